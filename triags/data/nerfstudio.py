"""nerfstudio ``transforms.json`` (what nerfstudio's ns-process-data, Polycam and Record3D export).

Intrinsics ``fl_x fl_y cx cy w h`` and distortion ``k1..k4 p1 p2`` live at the top level or per
frame (per-frame wins). ``camera_model`` OPENCV (or none) with zero distortion is used as a
pinhole; non-zero distortion is undistorted like COLMAP's OPENCV / FULL_OPENCV through pycolmap;
fisheye and equirectangular models are "not supported" errors. ``transform_matrix`` is
camera-to-world in OpenGL axes, as in Blender files. Optional ``mask_path`` per frame and
``ply_file_path`` (initial points). Split: every 8th view with ``eval_split``. ``downscale`` r
reads nerfstudio's ``images_r/`` copies when they exist.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .blender import c2w_opengl_to_viewmat, read_json
from .colmap import colmap_intrinsics, fallback_points
from .common import (
    View,
    background_color,
    build_scene,
    check_downscale,
    llff_split,
    read_points_ply,
    rescale_K,
    synthetic_gt,
    target_size,
)
from .images import image_size
from .scene import Scene, ViewSource

_DIST = ("k1", "k2", "k3", "k4", "p1", "p2")

log = logging.getLogger("triags.data")


def _pycolmap_camera(cid: int, intr: dict, where):
    import pycolmap

    model = str(intr.get("camera_model", "OPENCV")).upper()
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise DatasetError(
            f"{where}: camera_model {model} is not supported (fisheye and "
            f"equirectangular captures need undistorting first; supported: OPENCV, "
            f"PINHOLE)"
        )
    try:
        fx, fy = float(intr["fl_x"]), float(intr.get("fl_y", intr["fl_x"]))
        w, h = int(intr["w"]), int(intr["h"])
    except KeyError as e:
        raise DatasetError(f"{where}: missing intrinsic {e.args[0]!r} (need fl_x, w, h)") from None
    cx, cy = float(intr.get("cx", w / 2)), float(intr.get("cy", h / 2))
    d = {k: float(intr.get(k, 0.0)) for k in _DIST}
    if not np.all(np.isfinite([fx, fy, cx, cy, *d.values()])):
        raise DatasetError(f"{where}: non-finite intrinsics")
    if all(v == 0 for v in d.values()):
        return pycolmap.Camera(
            model="PINHOLE", width=w, height=h, params=[fx, fy, cx, cy], camera_id=cid
        )
    if d["k3"] == 0 and d["k4"] == 0:
        return pycolmap.Camera(
            model="OPENCV",
            width=w,
            height=h,
            camera_id=cid,
            params=[fx, fy, cx, cy, d["k1"], d["k2"], d["p1"], d["p2"]],
        )
    return pycolmap.Camera(
        model="FULL_OPENCV",
        width=w,
        height=h,
        camera_id=cid,
        params=[fx, fy, cx, cy, d["k1"], d["k2"], d["p1"], d["p2"], d["k3"], d["k4"], 0.0, 0.0],
    )


def load_nerfstudio(
    root: Path, downscale=1, eval_split=False, white_background=None, **kw
) -> Scene:
    root = Path(root)
    path = root / "transforms.json"
    meta = read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DatasetError(f"{path}: no frames")
    r = check_downscale(downscale)
    keys = ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h") + _DIST
    glob_intr = {k: meta[k] for k in keys if k in meta}
    cams: dict = {}
    und_cache: dict = {}
    views, missing, outside = [], [], []
    inside = root.resolve()
    for fr in sorted(frames, key=lambda f: str(f.get("file_path", ""))):
        fp = fr.get("file_path")
        if not isinstance(fp, str) or "transform_matrix" not in fr:
            raise DatasetError(f"{path}: a frame lacks file_path or transform_matrix")
        img = root / fp
        if not img.resolve().is_relative_to(inside):
            outside.append(fp)
        scale = 1.0
        if (
            r in (2, 4, 8)
            and Path(fp).parts[0] == "images"
            and (root / f"images_{int(r)}").is_dir()
        ):
            img, scale = root / f"images_{int(r)}" / Path(*Path(fp).parts[1:]), r
        if not img.is_file():
            missing.append(fp)
            continue
        intr = {**glob_intr, **{k: fr[k] for k in keys if k in fr}}
        key = tuple(sorted((k, str(v)) for k, v in intr.items()))
        if key not in cams:
            cams[key] = _pycolmap_camera(len(cams) + 1, intr, path)
        cam = cams[key]
        fw, fh = image_size(img)
        ew, eh = cam.width / scale, cam.height / scale
        if abs(fw - ew) > (0 if scale == 1 else 1) or abs(fh - eh) > (0 if scale == 1 else 1):
            raise DatasetError(
                f"{img}: image is {fw}x{fh} but {path.name} says {round(ew)}x{round(eh)}"
            )
        if (fw, fh) != (cam.width, cam.height):
            from .colmap import _rescaled

            cam = _rescaled(cam, fw, fh)
        K, w0, h0, und = colmap_intrinsics(cam, path, und_cache)
        w, h = target_size(w0 * scale, h0 * scale, r)
        V = c2w_opengl_to_viewmat(fr["transform_matrix"], fp, path)
        mask = root / fr["mask_path"] if isinstance(fr.get("mask_path"), str) else None
        if mask is not None and not mask.is_file():
            raise DatasetError(f"{path}: mask {fr['mask_path']} of frame {fp} not found")
        views.append(
            View(
                fp,
                rescale_K(K, w0, h0, w, h),
                V,
                w,
                h,
                ViewSource(img, mask_path=mask, alpha_mask=mask is None, undistort=und),
            )
        )
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(f"{path}: {len(missing)} of {len(frames)} images are missing: {shown}")
    if outside:
        log.warning(
            "%s: %d frame(s) name images outside the scene folder %s (e.g. %s); they "
            "are read from there",
            path,
            len(outside),
            root,
            outside[0],
        )
    ply = meta.get("ply_file_path")
    if isinstance(ply, str) and (root / ply).is_file():
        xyz, rgb = read_points_ply(root / ply)
    else:
        xyz, rgb = fallback_points(views)
    extra = {**synthetic_gt(root), **kw}
    return build_scene(
        "nerfstudio",
        root,
        views,
        llff_split(len(views), eval_split),
        xyz,
        rgb,
        background_color(white_background, False),
        **extra,
    )
