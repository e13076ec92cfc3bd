"""Synthetic ground truth written in the benchmarks' own file formats.

From a GT mesh and cameras, write what the official protocols read, so that ``dtu.py`` and
``tnt.py`` run end-to-end in tests and in ``triags suite`` on synthetic scenes:

* DTU (``write_dtu_gt``, ``write_dtu_scene``): ``Points/stl/stl{scan:03d}_total.ply`` (points at
  0.2 mm spacing, in mm), ``ObsMask/ObsMask{scan}_10.mat`` (``ObsMask`` bool grid, ``BB`` 2x3,
  ``Res``), ``ObsMask/Plane{scan}.mat`` (``P``, 4x1), and the scan folder's ``cameras.npz``
  (``world_mat_i``, ``scale_mat_i``) and ``mask/*.png`` silhouettes.
* Tanks and Temples (``write_tnt_gt``): ``<Scene>.ply``, ``<Scene>_COLMAP_SfM.log``,
  ``<Scene>_trans.txt``, ``<Scene>.json`` (a ``SelectionPolygonVolume``).

The real DTU ObsMask marks the volume the structured-light scanner observed; here it is the set of
voxels within ``obs_margin`` mm of the STL points, which exercises the same code path.
"""

from __future__ import annotations

import json
import os

import numpy as np
import open3d as o3d
import scipy.io
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from ..cameras import Camera, camera_center
from .dtu import gt_paths as dtu_gt_paths
from .dtu import radius_reduce, sample_lattice
from .nerf import camera_rays
from .tnt import gt_paths as tnt_gt_paths
from .tnt import write_trajectory

__all__ = [
    "sphere_mesh",
    "render_mask",
    "write_dtu_scene",
    "write_dtu_gt",
    "plane_to_mm",
    "write_tnt_gt",
    "dtu_gt_from_synthetic",
]


def sphere_mesh(radius: float = 1.0, center=(0.0, 0.0, 0.0), resolution: int = 40):
    """A UV sphere ``(vertices (N, 3), faces (F, 3))`` (Open3D primitive)."""
    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=resolution)
    return np.asarray(m.vertices) + np.asarray(center, np.float64), np.asarray(m.triangles)


