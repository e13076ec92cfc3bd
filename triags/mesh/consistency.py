"""Multi-view depth consistency for fusion, as MVS fusion does it: a pixel's depth is fused only
where enough neighbouring views agree on it.

A rendered depth map may hold surfaces no other view confirms: Gaussians densification put in
front of background the SfM points did not seed, which one view renders as a nearby surface and
its neighbours see through. For each pixel of view ``i`` the depth is lifted to its 3D point and
projected into each neighbour ``j`` (up to ``k``, :func:`triags.losses.neighbors.select_neighbors`);
``j`` agrees when its own depth at that pixel (nearest) equals the point's depth in ``j`` within
``rel_tol`` of it. The pixel is kept when at least ``min_views`` neighbours agree. A neighbour
that does not see the point (outside its image, no depth there) neither agrees nor counts
against it, so views at the edge of the capture lose only what no neighbour covers.
"""

from __future__ import annotations

import numpy as np
import torch

from ..cameras import pixel_rays, project
from ..errors import ConfigError

__all__ = ["agreement", "consistent_masks"]


def _points(cam, depth: np.ndarray) -> torch.Tensor:
    """(H*W, 3) float64 world points of a z-depth map."""
    d = torch.from_numpy(np.asarray(depth, np.float64)).reshape(cam.height, cam.width, 1)
    return (cam.center.double().cpu() + d * pixel_rays(cam)).reshape(-1, 3)


def agreement(cam_i, depth_i: np.ndarray, cam_j, depth_j: np.ndarray, rel_tol: float) -> np.ndarray:
    """(H, W) bool: the pixels of view ``i`` whose depth view ``j`` confirms (see module doc)."""
    di = np.asarray(depth_i, np.float64)
    dj = np.asarray(depth_j, np.float64)
    P = _points(cam_i, di)
    uv, z = project(P, cam_j.K.double().cpu(), cam_j.viewmat.double().cpu())
    uv, z = uv.numpy(), z.numpy()
    x = np.floor(uv[:, 0]).astype(np.int64)
    y = np.floor(uv[:, 1]).astype(np.int64)
    inb = (z > 0) & (x >= 0) & (x < cam_j.width) & (y >= 0) & (y < cam_j.height)
    seen = np.zeros(len(z))
    seen[inb] = dj[y[inb], x[inb]]
    ok = inb & (seen > 0) & (np.abs(seen - z) <= rel_tol * np.abs(z)) & (di.reshape(-1) > 0)
    return ok.reshape(di.shape)


def consistent_masks(
    cameras, depths, neighbors, *, rel_tol: float = 0.01, min_views: int = 2
) -> list[np.ndarray]:
    """Per view an (H, W) bool mask of the depth pixels at least ``min_views`` of its
    ``neighbors[i]`` confirm within ``rel_tol`` (relative depth)."""
    if min_views < 1:
        raise ConfigError(f"consistency: min_views must be >= 1, got {min_views}")
    if not rel_tol > 0:
        raise ConfigError(f"consistency: rel_tol must be positive, got {rel_tol}")
    cams = list(cameras)
    if len(depths) != len(cams) or len(neighbors) != len(cams):
        raise ValueError(
            f"consistency: {len(cams)} cameras, {len(depths)} depth maps, "
            f"{len(neighbors)} neighbour lists"
        )
    out = []
    for i, cam in enumerate(cams):
        count = np.zeros((cam.height, cam.width), np.int32)
        for j in neighbors[i]:
            count += agreement(cam, depths[i], cams[j], depths[j], rel_tol)
        out.append(count >= min_views)
    return out
