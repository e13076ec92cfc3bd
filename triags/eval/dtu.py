"""The DTU Chamfer protocol as the 3DGS surface papers run it (2DGS / PGSR culling + DTUeval-python).

Stage A (``cull_mesh``): project every vertex of the normalised-frame mesh into every view, carve
away vertices that any view sees outside its mask dilated by a 24 px disk, keep faces whose three
vertices survive, then map to DTU world millimetres with ``scale_mat``. The PGSR convention skips
the carving (``cull=False``) and only applies ``scale_mat``; outputs say which one ran.

Stage B (``evaluate_points``): regular barycentric lattice sampling at 0.2 mm plus the vertices,
shuffle, greedy 0.2 mm radius thinning, the ObsMask / bounding-box / ground-plane rules, accuracy
and completeness as means of nearest distances below 20 mm, overall = their mean.

All constants are those of the DTU protocol's ``eval.py`` (as 2DGS and PGSR ship it) and
2DGS's ``evaluate_single_scene.py`` (the culling). Files read:

* scene folder: ``cameras.npz`` (``world_mat_i``, ``scale_mat_i``), ``mask/*.png``,
  ``image/`` or ``images/`` (only counted: all views are used for culling);
* GT folder: ``Points/stl/stl{scan:03d}_total.ply``, ``ObsMask/ObsMask{scan}_10.mat``
  (``ObsMask``, ``BB``, ``Res``), ``ObsMask/Plane{scan}.mat`` (``P``).
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import open3d as o3d
import scipy.io
import scipy.linalg
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from ..errors import DatasetError
from .geometry import read_geometry, read_points

__all__ = [
    "DTU_SCANS",
    "DTU_DEFAULTS",
    "gt_paths",
    "decompose_projection",
    "load_cameras_npz",
    "load_masks",
    "dilate_mask",
    "cull_mesh",
    "to_world",
    "sample_lattice",
    "radius_reduce",
    "load_obs_mask",
    "load_plane",
    "evaluate_points",
    "evaluate_scan",
]

DTU_SCANS = (24, 37, 40, 55, 63, 65, 69, 83, 97, 105, 106, 110, 114, 118, 122)
DTU_DEFAULTS = {
    "downsample_density": 0.2,  # mm: lattice step and thinning radius
    "patch_size": 60.0,  # mm: BB margin (lower side; the upper side is 2x, as in eval.py)
    "max_dist": 20.0,  # mm: distances at or above are outliers, excluded from the means
    "visualize_threshold": 10.0,  # mm: the red end of the colour ramp
    "dilation_radius": 24,  # px: disk dilation of the masks before culling (UNISURF)
}


def gt_paths(gt_dir: str, scan: int) -> dict:
    """The three official GT files of ``scan`` under the ``Offical_DTU_Dataset`` folder."""
    return {
        "stl": os.path.join(gt_dir, "Points", "stl", f"stl{scan:03d}_total.ply"),
        "obs_mask": os.path.join(gt_dir, "ObsMask", f"ObsMask{scan}_10.mat"),
        "plane": os.path.join(gt_dir, "ObsMask", f"Plane{scan}.mat"),
    }


# -- cameras and masks --------------------------------------------------------------------------
def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 (or 4x4) projection ``P ~ K [R | t]`` into ``K`` (3, 3) with K[2,2] = 1 and
    positive focal lengths, and the world-to-camera ``viewmat`` (4, 4).

    The same split OpenCV's ``decomposeProjectionMatrix`` gives 2DGS, done by an RQ decomposition
    with the signs fixed so that the rotation is proper.
    """
    P = np.asarray(P, np.float64)[:3, :4]
    M = P[:, :3]
    if np.linalg.det(M) < 0:  # P is defined up to scale; pick the sign with a proper rotation
        P = -P
        M = P[:, :3]
    K, R = scipy.linalg.rq(M)
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = t
    return K, V


