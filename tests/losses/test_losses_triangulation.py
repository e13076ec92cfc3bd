import numpy as np
import pytest
import torch

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import plane_depth, rect_occluder_depth
from triags.errors import ConfigError
from triags.losses.triangulation import (
    DepthCache,
    TGGCConfig,
    dlt_rows,
    residual_image,
    solve_dlt,
    tggc_loss,
    tggc_sigma,
)

NW = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
NW = NW / NW.norm()
OFF = 0.05
EXTENT = 3.0
REF = 3
NBS = [0, 1, 2, 4, 5, 6]


@pytest.fixture(scope="module")
def scene():
    cams = ring_cameras(n=7, spread_deg=30.0, width=80, height=60, f=80.0)
    D = [plane_depth(c, NW, OFF) for c in cams]
    return cams, D


def _run(scene, ref_depth, nb_depths=None, **kw):
    cams, D = scene
    nb_depths = [D[j] for j in NBS] if nb_depths is None else nb_depths
    cfg = TGGCConfig(**{k: v for k, v in kw.items() if k in TGGCConfig.__dataclass_fields__})
    rest = {k: v for k, v in kw.items() if k not in TGGCConfig.__dataclass_fields__}
    return tggc_loss(
        cams[REF],
        ref_depth,
        [cams[j] for j in NBS],
        nb_depths,
        extent=EXTENT,
        cfg=cfg,
        generator=torch.Generator().manual_seed(0),
        **rest,
    )


def test_consensus_is_the_rendered_point_when_depths_are_exact(scene):
    _, D = scene
    loss, info = _run(scene, D[REF])
    v = info["valid"]
    assert info["n_valid"] > 0.9 * 4096
    assert info["n_views"][v].float().mean() > 4
    assert info["residual"][v].max() < 1e-5 * EXTENT
    assert float(loss) < 1e-10
    # float32 round-off stays small too
    _, info32 = _run(scene, D[REF].float(), [D[j].float() for j in NBS])
    assert info32["residual"][info32["valid"]].max() < 2e-5 * EXTENT


@pytest.mark.parametrize("delta", [0.01, -0.02, 0.05])
def test_perturbed_reference_depth_gives_residual_of_right_sign_and_size(scene, delta):
    cams, D = scene
    d = (D[REF] + delta).requires_grad_(True)
    loss, info = _run(scene, d, detach_consensus=True)
    v = info["valid"]
    pix = info["pixels"][v]
    # X* sits on the neighbours' surface: X_r - X* is delta along the reference ray (z = 1 ray)
    from triags.cameras import backproject_depth

    uv = pix.double() + 0.5
    X_true = backproject_depth(D[REF][pix[:, 1], pix[:, 0]], cams[REF].K, cams[REF].viewmat, uv)
    ray_len = (
        backproject_depth(
            torch.ones(len(uv), dtype=torch.float64), cams[REF].K, cams[REF].viewmat, uv
        )
        - cams[REF].center
    ).norm(dim=-1)
    err_true = (info["X_star"][v] - X_true).norm(dim=-1)
    assert err_true.median() < 0.05 * abs(delta)
    ratio = info["residual"][v] / (abs(delta) * ray_len)
    assert 0.9 < ratio.median() < 1.05 and ratio.min() > 0.7
    loss.backward()
    g = d.grad[pix[:, 1], pix[:, 0]]
    # the loss pulls the depth back: gradient has the sign of delta at (nearly) every pixel
    assert (torch.sign(g) == np.sign(delta)).float().mean() > 0.99


