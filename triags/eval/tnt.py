"""Tanks and Temples training-set protocol (the official toolbox, as 2DGS / GOF / PGSR run it).

1. Coarse alignment: camera centres of the estimated trajectory against the reference COLMAP
   trajectory mapped by ``<Scene>_trans.txt``, index-to-index correspondences, Open3D RANSAC with a
   scaled point-to-point estimate (a similarity): distance 0.2, ransac_n 6, 100000 iterations.
2. Three ICP refinements (point-to-point with scaling, "20 iterations" -- see ``_icp`` for what
   the toolbox's criteria call really sets), both clouds cropped by the ``<Scene>.json`` volume
   first: voxel tau / 80 tau, voxel tau/2 / 20 tau, uniform (at most 4e6 points) / 2 tau.
3. Metric: transform, crop both, voxel-downsample at tau/2, nearest distances both ways,
   precision = P(d_recon->gt < tau), recall = P(d_gt->recon < tau), F = 2PR / (P + R), with the
   cumulative histograms (bins tau/100 up to 5 tau) and the toolbox's precision/recall plot.

Open3D >= 0.10 API (``o3d.pipelines.registration``). The RANSAC criterion of the Open3D 0.9 code
(``max_validation = 100000``) no longer exists; ``confidence=1.0`` keeps all 100000 iterations.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os

import numpy as np
import open3d as o3d

from ..errors import DatasetError

__all__ = [
    "TNT_TAU",
    "TNT_SCENES",
    "MAX_POINT_NUMBER",
    "gt_paths",
    "read_trajectory",
    "write_trajectory",
    "read_crop_volume",
    "trajectory_alignment",
    "refine_alignment",
    "evaluate_histogram",
    "mesh_to_points",
    "evaluate_scene",
]

TNT_TAU = {
    "Barn": 0.01,
    "Caterpillar": 0.005,
    "Church": 0.025,
    "Courthouse": 0.025,
    "Ignatius": 0.003,
    "Meetingroom": 0.01,
    "Truck": 0.005,
}
TNT_SCENES = ("Barn", "Caterpillar", "Courthouse", "Ignatius", "Meetingroom", "Truck")
MAX_POINT_NUMBER = 4_000_000
PLOT_STRETCH = 5
_reg = o3d.pipelines.registration


def gt_paths(gt_dir: str, scene: str) -> dict:
    """The GT files of ``scene`` in its folder (``<Scene>.ply``, ``.json``, ``_trans.txt``, log)."""
    return {
        "ply": os.path.join(gt_dir, f"{scene}.ply"),
        "crop": os.path.join(gt_dir, f"{scene}.json"),
        "trans": os.path.join(gt_dir, f"{scene}_trans.txt"),
        "log": os.path.join(gt_dir, f"{scene}_COLMAP_SfM.log"),
    }


def read_trajectory(path: str) -> list[np.ndarray]:
    """A ``.log`` trajectory: 5-line blocks (3 integers of metadata, then a 4x4 camera-to-world)."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: trajectory .log file not found")
    with open(path) as f:
        lines = [ln.strip() for ln in f if ln.strip()]
    if len(lines) % 5:
        raise DatasetError(f"{path}: {len(lines)} non-empty lines; a .log holds 5-line blocks")
    poses = []
    for k in range(0, len(lines), 5):
        try:
            [int(x) for x in lines[k].split()]
            m = np.array([[float(x) for x in lines[k + r].split()] for r in range(1, 5)])
        except ValueError as e:
            raise DatasetError(f"{path}: block at line {k + 1} is malformed ({e})") from e
        if m.shape != (4, 4):
            raise DatasetError(f"{path}: block at line {k + 1} is not a 4x4 matrix")
        poses.append(m)
    if not poses:
        raise DatasetError(f"{path}: empty trajectory")
    return poses