def render_mask(vertices, faces, cam: Camera) -> np.ndarray:
    """(H, W) bool silhouette of a mesh seen by ``cam`` (pixel-centre rays, Open3D raycasting)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    rays = camera_rays(cam).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.isfinite(t).reshape(cam.height, cam.width)


def write_dtu_scene(
    scene_dir: str,
    cameras: list[Camera],
    scale_mat: np.ndarray,
    mask_mesh=None,
    write_images: bool = True,
) -> None:
    """An IDR-style scan folder: ``cameras.npz`` and (from ``mask_mesh``) ``mask/%03d.png``.

    ``cameras`` live in the normalised frame; ``scale_mat`` (diag(s, s, s, 1) + translation c)
    maps it to world mm. ``world_mat_i`` is the world-mm projection ``K [R | s t - R c]``, so that
    ``world_mat_i @ scale_mat`` = ``s K [R | t]``, the normalised projection up to scale.
    ``write_images`` adds black ``image/%03d.png`` placeholders (the cull counts the views there)
    when the folder has no ``image/`` or ``images/`` yet.
    """
    import imageio.v3 as iio

    os.makedirs(scene_dir, exist_ok=True)
    s = float(scale_mat[0, 0])
    c = np.asarray(scale_mat[:3, 3], np.float64)
    arrays = {}
    for i, cam in enumerate(cameras):
        R = cam.R.double().numpy()
        t = cam.t.double().numpy()
        K4 = np.eye(4)
        K4[:3, :3] = cam.K.double().numpy()
        E = np.eye(4)
        E[:3, :3] = R
        E[:3, 3] = s * t - R @ c
        arrays[f"world_mat_{i}"] = K4 @ E
        arrays[f"scale_mat_{i}"] = np.asarray(scale_mat, np.float64)
    np.savez(os.path.join(scene_dir, "cameras.npz"), **arrays)
    if mask_mesh is not None:
        os.makedirs(os.path.join(scene_dir, "mask"), exist_ok=True)
        for i, cam in enumerate(cameras):
            m = render_mask(*mask_mesh, cam)
            iio.imwrite(
                os.path.join(scene_dir, "mask", f"{i:03d}.png"),
                np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=-1),
            )
    has_images = any(os.path.isdir(os.path.join(scene_dir, d)) for d in ("image", "images"))
    if write_images and not has_images:
        os.makedirs(os.path.join(scene_dir, "image"), exist_ok=True)
        for i, cam in enumerate(cameras):
            iio.imwrite(
                os.path.join(scene_dir, "image", f"{i:03d}.png"),
                np.zeros((cam.height, cam.width, 3), np.uint8),
            )


def plane_to_mm(plane_norm, scale_mat: np.ndarray) -> np.ndarray:
    """A plane ``n.x + d`` (4,) of the normalised frame expressed in world mm (same sign)."""
    n = np.asarray(plane_norm[:3], np.float64)
    d = float(plane_norm[3])
    s = float(scale_mat[0, 0])
    c = np.asarray(scale_mat[:3, 3], np.float64)
    # x_n = (x_w - c) / s  =>  n.x_w + (s d - n.c) > 0 on the same side
    return np.array([*n, s * d - n @ c])


def write_dtu_gt(
    gt_dir: str,
    scan: int,
    mesh_norm,
    scale_mat: np.ndarray,
    *,
    plane_norm=None,
    res: float = 1.0,
    obs_margin: float = 10.0,
    spacing: float = 0.2,
    seed: int = 12345,
    observed=None,
    observed_radius: float = 2.0,
) -> dict:
    """The official DTU GT files for one scan from a GT mesh in the normalised frame.

    Args:
        mesh_norm: (vertices, faces) of the GT surface in the normalised frame.
        scale_mat: (4, 4) normalised -> world mm (as in cameras.npz).
        plane_norm: ground plane (4,) in the normalised frame, ``P.[x, 1] > 0`` above the table;
            default: a plane below every GT point (nothing is cut).
        res: ObsMask voxel edge (mm); obs_margin: ObsMask dilation around the points (mm).
        spacing: STL point spacing (mm): lattice sampling then greedy thinning, as DTU's 0.2 mm.
        observed: optional (M, 3) points (normalised frame) of the surface the cameras saw; the
            STL keeps only points within ``observed_radius`` mm of them (a scanner sees no hidden
            faces).
    Returns:
        dict of the written paths and the STL point count.
    """
    paths = dtu_gt_paths(gt_dir, scan)
    for p in paths.values():
        os.makedirs(os.path.dirname(p), exist_ok=True)
    V = np.asarray(mesh_norm[0], np.float64) * scale_mat[0, 0] + scale_mat[:3, 3]
    stl = radius_reduce(sample_lattice(V, mesh_norm[1], spacing), spacing, seed)
    if observed is not None:
        obs_mm = np.asarray(observed, np.float64) * scale_mat[0, 0] + scale_mat[:3, 3]
        d, _ = cKDTree(obs_mm).query(stl, k=1, distance_upper_bound=observed_radius, workers=-1)
        stl = stl[np.isfinite(d)]
    o3d.io.write_point_cloud(paths["stl"], o3d.geometry.PointCloud(o3d.utility.Vector3dVector(stl)))

    bb = np.stack([stl.min(0) - obs_margin, stl.max(0) + obs_margin])
    shape = np.ceil((bb[1] - bb[0]) / res).astype(int) + 1
    occ = np.zeros(shape, bool)
    idx = np.clip(np.around((stl - bb[0]) / res).astype(int), 0, shape - 1)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    obs = distance_transform_edt(~occ) * res <= obs_margin
    scipy.io.savemat(paths["obs_mask"], {"ObsMask": obs, "BB": bb, "Res": np.array([[res]])})

    if plane_norm is None:
        P = np.array([0.0, 0.0, 1.0, -(stl[:, 2].min() - 1.0)])  # z = min - 1 mm, all above
    else:
        P = plane_to_mm(plane_norm, scale_mat)
    scipy.io.savemat(paths["plane"], {"P": P.reshape(4, 1)})
    return {**paths, "n_stl": int(len(stl))}


def write_tnt_gt(
    gt_dir: str,
    scene: str,
    gt_points: np.ndarray,
    ref_c2ws,
    trans: np.ndarray,
    crop_min,
    crop_max,
) -> dict:
    """The Tanks-and-Temples GT files for one scene.

    Args:
        gt_points: (N, 3) GT scan points in the GT frame.
        ref_c2ws: camera-to-world 4x4s of the reference COLMAP trajectory, in the COLMAP frame.
        trans: (4, 4) COLMAP frame -> GT frame (``<Scene>_trans.txt``).
        crop_min, crop_max: (3,) axis-aligned crop box in the GT frame, written as a Z-axis
            ``SelectionPolygonVolume`` (the rectangle in XY, the Z range as axis_min/max).
    """
    os.makedirs(gt_dir, exist_ok=True)
    p = tnt_gt_paths(gt_dir, scene)
    o3d.io.write_point_cloud(
        p["ply"],
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(gt_points, np.float64))),
    )
    write_trajectory(p["log"], ref_c2ws)
    np.savetxt(p["trans"], np.asarray(trans, np.float64))
    lo, hi = np.asarray(crop_min, float), np.asarray(crop_max, float)
    poly = [[lo[0], lo[1], 0.0], [hi[0], lo[1], 0.0], [hi[0], hi[1], 0.0], [lo[0], hi[1], 0.0]]
    with open(p["crop"], "w") as f:
        json.dump(
            {
                "class_name": "SelectionPolygonVolume",
                "orthogonal_axis": "Z",
                "axis_min": float(lo[2]),
                "axis_max": float(hi[2]),
                "bounding_polygon": poly,
                "version_major": 1,
                "version_minor": 0,
            },
            f,
            indent=1,
        )
    return p


def c2w_of(cam: Camera) -> np.ndarray:
    """Camera-to-world 4x4 of a triags camera (the inverse of its viewmat)."""
    V = cam.viewmat.double().numpy()
    out = np.eye(4)
    out[:3, :3] = V[:3, :3].T
    out[:3, 3] = camera_center(cam.viewmat.double()).numpy()
    return out


def dtu_gt_from_synthetic(scene_dir: str, gt_dir: str, scan: int, **kw) -> dict:
    """The official DTU GT files for a ``triags.data.synthetic`` DTU-layout scene.

    Reads its ``gt_mesh.ply`` (object, normalised frame), ``gt_points.ply`` (the visible surface),
    ``cameras.npz`` (scale_mat) and ``meta.json`` (ground plane), and calls :func:`write_dtu_gt`.
    """
    from .dtu import load_cameras_npz
    from .geometry import read_geometry, read_points

    _, _, scale_mat = load_cameras_npz(os.path.join(scene_dir, "cameras.npz"), 1)
    V, F = read_geometry(os.path.join(scene_dir, "gt_mesh.ply"))
    obs = read_points(os.path.join(scene_dir, "gt_points.ply"))
    plane = None
    meta_path = os.path.join(scene_dir, "meta.json")
    if os.path.isfile(meta_path):
        with open(meta_path) as f:
            plane = json.load(f).get("ground_plane")
    return write_dtu_gt(gt_dir, scan, (V, F), scale_mat, plane_norm=plane, observed=obs, **kw)
