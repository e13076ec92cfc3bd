"""DTU as preprocessed for 2DGS / IDR / NeuS: ``images/`` (or ``image/``), ``mask/``,
``cameras.npz`` and, for 2DGS, a COLMAP ``sparse/`` model in the normalised frame.

Cameras come from the COLMAP model when there is one (what 2DGS-family training uses), else from
``cameras.npz`` (``P_i = world_mat_i @ scale_mat_i`` split into K and a pose). ``scale_mat``
(normalised unit-sphere frame -> DTU millimetres) is exposed as ``scene.gt["scale_mat"]`` for the
evaluator. Masks are matched to images by name, then by stem, then by the number in the stem
(DTU ships ``images/000000.png`` with ``mask/000.png``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import scipy.linalg

from ..errors import DatasetError
from .colmap import has_model, load_colmap
from .common import (
    View,
    background_color,
    build_scene,
    check_downscale,
    check_pose,
    llff_split,
    random_points,
    read_points_ply,
    rescale_K,
    synthetic_gt,
    target_size,
)
from .images import IMAGE_EXTS, image_size
from .scene import Scene, ViewSource


def read_cameras_npz(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """index -> (world_mat (4, 4), scale_mat (4, 4)) from an IDR ``cameras.npz``."""
    try:
        data = np.load(path)
        keys = list(data.keys())
    except Exception as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from None
    out = {}
    for k in keys:
        m = re.fullmatch(r"world_mat_(\d+)", k)
        if not m:
            continue
        i = int(m.group(1))
        W = np.asarray(data[k], np.float64)
        S = (
            np.asarray(data[f"scale_mat_{i}"], np.float64)
            if f"scale_mat_{i}" in keys
            else np.eye(4)
        )
        if W.shape == (3, 4):
            W = np.vstack([W, [0, 0, 0, 1]])
        if W.shape != (4, 4) or S.shape != (4, 4):
            raise DatasetError(f"{path}: {k} / scale_mat_{i} must be 4x4")
        if not (np.all(np.isfinite(W)) and np.all(np.isfinite(S))):
            raise DatasetError(f"{path}: {k} or scale_mat_{i} contains NaN or inf")
        out[i] = (W, S)
    if not out:
        raise DatasetError(f"{path}: no world_mat_<i> entries")
    return out


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, 4) projection -> (K (3, 3) with K[2, 2] = 1 and positive focals, world-to-camera 4x4)."""
    M = P[:3, :3]
    if np.linalg.det(M) < 0:  # P is defined up to scale; pick the sign giving a proper rotation
        P = -P
        M = -M
    K, R = scipy.linalg.rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:3, 3])
    K = K / K[2, 2]
    V = np.eye(4)
    V[:3, :3], V[:3, 3] = R, t
    return K, V


def _mask_lookup(mask_dir: Path):
    if not mask_dir.is_dir():
        return None
    files = [p for p in mask_dir.iterdir() if p.suffix in IMAGE_EXTS]
    by_name = {p.name: p for p in files}
    by_stem = {p.stem: p for p in files}
    by_num = {int(p.stem): p for p in files if p.stem.isdigit()}

    def find(name: str) -> Path:
        stem = Path(name).stem
        hit = by_name.get(Path(name).name) or by_stem.get(stem)
        if hit is None and stem.isdigit():
            hit = by_num.get(int(stem))
        if hit is None:
            raise DatasetError(f"{mask_dir}: no mask for image {name}")
        return hit

    return find


def load_dtu(root: Path, downscale=1, eval_split=False, white_background=None, **kw) -> Scene:
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: scene folder not found")
    images = kw.pop("images", "images" if (root / "images").is_dir() else "image")
    npz_path = root / "cameras.npz"
    mats = read_cameras_npz(npz_path) if npz_path.is_file() else None
    mask_for = _mask_lookup(root / "mask")
    extra = synthetic_gt(root)
    gt = extra.pop("gt", {})
    gt["cameras_npz"] = npz_path if mats else None
    if mats is not None and "scale_mat" not in gt:
        gt["scale_mat"] = mats[min(mats)][1]
    if mask_for is not None:
        gt["mask_dir"] = root / "mask"
    scan = re.fullmatch(r"scan(\d+)", root.name)
    if scan:
        gt["dtu_scan"] = int(scan.group(1))
    extra.setdefault("center", np.zeros(3))  # the normalised frame centres the object ...
    extra.setdefault("radius", 1.0)  # ... in the unit sphere
    if any(has_model(d) for d in (root / "sparse" / "0", root / "sparse")):
        scene = load_colmap(
            root,
            downscale,
            eval_split,
            white_background,
            images=images,
            fmt="dtu",
            mask_for=mask_for,
            **{**extra, **kw},
        )
        scene.gt.update(gt)
        return scene
    if mats is None:
        raise DatasetError(f"{root}: DTU folder needs a COLMAP sparse/ model or cameras.npz")
    return _from_npz(
        root,
        root / images,
        mats,
        mask_for,
        downscale,
        eval_split,
        white_background,
        gt,
        {**extra, **kw},
    )


def _from_npz(root, image_dir, mats, mask_for, downscale, eval_split, white_background, gt, extra):
    if not image_dir.is_dir():
        raise DatasetError(f"{image_dir}: image folder not found")
    files = sorted(p for p in image_dir.iterdir() if p.suffix in IMAGE_EXTS)
    if not files:
        raise DatasetError(f"{image_dir}: no images")
    if len(files) != len(mats):
        raise DatasetError(
            f"{root / 'cameras.npz'}: {len(mats)} cameras but {len(files)} images in {image_dir}"
        )
    r = check_downscale(downscale)
    # cameras.npz holds one calibration, made at one image size: images of another size would be
    # read with intrinsics that are not theirs
    sizes = {p.name: image_size(p) for p in files}
    first = files[0].name
    odd = [n for n, s in sizes.items() if s != sizes[first]]
    if odd:
        raise DatasetError(
            f"{image_dir}: the images differ in size ({first} is {sizes[first][0]}x"
            f"{sizes[first][1]}, {odd[0]} is {sizes[odd[0]][0]}x{sizes[odd[0]][1]}; {len(odd)} "
            f"differ), but {root / 'cameras.npz'} calibrates one size; resize them all to one "
            f"size first"
        )
    views = []
    for i, p in enumerate(files):
        W, S = mats[i] if i in mats else (None, None)
        if W is None:
            raise DatasetError(f"{root / 'cameras.npz'}: no world_mat_{i} for image {p.name}")
        K, V = decompose_projection((W @ S)[:3, :4])
        V = check_pose(V, p.name, root / "cameras.npz")
        w0, h0 = sizes[p.name]
        w, h = target_size(w0, h0, r)
        views.append(
            View(
                p.name,
                rescale_K(K, w0, h0, w, h),
                V,
                w,
                h,
                ViewSource(p, mask_path=mask_for(p.name) if mask_for else None),
            )
        )
    if (root / "points3d.ply").is_file():
        xyz, rgb = read_points_ply(root / "points3d.ply")
    else:  # random init inside the unit sphere's cube, where the object is
        xyz, rgb = random_points(100_000, -1.0, 1.0)
    return build_scene(
        "dtu",
        root,
        views,
        llff_split(len(views), eval_split),
        xyz,
        rgb,
        background_color(white_background, False),
        gt=gt,
        **extra,
    )