def write_trajectory(path: str, c2ws) -> None:
    """Write camera-to-world matrices as a ``.log`` (metadata line ``i i 0``)."""
    with open(path, "w") as f:
        for i, m in enumerate(c2ws):
            f.write(f"{i} {i} 0\n")
            for row in np.asarray(m, np.float64):
                f.write(" ".join(f"{x:.10f}" for x in row) + "\n")


def read_crop_volume(path: str):
    """The scene's ``SelectionPolygonVolume`` from its ``.json``."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: crop volume .json not found")
    try:
        with open(path) as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    for key in ("orthogonal_axis", "axis_min", "axis_max", "bounding_polygon"):
        if key not in meta:
            raise DatasetError(f"{path}: crop volume lacks '{key}'")
    return o3d.visualization.read_selection_polygon_volume(path)


def _centres(c2ws) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.array([np.asarray(m)[:3, 3] for m in c2ws]))
    )


def trajectory_alignment(traj_est, traj_ref, gt_trans, seed: int | None = 0) -> np.ndarray:
    """Coarse similarity (4, 4) from the estimated trajectory's frame to the GT frame: RANSAC on
    index-to-index camera-centre correspondences (reference centres mapped by ``gt_trans``)."""
    if len(traj_est) != len(traj_ref):
        raise DatasetError(
            f"the estimated trajectory has {len(traj_est)} poses, the reference "
            f"{len(traj_ref)}; the protocol pairs them index to index"
        )
    if len(traj_est) < 6:
        raise DatasetError(f"{len(traj_est)} cameras; RANSAC alignment needs at least 6")
    if seed is not None:
        o3d.utility.random.seed(seed)
    src = _centres(traj_est)
    dst = _centres(traj_ref)
    dst.transform(gt_trans)
    corres = o3d.utility.Vector2iVector(np.stack([np.arange(len(traj_est))] * 2, axis=1))
    reg = _reg.registration_ransac_based_on_correspondence(
        src,
        dst,
        corres,
        0.2,
        _reg.TransformationEstimationPointToPoint(True),
        6,
        [],
        _reg.RANSACConvergenceCriteria(100000, 1.0),
    )
    return np.asarray(reg.transformation)


def _crop_down(pcd, vol, method: str, voxel: float, trans) -> o3d.geometry.PointCloud:
    p = copy.deepcopy(pcd)
    p.transform(trans)
    p = vol.crop_point_cloud(p)
    if method == "voxel":
        return p.voxel_down_sample(voxel)
    n = len(p.points)
    if n > MAX_POINT_NUMBER:
        return p.uniform_down_sample(int(math.ceil(n / MAX_POINT_NUMBER)))
    return p


def _icp(source, target, vol, init, method, voxel, threshold, iters=20):
    s = _crop_down(source, vol, method, voxel, init)
    t = _crop_down(target, vol, method, voxel, np.eye(4))
    # The toolbox calls ICPConvergenceCriteria(1e-6, max_itr) positionally, which Open3D reads as
    # relative_fitness=1e-6, relative_rmse=max_itr (20, i.e. no rmse test) and the default
    # max_iteration=30. We reproduce what that call does, not what it appears to say.
    reg = _reg.registration_icp(
        s,
        t,
        threshold,
        np.eye(4),
        _reg.TransformationEstimationPointToPoint(True),
        _reg.ICPConvergenceCriteria(1e-6, float(iters)),
    )
    return np.asarray(reg.transformation) @ init


def refine_alignment(recon, gt, vol, init: np.ndarray, tau: float) -> list[np.ndarray]:
    """The three ICP passes from ``init``; returns the transform after each pass (the last is the
    final alignment)."""
    r2 = _icp(recon, gt, vol, init, "voxel", tau, 80 * tau)
    r3 = _icp(recon, gt, vol, r2, "voxel", tau / 2, 20 * tau)
    r4 = _icp(recon, gt, vol, r3, "uniform", 0.0, 2 * tau)
    return [r2, r3, r4]


def evaluate_histogram(
    recon, gt, trans, vol, tau: float, out_dir: str | None = None, scene: str = "scene"
) -> dict:
    """``EvaluateHisto``: precision, recall, F-score at ``tau`` after transform, crop and voxel
    downsampling at tau/2, plus the cumulative distance histograms."""
    s = copy.deepcopy(recon)
    s.transform(trans)
    s = vol.crop_point_cloud(s).voxel_down_sample(tau / 2)
    t = vol.crop_point_cloud(copy.deepcopy(gt)).voxel_down_sample(tau / 2)
    d1 = np.asarray(s.compute_point_cloud_distance(t))
    d2 = np.asarray(t.compute_point_cloud_distance(s))
    bins = np.arange(0, tau * PLOT_STRETCH, tau / 100)
    if len(d1) and len(d2):
        precision = float(np.mean(d1 < tau))
        recall = float(np.mean(d2 < tau))
        f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
        cum_s = np.cumsum(np.histogram(d1, bins)[0]) / len(d1)
        cum_t = np.cumsum(np.histogram(d2, bins)[0]) / len(d2)
    else:
        precision = recall = f = 0.0
        cum_s = cum_t = np.zeros(len(bins) - 1)
    out = {
        "precision": precision,
        "recall": recall,
        "fscore": f,
        "tau": tau,
        "n_recon": int(len(d1)),
        "n_gt": int(len(d2)),
        "edges": bins[1:],
        "cum_precision": cum_s,
        "cum_recall": cum_t,
        "d_recon": d1,
        "d_gt": d2,
        "recon_down": s,
        "gt_down": t,
    }
    if out_dir:
        _write_outputs(out, out_dir, scene)
    return out


def _colour_by_distance(pcd, d, tau):
    """The toolbox's precision/recall PLYs: a ramp up to tau, grey beyond."""
    c = np.clip(d / tau, 0, 1)[:, None]
    col = np.concatenate([c, 1 - c, np.zeros_like(c)], axis=1)
    col[d >= tau] = 0.5
    p = copy.deepcopy(pcd)
    p.colors = o3d.utility.Vector3dVector(col)
    return p


