"""NeRF-Synthetic Chamfer distance, NeRF2Mesh-style visible-surface protocol.

The Blender GT meshes hide internal surfaces, so points are not sampled over the whole mesh: a ray
is cast through every pixel centre of every test camera, against the GT mesh and (the same rays)
against the predicted mesh, and the hits are kept. ``n_points`` (2.5 M by default) are drawn from
each hit set, nearest distances are taken both ways, and the two directional means are combined.

Conventions differ between papers and TriaGS does not state its own, so every choice is an option
and is written into the result: Euclidean vs squared distances (``squared``), ``combine`` "sum"
(NeRF2Mesh / the referenced gist's ``direction='bi'``) vs "mean", the sampling draw (``replace``),
and the transform that undoes a method's scene scaling (``x_gt = (x_pred - offset) / scale``).
Distances are in scene (Blender) units; tables print them x1e-2.
"""

from __future__ import annotations

import json
import os

import numpy as np
import open3d as o3d
import torch

from ..cameras import Camera, backproject_depth, pixel_centers
from ..errors import DatasetError
from .geometry import nn_distances, read_geometry, sample_mesh

__all__ = ["NERF_SCENES", "camera_rays", "ray_hits", "visible_points", "chamfer", "evaluate_mesh"]

NERF_SCENES = ("chair", "drums", "ficus", "hotdog", "lego", "materials", "mic", "ship")


def camera_rays(cam: Camera, stride: int = 1) -> np.ndarray:
    """(H*W/stride^2, 6) rays (origin, unit direction) through the pixel centres of ``cam``
    (every ``stride``-th pixel), in world coordinates."""
    ones = torch.ones(cam.height, cam.width, dtype=torch.float64)[::stride, ::stride]
    uv = pixel_centers(cam.width, cam.height, dtype=torch.float64)[::stride, ::stride]
    pts = backproject_depth(ones, cam.K.double(), cam.viewmat.double(), uv=uv).reshape(-1, 3)
    o = cam.center.double()[None].expand_as(pts)
    d = pts - o
    d = d / d.norm(dim=1, keepdim=True)
    return torch.cat([o, d], dim=1).numpy()


