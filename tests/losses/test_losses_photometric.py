import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from triags.losses.photometric import l1, photometric_loss, ssim, ssim_map


def _pair(seed=0, H=40, W=52):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(H, W, 3, generator=g, dtype=torch.float64)
    # a correlated, blurred-and-noisy copy so SSIM is far from both 0 and 1
    b = (
        0.7 * a
        + 0.3 * torch.roll(a, 2, dims=1)
        + 0.05 * torch.randn(H, W, 3, generator=g, dtype=torch.float64)
    ).clamp(0, 1)
    return a, b


def test_ssim_matches_skimage():
    a, b = _pair()
    ref_scalar, ref_map = structural_similarity(
        a.numpy(),
        b.numpy(),
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1,
        channel_axis=-1,
        full=True,
    )
    ours_map = ssim_map(a, b)
    # interior pixels (window inside the image) do not depend on the padding
    np.testing.assert_allclose(ours_map[5:-5, 5:-5].numpy(), ref_map[5:-5, 5:-5], atol=1e-10)
    assert float(ssim(a, b, crop_border=True)) == pytest.approx(ref_scalar, abs=1e-10)
    assert 0.3 < ref_scalar < 0.95


def test_ssim_identity_and_gradient():
    a, b = _pair(1)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-9)
    x = b.clone().float().requires_grad_(True)
    loss = photometric_loss(x, a.float())
    loss.backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    expected = 0.8 * float(l1(b, a)) + 0.2 * (1 - float(ssim(b, a)))
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-5)


def test_l1():
    a = torch.zeros(2, 3, 3)
    b = torch.full((2, 3, 3), 0.25)
    assert float(l1(a, b)) == pytest.approx(0.25)


@pytest.mark.parametrize("H,W", [(40, 52), (9, 30), (64, 17)])
def test_fused_ssim_matches_pytorch(H, W):
    """The C++ SSIM (value and analytic gradient) equals the autograd definition, also for images
    smaller than the window, with and without the target's cached statistics."""
    from triags.losses.photometric import ssim_target_stats

    a, b = _pair(2, H, W)
    x = b.float().requires_grad_(True)
    y = a.float()
    ref = ssim(x, y, fused=False)
    (g_ref,) = torch.autograd.grad(ref, x)
    for stats in (None, ssim_target_stats(y)):
        ours = ssim(x, y, target_stats=stats, fused=True)
        (g_ours,) = torch.autograd.grad(ours, x)
        assert float(ours.detach()) == pytest.approx(float(ref.detach()), abs=2e-6)
        assert float((g_ours - g_ref).abs().max() / g_ref.abs().max()) < 1e-4
    assert 0.2 < float(ref.detach()) < 0.95


def test_fused_ssim_used_only_where_it_applies():
    a, b = _pair(3)
    x = b.float().requires_grad_(True)
    y = a.float().requires_grad_(True)  # a target with a gradient: the autograd path
    s = ssim(x, y)
    assert s.grad_fn is not None and "Fused" not in type(s.grad_fn).__name__
    s2 = ssim(x, a.float())
    assert "Fused" in type(s2.grad_fn).__name__
    # cropped scores (evaluation) are never fused
    cropped = ssim(x, a.float(), crop_border=True).detach()
    assert float(cropped) != pytest.approx(float(s2.detach()), abs=1e-6)
