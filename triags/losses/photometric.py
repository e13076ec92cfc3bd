"""Photometric losses: L1, SSIM and their 3DGS blend.

Images are ``(H, W, C)`` float tensors in [0, 1] (the layout the renderer returns). Everything is
differentiable; SSIM is a depthwise ``conv2d`` with a separable Gaussian window, as in 3DGS.
``ssim_map`` is the definition; the scalar ``ssim`` of a float32 CPU image runs the same
arithmetic fused in C++ (``native/csrc/losses/ssim.cpp``, analytic backward) when the extension
is available, which is what a CPU training step uses.

``masked_l1`` / ``masked_ssim`` leave out the pixels outside a ``(H, W)`` bool mask (the
``ignore`` mask mode): those pixels of the render are replaced by the target's, so they carry
no gradient and add no error, and the means are taken over the pixels inside the mask.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

__all__ = [
    "l1",
    "ssim",
    "ssim_map",
    "ssim_target_stats",
    "masked_l1",
    "masked_ssim",
    "photometric_loss",
]

_C1 = 0.01**2
_C2 = 0.03**2


def l1(img: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over all pixels and channels (scalar)."""
    return (img - gt).abs().mean()


@functools.lru_cache(maxsize=8)
def _gauss_1d(size: int, sigma: float) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def _filter(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian filter of ``(1, C, H, W)`` with zero padding (output the same size)."""
    C = x.shape[1]
    pad = g.numel() // 2
    gx = g.view(1, 1, 1, -1).expand(C, 1, 1, -1)
    gy = g.view(1, 1, -1, 1).expand(C, 1, -1, 1)
    x = F.conv2d(x, gx, padding=(0, pad), groups=C)
    return F.conv2d(x, gy, padding=(pad, 0), groups=C)


def ssim_target_stats(gt: torch.Tensor, window: int = 11, sigma: float = 1.5):
    """The target's local mean and second moment ``(C, H, W)`` each, as :func:`ssim_map` uses them.

    A trainer that sees the same ground-truth image many times can compute these once per view.
    """
    g = _gauss_1d(window, float(sigma)).to(device=gt.device, dtype=gt.dtype)
    y = gt.permute(2, 0, 1)
    return tuple(_filter(torch.cat([y, y * y])[None], g)[0].split(y.shape[0]))


def ssim_map(
    img: torch.Tensor,
    gt: torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
    target_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Per-pixel, per-channel SSIM ``(H, W, C)``.

    Local statistics use a ``window x window`` Gaussian (std ``sigma``) and zero padding at the
    border, like 3DGS; away from the border (``window // 2`` pixels) the values equal
    scikit-image's ``structural_similarity(gaussian_weights=True, use_sample_covariance=False)``.
    """
    if img.shape != gt.shape or img.dim() != 3:
        raise ValueError(
            f"ssim: images must both be (H, W, C), got {tuple(img.shape)} and {tuple(gt.shape)}"
        )
    g = _gauss_1d(window, float(sigma)).to(device=img.device, dtype=img.dtype)
    x = img.permute(2, 0, 1)
    y = gt.permute(2, 0, 1)
    C = x.shape[0]
    # Grouped filter passes (one call per group, not five); the target's statistics are kept out
    # of the autograd graph when it needs no gradient, which trims the backward convolution.
    if target_stats is not None:
        mu_y, eyy = target_stats
    else:
        with torch.set_grad_enabled(gt.requires_grad and torch.is_grad_enabled()):
            mu_y, eyy = ssim_target_stats(gt, window, sigma)
    mu_x, exx, exy = _filter(torch.cat([x, x * x, x * y])[None], g)[0].split(C)
    sxx = exx - mu_x**2
    syy = eyy - mu_y**2
    sxy = exy - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * sxy + _C2)
    den = (mu_x**2 + mu_y**2 + _C1) * (sxx + syy + _C2)
    return (num / den).permute(1, 2, 0)


