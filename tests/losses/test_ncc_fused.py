"""The fused NCC kernel against the PyTorch definition (``ncc_scores(fused=False)``): scores and
the gradient to the homographies, then the whole NCC term's gradient to depth and normals."""

import pytest
import torch

from triags.losses.multiview import MultiViewConfig, ncc_homography_loss, ncc_scores


def _gray(h, w, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 1, h // 4, w // 4, generator=g)  # smooth texture: gradients are informative
    x = torch.nn.functional.interpolate(x, size=(h, w), mode="bicubic", align_corners=False)
    return (x[0, 0] + 0.05 * torch.rand(h, w, generator=g)).contiguous()


def _homographies(P, seed):
    g = torch.Generator().manual_seed(seed)
    Hm = torch.eye(3).repeat(P, 1, 1)
    Hm[:, :2, :2] += 0.05 * torch.randn(P, 2, 2, generator=g)
    Hm[:, :2, 2] += 3.0 * torch.randn(P, 2, generator=g)
    Hm[:, 2, :2] += 1e-3 * torch.randn(P, 2, generator=g)
    return Hm


@pytest.mark.parametrize(
    "s_r,s_n,radius,off",
    [(1.0, 1.0, 3, 0.5), (2.0, 1.0, 2, 0.5), (1.0, 0.5, 3, 0.5), (1.0, 1.0, 3, 0.3)],
    ids=["centres", "ref-2x", "nb-half", "off-centre"],
)
def test_fused_ncc_matches_pytorch(s_r, s_n, radius, off):
    """Pixel centres on a same-size reference read it at whole pixels (the kernel's shortcut);
    a larger reference or off-centre points take the bilinear taps."""
    W, H = 48, 40
    ref = _gray(int(H * s_r), int(W * s_r), 1)
    nb = _gray(int(H * s_n), int(W * s_n), 2)
    P = 300
    g = torch.Generator().manual_seed(3)
    uv = torch.stack(
        [torch.randint(0, W, (P,), generator=g), torch.randint(0, H, (P,), generator=g)], -1
    )
    uv = uv.float() + off  # includes border pixels: the patches read zero padding
    Hm0 = _homographies(P, 4)
    w = torch.rand(P, generator=g)
    out = {}
    for name, fused, dt in (
        ("torch64", False, torch.float64),
        ("torch32", False, torch.float32),
        ("fused", True, torch.float32),
    ):
        Hm = Hm0.to(dt).requires_grad_()
        sc = ncc_scores(Hm, uv.to(dt), ref.to(dt), nb.to(dt), s_r, s_n, radius, fused=fused)
        (gH,) = torch.autograd.grad((sc * w.to(dt)).sum(), Hm)
        out[name] = (sc.detach().double(), gH.double())
    (s0, g0), (s1, g1) = out["torch64"], out["fused"]
    assert s0.min() < 0.5 and s0.max() > 0.9  # both well matched and poor patches
    # the kernel sums in double: closer to the float64 definition than float32 PyTorch is
    assert (s0 - s1).abs().max() < 2e-5
    assert (out["torch32"][0] - s1).abs().max() < 5e-4
    assert g0.abs().max() > 0
    rel = ((g0 - g1).abs().max() / g0.abs().max()).item()
    assert rel < 1e-4, rel


def test_ncc_backward_from_the_forwards_taps_equals_sampling_again():
    """The forward's kept neighbour samples and derivatives give the backward bit for bit what
    sampling the neighbour again gives, borders and far-off points included."""
    from triags.native import cpu as kernels

    W, H = 48, 40
    ref, nb = _gray(H, W, 1), _gray(H, W, 2)
    g = torch.Generator().manual_seed(3)
    P = 300
    uv = (
        torch.stack(
            [torch.randint(0, W, (P,), generator=g), torch.randint(0, H, (P,), generator=g)], -1
        ).float()
        + 0.5
    )
    Hm = _homographies(P, 4)
    Hm[:5, 0, 2] += 1e4  # patches that land far outside the neighbour read padding only
    w = torch.rand(P, generator=g)
    s0 = kernels.ncc_forward(Hm, uv, ref, nb, 1.0, 1.0, 3)
    s1, taps = kernels.ncc_forward(Hm, uv, ref, nb, 1.0, 1.0, 3, keep_taps=True)
    assert taps.shape == (P, 3, 49)
    assert torch.equal(s0, s1)
    g0 = kernels.ncc_backward(Hm, uv, ref, nb, 1.0, 1.0, 3, w)
    g1 = kernels.ncc_backward(Hm, uv, ref, nb, 1.0, 1.0, 3, w, taps)
    assert g0.abs().max() > 0
    assert torch.equal(g0, g1)
    with pytest.raises(ValueError, match="taps"):
        kernels.ncc_backward(Hm, uv, ref, nb, 1.0, 1.0, 3, w, taps[:, :2])


def test_fused_ncc_term_gives_the_same_depth_and_normal_gradients(camera_pair):
    ref_cam, nb_cam, depth, normal = camera_pair
    W, H = ref_cam.width, ref_cam.height
    ref, nb = _gray(H, W, 5), _gray(H, W, 6)
    g = torch.Generator().manual_seed(7)
    pix = torch.stack(
        [
            torch.randint(3, W - 3, (400,), generator=g),
            torch.randint(3, H - 3, (400,), generator=g),
        ],
        -1,
    )
    wts = torch.rand(400, generator=g)
    cfg = MultiViewConfig(ncc_valid_th=2.5)  # keep every patch: compare all gradients
    res = {}
    for fused in (False, True):
        d = depth.clone().requires_grad_()
        n = normal.clone().requires_grad_()
        loss, nv = ncc_homography_loss(ref_cam, d, n, nb_cam, ref, nb, pix, wts, cfg, fused=fused)
        gd, gn = torch.autograd.grad(loss, (d, n))
        res[fused] = (float(loss.detach()), nv, gd, gn)
    (l0, n0, gd0, gn0), (l1, n1, gd1, gn1) = res[False], res[True]
    assert n0 == n1 == 400
    assert abs(l0 - l1) < 1e-5
    for a, b in ((gd0, gd1), (gn0, gn1)):
        assert a.abs().max() > 0
        assert ((a - b).abs().max() / a.abs().max()) < 1e-3


@pytest.fixture
def camera_pair():
    from triags.cameras import Camera

    W, H = 40, 32
    K = torch.tensor([[40.0, 0, 20.5], [0, 40.0, 15.0], [0, 0, 1]])
    V = torch.eye(4)
    a = torch.tensor(0.08)
    Vn = torch.eye(4)
    Vn[:3, :3] = torch.tensor(
        [[torch.cos(a), 0, torch.sin(a)], [0, 1, 0], [-torch.sin(a), 0, torch.cos(a)]]
    )
    Vn[0, 3] = -0.2
    ref_cam = Camera(uid=0, width=W, height=H, K=K, viewmat=V)
    nb_cam = Camera(uid=1, width=W, height=H, K=K, viewmat=Vn)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    depth = (2.0 + 0.01 * xx + 0.005 * yy).float()[..., None]
    normal = (
        torch.nn.functional.normalize(torch.tensor([0.1, 0.05, -1.0]), dim=0)
        .expand(H, W, 3)
        .contiguous()
    )
    return ref_cam, nb_cam, depth, normal