def test_occluded_neighbour_is_gated_out(scene):
    cams, D = scene
    occ = rect_occluder_depth(
        cams[1], D[1], center=(0.0, 0.0, 1.0), half=0.5, normal=(0.0, 0.0, 1.0)
    )
    hit = occ < D[1] - 1e-9
    assert hit.float().mean() > 0.03
    nbd = [occ if j == 1 else D[j] for j in NBS]
    col = NBS.index(1)
    _, info = _run(scene, D[REF], nbd)
    _, nogate = _run(scene, D[REF], nbd, occlusion_px=1e9, irls_iters=0)
    # views the forward-backward gate removed are views whose pixel sees the occluder
    newly = nogate["view_valid"][:, col] & ~info["view_valid"][:, col]
    assert newly.sum() > 20
    from triags.cameras import backproject_depth, project

    pix = info["pixels"][newly]
    X = backproject_depth(
        D[REF][pix[:, 1], pix[:, 0]], cams[REF].K, cams[REF].viewmat, pix.double() + 0.5
    )
    uv, _ = project(X, cams[1].K, cams[1].viewmat)
    ij = uv.floor().long()
    near = torch.zeros(len(ij), dtype=torch.bool)
    for du in (-1, 0, 1):  # bilinear taps: the occluder within a pixel
        for dv in (-1, 0, 1):
            u = (ij[:, 0] + du).clamp(0, 79)
            v = (ij[:, 1] + dv).clamp(0, 59)
            near |= hit[v, u]
    assert near.all()
    # the occluders the gate cannot tell from a depth error are outvoted by IRLS
    assert info["residual"][info["valid"]].max() < 0.01
    assert nogate["residual"][nogate["valid"]].max() > 0.3


def test_batched_solver_matches_float64_reference():
    g = torch.Generator().manual_seed(1)
    P = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    X = torch.randn(200, 3, generator=g, dtype=torch.float64)
    q = torch.einsum("vij,pj->pvi", P[:, :, :3], X) + P[None, :, :, 3]
    uv = q[..., :2] / q[..., 2:] + 0.01 * torch.randn(200, 5, 2, generator=g, dtype=torch.float64)
    A = dlt_rows(P[None].expand(200, -1, -1, -1), uv)
    w = torch.rand(200, 5, generator=g, dtype=torch.float64) + 0.1
    Aw = (A * w.sqrt()[..., None, None]).reshape(200, 10, 4).numpy()
    ref = np.stack([np.linalg.svd(a)[2][-1] for a in Aw])
    for solver, dt, tol in [
        ("eigh", torch.float64, 1e-9),
        ("svd", torch.float64, 1e-9),
        ("svd", torch.float32, 1e-3),
        ("eigh", torch.float32, 1e-2),
    ]:
        h = solve_dlt(A.to(dt), w.to(dt), solver, dt).double().numpy()
        cos = np.abs((h * ref).sum(-1)) / np.linalg.norm(h, axis=-1)
        assert np.all(1 - cos < tol), (solver, dt, (1 - cos).max())
    # the closed-form inhomogeneous solver (h4 = 1) against float64 least squares
    x_ref = np.stack([np.linalg.lstsq(a[:, :3], -a[:, 3], rcond=None)[0] for a in Aw])
    h = solve_dlt(A, w, "normal", torch.float64).numpy()
    np.testing.assert_allclose(h[:, :3] / h[:, 3:], x_ref, rtol=1e-8, atol=1e-10)


def test_solvers_agree_in_the_consensus(scene):
    """In the conditioned frame all three solvers give the same consensus (to 1e-3 of the residual)."""
    _, D = scene
    out = {}
    for solver in ("normal", "eigh", "svd"):
        _, info = _run(scene, D[REF] + 0.03, solver=solver)
        out[solver] = info
    v = out["svd"]["valid"] & out["normal"]["valid"] & out["eigh"]["valid"]
    for solver in ("normal", "eigh"):
        diff = (out[solver]["X_star"][v] - out["svd"]["X_star"][v]).norm(dim=-1)
        assert diff.max() < 1e-3 * 0.03, (solver, diff.max())