def _write_outputs(r: dict, out_dir: str, scene: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    o3d.io.write_point_cloud(
        os.path.join(out_dir, f"{scene}.precision.ply"),
        _colour_by_distance(r["recon_down"], r["d_recon"], r["tau"]),
    )
    o3d.io.write_point_cloud(
        os.path.join(out_dir, f"{scene}.recall.ply"),
        _colour_by_distance(r["gt_down"], r["d_gt"], r["tau"]),
    )
    with open(os.path.join(out_dir, f"{scene}.histogram.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["distance", "cum_precision", "cum_recall"])
        for row in zip(r["edges"], r["cum_precision"], r["cum_recall"]):
            w.writerow([f"{x:.6g}" for x in row])
    r["plot"] = plot_pr_curve(r, os.path.join(out_dir, f"PR_{scene}_@d_th_{r['tau']:.4f}"), scene)


def plot_pr_curve(r: dict, stem: str, scene: str) -> str:
    """The toolbox's figure: cumulative precision and recall against distance, tau marked.
    Writes ``stem.png`` and ``stem.pdf``; returns the PNG path or a note if matplotlib is absent."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "n/a (matplotlib not installed; the curve is in the histogram CSV)"
    fig = plt.figure(figsize=(6, 4.5))
    plt.plot(r["edges"], r["cum_precision"] * 100, c="red", label="Precision")
    plt.plot(r["edges"], r["cum_recall"] * 100, c="blue", label="Recall")
    plt.axvline(r["tau"], c="black", ls="dashed", lw=1, label=f"tau = {r['tau']}")
    plt.title(f"Precision and Recall: {scene}, {r['fscore'] * 100:.2f}%")
    plt.xlabel("Meters")
    plt.ylabel("# of points (%)")
    plt.ylim(0, 100)
    plt.grid(True)
    plt.legend(loc="lower right")
    fig.savefig(stem + ".png", dpi=100, bbox_inches="tight")
    fig.savefig(stem + ".pdf", bbox_inches="tight")
    plt.close(fig)
    return stem + ".png"


def mesh_to_points(path: str, mode: str = "vertices") -> o3d.geometry.PointCloud:
    """The reconstruction as a point cloud: ``"vertices"`` (official toolbox and PGSR: the file's
    vertices, unreferenced ones removed) or ``"vertices+centroids"`` (2DGS: plus one centroid per
    face)."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: reconstruction not found")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(path)  # quiet: point-cloud files are expected here
    if len(mesh.triangles) == 0:
        pcd = o3d.io.read_point_cloud(path)
        if len(pcd.points) == 0:
            raise DatasetError(f"{path}: no points or vertices could be read")
        return pcd
    mesh.remove_unreferenced_vertices()
    pts = np.asarray(mesh.vertices)
    if mode == "vertices+centroids":
        pts = np.concatenate([pts, pts[np.asarray(mesh.triangles)].mean(axis=1)], axis=0)
    elif mode != "vertices":
        raise ValueError(f"mode must be 'vertices' or 'vertices+centroids', got {mode!r}")
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))


