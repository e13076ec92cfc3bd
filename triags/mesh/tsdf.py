"""TSDF fusion of rendered depth maps into a triangle mesh (as 2DGS / RaDe-GS do), with Open3D.

Open3D 0.20's legacy ``ScalableTSDFVolume`` returns an empty mesh for input that 0.19 fuses
(checked here: 30 views of a sphere give 0 triangles), so this module uses the tensor
``o3d.t.geometry.VoxelBlockGrid``, which works on 0.18-0.20 and is what RaDe-GS's own original
``mesh_extract.py`` used. Depth is z-depth. Open3D's integration reads the pixel
``(int(u), int(v))`` for a voxel projecting to ``(u, v)``: pixel i covers [i, i+1), the same
convention as ``triags.cameras`` (centres at +0.5), so our intrinsics go to Open3D unchanged.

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

__all__ = [
    "TSDFParams",
    "mesh_bounds",
    "fuse",
    "canonical_order",
    "clean_mesh",
    "crop_to_sphere",
    "contract",
    "uncontract",
    "fuse_contracted",
]


@dataclass
class TSDFParams:
    """Concrete fusion settings (all in scene units)."""

    voxel_size: float
    sdf_trunc: float
    depth_trunc: float
    center: np.ndarray | None = None  # focus sphere (bounded: the crop; unbounded: the unit ball)
    radius: float | None = None
    unbounded: bool = False

    def to_dict(self) -> dict:
        return {
            "voxel_size": float(self.voxel_size),
            "sdf_trunc": float(self.sdf_trunc),
            "depth_trunc": float(self.depth_trunc),
            "center": None if self.center is None else [float(x) for x in self.center],
            "radius": None if self.radius is None else float(self.radius),
            "unbounded": self.unbounded,
        }


def mesh_bounds(
    cameras: list[Camera],
    center=None,
    object_radius: float | None = None,
    *,
    voxel_size=None,
    sdf_trunc=None,
    depth_trunc=None,
    resolution: int = 512,
    unbounded: bool = False,
    extent: float | None = None,
) -> TSDFParams:
    """Fusion settings from the scene scale unless given.

    Bounded (object scenes, 2DGS rule): the sphere about the focus point ``center`` whose radius
    is the nearest camera's distance; depth_trunc = 2 radius. The voxel is the object's
    diameter (``2 object_radius``, else the sphere's) over ``resolution``, but at least the
    median pixel footprint on the object's near side; sdf_trunc = 5 voxels.
    Unbounded: no sphere, depth_trunc and voxel from the camera ``extent`` (the focus sphere
    still gives :func:`fuse_contracted` its centre and unit radius).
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
        return TSDFParams(vs, sdf_trunc or 5.0 * vs, dt, center, cam_r, unbounded=True)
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
    # Unchanged on purpose: Open3D's integration projects a voxel to (u, v) and reads the pixel
    # int(u), int(v), so pixel i covers [i, i+1), which is our +0.5-centre convention already.
    # Subtracting 0.5 would shift every fused surface by half a pixel (on exact depth maps it
    # triples the mesh error; tests/mesh holds this).
    k = K.detach().double().cpu().numpy().copy()
    return o3c.Tensor(k, o3c.float64)


def _as_np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def fuse(
    frames: Iterable[tuple[Camera, object, object]],
    params: TSDFParams,
    color: bool = True,
    block_resolution: int = 8,
) -> o3d.geometry.TriangleMesh:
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
        if params.center is not None and not params.unbounded:
            pts = backproject_depth(
                torch.from_numpy(d).double(), cam.K.double().cpu(), cam.viewmat.double().cpu()
            ).numpy()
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
            dimg,
            K,
            E,
            depth_scale=1.0,
            depth_max=params.depth_trunc,
            trunc_voxel_multiplier=trunc_mult,
        )
        if use_color:
            c = np.clip(_as_np(rgb if rgb is not None else np.zeros(d.shape + (3,))), 0, 1)
            cimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(c.astype(np.float32))))
            vbg.integrate(
                coords,
                dimg,
                cimg,
                K,
                K,
                E,
                depth_scale=1.0,
                depth_max=params.depth_trunc,
                trunc_voxel_multiplier=trunc_mult,
            )
        else:
            vbg.integrate(
                coords,
                dimg,
                K,
                E,
                depth_scale=1.0,
                depth_max=params.depth_trunc,
                trunc_voxel_multiplier=trunc_mult,
            )
    if vbg is None:
        return o3d.geometry.TriangleMesh()
    mesh = vbg.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    if use_color and mesh.has_vertex_colors():
        mesh.vertex_colors = o3d.utility.Vector3dVector(
            np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0)
        )
    return canonical_order(mesh)