class _FusedSSIM(torch.autograd.Function):
    """Mean SSIM of ``img`` against a constant ``gt`` in C++ (float32 CPU)."""

    @staticmethod
    def forward(ctx, img, gt, ystats, g):
        from ..native import cpu as kernels

        H, W, C = img.shape
        x, y = (t.detach().to(torch.float32).contiguous() for t in (img, gt))
        total, xstats = kernels.ssim_forward(x, y, ystats, g)
        ctx.save_for_backward(x, y, ystats, xstats, g)
        return img.new_tensor(total / (H * W * C))

    @staticmethod
    def backward(ctx, grad):
        from ..native import cpu as kernels

        x, y, ystats, xstats, g = ctx.saved_tensors
        H, W, C = x.shape
        gx = kernels.ssim_backward(x, y, ystats, xstats, g, float(grad) / (H * W * C))
        return gx, None, None, None


def _can_fuse(img: torch.Tensor, gt: torch.Tensor, window: int) -> bool:
    from .. import native

    return (
        img.device.type == "cpu"
        and img.dtype == torch.float32
        and gt.dtype == torch.float32
        and img.dim() == 3
        and img.shape == gt.shape
        and not gt.requires_grad
        and window % 2 == 1
        and native.available()
    )


def ssim(
    img: torch.Tensor,
    gt: torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
    crop_border: bool = False,
    target_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
    fused: bool | None = None,
) -> torch.Tensor:
    """Mean SSIM (scalar).

    ``crop_border=False`` (training, 3DGS convention) averages the whole zero-padded map;
    ``crop_border=True`` averages only pixels whose window lies inside the image, which is exactly
    scikit-image's scalar. ``fused`` (default: when possible) computes the uncropped mean in C++.
    """
    if fused is None:
        fused = not crop_border and _can_fuse(img, gt, window)
    if fused:
        g = _gauss_1d(window, float(sigma)).to(torch.float32)
        if target_stats is None:
            target_stats = ssim_target_stats(gt.detach(), window, sigma)
        ystats = torch.cat([t.detach().to(torch.float32) for t in target_stats]).contiguous()
        return _FusedSSIM.apply(img, gt, ystats, g)
    m = ssim_map(img, gt, window, sigma, target_stats)
    if crop_border:
        p = window // 2
        m = m[p:-p, p:-p]
    return m.mean()


def masked_l1(img: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean absolute error over the pixels where ``mask`` ((H, W) bool) is True (all channels);
    :func:`l1` when ``mask`` is None; 0 for an empty mask. Pixels outside get zero gradient."""
    if mask is None:
        return l1(img, gt)
    w = mask[..., None].to(img.dtype)
    n = (w.sum() * img.shape[-1]).clamp_min(1.0)
    return ((img - gt).abs() * w).sum() / n


def masked_ssim(
    img: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None,
    window: int = 11,
    sigma: float = 1.5,
    target_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """SSIM with the pixels outside ``mask`` ((H, W) bool) left out; :func:`ssim` when None.

    The render's masked-out pixels are replaced by the target's (no gradient reaches them, and
    a window lying wholly outside the mask compares equal images: SSIM exactly 1), then the
    dissimilarity of the whole map is renormalised to the masked-in area:
    ``1 - sum_p (1 - s_p) / n_in``. Windows straddling the mask edge still see the error of
    the pixels inside. It stays defined (1) for an empty mask, and the same target statistics
    (:func:`ssim_target_stats` of ``gt``) serve, so the fused C++ path still applies.
    """
    if mask is None:
        return ssim(img, gt, window, sigma, target_stats=target_stats)
    x = torch.where(mask[..., None], img, gt.detach())
    s = ssim(x, gt, window, sigma, target_stats=target_stats)
    frac = mask.sum().to(s.dtype).clamp_min(1.0) / mask.numel()
    return 1.0 - (1.0 - s) / frac


def photometric_loss(
    img: torch.Tensor,
    gt: torch.Tensor,
    lambda_dssim: float = 0.2,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The 3DGS image loss ``(1 - lambda) L1 + lambda (1 - SSIM)`` (scalar); ``mask``: only the
    pixels where it is True count (:func:`masked_l1`, :func:`masked_ssim`)."""
    return (1.0 - lambda_dssim) * masked_l1(img, gt, mask) + lambda_dssim * (
        1.0 - masked_ssim(img, gt, mask)
    )
