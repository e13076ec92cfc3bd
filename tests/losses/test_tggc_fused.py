"""The one-pass TGGC loss (``native/csrc/losses/tggc_loss.cpp``) against the PyTorch definition
(``tggc_loss(fused=False)``) on a scene where every gate fires: the loss, the per-pixel results
and the gradients to the reference depth and to two live neighbour maps, for each robust cost,
with and without the gradient through the consensus, with and without re-weighting."""

import pytest
import torch

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import plane_depth, rect_occluder_depth
from triags.losses.triangulation import TGGCConfig, tggc_loss

NW = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
NW = NW / NW.norm()
EXTENT = 3.0
REF = 3
NBS = [0, 1, 2, 4, 5, 6]
LIVE = (1, 4)  # positions in NBS whose maps carry gradient


@pytest.fixture(scope="module")
def scene():
    cams = ring_cameras(n=7, spread_deg=30.0, width=80, height=60, f=80.0)
    D = [plane_depth(c, NW, 0.05) for c in cams]
    maps = [D[j].float() for j in NBS]
    # an occluder in one neighbour and a smaller map in another: the gates and bounds all fire
    maps[2] = rect_occluder_depth(
        cams[NBS[2]], D[NBS[2]], [0.0, 0.0, 0.3], 0.2, [0.0, 0.0, 1.0]
    ).float()
    maps[5] = maps[5][:50, :70].contiguous()
    g = torch.Generator().manual_seed(3)
    ref = D[REF].float() * (1 + 0.01 * torch.randn(D[REF].shape, generator=g))
    return cams, ref, maps


