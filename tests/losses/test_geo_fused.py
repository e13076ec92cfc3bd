"""The fused forward-backward reprojection kernel against its PyTorch definition
(``forward_backward(fused=False)``): errors, validity and the gradients to the reference depth
and the neighbour's depth map, on every pixel and on a pixel list, and to both poses; and the
definition runs instead when an intrinsic matrix carries gradient."""

import pytest
import torch

from triags.cameras import Camera
from triags.losses.multiview import forward_backward


def _pair(W=48, H=36, skew=0.0):
    K = torch.tensor([[44.0, skew, 23.5], [0, 46.0, 17.0], [0, 0, 1]])
    Kn = torch.tensor([[42.0, 0.0, 25.0], [0, 43.0, 18.5], [0, 0, 1]])
    a = torch.tensor(0.12)
    Vn = torch.eye(4)
    Vn[:3, :3] = torch.tensor(
        [[torch.cos(a), 0, torch.sin(a)], [0, 1, 0], [-torch.sin(a), 0, torch.cos(a)]]
    )
    Vn[:3, 3] = torch.tensor([-0.25, 0.03, 0.02])
    ref = Camera(uid=0, width=W, height=H, K=K, viewmat=torch.eye(4))
    nb = Camera(uid=1, width=W + 4, height=H - 2, K=Kn, viewmat=Vn)
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    D = 2.0 + 0.01 * xx + 0.004 * yy + 0.02 * torch.rand(H, W, generator=g)
    D[5:9, 10:16] = 0.0  # a hole: its pixels and the neighbour pixels reading it are invalid
    yn, xn = torch.meshgrid(torch.arange(H - 2), torch.arange(W + 4), indexing="ij")
    Dn = 2.1 + 0.008 * xn - 0.003 * yn + 0.02 * torch.rand(H - 2, W + 4, generator=g)
    Dn[20:24, 3:12] = 0.0
    return ref, nb, D.float(), Dn.float()


def _pixels(n: int = 500, W: int = 48, H: int = 36) -> torch.Tensor:
    """(n, 2) random (col, row) pixels of a ``_pair`` reference, repeats allowed."""
    g = torch.Generator().manual_seed(2)
    return torch.stack(
        [torch.randint(0, W, (n,), generator=g), torch.randint(0, H, (n,), generator=g)], -1
    )


def _run(fused, ref, nb, D, Dn, pixels, keep=None, seed=1):
    D, Dn = D.clone().requires_grad_(), Dn.clone().requires_grad_()
    err, valid = forward_backward(ref, D, nb, Dn, pixels=pixels, fused=fused)
    w = torch.rand(err.shape, generator=torch.Generator().manual_seed(seed))
    if keep is not None:  # |.| has no gradient direction at 0: float32 and double part there
        w = w * keep
    gD, gDn = torch.autograd.grad((w * err).sum(), (D, Dn))
    return err.detach(), valid, gD, gDn


