"""TSDF fusion of rendered depth maps into a triangle mesh (spec §6.1), with Open3D.

Open3D 0.20's legacy ``ScalableTSDFVolume`` returns an empty mesh for input that 0.19 fuses
(checked here: 30 views of a sphere give 0 triangles), so this module uses the tensor
``o3d.t.geometry.VoxelBlockGrid``, which works on 0.18-0.20 and is what RaDe-GS's own original
``mesh_extract.py`` used. Depth is z-depth; Open3D indexes pixels by their integer corner, so
its principal point is ours minus 0.5 (``triags.cameras`` puts pixel centres at +0.5).

Pipeline: :func:`mesh_bounds` (focus sphere, voxel, truncation) -> :func:`fuse` over
``(camera, depth, colour)`` frames -> :func:`clean_mesh` (largest clusters) -> ``mesh.ply``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import open3d as o3d
import open3d.core as o3c
import torch

from ..cameras import Camera, backproject_depth, camera_center

__all__ = ["TSDFParams", "mesh_bounds", "fuse", "clean_mesh", "crop_to_sphere"]


@dataclass
class TSDFParams:
    """Concrete fusion settings (all in scene units)."""

    voxel_size: float
    sdf_trunc: float
    depth_trunc: float
    center: np.ndarray | None = None  # focus sphere; None = unbounded
    radius: float | None = None

    def to_dict(self) -> dict:
        return {
            "voxel_size": float(self.voxel_size),
            "sdf_trunc": float(self.sdf_trunc),
            "depth_trunc": float(self.depth_trunc),
            "center": None if self.center is None else [float(x) for x in self.center],
            "radius": None if self.radius is None else float(self.radius),
        }


def mesh_bounds(cameras: list[Camera], center=None, object_radius: float | None = None,
                *, voxel_size=None, sdf_trunc=None, depth_trunc=None, resolution: int = 512,
                unbounded: bool = False, extent: float | None = None) -> TSDFParams:
    """Fusion settings from the scene scale unless given.

    Bounded (object scenes, 2DGS rule): the sphere about the focus point ``center`` whose radius
    is the nearest camera's distance; depth_trunc = 2 radius. The voxel is the object's
    diameter (``2 object_radius``, else the sphere's) over ``resolution``, but at least the
    median pixel footprint on the object's near side; sdf_trunc = 5 voxels.
    Unbounded: no sphere, depth_trunc and voxel from the camera ``extent``.
    """
    centers = camera_center(torch.stack([c.viewmat.double().cpu() for c in cameras])).numpy()
    if center is None:
        center = centers.mean(0)
    center = np.asarray(center, np.float64).reshape(3)
    cam_r = float(np.linalg.norm(centers - center, axis=1).min())
    if unbounded:
        ext = float(extent) if extent else max(cam_r, 1e-3)
        dt = depth_trunc or 4.0 * ext
        vs = voxel_size or 2.0 * ext / resolution
        return TSDFParams(vs, sdf_trunc or 5.0 * vs, dt, None, None)
    radius = cam_r if cam_r > 0 else float(object_radius or 1.0)
    obj = float(object_radius) if object_radius else radius
    # never finer than a pixel's footprint on the object: Open3D samples depth at the nearest
    # pixel, so smaller voxels between neighbouring rays are never observed and become holes
    fx = np.array([c.fx for c in cameras])
    near = np.linalg.norm(centers - center, axis=1) - min(obj, radius)
    footprint = float(np.median(np.maximum(near, 1e-6) / fx))
    vs = voxel_size or max(2.0 * min(obj, radius) / resolution, footprint)
    return TSDFParams(vs, sdf_trunc or 5.0 * vs, depth_trunc or 2.0 * radius, center, radius)


def _o3d_intrinsics(K: torch.Tensor) -> o3c.Tensor:
    k = K.detach().double().cpu().numpy().copy()
    k[0, 2] -= 0.5  # our pixel centres are at +0.5; Open3D's at the integer index
    k[1, 2] -= 0.5
    return o3c.Tensor(k, o3c.float64)


def _as_np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def fuse(frames: Iterable[tuple[Camera, object, object]], params: TSDFParams,
         color: bool = True, block_resolution: int = 8) -> o3d.geometry.TriangleMesh:
    """Integrate ``(camera, depth (H, W) z-depth with 0 = empty, colour (H, W, 3) or None)``.

    Depth samples whose back-projection leaves the focus sphere are dropped (bounded mode), so
    the background never enters the volume. Returns a legacy Open3D mesh (possibly empty).
    """
    use_color = color
    attrs = ("tsdf", "weight", "color") if use_color else ("tsdf", "weight")
    dtypes = (o3c.float32,) * len(attrs)
    chans = (1, 1, 3) if use_color else (1, 1)
    vbg = None
    for cam, depth, rgb in frames:
        d = _as_np(depth).astype(np.float32).reshape(cam.height, cam.width)
        d = np.where(np.isfinite(d) & (d > 0) & (d < params.depth_trunc), d, 0.0).astype(np.float32)
        if params.center is not None:
            pts = backproject_depth(torch.from_numpy(d).double(), cam.K.double().cpu(),
                                    cam.viewmat.double().cpu()).numpy()
            outside = np.linalg.norm(pts - params.center, axis=-1) > params.radius
            d[outside] = 0.0
        if not (d > 0).any():
            continue
        if vbg is None:
            vbg = _grid(attrs, dtypes, chans, params, block_resolution, d)
        K = _o3d_intrinsics(cam.K)
        E = o3c.Tensor(cam.viewmat.detach().double().cpu().numpy(), o3c.float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d[..., None])))
        trunc_mult = params.sdf_trunc / params.voxel_size
        coords = vbg.compute_unique_block_coordinates(
            dimg, K, E, depth_scale=1.0, depth_max=params.depth_trunc,
            trunc_voxel_multiplier=trunc_mult)
        if use_color:
            c = np.clip(_as_np(rgb if rgb is not None else np.zeros(d.shape + (3,))), 0, 1)
            cimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c.astype(np.float32))))
            vbg.integrate(coords, dimg, cimg, K, K, E, depth_scale=1.0,
                          depth_max=params.depth_trunc, trunc_voxel_multiplier=trunc_mult)
        else:
            vbg.integrate(coords, dimg, K, E, depth_scale=1.0, depth_max=params.depth_trunc,
                          trunc_voxel_multiplier=trunc_mult)
    if vbg is None:
        return o3d.geometry.TriangleMesh()
    mesh = vbg.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    if use_color and mesh.has_vertex_colors():
        mesh.vertex_colors = o3d.utility.Vector3dVector(
            np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
    return mesh


def _grid(attrs, dtypes, chans, params: TSDFParams, block_res: int, depth: np.ndarray):
    # capacity: the sphere's surface in blocks, times a margin for the truncation band; the
    # hash map grows when needed, this only avoids most rehashes
    side = block_res * params.voxel_size
    r = params.radius if params.radius else params.depth_trunc / 4
    est = int(4 * np.pi * r * r / (side * side) * 4) + 1000
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=attrs, attr_dtypes=dtypes, attr_channels=chans,
        voxel_size=float(params.voxel_size), block_resolution=block_res,
        block_count=int(min(max(est, 2000), 400_000)), device=o3c.Device("CPU:0"))


def crop_to_sphere(mesh: o3d.geometry.TriangleMesh, center, radius: float):
    """Remove vertices (and their triangles) outside the sphere."""
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return mesh
    out = np.linalg.norm(v - np.asarray(center).reshape(1, 3), axis=1) > radius
    if out.any():
        mesh.remove_vertices_by_mask(out)
    return mesh


def clean_mesh(mesh: o3d.geometry.TriangleMesh, num_cluster: int = 1,
               min_triangles: int = 50) -> o3d.geometry.TriangleMesh:
    """Keep connected clusters at least as large as the ``num_cluster``-th largest (2DGS rule;
    threshold floored at ``min_triangles`` when ``num_cluster > 1``), then tidy."""
    if len(mesh.triangles) == 0:
        return mesh
    ids, counts, _ = mesh.cluster_connected_triangles()
    ids = np.asarray(ids)
    counts = np.asarray(counts)
    order = np.sort(counts)[::-1]
    thr = order[min(num_cluster, len(order)) - 1]
    if num_cluster > 1:
        thr = max(min(thr, min_triangles), 1)
    mesh.remove_triangles_by_mask(counts[ids] < thr)
    mesh.remove_unreferenced_vertices()
    mesh.remove_degenerate_triangles()
    return mesh