def test_gradient_reaches_the_rendered_neighbour_only_when_not_detached(scene):
    _, D = scene
    for detach in (False, True):
        d_ref = (D[REF] + 0.02).requires_grad_(True)
        d_nb = D[4].clone().requires_grad_(True)
        nbd = [d_nb if j == 4 else D[j] for j in NBS]
        loss, _ = _run(scene, d_ref, nbd, detach_consensus=detach)
        loss.backward()
        assert d_ref.grad.abs().sum() > 0
        if detach:
            assert d_nb.grad is None or d_nb.grad.abs().sum() == 0
        else:
            assert d_nb.grad.abs().sum() > 0


def test_literal_mode_is_degenerate(scene):
    """The paper read literally: X* = X_r to round-off, whatever the depth, and no gradient."""
    _, D = scene
    for dt, solver in [(torch.float64, "eigh"), (torch.float32, "svd")]:
        d = (D[REF].to(dt) * 1.1 + 0.05).requires_grad_(True)
        loss, info = _run(
            scene,
            d,
            mode="literal",
            solver=solver,
            solve_dtype="float32" if dt == torch.float32 else "float64",
        )
        v = info["valid"]
        assert info["n_valid"] > 0.9 * 4096
        assert info["residual"][v].max() < 1e-5 * EXTENT
        loss.backward()
        assert d.grad.abs().max() < 1e-6
    # the consensus mode on the same perturbed depth carries a real gradient
    d = (D[REF] * 1.1 + 0.05).requires_grad_(True)
    loss, _ = _run(scene, d)
    loss.backward()
    assert d.grad.abs().max() > 1e-6


def test_released_mode_reproduces_the_sign_bug(scene):
    _, D = scene
    loss, info = _run(scene, D[REF].float(), [D[j].float() for j in NBS], mode="released")
    v = info["valid"]
    X_r_norm = info["X_star"][v].norm(dim=-1)
    res = info["residual"][v]
    flipped = res > 1e-3
    # every point is either right (residual ~0) or mirrored through the origin (residual 2|X_r|)
    assert torch.allclose(res[flipped], 2 * X_r_norm[flipped], rtol=1e-3)
    assert 0.0 < info["flipped_frac"] < 1.0
    assert abs(flipped.float().mean().item() - info["flipped_frac"]) < 1e-6
    assert float(loss) > 1e-3


def test_l2_and_sigma_schedule_and_config_errors(scene):
    _, D = scene
    lg, ig = _run(scene, D[REF] + 0.05)
    ll, il = _run(scene, D[REF] + 0.05, robust="l2")
    assert float(ll) > float(lg)  # GM saturates, L2 does not
    cfg = TGGCConfig()
    assert tggc_sigma(cfg, 0, 100, 2.0) == pytest.approx(cfg.sigma_start_rel * 2.0)
    assert tggc_sigma(cfg, 100, 100, 2.0) == pytest.approx(cfg.sigma_end_rel * 2.0)
    mid = tggc_sigma(cfg, 75, 100, 2.0)
    assert mid == pytest.approx(2.0 * (cfg.sigma_start_rel * cfg.sigma_end_rel) ** 0.5)
    with pytest.raises(ConfigError):
        TGGCConfig(mode="bogus").validate()
    img = residual_image(ig, 60, 80)
    assert torch.isfinite(img).sum() == ig["n_valid"]


def test_depth_cache():
    c = DepthCache()
    c.update(3, torch.ones(4, 5, 1, requires_grad=True) * 2, step=10)
    assert 3 in c and len(c) == 1 and c.nbytes == 4 * 5 * 4
    assert not c.get(3).requires_grad and c.get(3).shape == (4, 5)
    assert c.age(3, 25) == 15 and c.age(7, 25) is None
    live = torch.zeros(4, 5, requires_grad=True)
    kept, depths = c.gather([3, 7, 8], live={8: live})
    assert kept == [3, 8] and depths[1] is live


