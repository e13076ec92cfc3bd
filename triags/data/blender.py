"""NeRF-Synthetic / Blender scenes: ``transforms_{train,val,test}.json`` and RGBA images.

Conventions (as the 3DGS reader): ``transform_matrix`` is camera-to-world with OpenGL/Blender
axes (y up, looking down -z), turned into OpenCV by negating its y and z columns;
``fx = fy = W / (2 tan(camera_angle_x / 2))``, principal point at the image centre unless the file
gives ``cx``/``cy``; file paths without an extension get ``.png``. RGBA images are composited on
``scene.background`` (white by default, as the benchmark trains) and alpha > 0.5 is the mask.
Split: with ``eval_split`` the JSON train/test lists; without, test views join training (3DGS
behaviour). ``val`` is never used. With no ``points3d.ply``, 100k random points in [-1.3, 1.3]^3.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .common import (
    View,
    background_color,
    build_scene,
    check_downscale,
    check_pose,
    random_points,
    read_points_ply,
    rescale_K,
    synthetic_gt,
    target_size,
)
from .images import image_size
from .scene import Scene, ViewSource

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level")
    return data


def c2w_opengl_to_viewmat(M, name: str, where) -> np.ndarray:
    """World-to-camera (OpenCV axes) from an OpenGL camera-to-world 4x4 (or 3x4)."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape == (3, 4):
        M = np.vstack([M, [0, 0, 0, 1]])
    if M.shape != (4, 4):
        raise DatasetError(f"{where}: frame {name!r} transform_matrix must be 4x4, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{where}: view {name!r} has a non-finite pose (NaN or inf)")
    c2w = M @ OPENGL_TO_OPENCV
    try:
        V = np.linalg.inv(c2w)
    except np.linalg.LinAlgError:
        raise DatasetError(f"{where}: view {name!r} has a singular transform_matrix") from None
    return check_pose(V, name, where)


def frame_path(root: Path, file_path: str) -> Path:
    p = root / file_path
    if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".exr") and p.is_file():
        return p
    return p.with_name(p.name + ".png") if not p.is_file() else p


def _split_views(root: Path, split: str, r: float, sizes: dict) -> list[View]:
    path = root / f"transforms_{split}.json"
    meta = read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list):
        raise DatasetError(f"{path}: no 'frames' list")
    if not frames:
        return []
    if "camera_angle_x" not in meta and "fl_x" not in meta:
        raise DatasetError(f"{path}: needs camera_angle_x (or fl_x)")
    views, missing = [], []
    for fr in frames:
        fp = fr.get("file_path")
        if not isinstance(fp, str) or "transform_matrix" not in fr:
            raise DatasetError(f"{path}: a frame lacks file_path or transform_matrix")
        img = frame_path(root, fp)
        if not img.is_file():
            missing.append(fp)
            continue
        name = (
            Path(fp.removeprefix("./")).with_suffix("").as_posix()
            if Path(fp).suffix.lower() in (".png", ".jpg", ".jpeg")
            else fp.removeprefix("./")
        )
        w0, h0 = image_size(img)
        if sizes.setdefault("size", (w0, h0)) != (w0, h0):
            raise DatasetError(
                f"{img}: image is {w0}x{h0} but the scene's images are "
                f"{sizes['size'][0]}x{sizes['size'][1]} (mismatched image sizes)"
            )
        fx = (
            float(meta["fl_x"])
            if "fl_x" in meta
            else 0.5 * w0 / np.tan(0.5 * float(meta["camera_angle_x"]))
        )
        fy = float(meta.get("fl_y", fx))
        K = np.array(
            [
                [fx, 0, float(meta.get("cx", w0 / 2))],
                [0, fy, float(meta.get("cy", h0 / 2))],
                [0, 0, 1.0],
            ]
        )
        V = c2w_opengl_to_viewmat(fr["transform_matrix"], name, path)
        w, h = target_size(w0, h0, r)
        views.append(
            View(
                name,
                rescale_K(K, w0, h0, w, h),
                V,
                w,
                h,
                ViewSource(img, alpha_mask=True),
                split=split,
            )
        )
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(f"{path}: {len(missing)} of {len(frames)} images are missing: {shown}")
    return views


def load_blender(root: Path, downscale=1, eval_split=False, white_background=None, **kw) -> Scene:
    root = Path(root)
    if not (root / "transforms_train.json").is_file():
        raise DatasetError(f"{root}: no transforms_train.json (not a Blender/NeRF-Synthetic scene)")
    r = check_downscale(downscale)
    sizes: dict = {}
    train = _split_views(root, "train", r, sizes)
    test = _split_views(root, "test", r, sizes) if (root / "transforms_test.json").is_file() else []
    if not train:
        raise DatasetError(f"{root / 'transforms_train.json'}: no frames")
    views = train + test
    is_test = np.array([v.split == "test" and eval_split for v in views])
    if (root / "points3d.ply").is_file():
        xyz, rgb = read_points_ply(root / "points3d.ply")
    else:
        xyz, rgb = random_points(100_000, -1.3, 1.3, seed=0)
    extra = {"center": np.zeros(3), "radius": 1.5, **synthetic_gt(root), **kw}
    return build_scene(
        "blender", root, views, is_test, xyz, rgb, background_color(white_background, True), **extra
    )