def ray_hits(vertices, faces, cameras, stride: int = 1) -> np.ndarray:
    """First-hit points (N, 3) of the pixel rays of ``cameras`` against a triangle mesh (rays that
    miss are dropped). Open3D's RaycastingScene stands in for NeRF2Mesh's cubvh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    hits = []
    for cam in cameras:
        rays = camera_rays(cam, stride)
        t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        ok = np.isfinite(t)
        hits.append(rays[ok, :3] + t[ok, None].astype(np.float64) * rays[ok, 3:])
    return np.concatenate(hits, axis=0) if hits else np.zeros((0, 3))


def visible_points(
    vertices,
    faces,
    cameras,
    n_points: int,
    *,
    replace: bool = False,
    seed: int = 0,
    stride: int = 1,
) -> tuple[np.ndarray, int]:
    """``n_points`` drawn from the ray hits (``np.random.choice`` semantics; without replacement
    and fewer hits than asked, all hits are used). Returns (points, number of hits)."""
    hits = ray_hits(vertices, faces, cameras, stride)
    rng = np.random.default_rng(seed)
    if len(hits) == 0:
        return hits, 0
    if replace or n_points <= len(hits):
        idx = rng.choice(len(hits), size=n_points, replace=replace)
        return hits[idx], len(hits)
    return hits, len(hits)


def chamfer(
    pred: np.ndarray, gt: np.ndarray, *, squared: bool = False, combine: str = "sum"
) -> dict:
    """Bidirectional Chamfer from nearest neighbours (cKDTree).

    Returns ``accuracy`` (mean pred->GT), ``completeness`` (mean GT->pred) and ``chamfer``
    = their sum (``combine="sum"``) or mean (``"mean"``); distances squared if ``squared``.
    """
    if combine not in ("sum", "mean"):
        raise ValueError(f"combine must be 'sum' or 'mean', got {combine!r}")
    d1 = nn_distances(pred, gt)
    d2 = nn_distances(gt, pred)
    if squared:
        d1, d2 = d1**2, d2**2
    acc = float(d1.mean()) if len(d1) else float("inf")
    comp = float(d2.mean()) if len(d2) else float("inf")
    cd = acc + comp if combine == "sum" else 0.5 * (acc + comp)
    return {"accuracy": acc, "completeness": comp, "chamfer": cd}


def evaluate_mesh(
    pred_mesh_path: str,
    gt_mesh_path: str,
    cameras: list[Camera],
    *,
    n_points: int = 2_500_000,
    replace: bool = False,
    squared: bool = False,
    combine: str = "sum",
    scale: float = 1.0,
    offset=(0.0, 0.0, 0.0),
    stride: int = 1,
    seed: int = 0,
    sampling: str = "visible",
    out_dir: str | None = None,
) -> dict:
    """Visible-surface Chamfer of a predicted mesh against the GT mesh, seen by the test cameras.

    Args:
        cameras: the test cameras (200 at 800x800 on NeRF-Synthetic), in the GT frame.
        scale, offset: undo the method's scene normalisation, ``x_gt = (x_pred - offset) / scale``.
        stride: cast every stride-th pixel only (1 = the protocol; >1 for quick checks).
        sampling: "visible" (NeRF2Mesh: test-camera ray hits) or "uniform" (``n_points`` area
            samples on each whole mesh, as nvdiffrec and the TriaGS repo's ``eval_nerf.py``
            do; that script's visual-hull mesh filter is not reproduced).
    Returns:
        dict with ``chamfer`` (scene units), ``chamfer_x1e2``, both directional means and the
        ``convention`` used; written to ``out_dir/nerf_cd.json`` when ``out_dir`` is given.
    """
    if not cameras:
        raise DatasetError(f"{gt_mesh_path}: no test cameras given to cast rays from")
    gv, gf = read_geometry(gt_mesh_path)
    pv, pf = read_geometry(pred_mesh_path)
    for path, f in ((gt_mesh_path, gf), (pred_mesh_path, pf)):
        if f is None:
            raise DatasetError(f"{path}: the NeRF-Synthetic protocol needs a triangle mesh")
    pv = (pv - np.asarray(offset, np.float64)) / float(scale)
    if sampling == "visible":
        gt_pts, n_gt_hits = visible_points(
            gv, gf, cameras, n_points, replace=replace, seed=seed, stride=stride
        )
        pr_pts, n_pr_hits = visible_points(
            pv, pf, cameras, n_points, replace=replace, seed=seed + 1, stride=stride
        )
    elif sampling == "uniform":
        gt_pts = sample_mesh(gv, gf, n_points, seed)
        pr_pts = sample_mesh(pv, pf, n_points, seed + 1) if len(pf) else np.zeros((0, 3))
        n_gt_hits, n_pr_hits = len(gt_pts), len(pr_pts)
    else:
        raise ValueError(f"sampling must be 'visible' or 'uniform', got {sampling!r}")
    if len(gt_pts) == 0:
        raise DatasetError(
            f"{gt_mesh_path}: no test-camera ray hits the GT mesh (wrong frame or cameras?)"
        )
    if len(pr_pts) == 0:
        res = {"accuracy": float("inf"), "completeness": float("inf"), "chamfer": float("inf")}
    else:
        res = chamfer(pr_pts, gt_pts, squared=squared, combine=combine)
    res["chamfer_x1e2"] = 100.0 * res["chamfer"]
    res.update(
        {
            "n_gt_hits": int(n_gt_hits),
            "n_pred_hits": int(n_pr_hits),
            "n_gt_points": int(len(gt_pts)),
            "n_pred_points": int(len(pr_pts)),
            "convention": {
                "protocol": "NeRF2Mesh visible surface (test-camera ray hits on both meshes)"
                if sampling == "visible"
                else "uniform area samples on both whole meshes",
                "distance": "squared L2" if squared else "L2 (Euclidean)",
                "combine": "sum of the two directional means"
                if combine == "sum"
                else "mean of the two directional means",
                "n_points": n_points,
                "replace": replace,
                "stride": stride,
                "pred_to_gt": f"(x - {list(map(float, np.broadcast_to(offset, 3)))}) / {scale}",
                "units": "scene (Blender) units; chamfer_x1e2 = 100 x chamfer",
                "n_cameras": len(cameras),
            },
        }
    )
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "nerf_cd.json"), "w") as f:
            json.dump(res, f, indent=2)
    return res
