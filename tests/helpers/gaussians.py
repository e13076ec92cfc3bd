"""Seeded random Gaussians for the rasterizer tests."""

import torch


def random_gaussians(
    n=200,
    seed=0,
    dtype=torch.float32,
    sh_degree=None,
    C=3,
    spread=0.6,
    scale_lo=0.02,
    scale_hi=0.15,
    opacity_lo=0.02,
    opacity_hi=0.99,
):
    """``n`` Gaussians in the cube of half-side ``spread`` around the origin, drawn in ``dtype``
    from ``seed``: (means, quats, scales, opacities, colors). Colours are ``C`` channels in
    [0, 1), or SH coefficients (n, (sh_degree + 1)**2, 3) when ``sh_degree`` is given."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1) * spread
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = scale_lo + (scale_hi - scale_lo) * torch.rand(n, 3, generator=g, dtype=dtype)
    opac = opacity_lo + (opacity_hi - opacity_lo) * torch.rand(n, generator=g, dtype=dtype)
    if sh_degree is None:
        colors = torch.rand(n, C, generator=g, dtype=dtype)
    else:
        colors = 0.3 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    return means, quats, scales, opac, colors
