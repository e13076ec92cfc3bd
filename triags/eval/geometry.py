"""Geometry metrics against a ground-truth mesh or point cloud.

Accuracy (prediction -> GT), completeness (GT -> prediction), Chamfer (their mean) and
precision / recall / F1 at a distance threshold, on points sampled from the meshes and cropped to a
scoring box.

Distances go to the other side's *surface* wherever that side is a mesh (exact point-to-triangle
distance, Open3D's ``RaycastingScene``), else to its nearest point (SciPy's cKDTree). Point-to-point
distances between two finite samplings of the same surface are not zero: a perfect reconstruction
scores about half the sample spacing (0.0015-0.002 on the synthetic scenes, a third of a good
run's error there), which hides differences between methods. ``distance="points"`` gives the
point-to-point variant.

These are the generic metrics that ``triags train`` reports on synthetic scenes; the benchmark
protocols (``dtu.py``, ``tnt.py``, ``nerf.py``) build on the same primitives but follow their own
official rules.
"""

from __future__ import annotations

import os

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from ..errors import DatasetError

__all__ = [
    "read_geometry",
    "read_points",
    "sample_mesh",
    "nn_distances",
    "surface_distances",
    "crop_to_box",
    "distance_metrics",
    "score_geometry",
]


def read_geometry(path: str):
    """Read a PLY/OBJ/STL file as ``(vertices (N, 3) float64, faces (F, 3) int64 or None)``.

    A file with triangles is a mesh; one without is a point cloud (``faces`` is None).
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: geometry file not found")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(path)  # quiet: point-cloud files are expected here
    if len(mesh.triangles) > 0:
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)
    pcd = o3d.io.read_point_cloud(path)
    pts = np.asarray(pcd.points, np.float64)
    if len(pts) == 0:
        pts = np.asarray(mesh.vertices, np.float64)
    if len(pts) == 0:
        raise DatasetError(f"{path}: no vertices or points could be read (empty or not a PLY/OBJ)")
    return pts, None


def read_points(path: str) -> np.ndarray:
    """Vertices / points of a geometry file, (N, 3) float64."""
    return read_geometry(path)[0]


def sample_mesh(
    vertices: np.ndarray, faces: np.ndarray | None, n: int, seed: int = 0
) -> np.ndarray:
    """``n`` points uniformly distributed over a mesh's area, (n, 3) float64.

    Area-weighted triangle choice plus uniform barycentrics (the square-root trick), seeded so
    scores are reproducible. A point cloud (``faces`` None) is returned as is.
    """
    if faces is None or len(faces) == 0:
        return np.asarray(vertices, np.float64)
    rng = np.random.default_rng(seed)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise DatasetError("mesh has zero total area; nothing to sample")
    idx = rng.choice(len(tri), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = tri[idx, 0], tri[idx, 1], tri[idx, 2]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def nn_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distance from every point of ``src`` (N, 3) to its nearest point of ``dst`` (M, 3): (N,)."""
    if len(dst) == 0:
        return np.full(len(src), np.inf)
    if len(src) == 0:
        return np.zeros(0)
    d, _ = cKDTree(dst).query(src, k=1, workers=-1)
    return d


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned distance from every point (N, 3) to the nearest point of a triangle mesh: (N,).

    Computed in float32 by Open3D (relative round-off ~1e-7 of the coordinates' magnitude).
    """
    if len(points) == 0:
        return np.zeros(0)
    if faces is None or len(faces) == 0:
        return np.full(len(points), np.inf)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
    )
    q = o3d.core.Tensor(np.ascontiguousarray(points, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def crop_to_box(points: np.ndarray, box_min, box_max) -> np.ndarray:
    """The points inside the axis-aligned box ``[box_min, box_max]`` (inclusive)."""
    lo = np.asarray(box_min, np.float64)
    hi = np.asarray(box_max, np.float64)
    keep = np.all((points >= lo) & (points <= hi), axis=1)
    return points[keep]


def distance_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    threshold: float,
    *,
    pred_surface: tuple | None = None,
    gt_surface: tuple | None = None,
) -> dict:
    """Accuracy, completeness, Chamfer and precision / recall / F1 between two point sets.

    Args:
        pred: (N, 3) points of the reconstruction.
        gt: (M, 3) points of the ground truth.
        threshold: distance under which a point counts as correct (precision / recall).
        pred_surface, gt_surface: optional ``(vertices, faces)`` meshes: distances *to* that side
            are then measured to its surface (:func:`surface_distances`) instead of its points.
    Returns:
        dict with ``accuracy`` (mean pred->GT distance), ``completeness`` (mean GT->pred),
        ``chamfer`` ((acc + comp) / 2), ``precision``, ``recall``, ``f1``, ``threshold``,
        ``n_pred``, ``n_gt``. An empty prediction scores inf distances and zero F1.
    """
    if len(pred) == 0:
        d_acc, d_comp = np.zeros(0), np.full(len(gt), np.inf)
    else:
        d_acc = surface_distances(pred, *gt_surface) if gt_surface else nn_distances(pred, gt)
        d_comp = surface_distances(gt, *pred_surface) if pred_surface else nn_distances(gt, pred)
    acc = float(d_acc.mean()) if len(d_acc) else float("inf")
    comp = float(d_comp.mean()) if len(d_comp) else float("inf")
    prec = float((d_acc < threshold).mean()) if len(d_acc) else 0.0
    rec = float((d_comp < threshold).mean()) if len(d_comp) else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {
        "accuracy": acc,
        "completeness": comp,
        "chamfer": 0.5 * (acc + comp),
        "precision": prec,
        "recall": rec,
        "f1": f1,
        "threshold": float(threshold),
        "n_pred": int(len(pred)),
        "n_gt": int(len(gt)),
    }


def score_geometry(
    pred_path: str,
    gt_path: str,
    *,
    threshold: float,
    box: tuple | None = None,
    n_samples: int = 200_000,
    seed: int = 0,
    gt_surface_path: str | None = None,
    distance: str = "surface",
) -> dict:
    """Score a reconstructed mesh (or point cloud) file against a GT mesh or point cloud file.

    Meshes are sampled uniformly with ``n_samples`` points (seeded); point clouds are used as they
    are. Both sets are cropped to ``box = (min_xyz, max_xyz)`` when given, then compared with
    :func:`distance_metrics`. With ``distance="surface"`` (default) distances to a mesh are
    measured to its triangles; ``gt_surface_path`` names the GT's surface when ``gt_path`` holds
    points (e.g. the visible-surface points of a synthetic scene, whose mesh is known).
    ``distance="points"``: nearest sample only. The returned dict says how it was measured.
    """
    if distance not in ("surface", "points"):
        raise ValueError(f"distance must be 'surface' or 'points', not {distance!r}")
    pv, pf = read_geometry(pred_path)
    gv, gf = read_geometry(gt_path)
    pred = sample_mesh(pv, pf, n_samples, seed) if pf is not None else pv
    gt = sample_mesh(gv, gf, n_samples, seed + 1) if gf is not None else gv
    if box is not None:
        pred = crop_to_box(pred, *box)
        gt = crop_to_box(gt, *box)
        if len(gt) == 0:
            raise DatasetError(
                f"{gt_path}: no ground-truth point lies inside the scoring box {box}"
            )
    gt_surface = pred_surface = None
    if distance == "surface":
        if gt_surface_path is not None:
            sv, sf = read_geometry(gt_surface_path)
            if sf is None:
                raise DatasetError(f"{gt_surface_path}: the ground-truth surface has no triangles")
            gt_surface = (sv, sf)
        elif gf is not None:
            gt_surface = (gv, gf)
        pred_surface = (pv, pf) if pf is not None else None
    out = distance_metrics(pred, gt, threshold, pred_surface=pred_surface, gt_surface=gt_surface)
    out["distance"] = {
        "accuracy": "to the GT surface" if gt_surface else "to the nearest GT point",
        "completeness": "to the predicted surface"
        if pred_surface
        else "to the nearest predicted point",
    }
    out["sampling"] = {
        "pred": f"{n_samples} uniform area samples" if pf is not None else "point cloud as is",
        "gt": f"{n_samples} uniform area samples" if gf is not None else "point cloud as is",
        "box": None if box is None else [list(map(float, box[0])), list(map(float, box[1]))],
        "seed": seed,
    }
    return out