def evaluate_scene(
    recon_path: str,
    scene: str,
    gt_dir: str,
    out_dir: str,
    *,
    traj_path: str | None = None,
    tau: float | None = None,
    points: str = "vertices",
    seed: int | None = 0,
) -> dict:
    """The whole protocol for one scene; writes ``result.json``, the histogram CSV, the coloured
    PLYs and the PR plot to ``out_dir``.

    Args:
        recon_path: the reconstruction (mesh or points) in the frame of ``traj_path``.
        traj_path: the trajectory the reconstruction is expressed in; by default the scene's own
            ``<Scene>_COLMAP_SfM.log`` (2DGS / PGSR train on those poses).
        tau: the threshold; default the official per-scene value (required for other scenes).
    """
    paths = gt_paths(gt_dir, scene)
    for key, p in paths.items():
        if not os.path.isfile(p):
            raise DatasetError(f"{p}: Tanks-and-Temples GT file ({key}) for {scene} not found")
    if tau is None:
        if scene not in TNT_TAU:
            raise DatasetError(f"{scene}: no official tau (known: {', '.join(TNT_TAU)}); pass tau")
        tau = TNT_TAU[scene]
    try:
        gt_trans = np.loadtxt(paths["trans"]).reshape(4, 4)
    except ValueError as e:
        raise DatasetError(f"{paths['trans']}: not a 4x4 matrix ({e})") from e
    traj_ref = read_trajectory(paths["log"])
    traj_est = read_trajectory(traj_path or paths["log"])
    vol = read_crop_volume(paths["crop"])
    gt = o3d.io.read_point_cloud(paths["ply"])
    if len(gt.points) == 0:
        raise DatasetError(f"{paths['ply']}: GT point cloud is empty or unreadable")
    recon = mesh_to_points(recon_path, points)

    coarse = trajectory_alignment(traj_est, traj_ref, gt_trans, seed)
    passes = refine_alignment(recon, gt, vol, coarse, tau)
    r = evaluate_histogram(recon, gt, passes[-1], vol, tau, out_dir, scene)
    out = {
        "scene": scene,
        "tau": tau,
        "precision": r["precision"],
        "recall": r["recall"],
        "fscore": r["fscore"],
        "n_recon": r["n_recon"],
        "n_gt": r["n_gt"],
        "points": points,
        "plot": r.get("plot"),
        "transform_coarse": coarse.tolist(),
        "transform_final": passes[-1].tolist(),
        "protocol": "TnT official training-set (trajectory RANSAC + 3x ICP, crop, voxel tau/2)",
    }
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "result.json"), "w") as f:
        json.dump(out, f, indent=2)
    return out