def test_neighbour_samples_across_a_depth_edge_are_dropped():
    from triags.losses.triangulation import _sample_depth_many

    D = torch.full((6, 8), 2.0, dtype=torch.float64)
    D[:, 4:] = 3.0  # a step edge between columns 3 and 4 (pixel centres 3.5 and 4.5)
    # u = 4.0 interpolates between the centres 3.5 (depth 2) and 4.5 (depth 3): dropped
    uv = torch.tensor([[2.0, 3.0], [4.0, 3.0], [4.6, 3.0], [6.0, 3.0]], dtype=torch.float64)

    def agree(rel):
        return _sample_depth_many(D[None], uv[:, None], rel)[1][:, 0]

    assert agree(0.1).tolist() == [True, False, True, True]
    assert agree(0.6).all()


def test_fused_consensus_solve_matches_pytorch(scene):
    """The C++ TGGC (observations and solve, float32 CPU) equals the PyTorch definition: consensus
    points, and the gradients the loss sends to the reference depth and the rendered neighbour."""
    _, D = scene
    outs = []
    for fused in (True, False):
        d_ref = (
            (
                D[REF]
                + 0.02 * torch.sin(torch.arange(D[REF].numel()).reshape(D[REF].shape).double() / 50)
            )
            .float()
            .requires_grad_(True)
        )
        d_nb = D[4].float().clone().requires_grad_(True)
        nbd = [d_nb if j == 4 else D[j].float() for j in NBS]
        loss, info = _run(scene, d_ref, nbd, irls_iters=2, fused=fused)
        loss.backward()
        outs.append((float(loss.detach()), info["X_star"], info["valid"], d_ref.grad, d_nb.grad))
    (l1, x1, v1, gr1, gn1), (l2, x2, v2, gr2, gn2) = outs
    assert torch.equal(v1, v2) and v1.sum() > 1000
    assert (x1[v1] - x2[v1]).norm(dim=-1).max() < 1e-5 * EXTENT
    assert l1 == pytest.approx(l2, rel=1e-4)
    for a, b in ((gr1, gr2), (gn1, gn2)):
        assert b.abs().sum() > 0
        assert float((a - b).abs().max() / b.abs().max()) < 1e-3


def test_fused_consensus_point_gradient_in_the_observations():
    """consensus_point's analytic backward (C++) against autograd through the PyTorch solve, on
    random well-posed systems with some zero-weight views and one singular pixel."""
    from triags.losses.triangulation import consensus_point

    g = torch.Generator().manual_seed(1)
    cams = ring_cameras(n=5, spread_deg=40.0, width=80, height=60, f=80.0)
    P = torch.stack([c.K.double() @ c.viewmat.double()[:3] for c in cams]).float()
    Pn = 64
    X = 0.3 * torch.randn(Pn, 3, generator=g, dtype=torch.float64)
    Xh = torch.cat([X, torch.ones(Pn, 1, dtype=torch.float64)], 1)
    proj = torch.einsum("vij,pj->pvi", P.double(), Xh)
    O = (proj[..., :2] / proj[..., 2:]).float() + 4.0 * torch.randn(Pn, 5, 2, generator=g)
    w = (torch.rand(Pn, 5, generator=g) > 0.2).float()
    w[:, 0] = 1.0
    w[0, 1:] = 0.0  # only its own ray: singular
    X0 = (X + 0.01 * torch.randn(Pn, 3, generator=g, dtype=torch.float64)).float()
    s = (proj[:, 0, 2]).float()
    ref_O = O.clone().requires_grad_(True)
    ours_O = O.clone().requires_grad_(True)
    Xr, okr = consensus_point(ref_O, P, w, X0, s, fused=False)
    Xo, oko = consensus_point(ours_O, P, w, X0, s, fused=True)
    assert torch.equal(okr, oko) and not oko[0] and oko[1:].all()
    torch.testing.assert_close(Xo[oko], Xr[okr].float(), atol=1e-5, rtol=1e-5)
    wts = torch.randn(Pn, 3, generator=g)
    (Xr[okr] * wts[okr]).sum().backward()
    (Xo[oko] * wts[oko]).sum().backward()
    ga, gb = ours_O.grad, ref_O.grad
    assert gb.abs().max() > 0
    assert float((ga - gb).abs().max() / gb.abs().max()) < 1e-4


