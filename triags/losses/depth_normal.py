"""Normals from depth and the RaDe-GS depth-normal consistency loss (spec section 4.4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from triags.cameras import backproject_depth

__all__ = ["depth_to_points_camera", "depth_to_normal", "depth_normal_loss"]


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


def depth_to_normal(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-space unit normals ``(H, W, 3)`` of a z-depth map, facing the camera.

    Central differences of the back-projected points; ``cross(d/drow, d/dcol)`` points toward the
    camera (negative z for a fronto-parallel plane), the orientation of the rendered normal. The
    one-pixel border, where a central difference does not exist, is 0.
    """
    P = depth_to_points_camera(depth, K)
    d_row = P[2:, 1:-1] - P[:-2, 1:-1]
    d_col = P[1:-1, 2:] - P[1:-1, :-2]
    n = F.normalize(torch.linalg.cross(d_row, d_col, dim=-1), dim=-1)
    # Pad the border with zeros (F.pad on the two spatial dims of an (H, W, 3) tensor).
    return F.pad(n.permute(2, 0, 1), (1, 1, 1, 1)).permute(1, 2, 0)


def depth_normal_loss(
    normal: torch.Tensor,
    depth: torch.Tensor,
    median_depth: torch.Tensor,
    K: torch.Tensor,
    median_weight: float = 0.6,
    mask: torch.Tensor | None = None,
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
    errs = []
    for d in (depth, median_depth):
        n_d = depth_to_normal(d, K)
        errs.append(1.0 - (normal * n_d).sum(-1))
    if mask is not None:
        m = _as_map(mask).to(errs[0].dtype)
        denom = m.sum().clamp_min(1.0)
        means = [(e * m).sum() / denom for e in errs]
    else:
        means = [e.mean() for e in errs]
    return (1.0 - median_weight) * means[0] + median_weight * means[1]