def _run(scene, fused, pixels=None, cams=None, **kw):
    """Loss, info and the gradients to the reference depth and the live neighbour maps;
    ``cams`` (indexable by view) replaces the scene's cameras."""
    scene_cams, ref, maps = scene
    cams = scene_cams if cams is None else cams
    d = ref.clone().requires_grad_(True)
    live = {j: maps[j].clone().requires_grad_(True) for j in LIVE}
    nbd = [live.get(j, m) for j, m in enumerate(maps)]
    loss, info = tggc_loss(
        cams[REF],
        d,
        [cams[j] for j in NBS],
        nbd,
        extent=EXTENT,
        cfg=TGGCConfig(n_pixels=3000, **kw),
        sigma=0.01,
        pixels=pixels,
        generator=torch.Generator().manual_seed(0),
        fused=fused,
    )
    loss.backward()
    return loss.detach(), info, d.grad, [live[j].grad for j in LIVE]


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"robust": "l2"},
        {"detach_consensus": True},
        {"irls_iters": 0, "min_views": 3},
    ],
    ids=["gm", "l2", "detached", "no-irls-min3"],
)
def test_one_pass_loss_matches_the_definition(scene, kw, monkeypatch):
    from triags.native import cpu as kernels

    calls = []
    real = kernels.tggc_loss_fused
    monkeypatch.setattr(
        kernels, "tggc_loss_fused", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    l1, i1, gd1, gm1 = _run(scene, None, **kw)
    assert calls, "the default path on float32 CPU maps must run the one-pass kernel"
    l0, i0, gd0, gm0 = _run(scene, False, **kw)
    assert torch.equal(i1["pixels"], i0["pixels"])
    v0, v1 = i0["valid"], i1["valid"]
    assert 1000 < int(v0.sum()) < len(v0)  # some pixels fail (occluded, off the map)
    assert (v0 != v1).float().mean() < 2e-3  # a pixel on a threshold may part
    assert (i0["n_views"] != i1["n_views"]).float().mean() < 2e-3
    assert (i0["view_valid"] != i1["view_valid"]).float().mean() < 1e-3
    both = v0 & v1
    assert (i1["residual"][both] - i0["residual"][both]).abs().max() < 1e-5 * EXTENT
    assert (i1["X_star"][both] - i0["X_star"][both]).norm(dim=-1).max() < 1e-5 * EXTENT
    assert float(l1) == pytest.approx(float(l0), rel=2e-3)
    assert i1["n_valid"] == int(v1.sum()) and i1["raw"] == pytest.approx(float(l1) / 0.1)
    for a, b in ((gd1, gd0), *zip(gm1, gm0)):
        if kw.get("detach_consensus") and b is not gd0:
            assert a is None or not a.abs().any()  # no gradient reaches a neighbour then
            continue
        assert b.abs().sum() > 0
        assert float((a - b).abs().max() / b.abs().max()) < 1e-2  # float32 cancellation in r
        assert float((a - b).abs().sum() / b.abs().sum()) < 1e-3


def test_one_pass_loss_with_more_neighbours_than_one_vector_group(scene):
    """The pass evaluates a pixel's pairs eight neighbours at a time: with eleven (the scene's
    six, then five of them again) the second group, partly filled, gives each repeated view the
    first one's gates and the definition's results."""
    cams, ref, maps = scene
    order = list(range(len(NBS))) + [0, 1, 2, 4, 5]  # map 2 has the occluder, map 5 is smaller
    out = []
    for fused in (None, False):
        loss, info = tggc_loss(
            cams[REF],
            ref,
            [cams[NBS[j]] for j in order],
            [maps[j] for j in order],
            extent=EXTENT,
            cfg=TGGCConfig(n_pixels=3000),
            sigma=0.01,
            generator=torch.Generator().manual_seed(0),
            fused=fused,
        )
        out.append((float(loss), info))
    (l1, i1), (l0, i0) = out
    vv = i1["view_valid"]
    assert vv.shape[1] == len(order) and 0.2 < float(vv.float().mean()) < 0.99
    assert torch.equal(vv[:, len(NBS) :], vv[:, order[len(NBS) :]])
    assert (vv != i0["view_valid"]).float().mean() < 1e-3
    assert (i1["valid"] != i0["valid"]).float().mean() < 2e-3
    assert l1 == pytest.approx(l0, rel=2e-3)


def test_one_pass_loss_repeated_pixels_and_none_valid(scene):
    """A pixel listed twice counts twice, as in the definition; with no valid pixel the loss is
    zero and its gradient too."""
    cams, ref, _ = scene
    pix = torch.tensor([[40, 30], [40, 30], [41, 29]])
    l1, _, gd1, _ = _run(scene, None, pixels=pix)
    l0, _, gd0, _ = _run(scene, False, pixels=pix)
    assert float(l1) == pytest.approx(float(l0), rel=1e-3, abs=1e-9)
    torch.testing.assert_close(gd1, gd0, rtol=5e-3, atol=1e-7)
    far = torch.tensor([[0, 0]])  # the corner: no neighbour sees it within the occlusion gate
    loss, info, gd, _ = _run(scene, None, pixels=far, min_views=6)
    assert info["n_valid"] == 0 and float(loss) == 0.0 and not gd.abs().any()


def test_one_pass_kernel_rejects_bad_pixels(scene):
    from triags.native import cpu as kernels

    cams, ref, maps = scene
    Ks = [cams[j].K.float() for j in (REF, *NBS)]
    Vs = [cams[j].viewmat.float() for j in (REF, *NBS)]
    kw = dict(
        rel=0.1,
        occ_px=4.0,
        min_views=1,
        irls_scale=0.005,
        irls_iters=2,
        sigma=0.01,
        robust="gm",
        max_r2=1.0,
        through_consensus=True,
    )
    with pytest.raises(ValueError, match="tggc_loss_fused: pixels must lie inside"):
        kernels.tggc_loss_fused(ref, torch.tensor([[80, 0]]), Ks, Vs, maps, **kw)
    with pytest.raises(ValueError, match="tggc_loss_fused: pixels must lie inside"):
        kernels.tggc_loss_fused(ref, torch.tensor([[3, -1]]), Ks, Vs, maps, **kw)
    with pytest.raises(ValueError, match="tggc_loss_fused: pixels must be torch.int64"):
        kernels.tggc_loss_fused(ref, torch.tensor([[1.0, 0.0]]), Ks, Vs, maps, **kw)
    bad = [*Vs[:2], Vs[2][:3], *Vs[3:]]
    with pytest.raises(ValueError, match=r"Vs\[2\] must have shape \(4, 4\)"):
        kernels.tggc_loss_fused(ref, torch.tensor([[1, 0]]), Ks, bad, maps, **kw)
    with pytest.raises(ValueError, match="need k \\+ 1 = 7 intrinsics and poses"):
        kernels.tggc_loss_fused(ref, torch.tensor([[1, 0]]), Ks[:-1], Vs, maps, **kw)
    with pytest.raises(ValueError, match=r"maps\[0\] must be torch.float32"):
        kernels.tggc_loss_fused(
            ref, torch.tensor([[1, 0]]), Ks, Vs, [maps[0].double()] + maps[1:], **kw
        )


def test_one_pass_kernel_sums_and_scatters_as_its_per_pixel_outputs(scene):
    """The pass's sums (rho, valid pixels, views) and its dense gradient maps are those of
    its per-pixel outputs, repeated pixels adding up."""
    from triags.native import cpu as kernels

    cams, ref, maps = scene
    Ks = [cams[j].K.float() for j in (REF, *NBS)]
    Vs = [cams[j].viewmat.float() for j in (REF, *NBS)]
    g = torch.Generator().manual_seed(1)
    pix = torch.stack(
        [torch.randint(0, 80, (900,), generator=g), torch.randint(0, 60, (900,), generator=g)], 1
    )
    pix = torch.cat([pix, pix[:50]])
    kw = dict(rel=0.1, occ_px=4.0, min_views=2, irls_scale=0.005, irls_iters=2, sigma=0.01)
    kw.update(robust="gm", max_r2=1.0, through_consensus=True)
    out = kernels.tggc_loss_fused(ref, pix, Ks, Vs, maps, grad_depth=True, grad_maps=(1, 5), **kw)
    v = out.valid
    assert out.n_valid == int(v.sum()) and 200 < out.n_valid < len(pix)
    assert out.rho_sum == pytest.approx(float(out.rho[v].double().sum()), rel=1e-12)
    assert out.views_mean == pytest.approx(float(out.n_views.double().mean()), rel=1e-12)
    gD = torch.zeros(60 * 80).index_add_(0, pix[:, 1] * 80 + pix[:, 0], out.g_d).view(60, 80)
    torch.testing.assert_close(out.g_D, gD, rtol=1e-6, atol=1e-12)
    assert out.g_D.abs().sum() > 0
    for j in (1, 5):
        H, W = maps[j].shape
        idx = out.base[:, j, None] + torch.tensor([0, 1, W, W + 1])
        gm = torch.zeros(H * W).index_add_(0, idx.reshape(-1), out.g_taps[:, j].reshape(-1))
        assert out.g_maps[j].shape == (H, W) and out.g_maps[j].abs().sum() > 0
        torch.testing.assert_close(out.g_maps[j], gm.view(H, W), rtol=1e-6, atol=1e-12)
    assert set(out.g_maps) == {1, 5} and out.g_V is None


def test_one_pass_loss_gives_a_float64_map_its_own_dtype(scene):
    """A neighbour map of another dtype than the reference depth is read as float32 and gets
    its gradient back in its own dtype, equal to the definition's."""
    cams, ref, maps = scene
    out = []
    for fused in (None, False):
        d = ref.clone().requires_grad_(True)
        live = maps[1].double().requires_grad_(True)
        nbd = [live if j == 1 else m for j, m in enumerate(maps)]
        loss, _ = tggc_loss(
            cams[REF],
            d,
            [cams[j] for j in NBS],
            nbd,
            extent=EXTENT,
            cfg=TGGCConfig(n_pixels=2000),
            sigma=0.01,
            generator=torch.Generator().manual_seed(0),
            fused=fused,
        )
        loss.backward()
        out.append(live.grad)
    assert out[0].dtype == torch.float64
    assert float((out[0] - out[1]).abs().sum() / out[1].abs().sum()) < 1e-3


def _run_posed(scene, fused, focal=False, **kw):
    """``_run`` with every camera's pose (and with ``focal`` its focal length) under a small
    trained increment, as ``pose_opt`` gives them: the gradients to the increments too."""
    from dataclasses import replace

    from triags.model.poses import se3_exp

    cams = scene[0]
    ids = [REF, *NBS]
    g = torch.Generator().manual_seed(5)
    xi = (1e-3 * torch.randn(len(ids), 6, generator=g)).requires_grad_(True)
    lf = torch.zeros((), requires_grad=True)
    posed = {}
    for i, j in enumerate(ids):
        c = cams[j]
        K = c.K.float()
        if focal:
            K = K * torch.stack([lf.exp(), lf.exp(), torch.ones(())])[:, None]
        posed[j] = replace(c, viewmat=se3_exp(xi[i]) @ c.viewmat.float(), K=K)
    loss, info, gd, gm = _run(scene, fused, cams=posed, **kw)
    return loss, info, gd, gm, xi.grad


@pytest.mark.parametrize(
    "kw", [{}, {"robust": "l2"}, {"detach_consensus": True}], ids=["gm", "l2", "detached"]
)
def test_one_pass_loss_differentiates_the_poses(scene, kw, monkeypatch):
    """Refined cameras (poses carrying a gradient) stay on the one pass, and its gradient to
    every pose increment (the reference's and each neighbour's) is the definition's."""
    from triags.native import cpu as kernels

    calls = []
    real = kernels.tggc_loss_fused
    monkeypatch.setattr(
        kernels, "tggc_loss_fused", lambda *a, **k: calls.append(k["cam_grad"]) or real(*a, **k)
    )
    l1, i1, gd1, gm1, gx1 = _run_posed(scene, None, **kw)
    assert calls == [True]
    l0, i0, gd0, gm0, gx0 = _run_posed(scene, False, **kw)
    assert float(l1) == pytest.approx(float(l0), rel=2e-3)
    assert (i0["valid"] != i1["valid"]).float().mean() < 2e-3
    assert gx0.abs().min() > 0  # every view's rotation and translation is reached
    err = (gx1 - gx0).norm(dim=1) / gx0.norm(dim=1)
    assert float(err.max()) < 1e-2, err
    assert float((gx1 - gx0).norm() / gx0.norm()) < 3e-3
    assert float((gd1 - gd0).abs().sum() / gd0.abs().sum()) < 1e-3
    if not kw.get("detach_consensus"):
        for a, b in zip(gm1, gm0):
            assert float((a - b).abs().sum() / b.abs().sum()) < 1e-3


def test_one_pass_loss_leaves_a_refined_focal_length_to_the_definition(scene, monkeypatch):
    """The pass does not differentiate the intrinsics: a trained focal length takes the
    definitions' path."""
    from triags.native import cpu as kernels

    calls = []
    monkeypatch.setattr(kernels, "tggc_loss_fused", lambda *a, **k: calls.append(1))
    _, info, _, _, gx = _run_posed(scene, None, focal=True)
    assert not calls and info["n_valid"] > 1000 and gx.abs().sum() > 0
