"""COLMAP sparse models (binary or text, in ``sparse/0/`` or ``sparse/``) read with pycolmap.

Camera models: PINHOLE and SIMPLE_PINHOLE are used as they are (principal point honoured);
SIMPLE_RADIAL, RADIAL, OPENCV and FULL_OPENCV are undistorted to pinhole with pycolmap (the
COLMAP image_undistorter's camera and warp); every other model (the fisheye family, FOV, ...) is a
clear "not supported" error. pycolmap's own errors on broken files are unhelpful
("unordered_map::at"), so on failure the binary files are walked by ``validate_binary`` to name
the file and the record that is broken.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

from ..errors import DatasetError
from .common import (
    View,
    background_color,
    build_scene,
    check_downscale,
    check_pose,
    find_image,
    llff_split,
    missing_error,
    random_points,
    rescale_K,
    synthetic_gt,
    target_size,
)
from .images import Undistorter, image_size
from .scene import Scene, ViewSource

log = logging.getLogger("triags.data")

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
UNDISTORT_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
MODEL_FILES = ("cameras", "images", "points3D")
# COLMAP model id -> number of parameters (the binary cameras.bin needs it to walk records)
_NUM_PARAMS = {
    0: 3,
    1: 4,
    2: 4,
    3: 5,
    4: 8,
    5: 8,
    6: 12,
    7: 5,
    8: 4,
    9: 5,
    10: 12,
    11: 16,
    12: 5,
    13: 8,
    14: 5,
    15: 8,
    16: 6,
    17: 6,
}


def has_model(d: Path) -> bool:
    return d.is_dir() and any((d / f"cameras{ext}").is_file() for ext in (".bin", ".txt"))


def find_model_dir(root: Path) -> Path:
    """The COLMAP model folder of a scene: ``sparse/0/``, then ``sparse/``."""
    root = Path(root)
    for d in (root / "sparse" / "0", root / "sparse"):
        if has_model(d):
            return d
    if (root / "sparse").is_dir():
        raise DatasetError(
            f"{root / 'sparse'}: holds no COLMAP model (expected cameras, images "
            f"and points3D as .bin or .txt, in sparse/0/ or sparse/)"
        )
    raise DatasetError(f"{root}: no COLMAP model (no sparse/0/ or sparse/ folder)")


MASK_DIRS = ("masks", "mask")


def find_mask_file(mask_dir: Path, name: str) -> Path | None:
    """An image's mask in ``mask_dir``, or None: ``<name>`` (the same file name),
    ``<name>.png`` (COLMAP's ``image.jpg.png``) or ``<stem>.png``, below the image's subfolders,
    then by the image's file name alone. The one naming rule for masks (scenes and captures)."""
    rel = Path(name)
    for base in dict.fromkeys((rel, Path(rel.name))):
        for cand in (base, base.with_name(base.name + ".png"), base.with_suffix(".png")):
            if (Path(mask_dir) / cand).is_file():
                return Path(mask_dir) / cand
    return None


def find_masks(root: Path, file_scale: float = 1.0):
    """The mask lookup of a COLMAP scene folder, ``(name -> Path, mask_scale)``, or None
    without a mask folder.

    The folder is ``masks/`` (else ``mask/``) beside ``images/``; for pre-downsampled images
    (``file_scale`` r > 1, Mip-NeRF 360's ``images_r/``) ``masks_r/`` or ``mask_r/`` first, else
    the full-size ``masks/`` with ``mask_scale`` r (resized when decoded). A mask matches its image by
    name: ``masks/<name>`` (the same file name), ``masks/<name>.png`` (COLMAP's own
    ``image.jpg.png``) or ``masks/<stem>.png``, below the image's subfolders, then by the
    image's file name alone. Every image needs its mask once the folder exists: a missing one is
    a DatasetError naming the image (never a silent full mask).
    """
    root = Path(root)
    dirs = [(f"{d}_{int(file_scale)}", 1.0) for d in MASK_DIRS] if file_scale != 1 else []
    dirs += [(d, float(file_scale)) for d in MASK_DIRS]
    mask_dir, scale = next(((root / d, s) for d, s in dirs if (root / d).is_dir()), (None, 1.0))
    if mask_dir is None:
        return None

    def find(name: str) -> Path:
        rel = Path(name)
        hit = find_mask_file(mask_dir, name)
        if hit is not None:
            return hit
        raise DatasetError(
            f"{mask_dir}: no mask for image {name} (looked for {rel.name}, {rel.name}.png and "
            f"{rel.stem}.png); with a {mask_dir.name}/ folder every image needs its mask"
        )

    return find, scale


def read_model(model_dir: Path):
    """A ``pycolmap.Reconstruction`` from a model folder; binary preferred, text as fallback."""
    import pycolmap

    model_dir = Path(model_dir)
    kinds = [
        ext
        for ext in (".bin", ".txt")
        if all((model_dir / f"{f}{ext}").is_file() for f in MODEL_FILES)
    ]
    if not kinds:
        present = sorted(p.name for p in model_dir.iterdir()) if model_dir.is_dir() else []
        missing = [
            f"{f}.bin/.txt"
            for f in MODEL_FILES
            if not any((model_dir / f"{f}{e}").is_file() for e in (".bin", ".txt"))
        ]
        raise DatasetError(
            f"{model_dir}: incomplete COLMAP model, missing {', '.join(missing)} "
            f"(found: {', '.join(present) or 'nothing'})"
        )
    errors = []
    for ext in kinds:
        rec = pycolmap.Reconstruction()
        try:
            if ext == ".bin":
                try:
                    rec.read_binary(str(model_dir))
                except Exception:
                    validate_binary(model_dir)  # names the broken file and record
                    raise
                if not _binary_sizes_match(model_dir, rec):
                    # the slow exact walk decides; a model whose tracks and 2D points disagree
                    # can miss the size formula and still be well-formed
                    validate_binary(model_dir)
            else:
                rec.read_text(str(model_dir))
            if errors:
                log.warning(
                    "%s: binary model unreadable (%s); read the text model instead",
                    model_dir,
                    errors[0],
                )
            return rec
        except DatasetError as e:
            errors.append(str(e))
        except Exception as e:  # pycolmap raises IndexError/ValueError/RuntimeError on bad files
            errors.append(f"{model_dir}: cannot parse the COLMAP {ext[1:]} model ({e})")
    raise DatasetError("; ".join(errors))


class _Reader:
    """Bounds-checked cursor over a binary file; ``what``/``index`` name the record on error
    (formatted only then, since a points3D.bin can hold millions of records)."""

    def __init__(self, path: Path):
        self.path = path
        self.buf = path.read_bytes()
        self.pos = 0

    def _fail(self, what: str, index):
        where = what if index is None else f"{what} {index}"
        raise DatasetError(
            f"{self.path}: truncated or corrupt binary file (ends inside {where}, "
            f"at byte {self.pos} of {len(self.buf)})"
        )

    def take(self, fmt: str, what: str, index=None):
        n = struct.calcsize(fmt)
        if self.pos + n > len(self.buf):
            self._fail(what, index)
        out = struct.unpack_from(fmt, self.buf, self.pos)
        self.pos += n
        return out

    def skip(self, n: int, what: str, index=None):
        if n < 0 or self.pos + n > len(self.buf):
            self._fail(what, index)
        self.pos += n

    def done(self):
        if self.pos != len(self.buf):
            raise DatasetError(
                f"{self.path}: corrupt binary file ({len(self.buf) - self.pos} "
                f"unexpected bytes after the last record)"
            )


def validate_binary(model_dir: Path) -> None:
    """Walk cameras.bin, images.bin and points3D.bin record by record; DatasetError on the
    first inconsistency (names the file and the record). No per-point decoding."""
    r = _Reader(model_dir / "cameras.bin")
    (n,) = r.take("<Q", "the camera count")
    for i in range(n):
        _, model, w, h = r.take("<iiQQ", "camera record", i)
        if model not in _NUM_PARAMS:
            raise DatasetError(
                f"{r.path}: corrupt binary file (camera record {i} has unknown model id {model})"
            )
        r.skip(8 * _NUM_PARAMS[model], "camera record", i)
    r.done()
    r = _Reader(model_dir / "images.bin")
    (n,) = r.take("<Q", "the image count")
    for i in range(n):
        r.skip(4 + 7 * 8 + 4, "image record", i)
        end = r.buf.find(b"\0", r.pos)
        if end < 0:
            raise DatasetError(
                f"{r.path}: truncated or corrupt binary file (image record {i} has "
                f"no terminated name)"
            )
        r.pos = end + 1
        (n2d,) = r.take("<Q", "image record", i)
        r.skip(24 * n2d, "the 2D points of image record", i)
    r.done()
    r = _Reader(model_dir / "points3D.bin")
    (n,) = r.take("<Q", "the point count")
    for i in range(n):
        r.skip(8 + 24 + 3 + 8, "point record", i)
        (tl,) = r.take("<Q", "point record", i)
        r.skip(8 * tl, "the track of point record", i)
    r.done()


def _binary_sizes_match(model_dir: Path, rec) -> bool:
    """Whether the three .bin files have exactly the sizes the records pycolmap read imply.

    pycolmap does not notice trailing bytes or (always) a file cut inside its last record; this
    catches both without walking millions of point records in Python.
    """
    cams = 8 + sum(24 + 8 * len(c.params) for c in rec.cameras.values())
    ims = 8 + sum(73 + len(im.name.encode()) + 24 * len(im.points2D) for im in rec.images.values())
    pts = 8 + 51 * rec.num_points3D() + 8 * rec.compute_num_observations()
    return all(
        (model_dir / f).stat().st_size == n
        for f, n in (("cameras.bin", cams), ("images.bin", ims), ("points3D.bin", pts))
    )


def _cam_from_world(im) -> np.ndarray:
    pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
    V = np.eye(4)
    V[:3, :] = np.asarray(pose.matrix(), dtype=np.float64)
    return V


def colmap_intrinsics(cam, where, undistort_cache: dict):
    """(K, width, height, Undistorter | None) for a pycolmap camera at its own resolution."""
    import pycolmap

    model = cam.model.name
    if model in PINHOLE_MODELS:
        return np.asarray(cam.calibration_matrix(), np.float64), cam.width, cam.height, None
    if model in UNDISTORT_MODELS:
        key = (cam.camera_id, cam.width, cam.height)
        if key not in undistort_cache:
            dst = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), cam)
            undistort_cache[key] = Undistorter(cam, dst)
            log.info(
                "%s: camera %d (%s) undistorted to PINHOLE %dx%d",
                where,
                cam.camera_id,
                model,
                dst.width,
                dst.height,
            )
        u = undistort_cache[key]
        return np.asarray(u.dst.calibration_matrix(), np.float64), u.dst.width, u.dst.height, u
    kind = "fisheye " if "FISHEYE" in model or model in ("FOV", "EUCM") else ""
    raise DatasetError(
        f"{where}: camera {cam.camera_id} uses the {kind}model {model}, which is "
        f"not supported (supported: {', '.join(PINHOLE_MODELS + UNDISTORT_MODELS)}; "
        f"run COLMAP's image_undistorter first)"
    )