def test_fused_irls_matches_the_pytorch_loop():
    """consensus_point_irls in C++ (the whole re-weighting loop) against the PyTorch loop: the
    consensus points after two re-weightings, and the gradient to the observations through the
    last solve; an outlying view's weight must have moved the point."""
    from triags.losses.triangulation import consensus_point, consensus_point_irls

    g = torch.Generator().manual_seed(2)
    cams = ring_cameras(n=6, spread_deg=40.0, width=80, height=60, f=80.0)
    P = torch.stack([c.K.double() @ c.viewmat.double()[:3] for c in cams]).float()
    Pn = 96
    X = 0.3 * torch.randn(Pn, 3, generator=g, dtype=torch.float64)
    Xh = torch.cat([X, torch.ones(Pn, 1, dtype=torch.float64)], 1)
    proj = torch.einsum("vij,pj->pvi", P.double(), Xh)
    O = (proj[..., :2] / proj[..., 2:]).float() + 0.5 * torch.randn(Pn, 6, 2, generator=g)
    O[:, 3] += 15.0  # one view disagrees by far: the re-weighting must discount it
    w = torch.ones(Pn, 6)
    X0 = (X + 0.01 * torch.randn(Pn, 3, generator=g, dtype=torch.float64)).float()
    s = proj[:, 0, 2].float()
    Y = (X[:, None] + 0.002 * torch.randn(Pn, 5, 3, generator=g, dtype=torch.float64)).float()
    Y[:, 2] += 0.2  # view 3's point on the reference ray (Y is indexed from view 1)
    outs = []
    for fused in (False, True):
        Og = O.clone().requires_grad_(True)
        Xs, ok = consensus_point_irls(Og, P, w, X0, s, Y, 0.01, 2, fused=fused)
        wts = torch.randn(Pn, 3, generator=torch.Generator().manual_seed(3))
        (Xs[ok] * wts[ok]).sum().backward()
        outs.append((Xs.detach(), ok, Og.grad))
    (x0, ok0, g0), (x1, ok1, g1) = outs
    assert torch.equal(ok0, ok1) and ok0.all()
    assert (x0 - x1).norm(dim=-1).max() < 1e-5
    plain, _ = consensus_point(O, P, w, X0, s, fused=False)
    assert (plain - x0).norm(dim=-1).median() > 10 * (x0 - X.float()).norm(dim=-1).median()
    assert g0.abs().max() > 0
    assert float((g0 - g1).abs().max() / g0.abs().max()) < 1e-4


