"""Per-camera pose corrections: a small SE(3) increment per training view, trained with the
Gaussians so that the rendered views, and every multi-view term that projects through the
cameras, see the corrected poses.

A view's corrected pose is ``exp(xi) @ viewmat``: the increment acts in the camera's own frame
(``xi = (omega, v)``: a rotation vector and a translation, both in camera axes), starts at the
identity, and its gradient is the rasterizer's exact viewmat gradient pulled through the
exponential map. Gauge: a joint rigid motion of every camera and the Gaussians changes no
image, so one view (the first, by default) is held fixed; the remaining freedom, a common
scale about that camera, is left to the Gaussians (the learning rates keep it from drifting in
practice; the pose error is measured after a similarity alignment).
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import nn

from ..cameras import Camera

__all__ = ["se3_exp", "PoseCorrections"]


def _skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` increments ``(omega, v)`` -> ``(..., 4, 4)`` rigid transforms.

    The exact exponential (Rodrigues for the rotation, the left Jacobian for the translation),
    with Taylor expansions near zero so that the identity is exact and its gradient finite."""
    w, v = xi[..., :3], xi[..., 3:]
    th2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = th2 < 1e-8
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2s)
    c = torch.where(small, 1 / 6 - th2 / 120, (th - torch.sin(th)) / (th2s * th))
    W = _skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a * W + b * W2
    Jl = eye + b * W + c * W2
    t = (Jl @ v[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


class PoseCorrections(nn.Module):
    """One SE(3) increment per view (``delta``, ``(n_views, 6)``, zeros at the start).

    Args:
        n_views: training views; ``fixed``: the view whose pose is never corrected (None:
            none, when something else pins the gauge); ``trans_scale``: the unit of the
            translation parameters (the scene extent).
    """

    def __init__(self, n_views: int, fixed: int | None = 0, trans_scale: float = 1.0):
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n_views, 6))
        self.fixed = fixed
        # translations are learned in units of the scene extent: one learning rate fits both
        self.register_buffer("scale", torch.tensor([1.0, 1.0, 1.0] + [float(trans_scale)] * 3))
        mask = torch.ones(n_views, 1)
        if fixed is not None:
            mask[fixed] = 0
        self.register_buffer("mask", mask)

    def increment(self, view: int) -> torch.Tensor:
        """The (4, 4) correction of ``view`` (the identity for the fixed view)."""
        return se3_exp(self.delta[view] * self.mask[view] * self.scale)

    def viewmat(self, view: int, viewmat: torch.Tensor) -> torch.Tensor:
        """The corrected world-to-camera pose of ``view`` (differentiable in ``delta``)."""
        return self.increment(view).to(viewmat.dtype) @ viewmat.to(self.delta.device)

    def camera(self, cam: Camera, view: int) -> Camera:
        """``cam`` with its corrected pose, float32 like the renders, carrying the gradient."""
        return replace(cam, viewmat=self.viewmat(view, cam.viewmat.to(torch.float32)))

    @torch.no_grad()
    def corrected(self, cameras) -> list[Camera]:
        """Detached corrected cameras in the input's precision (outputs, meshing, scoring)."""
        xi = (self.delta * self.mask * self.scale).double()
        return [
            replace(c, viewmat=se3_exp(xi[i]) @ c.viewmat.double()) for i, c in enumerate(cameras)
        ]
