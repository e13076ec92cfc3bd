"""The fused plane-induced homographies of PGSR's NCC term against their PyTorch definition
(``plane_homographies(fused=False)``): the matrices and the gradients to the depths and the
normals, with a skewed K and with normals nearly parallel to the image plane's rays, and to both
poses; the definition runs instead when an intrinsic matrix carries gradient; the NCC loss is
the same either way."""

import torch

from triags.cameras import Camera
from triags.losses.multiview import MultiViewConfig, ncc_homography_loss, plane_homographies


def _rig(skew=1.5):
    K = torch.tensor([[44.0, skew, 23.5], [0, 46.0, 17.0], [0, 0, 1]])
    Kn = torch.tensor([[42.0, 0.0, 25.0], [0, 43.0, 18.5], [0, 0, 1]])
    a = torch.tensor(0.15)
    V = torch.eye(4)
    V[:3, 3] = torch.tensor([0.02, -0.01, 0.05])
    Vn = torch.eye(4)
    Vn[:3, :3] = torch.tensor(
        [[torch.cos(a), 0, torch.sin(a)], [0, 1, 0], [-torch.sin(a), 0, torch.cos(a)]]
    )
    Vn[:3, 3] = torch.tensor([-0.3, 0.04, 0.02])
    return K, V, Kn, Vn


def _inputs(P=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(P, 2, generator=g) * torch.tensor([48.0, 36.0])
    d = 1.5 + torch.rand(P, generator=g)
    n = torch.randn(P, 3, generator=g)
    n[:, 2] = -n[:, 2].abs() - 0.2  # facing the camera
    n = n / n.norm(dim=-1, keepdim=True)
    return uv, d, n


def _grads(fused, uv, d, n, cams, w):
    d, n = d.clone().requires_grad_(), n.clone().requires_grad_()
    H = plane_homographies(uv, d, n, *cams, fused=fused)
    gd, gn = torch.autograd.grad((w * H).sum(), (d, n))
    return H.detach(), gd, gn


def test_fused_homographies_match_pytorch():
    cams = _rig()
    uv, d, n = _inputs()
    w = torch.randn(len(d), 3, 3, generator=torch.Generator().manual_seed(3))
    # the definition in float64 is the truth: the kernel computes in double, rounds at the end
    dbl = [c.double() for c in cams]
    H0, gd0, gn0 = _grads(False, uv.double(), d.double(), n.double(), dbl, w.double())
    H1, gd1, gn1 = _grads(True, uv, d, n, cams, w)
    assert (H0[:, 0, 2] - H0[:, 0, 2].mean()).abs().max() > 1.0  # per-pixel planes differ
    assert ((H0 - H1).abs().max() / H0.abs().max()) < 1e-6
    for a, b in ((gd0, gd1), (gn0, gn1)):
        assert a.abs().max() > 0
        assert ((a - b).abs().max() / a.abs().max()) < 1e-5


def test_pytorch_definition_matches_finite_differences():
    cams = [c.double() for c in _rig()]
    uv, d, n = (t.double() for t in _inputs(P=20, seed=1))
    d.requires_grad_()
    n.requires_grad_()
    assert torch.autograd.gradcheck(
        lambda d_, n_: plane_homographies(uv, d_, n_, *cams, fused=False), (d, n)
    )


def test_fused_pose_gradients_match_pytorch():
    from triags.model.poses import se3_exp

    K, V, Kn, Vn = _rig()
    uv, d, n = _inputs(P=300)
    w = torch.randn(300, 3, 3, generator=torch.Generator().manual_seed(4))
    base = torch.tensor([[0.03, -0.02, 0.01, 0.05, 0.02, -0.04], [0.01, 0.02, -0.01, 0, 0, 0]])
    out = []
    for fused in (False, True):
        xi = base.clone().requires_grad_()
        H = plane_homographies(uv, d, n, K, se3_exp(xi[0]) @ V, Kn, se3_exp(xi[1]) @ Vn, fused)
        (g,) = torch.autograd.grad((w * H).sum(), xi)
        out.append(g)
    assert out[0].abs().min() > 0
    torch.testing.assert_close(out[1], out[0], rtol=1e-4, atol=1e-5 * float(out[0].abs().max()))


def test_a_focal_gradient_takes_the_pytorch_definition(monkeypatch):
    from triags.native import cpu as kernels

    monkeypatch.setattr(kernels, "plane_homographies", None)  # would fail if called
    K, V, Kn, Vn = _rig()
    uv, d, n = _inputs(P=50)
    Kg = Kn.clone().requires_grad_()
    H = plane_homographies(uv, d, n, K, V, Kg, Vn)
    (gK,) = torch.autograd.grad(H.sum(), Kg)
    assert gK.abs().max() > 0


def test_ncc_loss_is_the_same_fused_or_not():
    K, V, Kn, Vn = _rig(skew=0.0)
    W, H = 48, 36
    ref = Camera(uid=0, width=W, height=H, K=K, viewmat=V)
    nb = Camera(uid=1, width=W, height=H, K=Kn, viewmat=Vn)
    g = torch.Generator().manual_seed(4)
    D = (2.0 + 0.2 * torch.rand(H, W, generator=g)).requires_grad_()
    normal = torch.zeros(H, W, 3)
    normal[..., 2] = -1.0
    normal = (normal + 0.1 * torch.randn(H, W, 3, generator=g)).requires_grad_()
    gray_r = torch.rand(H, W, generator=g)
    gray_n = torch.rand(H, W, generator=g)
    rows, cols = (
        torch.randint(4, H - 4, (60,), generator=g),
        torch.randint(4, W - 4, (60,), generator=g),
    )
    pix = torch.stack([cols, rows], -1)
    wts = torch.rand(60, generator=g)
    cfg = MultiViewConfig(ncc_valid_th=2.5)
    out = []
    for fused in (False, True):
        loss, n_ok = ncc_homography_loss(ref, D, normal, nb, gray_r, gray_n, pix, wts, cfg, fused)
        gD, gN = torch.autograd.grad(loss, (D, normal))
        out.append((float(loss.detach()), n_ok, gD, gN))
    (l0, k0, gD0, gN0), (l1, k1, gD1, gN1) = out
    assert k0 == k1 == 60
    assert abs(l0 - l1) < 1e-5 * abs(l0)
    for a, b in ((gD0, gD1), (gN0, gN1)):
        assert a.abs().max() > 0
        assert ((a - b).abs().max() / a.abs().max()) < 1e-3