def load_cameras_npz(path: str, n_views: int | None = None):
    """Read an IDR ``cameras.npz``.

    Returns:
        Ks: (n, 3, 3) intrinsics, viewmats: (n, 4, 4) world-to-camera poses, both in the
        normalised frame (``P_i = world_mat_i @ scale_mat_i``), and scale_mat: (4, 4) of view 0.
    """
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: cameras.npz not found")
    try:
        data = np.load(path)
    except Exception as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    ids = sorted(
        int(k[len("world_mat_") :])
        for k in data.files
        if k.startswith("world_mat_") and not k.startswith("world_mat_inv")
    )
    if not ids:
        raise DatasetError(f"{path}: no world_mat_<i> entries")
    if n_views is not None:
        if n_views > len(ids):
            raise DatasetError(
                f"{path}: {n_views} views need world_mat_0..{n_views - 1}, "
                f"but only {len(ids)} are present"
            )
        ids = ids[:n_views]
    Ks, Vs = [], []
    for i in ids:
        if f"scale_mat_{i}" not in data.files:
            raise DatasetError(f"{path}: world_mat_{i} has no matching scale_mat_{i}")
        P = data[f"world_mat_{i}"] @ data[f"scale_mat_{i}"]
        K, V = decompose_projection(P)
        Ks.append(K)
        Vs.append(V)
    return np.stack(Ks), np.stack(Vs), np.asarray(data[f"scale_mat_{ids[0]}"], np.float64)


def _list_images(scene_dir: str) -> list[str]:
    for sub in ("image", "images"):
        files = sorted(
            glob.glob(os.path.join(scene_dir, sub, "*.png"))
            + glob.glob(os.path.join(scene_dir, sub, "*.jpg"))
        )
        if files:
            return files
    return []


def load_masks(scene_dir: str, n_views: int) -> list[np.ndarray]:
    """The first ``n_views`` masks of ``scene_dir/mask/*.png`` (sorted), as (H, W) bool arrays:
    channel 0, any non-zero value is foreground (as the cull code reads them)."""
    import imageio.v3 as iio

    files = sorted(glob.glob(os.path.join(scene_dir, "mask", "*.png")))
    if len(files) < n_views:
        raise DatasetError(
            f"{scene_dir}/mask: {len(files)} mask PNGs for {n_views} views; "
            "mask culling needs one mask per view (or run without culling)"
        )
    out = []
    for f in files[:n_views]:
        a = iio.imread(f)
        out.append((a[..., 0] if a.ndim == 3 else a) > 0)
    return out


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a disk of ``radius`` px (the set ``x^2 + y^2 <= r^2``, like
    ``skimage.morphology.disk``), computed exactly through the Euclidean distance transform."""
    if radius <= 0 or not mask.any():
        return mask.copy()
    d = distance_transform_edt(~mask)
    return d * d <= radius * radius + 1e-9


def cull_mesh(vertices, faces, Ks, viewmats, masks, dilation_radius: int = 24):
    """Visual-hull carving of a normalised-frame mesh (``evaluate_single_scene.py::cull_scan``).

    A vertex is kept iff, in every view, it projects outside the image or onto the dilated mask
    (nearest sampling, ``align_corners=True`` indexing); a face is kept iff its three vertices are.

    Args:
        vertices: (N, 3), faces: (F, 3); Ks: (n, 3, 3); viewmats: (n, 4, 4); masks: n (H, W) bool.
    Returns:
        (vertices (N', 3), faces (F', 3), keep (N,) bool).
    """
    V = np.asarray(vertices, np.float64)
    keep = np.ones(len(V), bool)
    Vh = np.concatenate([V, np.ones((len(V), 1))], axis=1)
    for K, W2C, m in zip(Ks, viewmats, masks):
        H, W = m.shape
        dm = dilate_mask(m, dilation_radius)
        p = (K @ (W2C @ Vh.T)[:3]).T
        u = p[:, 0] / (p[:, 2] + 1e-6)
        v = p[:, 1] / (p[:, 2] + 1e-6)
        gx = 2 * (u / (W - 1)) - 1
        gy = 2 * (v / (H - 1)) - 1
        inside = (gx > -1) & (gx < 1) & (gy > -1) & (gy < 1)
        # nearest sample with align_corners=True: index = round(u); zeros padding elsewhere
        iu = np.rint(u)
        iv = np.rint(v)
        ok = (
            (iu >= 0)
            & (iu <= W - 1)
            & (iv >= 0)
            & (iv <= H - 1)
            & np.isfinite(iu)
            & np.isfinite(iv)
        )
        val = np.zeros(len(V))
        val[ok] = dm[iv[ok].astype(np.int64), iu[ok].astype(np.int64)]
        keep &= (val + (~inside)) > 0
    F = np.asarray(faces, np.int64)
    fkeep = keep[F].all(axis=1) if len(F) else np.zeros(0, bool)
    remap = np.cumsum(keep) - 1
    return V[keep], remap[F[fkeep]], keep


def to_world(vertices: np.ndarray, scale_mat: np.ndarray) -> np.ndarray:
    """Normalised frame -> DTU world mm: ``v * scale_mat[0, 0] + scale_mat[:3, 3]``."""
    return np.asarray(vertices, np.float64) * scale_mat[0, 0] + scale_mat[:3, 3]


# -- eval.py --------------------------------------------------------------------------------------
def sample_lattice(vertices, faces, density: float = 0.2, chunk: int = 4_000_000) -> np.ndarray:
    """DTUeval-python's dense mesh sampling: a regular barycentric lattice per triangle plus all
    vertices.

    For a triangle (a, b, c): e1 = b - a, e2 = c - a, step = density * sqrt(|e1||e2| / |e1 x e2|),
    n_k = floor(|e_k| / step); candidates ((i + .5) / n1, (j + .5) / n2), i <= n1, j <= n2, kept
    when the sum is < 1. Zero-area triangles are dropped. Returns (M, 3).
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    if len(F) == 0:
        return V.copy()
    a = V[F[:, 0]]
    e1 = V[F[:, 1]] - a
    e2 = V[F[:, 2]] - a
    l1 = np.linalg.norm(e1, axis=1)
    l2 = np.linalg.norm(e2, axis=1)
    a2 = np.linalg.norm(np.cross(e1, e2), axis=1)
    nz = a2 > 0
    a, e1, e2, l1, l2, a2 = a[nz], e1[nz], e2[nz], l1[nz], l2[nz], a2[nz]
    thr = density * np.sqrt(l1 * l2 / a2)
    n1 = np.floor(l1 / thr)
    n2 = np.floor(l2 / thr)
    counts = ((n1 + 1) * (n2 + 1)).astype(np.int64)
    out = []
    start = 0
    csum = np.cumsum(counts)
    while start < len(counts):
        # a chunk of triangles holding about `chunk` candidates (at least one triangle)
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + chunk, side="right")), start + 1)
        sl = slice(start, stop)
        cnt = counts[sl]
        tri = np.repeat(np.arange(stop - start), cnt)
        local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w2 = (n2[sl] + 1).astype(np.int64)[tri]
        i, j = local // w2, local % w2
        alpha = (i + 0.5) / np.maximum(n1[sl][tri], 1e-7)
        beta = (j + 0.5) / np.maximum(n2[sl][tri], 1e-7)
        ok = alpha + beta < 1
        tri, alpha, beta = tri[ok], alpha[ok], beta[ok]
        out.append(a[sl][tri] + alpha[:, None] * e1[sl][tri] + beta[:, None] * e2[sl][tri])
        start = stop
    out.append(V)
    return np.concatenate(out, axis=0)