def colmap_views(
    rec,
    model_dir: Path,
    images_dir: Path,
    downscale: float = 1.0,
    mask_for=None,
    file_scale: float = 1.0,
    skip_missing: bool = False,
) -> list[View]:
    """Name-sorted views of a reconstruction.

    Args:
        images_dir: folder of the image files.
        downscale: training size = round(model size / downscale).
        mask_for: optional callable name -> mask Path | None.
        file_scale: the files in ``images_dir`` are the model's size / file_scale (Mip-NeRF 360's
            pre-downsampled ``images_4``); sizes within 1 px of that are accepted.
        skip_missing: images of the model without a file in ``images_dir`` are skipped with a
            warning instead of being an error (none present is still an error).
    """
    images = sorted(rec.images.values(), key=lambda im: im.name)
    unposed = [im.name for im in images if not getattr(im, "has_pose", True)]
    if unposed:
        log.warning(
            "%s: skipping %d images without a pose (e.g. %s)", model_dir, len(unposed), unposed[0]
        )
        images = [im for im in images if getattr(im, "has_pose", True)]
    if not images:
        raise DatasetError(f"{model_dir}: the COLMAP model has no images")
    if not images_dir.is_dir():
        raise DatasetError(f"{images_dir}: image folder not found")
    missing = [im.name for im in images if find_image(images_dir, im.name) is None]
    if missing:
        if not skip_missing or len(missing) == len(images):
            raise missing_error(model_dir, images_dir, missing, len(images))
        log.warning(
            "%s: skipped %d of %d images of the model missing from %s (%s); training on the "
            "other %d",
            model_dir,
            len(missing),
            len(images),
            images_dir,
            ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""),
            len(images) - len(missing),
        )
        gone = set(missing)
        images = [im for im in images if im.name not in gone]
    cache: dict = {}
    views = []
    for im in images:
        cam = rec.cameras[im.camera_id]
        path = find_image(images_dir, im.name)
        fw, fh = image_size(path)
        ew, eh = cam.width / file_scale, cam.height / file_scale
        if abs(fw - ew) > (0 if file_scale == 1 else 1) or abs(fh - eh) > (
            0 if file_scale == 1 else 1
        ):
            raise DatasetError(
                f"{path}: image is {fw}x{fh} but the COLMAP camera {cam.camera_id} "
                f"expects {round(ew)}x{round(eh)}"
            )
        if (fw, fh) != (cam.width, cam.height):
            cam = _rescaled(cam, fw, fh)
        K, w0, h0, und = colmap_intrinsics(cam, model_dir, cache)
        w, h = target_size(w0 * file_scale, h0 * file_scale, downscale)
        K = rescale_K(K, w0, h0, w, h)
        V = check_pose(_cam_from_world(im), im.name, model_dir)
        mask = mask_for(im.name) if mask_for else None
        # RGBA files (NeRF-Synthetic run through COLMAP) give their alpha as the mask
        views.append(
            View(
                im.name,
                K,
                V,
                w,
                h,
                ViewSource(path, mask_path=mask, alpha_mask=mask is None, undistort=und),
            )
        )
    return views