def test_fused_observations_match_pytorch_values_gates_and_gradients(scene):
    """consensus_observations in C++ against its PyTorch definition, on a scene where every gate
    fires: an occluder in one neighbour, a perturbed reference (so X_j != X_r), pixels near the
    borders, and neighbour maps of different sizes; gradients to X_r and to the rendered map."""
    from triags.cameras import backproject_depth
    from triags.losses.triangulation import consensus_observations

    cams, D = scene
    ref = cams[REF]
    nbs = [cams[j] for j in NBS]
    maps = [D[j].float().clone() for j in NBS]
    maps[2] = rect_occluder_depth(
        cams[NBS[2]], D[NBS[2]], [0.0, 0.0, 0.3], 0.2, [0.0, 0.0, 1.0]
    ).float()
    maps[4] = maps[4][:50, :70].contiguous()  # a smaller map: its own bounds apply
    g = torch.Generator().manual_seed(5)
    pix = torch.stack(
        [
            torch.randint(0, ref.width, (3000,), generator=g),
            torch.randint(0, ref.height, (3000,), generator=g),
        ],
        -1,
    )
    Dr = D[REF].float()
    d = (Dr[pix[:, 1], pix[:, 0]] * (1 + 0.03 * torch.randn(3000, generator=g))).clamp_min(0.1)
    uv = pix.float() + 0.5
    K, Vm = ref.K.float(), ref.viewmat.float()
    Ks = torch.stack([c.K.float() for c in nbs])
    Vs = torch.stack([c.viewmat.float() for c in nbs])
    C_r = -(Vm[:3, :3].T @ Vm[:3, 3])
    ray = backproject_depth(torch.ones_like(d), K, Vm, uv) - C_r
    ray = ray / ray.norm(dim=-1, keepdim=True)
    wts = torch.randn(3000, len(nbs), 2, generator=g)
    outs = []
    for fused in (True, False):
        dd = d.clone().requires_grad_(True)
        live = maps[1].clone().requires_grad_(True)
        ms = [live if j == 1 else m for j, m in enumerate(maps)]
        X_r = backproject_depth(dd, K, Vm, uv)
        o, Y, ok = consensus_observations(X_r, ray, uv, K, Vm, Ks, Vs, ms, 0.1, 1.0, fused=fused)
        (o * wts * ok[..., None]).sum().backward()
        outs.append((o.detach(), Y, ok, dd.grad, live.grad))
    (o1, Y1, k1, gd1, gm1), (o2, Y2, k2, gd2, gm2) = outs
    # every gate is exercised, and the two agree on (almost) all of them: float32 PyTorch and
    # the double-precision kernel may part on a sample that sits on a threshold
    assert 0.3 < k2.float().mean() < 0.95
    assert (k1 != k2).float().mean() < 1e-3
    both = k1 & k2
    assert (o1[both] - o2[both]).abs().max() < 2e-3  # pixels; float32 through two projections
    assert (Y1[both] - Y2[both]).abs().max() < 1e-4 * EXTENT
    assert torch.isfinite(o1).all() and torch.isfinite(Y1).all()
    for a, b in ((gd1, gd2), (gm1, gm2)):
        assert b.abs().sum() > 0
        assert float((a - b).abs().max() / b.abs().max()) < 2e-3


def test_refined_cameras_get_the_whole_gradient_on_the_cpu(scene):
    """With cameras that carry a gradient (pose refinement), the default path on float32 CPU
    maps gives every camera the gradient of the PyTorch definition (run in float64 here, so
    that the float32 paths' own rounding is measured against the same truth): the batched C++
    observations and solve hold the cameras constant, so they must not run then."""
    from dataclasses import replace

    from triags.model.poses import se3_exp

    cams, D = scene

    def grads(fused, dt=torch.float32):
        xi = torch.zeros(len(cams), 6, dtype=dt, requires_grad=True)
        live = [
            replace(c, viewmat=se3_exp(xi[i]) @ c.viewmat.to(dt), K=c.K.to(dt))
            for i, c in enumerate(cams)
        ]
        loss, _ = tggc_loss(
            live[REF],
            (D[REF] + 0.02).to(dt),
            [live[j] for j in NBS],
            [D[j].to(dt) for j in NBS],
            extent=EXTENT,
            cfg=TGGCConfig(n_pixels=512),
            generator=torch.Generator().manual_seed(0),
            fused=fused,
        )
        loss.backward()
        return xi.grad.double()

    auto, definition = grads(None), grads(False, torch.float64)
    assert definition[NBS].abs().sum(1).min() > 0  # every neighbour's pose gets one
    # float32 against float64: ~1e-5 relative (the float32 definition is as far off)
    torch.testing.assert_close(auto, definition, rtol=1e-4, atol=1e-5)
    assert float((auto - definition).norm() / definition.norm()) < 2e-5