def radius_reduce(points: np.ndarray, radius: float = 0.2, seed: int | None = 0) -> np.ndarray:
    """Shuffle, then greedy radius thinning: walking the shuffled points, each still-alive point is
    kept and kills every neighbour within ``radius``. No two survivors are within ``radius``.

    Computed in parallel rounds that give exactly the sequential walk's result (a point is kept in
    a round when no undecided neighbour comes earlier in the walk). ``seed=None`` is unseeded, as
    in eval.py; the default seeds it so scores are reproducible (runs differ by ~0.01 %).
    Returns the survivors (M, 3) in walk order.
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, np.float64)[rng.permutation(len(points))]
    n = len(pts)
    if n == 0:
        return pts
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    del pairs
    state = np.zeros(n, np.int8)  # 0 undecided, 1 kept, 2 removed; index = walk position
    while True:
        und = state == 0
        if not und.any():
            break
        act = und[a] & und[b]
        a, b = a[act], b[act]
        blocked = np.zeros(n, bool)
        blocked[a[b < a]] = True  # an undecided neighbour comes earlier in the walk
        sel = und & ~blocked
        state[sel] = 1
        state[b[sel[a]]] = 2
    return pts[state == 1]


def load_obs_mask(path: str):
    """``(ObsMask (X, Y, Z) bool, BB (2, 3) float, Res float)`` from ``ObsMask<scan>_10.mat``."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: DTU ObsMask file not found")
    try:
        m = scipy.io.loadmat(path)
        obs, bb, res = m["ObsMask"], m["BB"], m["Res"]
    except KeyError as e:
        raise DatasetError(f"{path}: missing variable {e} (needs ObsMask, BB, Res)") from e
    except Exception as e:
        raise DatasetError(f"{path}: not a MATLAB v5 .mat file scipy can read ({e})") from e
    bb = np.asarray(bb, np.float32).reshape(2, 3)  # eval.py casts BB to float32
    return np.asarray(obs).astype(bool), bb, float(np.asarray(res).ravel()[0])