@pytest.mark.parametrize("use_pixels,skew", [(False, 0.0), (False, 1.5), (True, 0.0), (True, 1.5)])
def test_fused_forward_backward_matches_pytorch(use_pixels, skew):
    ref, nb, D, Dn = _pair(skew=skew)
    pix = _pixels() if use_pixels else None
    e0, v0, _, _ = _run(False, ref, nb, D, Dn, pix)
    keep = e0 > 1e-3
    e0, v0, gD0, gDn0 = _run(False, ref, nb, D, Dn, pix, keep)
    e1, v1, gD1, gDn1 = _run(True, ref, nb, D, Dn, pix, keep)
    n = v0.numel()
    assert 0.5 * n < int(v0.sum()) < n  # most pixels valid, some not (hole, edges)
    assert int((v0 != v1).sum()) <= max(1, n // 500)  # only a threshold hit by rounding
    both = v0 & v1
    assert e0[both].max() > 0.05  # the depths disagree: real errors
    assert (e0[both] - e1[both]).abs().max() < 2e-3
    for a, b in ((gD0, gD1), (gDn0, gDn1)):
        assert a.abs().max() > 0
        assert ((a - b).abs().max() / a.abs().max()) < 1e-4


def _posed(cam, xi):
    from dataclasses import replace

    from triags.model.poses import se3_exp

    return replace(cam, viewmat=se3_exp(xi) @ cam.viewmat.float())


@pytest.mark.parametrize("use_pixels", [False, True])
def test_fused_pose_gradients_match_pytorch(use_pixels):
    """Both poses under trained increments (a moved reference too: every term of the relative
    pose is exercised): the kernel's gradients to them are the definition's."""
    ref, nb, D, Dn = _pair(skew=1.5)
    pix = _pixels() if use_pixels else None
    base = torch.tensor([[0.03, -0.02, 0.01, 0.05, 0.02, -0.04], [0.01, 0.02, -0.01, 0, 0, 0]])
    out = []
    for fused in (False, True):
        xi = base.clone().requires_grad_()
        err, valid = forward_backward(
            _posed(ref, xi[0]), D, _posed(nb, xi[1]), Dn, pixels=pix, fused=fused
        )
        w = torch.rand(err.shape, generator=torch.Generator().manual_seed(1)) * (err > 1e-3)
        (g,) = torch.autograd.grad((w * err).sum(), xi)
        out.append(g)
    assert valid.sum() > 100 and out[0].abs().min() > 0
    torch.testing.assert_close(out[1], out[0], rtol=2e-4, atol=1e-4 * float(out[0].abs().max()))


def test_a_focal_gradient_takes_the_pytorch_definition(monkeypatch):
    from triags.native import cpu as kernels

    monkeypatch.setattr(kernels, "geo_forward", None)  # would fail if called
    ref, nb, D, Dn = _pair()
    K = nb.K.clone().requires_grad_()
    nb_g = Camera(uid=1, width=nb.width, height=nb.height, K=K, viewmat=nb.viewmat)
    err, valid = forward_backward(ref, D, nb_g, Dn)
    (gK,) = torch.autograd.grad(err.sum(), K)
    assert valid.any() and gK.abs().max() > 0


def test_kept_pixels_matches_the_pytorch_selection_and_weights():
    from triags.native import cpu as kernels

    g = torch.Generator().manual_seed(3)
    for P, th in [(0, 1.0), (1, 1.0), (2500, 1.0), (2500, 0.1 + 1e-9), (777, 0.5)]:
        err = torch.rand(P, generator=g) * 2
        err[torch.rand(P, generator=g) < 0.05] = float("nan")
        err[torch.rand(P, generator=g) < 0.05] = 1.0  # ties with the threshold
        valid = torch.rand(P, generator=g) < 0.8
        w, idx, finite = kernels.kept_pixels(err, valid, th)
        want = valid & (err < th)  # a float32 tensor against a Python number
        assert torch.equal(w > 0, want)
        torch.testing.assert_close(w[want], torch.exp(-err[want]), rtol=2e-7, atol=0.0)
        assert not w[~want].any()
        assert torch.equal(idx, want.nonzero()[:, 0])
        assert finite == bool(torch.isfinite(err).all())
    assert kernels.kept_pixels(torch.rand(10), torch.ones(10, dtype=torch.bool), 0.5)[2]
    assert not kernels.kept_pixels(
        torch.tensor([0.1, float("inf")]), torch.ones(2, dtype=torch.bool), 0.5
    )[2]
    with pytest.raises(ValueError, match="valid must be torch.bool"):
        kernels.kept_pixels(torch.zeros(3), torch.zeros(3), 1.0)


def test_below_weights_matches_the_pytorch_selection():
    """NCC's valid patches: the weights where the score is below the threshold (NaN never is),
    their count, and whether every score is finite."""
    from triags.native import cpu as kernels

    g = torch.Generator().manual_seed(4)
    for P, th in [(0, 0.9), (1, 0.9), (3000, 0.9), (3000, 0.5 + 1e-9)]:
        x = torch.rand(P, generator=g) * 2
        x[torch.rand(P, generator=g) < 0.05] = float("nan")
        x[torch.rand(P, generator=g) < 0.05] = 0.5  # ties with the threshold
        w = torch.rand(P, generator=g)
        out, n, finite = kernels.below_weights(x, th, w)
        ok = x < th
        assert torch.equal(out, torch.where(ok, w, 0.0)) and n == int(ok.sum())
        assert finite == bool(torch.isfinite(x).all())
    assert kernels.below_weights(torch.rand(5), 0.5, torch.ones(5))[2]
    with pytest.raises(ValueError, match="w must have shape"):
        kernels.below_weights(torch.zeros(3), 0.5, torch.zeros(4))
