"""Free-space pruning: Gaussians the other views see through.

A Gaussian floating in front of the true surface (densification fills unseeded background
with them) is the surface in the few views whose photos it explains, and in every other view
that looks at it the rendered surface lies behind its centre: those views see through it. MVS
fusion drops such points as visibility violations; here the test runs on the Gaussian centres
against each view's rendered median depth:

- a view *contradicts* a centre projecting inside it at depth ``z`` when the Gaussian's body
  ends in front of the nearest rendered surface around its pixel: ``z + m < (1 - rel_tol) d``,
  ``d`` the minimum rendered depth over a ``window`` x ``window`` neighbourhood (so that a centre
  on an object's silhouette, whose pixel may show the background, is not counted) and ``m``
  ``sigmas`` standard deviations of the Gaussian along the viewing ray (0 without scales): a
  Gaussian on the surface whose centre sits off it by part of its own thickness is not a
  floater;
- a view *supports* it when its pixel's rendered depth ``d`` is within ``rel_tol d + m`` of ``z``.

A centre is contradicted when at least ``min_views`` views contradict it and more views
contradict than support it. Pixels where nothing was rendered (median depth 0) neither
contradict nor support.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from ..cameras import project
from ..render.projection import quat_to_rotmat

__all__ = ["contradicted"]


@torch.no_grad()
def contradicted(
    means: torch.Tensor,
    cameras: Sequence,
    median_depth: Callable[[object], torch.Tensor],
    scales: torch.Tensor | None = None,
    quats: torch.Tensor | None = None,
    rel_tol: float = 0.03,
    min_views: int = 2,
    window: int = 3,
    sigmas: float = 3.0,
) -> tuple[torch.Tensor, dict]:
    """Which Gaussian centres the views see through.

    Args:
        means: (N, 3) world centres.
        cameras: the views (``triags.cameras.Camera``), at the poses the depths are rendered at.
        median_depth: camera -> (H, W) or (H, W, 1) rendered median z-depth (0 where empty).
        scales, quats: (N, 3) linear scales and (N, 4) wxyz rotations (normalised here) of the
            Gaussians, for their extent along each ray; None: points.
        rel_tol: the relative depth margin of both tests.
        min_views: contradicting views needed at least.
        window: odd side of the neighbourhood whose nearest surface a centre must be in front
            of to be contradicted.
        sigmas: the extent counted, in standard deviations along the ray.
    Returns:
        ``(mask (N,) bool, stats)``: the contradicted centres, and per-centre counts
        (``contradicting``, ``supporting`` (N,) int tensors).
    """
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"contradicted: means must be (N, 3), got {tuple(means.shape)}")
    if window < 1 or window % 2 == 0:
        raise ValueError(f"contradicted: window must be a positive odd number, got {window}")
    if not 0.0 < rel_tol < 1.0:
        raise ValueError(f"contradicted: rel_tol must be in (0, 1), got {rel_tol}")
    n = means.shape[0]
    dev = means.device
    x = means.detach().float()
    axes = None
    if scales is not None:
        if scales.shape != (n, 3) or quats is None or quats.shape != (n, 4):
            raise ValueError(
                f"contradicted: scales (N, 3) and quats (N, 4) for N = {n} centres, got "
                f"{tuple(scales.shape)} and {None if quats is None else tuple(quats.shape)}"
            )
        # the covariance's principal axes scaled by their standard deviations: (N, 3, 3) columns
        axes = quat_to_rotmat(quats.detach().float()) * scales.detach().float()[:, None, :]
    against = torch.zeros(n, dtype=torch.int32, device=dev)
    support = torch.zeros(n, dtype=torch.int32, device=dev)
    for cam in cameras:
        D = median_depth(cam).detach().float().to(dev)
        if D.dim() == 3:
            D = D[..., 0]
        H, W = D.shape
        uv, z = project(x, cam.K.to(dev, torch.float32), cam.viewmat.to(dev, torch.float32))
        px, py = torch.floor(uv[:, 0]).long(), torch.floor(uv[:, 1]).long()
        inside = (z > 0) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
        idx = (py.clamp(0, H - 1) * W + px.clamp(0, W - 1))[inside]
        far = torch.where(D > 0, D, torch.full_like(D, float("inf")))
        near = -F.max_pool2d(-far[None, None], window, stride=1, padding=window // 2)[0, 0]
        zi, d, m = z[inside], D.reshape(-1)[idx], near.reshape(-1)[idx]
        ext = torch.zeros_like(zi)
        if axes is not None:
            ray = x[inside] - cam.center.to(dev, torch.float32)
            ray = ray / ray.norm(dim=1, keepdim=True).clamp_min(1e-12)
            # std along the ray sqrt(r^T Sigma r), in z units along it (z grows as r_z)
            rz = (ray @ cam.viewmat[2, :3].to(dev, torch.float32)).clamp_min(1e-6)
            ext = sigmas * (ray[:, None, :] @ axes[inside]).norm(dim=2)[:, 0] * rz
        against[inside] += (torch.isfinite(m) & (zi + ext < (1.0 - rel_tol) * m)).int()
        support[inside] += ((d > 0) & ((zi - d).abs() <= rel_tol * d + ext)).int()
    mask = (against >= min_views) & (against > support)
    return mask, {"contradicting": against, "supporting": support}
