"""A small built-in Gaussian scene that resembles a trained one (CLI demo, benchmarks, tests).

Gaussians on a wavy height field with a bump, seen from above at an angle: flat along the
surface, in-plane size like a kNN initialisation (~ the point spacing), opacities 0.3..1.
"""

from __future__ import annotations

import torch


def builtin_scene(n: int = 20000, seed: int = 0):
    """(means, quats, scales, opacities, colors) of n Gaussians on a wavy surface, |x|,|y| <= 1."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 2 - 1
    x, y = xy[:, 0], xy[:, 1]
    bump = torch.exp(-8 * (x * x + y * y))
    z = 0.15 * torch.sin(3 * x) * torch.cos(2 * y) + 0.4 * bump
    dzdx = 0.45 * torch.cos(3 * x) * torch.cos(2 * y) - 6.4 * x * bump
    dzdy = -0.3 * torch.sin(3 * x) * torch.sin(2 * y) - 6.4 * y * bump
    nrm = torch.stack([-dzdx, -dzdy, torch.ones_like(x)], -1)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    # wxyz quaternion turning +z onto the surface normal: (1 + n_z, e_z x n), normalised.
    quats = torch.stack([1 + nrm[:, 2], -nrm[:, 1], nrm[:, 0], torch.zeros_like(x)], -1)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    spacing = (4.0 / n) ** 0.5  # kNN-like in-plane size, flat across the surface
    s = spacing * (0.6 + 0.8 * torch.rand(n, 2, generator=g))
    scales = torch.cat([s, 0.05 * s[:, :1]], -1)
    opac = 0.3 + 0.7 * torch.rand(n, generator=g)
    colors = torch.stack([0.5 + 0.5 * x, 0.5 + 0.5 * y, 0.3 + 0.7 * bump], -1).clamp(0, 1)
    return torch.stack([x, y, z], -1), quats, scales, opac, colors


def builtin_camera(width: int, height: int):
    from ..cameras import look_at

    vm = look_at([0.0, -2.2, 2.0], [0.0, 0.0, 0.1], up=(0.0, 0.0, 1.0)).float()
    f = 0.95 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return vm, K