def load_plane(path: str) -> np.ndarray:
    """The ground plane ``P`` (4,) from ``Plane<scan>.mat``; a point is above it when P.[x, 1] > 0."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: DTU Plane file not found")
    try:
        P = scipy.io.loadmat(path)["P"]
    except KeyError as e:
        raise DatasetError(f"{path}: missing variable 'P'") from e
    except Exception as e:
        raise DatasetError(f"{path}: not a MATLAB v5 .mat file scipy can read ({e})") from e
    P = np.asarray(P, np.float64).ravel()
    if P.size != 4:
        raise DatasetError(f"{path}: P must have 4 entries, has {P.size}")
    return P


def evaluate_points(
    data: np.ndarray,
    stl: np.ndarray,
    obs_mask: np.ndarray,
    bb: np.ndarray,
    res: float,
    plane: np.ndarray,
    *,
    patch: float = 60.0,
    max_dist: float = 20.0,
) -> dict:
    """eval.py steps 4-7 on already thinned points ``data`` (N, 3) mm against ``stl`` (M, 3) mm.

    Returns dict with ``mean_d2s`` (accuracy), ``mean_s2d`` (completeness), ``overall`` and the
    arrays needed for the visualisations: ``d2s``/``d2s_index`` (distances of the obs-masked points
    and their indices into ``data``), ``s2d``/``s2d_index`` (above-plane STL points).
    """
    data = np.asarray(data, np.float64)
    inbound = np.all((data >= bb[:1] - patch) & (data < bb[1:] + 2 * patch), axis=1)
    idx_in = np.flatnonzero(inbound)
    data_in = data[idx_in]
    grid = np.around((data_in - bb[:1]) / res).astype(np.int64)
    grid_ok = np.all((grid >= 0) & (grid < np.array(obs_mask.shape)[None]), axis=1)
    g = grid[grid_ok]
    in_obs = obs_mask[g[:, 0], g[:, 1], g[:, 2]]
    idx_obs = idx_in[grid_ok][in_obs]
    data_in_obs = data[idx_obs]

    stl = np.asarray(stl, np.float64)
    above = (np.concatenate([stl, np.ones((len(stl), 1))], axis=1) @ plane) > 0
    idx_above = np.flatnonzero(above)

    # Distances >= max_dist only count as outliers, so the searches stop there (inf beyond): the
    # means are unchanged, and cKDTree no longer crawls a surface-like cloud from far away
    # (minutes for STL points of a part the reconstruction lacks).
    q = {"k": 1, "workers": -1, "distance_upper_bound": max_dist}
    d2s = cKDTree(stl).query(data_in_obs, **q)[0] if len(data_in_obs) else np.zeros(0)
    if len(data_in):
        s2d = cKDTree(data_in).query(stl[idx_above], **q)[0]
    else:
        s2d = np.full(len(idx_above), np.inf)
    acc_keep = d2s[d2s < max_dist]
    comp_keep = s2d[s2d < max_dist]
    mean_d2s = float(acc_keep.mean()) if len(acc_keep) else float("nan")
    mean_s2d = float(comp_keep.mean()) if len(comp_keep) else float("nan")
    return {
        "mean_d2s": mean_d2s,
        "mean_s2d": mean_s2d,
        "overall": 0.5 * (mean_d2s + mean_s2d),
        "n_data": int(len(data)),
        "n_data_in": int(len(data_in)),
        "n_data_in_obs": int(len(data_in_obs)),
        "n_stl_above": int(len(idx_above)),
        "frac_d2s_outliers": float(np.mean(d2s >= max_dist)) if len(d2s) else 0.0,
        "frac_s2d_outliers": float(np.mean(s2d >= max_dist)) if len(s2d) else 0.0,
        "d2s": d2s,
        "d2s_index": idx_obs,
        "s2d": s2d,
        "s2d_index": idx_above,
    }


def _write_vis(path, points, index, dist, vis_dist, max_dist):
    """Coloured PLY: blue = not evaluated, white->red up to vis_dist, green = outlier."""
    col = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    t = np.clip(np.nan_to_num(dist, posinf=vis_dist), None, vis_dist)[:, None] / vis_dist
    col[index] = np.array([1.0, 0, 0]) * t + np.array([1.0, 1, 1]) * (1 - t)
    col[index[dist >= max_dist]] = [0.0, 1.0, 0.0]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.colors = o3d.utility.Vector3dVector(col)
    o3d.io.write_point_cloud(path, pcd)


def evaluate_scan(
    mesh_path: str,
    scan: int,
    scene_dir: str,
    gt_dir: str,
    out_dir: str,
    *,
    cull: bool = True,
    dilation_radius: int = 24,
    density: float = 0.2,
    patch: float = 60.0,
    max_dist: float = 20.0,
    visualize_threshold: float = 10.0,
    seed: int | None = 0,
    write_vis: bool = True,
) -> dict:
    """The whole DTU protocol for one scan: cull (or not), to mm, sample, thin, score.

    Args:
        mesh_path: the reconstructed mesh in the normalised frame of ``scene_dir/cameras.npz``.
        scan: DTU scan id (names the GT files).
        scene_dir: the IDR-style scan folder (``cameras.npz``, ``mask/``, ``image(s)/``).
        gt_dir: the ``Offical_DTU_Dataset`` folder.
        out_dir: receives ``culled_mesh.ply``, ``results.json`` and the two ``vis_*.ply``.
        cull: True = 2DGS mask carving (default); False = the PGSR convention (scale_mat only).
    Returns:
        the results dict (also written to ``out_dir/results.json``), in mm.
    """
    paths = gt_paths(gt_dir, scan)
    for key in ("stl", "obs_mask", "plane"):
        if not os.path.isfile(paths[key]):
            raise DatasetError(f"{paths[key]}: DTU ground-truth file for scan {scan} not found")
    V, F = read_geometry(mesh_path)
    if F is None:
        raise DatasetError(f"{mesh_path}: the DTU mesh protocol needs a triangle mesh, got points")
    cam_path = os.path.join(scene_dir, "cameras.npz")
    if cull:
        images = _list_images(scene_dir)
        n = len(images) if images else len(glob.glob(os.path.join(scene_dir, "mask", "*.png")))
        Ks, Vs, scale_mat = load_cameras_npz(cam_path, n)
        masks = load_masks(scene_dir, len(Ks))
        V, F, _ = cull_mesh(V, F, Ks, Vs, masks, dilation_radius)
        culling = f"mask carving (2DGS): {len(Ks)} views, disk({dilation_radius}) dilation"
    else:
        _, _, scale_mat = load_cameras_npz(cam_path, 1)
        culling = "none (PGSR convention: scale_mat only)"
    V = to_world(V, scale_mat)
    os.makedirs(out_dir, exist_ok=True)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    o3d.io.write_triangle_mesh(os.path.join(out_dir, "culled_mesh.ply"), mesh)

    dense = sample_lattice(V, F, density)
    data = radius_reduce(dense, density, seed)
    obs, bb, res = load_obs_mask(paths["obs_mask"])
    plane = load_plane(paths["plane"])
    stl = read_points(paths["stl"])
    r = evaluate_points(data, stl, obs, bb, res, plane, patch=patch, max_dist=max_dist)
    if write_vis:
        _write_vis(
            os.path.join(out_dir, f"vis_{scan:03d}_d2s.ply"),
            data,
            r["d2s_index"],
            r["d2s"],
            visualize_threshold,
            max_dist,
        )
        _write_vis(
            os.path.join(out_dir, f"vis_{scan:03d}_s2d.ply"),
            stl,
            r["s2d_index"],
            r["s2d"],
            visualize_threshold,
            max_dist,
        )
    out = {k: v for k, v in r.items() if not isinstance(v, np.ndarray)}
    out.update(
        {
            "scan": int(scan),
            "units": "mm (DTU world frame, via scale_mat)",
            "culling": culling,
            "n_vertices_after_cull": int(len(V)),
            "n_faces_after_cull": int(len(F)),
            "n_dense_samples": int(len(dense)),
            "params": {
                "downsample_density": density,
                "patch_size": patch,
                "max_dist": max_dist,
                "visualize_threshold": visualize_threshold,
                "seed": seed,
            },
        }
    )
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(out, f, indent=2)
    return out