def canonical_order(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """The same surface with its vertices sorted by position and its triangles sorted.

    The voxel block grid's hash map is filled by several threads, so the order in which it hands
    out blocks, and with it the order of the extracted vertices and triangles, changes from run
    to run while the geometry does not. Whatever samples a mesh by index afterwards (scoring,
    cleaning) then differs too; a fixed order makes the same depths give the same file.
    Vertex colours and normals follow their vertices; other attributes (triangle normals, UVs),
    which fusion does not make, are dropped.
    """
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    if len(V) == 0:
        return mesh
    order = np.lexsort(V.T[::-1])  # x, then y, then z
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    F = rank[F]
    # start each triangle at its smallest index (a rotation keeps its orientation), then sort
    F = np.take_along_axis(F, (np.argmin(F, 1)[:, None] + np.arange(3)) % 3, 1)
    F = F[np.lexsort(F.T[::-1])]
    out = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(V[order]), o3d.utility.Vector3iVector(F.astype(np.int32))
    )
    if mesh.has_vertex_colors():
        out.vertex_colors = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_colors)[order])
    if mesh.has_vertex_normals():
        out.vertex_normals = o3d.utility.Vector3dVector(np.asarray(mesh.vertex_normals)[order])
    return out


def _grid(attrs, dtypes, chans, params: TSDFParams, block_res: int, depth: np.ndarray):
    # capacity: the sphere's surface in blocks, times a margin for the truncation band; the
    # hash map grows when needed, this only avoids most rehashes
    side = block_res * params.voxel_size
    r = params.radius if params.radius else params.depth_trunc / 4
    est = int(4 * np.pi * r * r / (side * side) * 4) + 1000
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=attrs,
        attr_dtypes=dtypes,
        attr_channels=chans,
        voxel_size=float(params.voxel_size),
        block_resolution=block_res,
        block_count=int(min(max(est, 2000), 400_000)),
        device=o3c.Device("CPU:0"),
    )


def crop_to_sphere(mesh: o3d.geometry.TriangleMesh, center, radius: float):
    """Remove vertices (and their triangles) outside the sphere."""
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return mesh
    out = np.linalg.norm(v - np.asarray(center).reshape(1, 3), axis=1) > radius
    if out.any():
        mesh.remove_vertices_by_mask(out)
    return mesh


def clean_mesh(
    mesh: o3d.geometry.TriangleMesh, num_cluster: int = 1, min_triangles: int = 50
) -> o3d.geometry.TriangleMesh:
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


# -- unbounded scenes: TSDF in contracted space (2DGS ``--unbounded``) --------------------------
def contract(x: np.ndarray) -> np.ndarray:
    """Mip-NeRF 360 contraction of normalised points: identity in the unit ball, the rest of
    space squeezed into the shell 1 < |y| < 2."""
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(n <= 1, x, (2 - 1 / np.maximum(n, 1e-12)) * x / np.maximum(n, 1e-12))


