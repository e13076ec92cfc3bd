"""nerfstudio ``transforms.json`` (what nerfstudio's ns-process-data, Polycam and Record3D export).

Intrinsics ``fl_x fl_y cx cy w h`` and distortion ``k1..k4 p1 p2`` live at the top level or per
frame (per-frame wins). ``camera_model`` OPENCV (or none) with zero distortion is used as a
pinhole; non-zero distortion is undistorted like COLMAP's OPENCV / FULL_OPENCV through pycolmap;
fisheye and equirectangular models are "not supported" errors. ``transform_matrix`` is
camera-to-world in OpenGL axes, as in Blender files. Optional ``mask_path`` per frame and
``ply_file_path`` (initial points). Split: every 8th view with ``eval_split``. ``downscale`` r
reads nerfstudio's ``images_r/`` copies when they exist.

Captures as published do not always match their files: instant-ngp's fox writes intrinsics for
1080x1920 next to 540x960 images. Intrinsics written for another size with the same aspect ratio
(one uniform scale maps their ``w h`` to the file's size within half a pixel) are rescaled to the
file (focal lengths and principal point, per axis; distortion coefficients act on normalised
coordinates and stay), before the undistortion is built; any other size is an error naming the
file. Frames whose image is missing are an error unless ``skip_missing=True``, which trains on the
present ones and logs how many were skipped.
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


def _same_aspect(fw: int, fh: int, w: int, h: int) -> bool:
    """Whether one uniform scale s maps (w, h) to within half a pixel of (fw, fh) on both axes
    (a resize of a w x h image by s, each side rounded)."""
    lo = max((fw - 0.5) / w, (fh - 0.5) / h)
    hi = min((fw + 0.5) / w, (fh + 0.5) / h)
    return lo <= hi * (1 + 1e-12)


def _fit_to_file(cam, img: Path, size, scale: float, full: Path, path: Path):
    """The frame's pycolmap camera at the size of its image file ``img``.

    ``size`` is the file's (width, height). ``scale`` 1: ``img`` is the frame's own file; a size
    other than the intrinsics' ``w h`` is rescaled to when the aspect ratio agrees (within half a
    pixel), else DatasetError. ``scale`` r > 1: ``img`` is an ``images_r/`` copy, expected within
    1 px of the intrinsics' size / r, or of the size of ``full`` (the ``images/`` file) / r when
    the intrinsics were written for another size than that file.
    """
    fw, fh = size
    w, h = cam.width, cam.height

    def check_aspect(f: Path, iw: int, ih: int):
        if not _same_aspect(iw, ih, w, h):
            raise DatasetError(
                f"{f}: image is {iw}x{ih} but {path.name} has intrinsics written for {w}x{h}, "
                f"a different aspect ratio ({iw / ih:.4f} vs {w / h:.4f}); they cannot be "
                f"rescaled to this image (wrong file, or a crop)"
            )

    if scale == 1:
        if (fw, fh) != (w, h):
            check_aspect(img, fw, fh)
    else:
        bw, bh = w, h
        near = lambda a, b: abs(fw - a / scale) <= 1 and abs(fh - b / scale) <= 1  # noqa: E731
        if not near(bw, bh) and full.is_file():
            bw, bh = image_size(full)
            if (bw, bh) != (w, h):
                check_aspect(full, bw, bh)
        if not near(bw, bh):
            raise DatasetError(
                f"{img}: image is {fw}x{fh} but {path.name} says "
                f"{round(bw / scale)}x{round(bh / scale)} ({bw}x{bh} / {scale:g})"
            )
    if (fw, fh) == (w, h):
        return cam
    from .colmap import _rescaled

    return _rescaled(cam, fw, fh)


def load_nerfstudio(
    root: Path,
    downscale=1,
    eval_split=False,
    white_background=None,
    skip_missing: bool = False,
    **kw,
) -> Scene:
    """A nerfstudio / instant-ngp scene folder (``transforms.json``).

    ``skip_missing``: frames whose image file does not exist are skipped with a warning (how
    many of how many) instead of being an error; none present is still an error.
    """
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
        # the camera at the file's size: the undistortion is built from it (und_cache is keyed
        # by camera id and size), and K, w0, h0 are those of the file's undistorted pixels
        cam = _fit_to_file(cam, img, image_size(img), scale, root / fp, path)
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
        if not skip_missing:
            raise DatasetError(
                f"{path}: {len(missing)} of {len(frames)} images are missing: {shown} "
                f"(skip_missing=True, or --skip-missing, trains on the others)"
            )
        if not views:
            raise DatasetError(
                f"{path}: all {len(frames)} images are missing ({shown}); nothing to train on"
            )
        log.warning(
            "%s: skipped %d of %d frames whose images are missing (%s); training on the other %d",
            path,
            len(missing),
            len(frames),
            shown,
            len(views),
        )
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
