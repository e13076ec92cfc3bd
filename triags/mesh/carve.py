"""Visual-hull carving of a fused mesh with the views' foreground masks.

TSDF fusion reads a zero depth as "unobserved", so masking the depth maps (what
``extract.py`` does before fusing) keeps the background out of the views that mask it but does
not carve: a floater seen inside the mask of one view and as background by every other view
is still fused from that one view. A masked-out pixel says more than "no depth": the object is
nowhere along its ray.

Two ways to use that were weighed. Fusing masked-out pixels as free space (a depth at the far
bound) relies on Open3D's ``VoxelBlockGrid`` allocating the voxels in front of that depth, but
it allocates blocks only within the truncation band of the depths it is given, ``fuse`` drops
depths that back-project outside the focus sphere, and whether a floater then disappears
depends on how the weights of the views average. The post-pass here is
the standard silhouette (visual-hull) test, exact and independent of the fusion: a vertex is
dropped when it projects outside the mask, dilated by ``margin`` pixels, in at least
``min_views`` views where it lies in front of the camera and inside the frame; the triangles
that use it go with it. The silhouette of a solid object contains the projection of every point
of it whatever occludes what, so the object itself is kept wherever the masks are right; the
dilation absorbs the TSDF's sub-voxel offsets at the rim and small mask errors.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from ..cameras import project

__all__ = ["dilate_mask", "outside_hull", "carve_mesh"]

log = logging.getLogger("triags.mesh")


def dilate_mask(mask, margin: float) -> np.ndarray:
    """(H, W) bool mask grown by ``margin`` pixels (Euclidean distance between pixel centres)."""
    m = np.asarray(mask.cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
    if margin <= 0 or m.all() or not m.any():
        return m
    return distance_transform_edt(~m) <= margin


def outside_hull(points, cameras, masks, *, margin: float = 2.0, min_views: int = 1) -> np.ndarray:
    """(N,) bool: the points outside the masks' visual hull.

    A point is outside when, in at least ``min_views`` of the views, it lies in front of the
    camera (z > 0), projects into the frame (pixel ``floor(u), floor(v)`` of a ``width x
    height`` image: centres at +0.5) and lands on a pixel outside the view's mask dilated by
    ``margin`` pixels. Views whose mask is None say nothing.

    Args:
        points: (N, 3) world points.
        cameras: ``triags.cameras.Camera`` list (masks at their sizes).
        masks: one (H, W) bool mask (numpy or torch) or None per camera.
    """
    P = torch.as_tensor(np.asarray(points, np.float64).reshape(-1, 3))
    votes = np.zeros(len(P), np.int32)
    for cam, mask in zip(cameras, masks):
        if mask is None:
            continue
        m = dilate_mask(mask, margin)
        if m.shape != (cam.height, cam.width):
            raise ValueError(
                f"view {cam.name!r}: mask is {m.shape[1]}x{m.shape[0]} but the camera is "
                f"{cam.width}x{cam.height}"
            )
        uv, z = project(P, cam.K.double().cpu(), cam.viewmat.double().cpu())
        uv, z = uv.numpy(), z.numpy()
        with np.errstate(invalid="ignore"):
            px, py = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            seen = (z > 0) & (px >= 0) & (px < cam.width) & (py >= 0) & (py < cam.height)
        i = np.flatnonzero(seen)
        votes[i] += ~m[py[i].astype(np.int64), px[i].astype(np.int64)]
    return votes >= max(int(min_views), 1)


def carve_mesh(mesh, cameras, masks, *, margin: float = 2.0, min_views: int = 1) -> int:
    """Remove, in place, the vertices of an Open3D ``TriangleMesh`` outside the masks' visual
    hull (:func:`outside_hull`) and the triangles using them. Returns the vertices removed."""
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return 0
    out = outside_hull(v, cameras, masks, margin=margin, min_views=min_views)
    n = int(out.sum())
    if n:
        mesh.remove_vertices_by_mask(out)
        log.info("carving: %d of %d vertices outside the masks' visual hull", n, len(v))
    return n