def uncontract(y: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(y, axis=-1, keepdims=True)
    return np.where(n <= 1, y, y / np.maximum(n, 1e-12) / np.maximum(2 - n, 1e-6))


def fuse_contracted(
    frames: Iterable[tuple[Camera, object, object]],
    center,
    radius: float,
    resolution: int = 128,
    trunc_voxels: float = 5.0,
    bound: float = 1.9,
    min_weight: int = 2,
):
    """TSDF of ``(camera, depth, _)`` frames on a dense grid over the contracted cube
    ``[-bound, bound]^3`` (world = center + radius * uncontract(grid)); marching cubes; vertices
    mapped back to the world. The truncation grows as 1/(2 - |y|) outside the unit ball, so far
    surfaces, seen with coarser contracted voxels, still get a band several voxels wide.

    Returns a legacy Open3D mesh (no colour).
    """
    from skimage.measure import marching_cubes

    N = int(resolution)
    vox = 2 * bound / N
    g = -bound + (np.arange(N) + 0.5) * vox
    Y = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    yn = np.linalg.norm(Y, axis=1)
    X = np.asarray(center, np.float64) + radius * uncontract(Y)
    trunc = trunc_voxels * vox * radius * np.where(yn <= 1, 1.0, 1.0 / np.maximum(2 - yn, 1e-3))
    tsdf = np.ones(len(Y), np.float32)
    weight = np.zeros(len(Y), np.float32)
    for cam, depth, _ in frames:
        d = _as_np(depth).astype(np.float32).reshape(cam.height, cam.width)
        V = cam.viewmat.double().cpu().numpy()
        K = cam.K.double().cpu().numpy()
        Xc = X @ V[:3, :3].T + V[:3, 3]
        z = Xc[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = K[0, 0] * Xc[:, 0] / zs + K[0, 1] * Xc[:, 1] / zs + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
        # nearest pixel under the +0.5 convention: pixel i covers [i, i+1)
        iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        ok = (z > 1e-6) & (iu >= 0) & (iu < cam.width) & (iv >= 0) & (iv < cam.height)
        dd = np.zeros_like(z)
        dd[ok] = d[iv[ok], iu[ok]]
        ok &= dd > 0
        sdf = dd - z
        ok &= sdf > -trunc
        t = np.clip(sdf / trunc, -1, 1).astype(np.float32)
        w = ok.astype(np.float32)
        tsdf = np.where(ok, (tsdf * weight + t) / np.maximum(weight + w, 1e-6), tsdf)
        weight += w
    vol = tsdf.reshape(N, N, N)
    seen = weight.reshape(N, N, N) >= min_weight
    mesh = o3d.geometry.TriangleMesh()
    if not seen.any() or vol[seen].min() > 0 or vol[seen].max() < 0:
        return mesh
    # a cube is meshed only when all 8 corners were observed (skimage's mask is per cube
    # origin): unobserved interior voxels keep the initial +1 and would fake a surface
    cube = np.zeros_like(seen)
    c = seen[:-1, :-1, :-1].copy()
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c &= seen[dx : N - 1 + dx, dy : N - 1 + dy, dz : N - 1 + dz]
    cube[:-1, :-1, :-1] = c
    if not cube.any():
        return mesh
    verts, faces, _, _ = marching_cubes(vol, level=0.0, mask=cube)
    # skimage applies the mask per voxel, so still drop every triangle with a vertex in a cube
    # that is not fully observed
    ci = np.clip(np.floor(verts).astype(np.int64), 0, N - 1)
    vert_ok = cube[ci[:, 0], ci[:, 1], ci[:, 2]]
    faces = faces[vert_ok[faces].all(axis=1)]
    if len(faces) == 0:
        return mesh
    Yv = -bound + (verts + 0.5) * vox
    Xv = np.asarray(center, np.float64) + radius * uncontract(Yv)
    mesh.vertices = o3d.utility.Vector3dVector(Xv)
    # skimage's winding faces the negative side; flip so normals point to free space
    mesh.triangles = o3d.utility.Vector3iVector(faces[:, ::-1].astype(np.int32))
    mesh.remove_unreferenced_vertices()
    return mesh