def _rescaled(cam, w: int, h: int):
    import pycolmap

    c = pycolmap.Camera(
        model=cam.model,
        width=cam.width,
        height=cam.height,
        params=np.array(cam.params),
        camera_id=cam.camera_id,
    )
    c.rescale(w, h)
    return c


def colmap_points(rec, where) -> tuple[np.ndarray, np.ndarray]:
    pts = list(rec.points3D.values())
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    xyz = np.array([p.xyz for p in pts], np.float32)
    rgb = np.array([p.color for p in pts], np.float32) / 255.0
    good = np.all(np.isfinite(xyz), axis=1)
    if not good.all():
        log.warning("%s: dropped %d points with non-finite coordinates", where, (~good).sum())
    return xyz[good], rgb[good]


def fallback_points(views: list[View], n: int = 100_000, seed: int = 0):
    """Random points in the box spanned by the camera centres (used when a model has none)."""
    c = np.array([-v.viewmat[:3, :3].T @ v.viewmat[:3, 3] for v in views])
    lo, hi = c.min(0), c.max(0)
    pad = 0.1 * max(float((hi - lo).max()), 1e-3)
    return random_points(n, lo - pad, hi + pad, seed)


def load_colmap(
    root: Path,
    downscale=1,
    eval_split=False,
    white_background=None,
    images: str = "images",
    fmt: str = "colmap",
    mask_for=None,
    file_scale=1.0,
    skip_missing: bool = False,
    invert_masks: bool = False,
    **scene_kw,
) -> Scene:
    """A COLMAP scene folder: ``images/`` + ``sparse/0/`` (or ``sparse/``).

    Masks: a ``masks/`` (or ``mask/``) folder is found by itself (:func:`find_masks`; white or
    any non-zero value = the object) unless the caller passes its own ``mask_for``;
    ``invert_masks`` flips mask files whose white is the background. Without one, RGBA images
    give their alpha as the mask.

    ``skip_missing``: images of the model missing from the image folder are skipped with a
    warning (how many of how many) instead of being an error.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: scene folder not found")
    r = check_downscale(downscale)
    model_dir = find_model_dir(root)
    rec = read_model(model_dir)
    found = find_masks(root, file_scale) if mask_for is None else None
    if found is not None:
        mask_for, mask_scale = found
    views = colmap_views(
        rec,
        model_dir,
        root / images,
        r,
        mask_for=mask_for,
        file_scale=file_scale,
        skip_missing=skip_missing,
    )
    if found is not None:  # COLMAP's convention: any non-zero mask value is the object
        for v in views:
            v.source.mask_nonzero, v.source.mask_scale = True, mask_scale
    xyz, rgb = colmap_points(rec, model_dir)
    if len(xyz) == 0:
        log.warning("%s: the model has no 3D points; starting from random points", model_dir)
        xyz, rgb = fallback_points(views)
    kw = {**synthetic_gt(root), **scene_kw, "invert_masks": invert_masks}
    return build_scene(
        fmt,
        root,
        views,
        llff_split(len(views), eval_split),
        xyz,
        rgb,
        background_color(white_background, False),
        **kw,
    )


def write_colmap_text(
    model_dir: Path,
    camera: tuple,
    views: list[tuple],
    points: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    tracks: list[list[tuple[int, np.ndarray]]] | None = None,
    errors: np.ndarray | None = None,
) -> None:
    """Write a classic three-file COLMAP text model (one shared camera).

    Args:
        camera: (model name, width, height, params list), e.g. ("PINHOLE", W, H, [fx, fy, cx, cy]).
        views: (name, viewmat (4, 4)) in image-id order (ids start at 1).
        points: (M, 3) xyz; colors (M, 3) in [0, 1]; errors (M,) reprojection errors.
        tracks: per point, a list of (view index, (2,) pixel xy) observations.
    """
    from ..cameras import rotmat_to_qvec

    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    model, w, h, params = camera
    with open(model_dir / "cameras.txt", "w") as fh:
        fh.write(
            "# Camera list with one line of data per camera:\n"
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        )
        fh.write(f"1 {model} {w} {h} " + " ".join(f"{p:.10g}" for p in params) + "\n")
    obs: list[list[tuple[float, float, int]]] = [[] for _ in views]
    if points is not None and tracks is not None:
        for pid, track in enumerate(tracks):
            for vi, xy in track:
                obs[vi].append((float(xy[0]), float(xy[1]), pid + 1))
    with open(model_dir / "images.txt", "w") as fh:
        fh.write(
            "# Image list with two lines of data per image:\n"
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
            "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        )
        for i, (name, V) in enumerate(views):
            V = np.asarray(V, np.float64)
            q = rotmat_to_qvec(V[:3, :3]).numpy()
            t = V[:3, 3]
            fh.write(f"{i + 1} " + " ".join(f"{x:.12g}" for x in (*q, *t)) + f" 1 {name}\n")
            fh.write(" ".join(f"{x:.4f} {y:.4f} {p}" for x, y, p in obs[i]) + "\n")
    # point2D index of each observation = its position in that image's POINTS2D line
    index: dict[tuple[int, int], int] = {}
    for vi, lst in enumerate(obs):
        for k, (_, _, pid) in enumerate(lst):
            index[(vi, pid)] = k
    with open(model_dir / "points3D.txt", "w") as fh:
        fh.write(
            "# 3D point list with one line of data per point:\n"
            "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        )
        if points is None:
            return
        cols = np.zeros_like(points) if colors is None else colors
        errs = np.full(len(points), 0.5) if errors is None else errors
        for pid, (p, c, e) in enumerate(zip(points, cols, errs)):
            rgb = np.clip(np.round(np.asarray(c) * 255), 0, 255).astype(int)
            tr = " ".join(
                f"{vi + 1} {index[(vi, pid + 1)]}" for vi, _ in (tracks[pid] if tracks else [])
            )
            fh.write(
                f"{pid + 1} {p[0]:.8g} {p[1]:.8g} {p[2]:.8g} {rgb[0]} {rgb[1]} {rgb[2]} "
                f"{e:.4g} {tr}\n"
            )
