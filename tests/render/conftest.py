"""Small seeded scenes for the rasterizer tests."""

import math

import pytest
import torch

from triags.cameras import look_at


def make_scene(n=200, seed=0, dtype=torch.float32, sh_degree=None, C=3, spread=0.6,
               scale_lo=0.02, scale_hi=0.15):
    """Gaussians around the origin: (means, quats, scales, opacities, colors)."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1) * spread
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = scale_lo + (scale_hi - scale_lo) * torch.rand(n, 3, generator=g, dtype=dtype)
    opac = 0.02 + 0.97 * torch.rand(n, generator=g, dtype=dtype)
    if sh_degree is None:
        colors = torch.rand(n, C, generator=g, dtype=dtype)
    else:
        colors = 0.3 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype)
    return means, quats, scales, opac, colors


def make_camera(pose=0, width=64, height=48, dtype=torch.float32, fx=None, cx_off=0.0,
                cy_off=0.0, dist=3.0, skew=0.0):
    """A camera on a ring around the origin with an off-centre principal point."""
    ang = 0.9 * pose
    eye = [dist * math.sin(ang), -dist * math.cos(ang), 0.6 + 0.3 * pose]
    vm = look_at(eye, [0.05 * pose, 0.0, 0.0]).to(dtype)
    fx = fx or 1.1 * width
    K = torch.tensor([[fx, skew, width / 2 + cx_off], [0.0, 1.05 * fx, height / 2 + cy_off],
                      [0.0, 0.0, 1.0]], dtype=dtype)
    return vm, K


@pytest.fixture
def scene():
    return make_scene


@pytest.fixture
def camera():
    return make_camera

