"""Normals from depth and the RaDe-GS depth-normal consistency loss.

The PyTorch functions here are the definition; on float32 CPU tensors the per-pixel errors of
:func:`depth_normal_loss` run fused in C++ (``native/csrc/losses/depth_normal.cpp``, analytic
backward) when the extension is available, which is what a CPU training step uses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from triags.cameras import backproject_depth

__all__ = ["depth_to_points_camera", "depth_to_normal", "depth_normal_errors", "depth_normal_loss"]


def _as_map(depth: torch.Tensor) -> torch.Tensor:
    if depth.dim() == 3:
        if depth.shape[-1] != 1:
            raise ValueError(f"depth map must be (H, W) or (H, W, 1), got {tuple(depth.shape)}")
        depth = depth[..., 0]
    if depth.dim() != 2:
        raise ValueError(f"depth map must be (H, W) or (H, W, 1), got {tuple(depth.shape)}")
    return depth


def depth_to_points_camera(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-space points ``(H, W, 3)`` from a z-depth map ``(H, W[, 1])`` at +0.5 pixel centres."""
    depth = _as_map(depth)
    eye = torch.eye(4, dtype=depth.dtype, device=depth.device)
    return backproject_depth(depth, K.to(device=depth.device, dtype=depth.dtype), eye)


def _normals_from_points(P: torch.Tensor) -> torch.Tensor:
    """Unit normals ``(..., H, W, 3)`` of point maps ``(..., H, W, 3)``; the border is 0."""
    a = P[..., 2:, 1:-1, :] - P[..., :-2, 1:-1, :]  # d/drow
    b = P[..., 1:-1, 2:, :] - P[..., 1:-1, :-2, :]  # d/dcol
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    # cross(a, b) written out: torch.linalg.cross is several times slower on CPU for this shape
    n = torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)
    n = F.normalize(n, dim=-1)
    return F.pad(n, (0, 0, 1, 1, 1, 1))


_RAYS: dict[tuple, torch.Tensor] = {}  # a few intrinsics' ray maps: every step needs one
_RAYS_KEPT = 4


def _camera_rays(K: torch.Tensor, H: int, W: int, like: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) camera-space rays with z = 1 through the pixel centres (no gradient).

    Kept for the last few intrinsics: a training step needs the map of its view's camera,
    which most captures share, and building it is ~2 ms at 256x192 on a CPU."""
    key = (tuple(K.detach().reshape(-1).tolist()), int(H), int(W), like.dtype, like.device)
    rays = _RAYS.pop(key, None)
    if rays is None:
        with torch.no_grad():
            ones = torch.ones(H, W, dtype=like.dtype, device=like.device)
            rays = depth_to_points_camera(ones, K.detach())
    _RAYS[key] = rays  # most recent last
    while len(_RAYS) > _RAYS_KEPT:
        _RAYS.pop(next(iter(_RAYS)))
    return rays


def depth_to_normal(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-space unit normals ``(H, W, 3)`` of a z-depth map, facing the camera.

    Central differences of the back-projected points; ``cross(d/drow, d/dcol)`` points toward the
    camera (negative z for a fronto-parallel plane), the orientation of the rendered normal. The
    one-pixel border, where a central difference does not exist, is 0.
    """
    return _normals_from_points(depth_to_points_camera(depth, K))


class _FusedErrors(torch.autograd.Function):
    """(nmaps, H, W) errors ``1 - <normal, n_d(depths[m])>`` in C++ (float32 CPU)."""

    @staticmethod
    def forward(ctx, normal, depths, rays):
        from ..native import cpu as kernels

        normal, depths, rays = (
            t.detach().to(torch.float32).contiguous() for t in (normal, depths, rays)
        )
        err = kernels.depth_normal_forward(normal, depths, rays)
        ctx.save_for_backward(normal, depths, rays)
        return err

    @staticmethod
    def backward(ctx, g_err):
        from ..native import cpu as kernels

        normal, depths, rays = ctx.saved_tensors
        g_normal, g_depths = kernels.depth_normal_backward(
            normal, depths, rays, g_err.to(torch.float32)
        )
        return g_normal, g_depths, None


def _can_fuse(*ts: torch.Tensor) -> bool:
    from .. import native

    return (
        all(t.device.type == "cpu" and t.dtype == torch.float32 for t in ts) and native.available()
    )


def depth_normal_errors(
    normal: torch.Tensor, D: torch.Tensor, K: torch.Tensor, fused: bool | None = None
) -> torch.Tensor:
    """``(M, H, W)`` per-pixel errors ``1 - <normal, n_d(D[m])>`` for depth maps ``D (M, H, W)``."""
    rays = _camera_rays(K, D.shape[1], D.shape[2], D)
    if fused is None:
        fused = _can_fuse(normal, D, rays)
    if fused:
        return _FusedErrors.apply(normal, D, rays)
    n_d = _normals_from_points(D[..., None] * rays)
    return 1.0 - (normal[None] * n_d).sum(-1)


def depth_normal_loss(
    normal: torch.Tensor,
    depth: torch.Tensor,
    median_depth: torch.Tensor,
    K: torch.Tensor,
    median_weight: float = 0.6,
    mask: torch.Tensor | None = None,
    fused: bool | None = None,
) -> torch.Tensor:
    """RaDe-GS depth-normal consistency (scalar, unweighted; the trainer applies its 0.05).

    ``(1 - w) mean(1 - <n, n_d(depth)>) + w mean(1 - <n, n_d(median)>)`` with ``w = median_weight``.

    Args:
        normal: (H, W, 3) rendered camera-space normal (not renormalised, as in RaDe-GS, so
            background pixels give error 1 with no gradient).
        depth, median_depth: (H, W[, 1]) expected and median z-depth.
        K: (3, 3) intrinsics of the view.
        mask: optional (H, W[, 1]) bool/float mask; the means run over it.
    """
    D = torch.stack([_as_map(depth), _as_map(median_depth)])  # both maps in one batched pass
    errs = depth_normal_errors(normal, D, K, fused).unbind(0)
    if mask is not None:
        m = _as_map(mask).to(errs[0].dtype)
        denom = m.sum().clamp_min(1.0)
        means = [(e * m).sum() / denom for e in errs]
    else:
        means = [e.mean() for e in errs]
    return (1.0 - median_weight) * means[0] + median_weight * means[1]
