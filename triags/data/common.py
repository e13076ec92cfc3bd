"""Pieces every reader shares: view records, splits, intrinsics rescaling, point clouds."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..cameras import Camera
from ..errors import DatasetError
from .scene import Scene, ViewSource

log = logging.getLogger("triags.data")

LLFF_HOLD = 8


@dataclass
class View:
    """A reader's raw description of one view before the split.

    Attributes:
        name: image name as in the dataset (unique in the scene).
        K: (3, 3) float64 pixel intrinsics at (width, height).
        viewmat: (4, 4) float64 world-to-camera.
        width, height: size of the training image.
        source: where its pixels come from.
        split: "train" / "test" / "val" when the dataset fixes it, else None.
    """

    name: str
    K: np.ndarray
    viewmat: np.ndarray
    width: int
    height: int
    source: ViewSource
    split: str | None = None


def check_pose(viewmat: np.ndarray, name: str, where) -> np.ndarray:
    """Validate a world-to-camera 4x4: finite, with an orthonormal rotation of det +1."""
    V = np.asarray(viewmat, dtype=np.float64)
    if V.shape != (4, 4) or not np.all(np.isfinite(V)):
        raise DatasetError(f"{where}: view {name!r} has a non-finite pose (NaN or inf)")
    R = V[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise DatasetError(
            f"{where}: view {name!r} has a rotation that is not orthonormal (det "
            f"{np.linalg.det(R):.4f})"
        )
    return V


def rescale_K(K: np.ndarray, w0: int, h0: int, w1: int, h1: int) -> np.ndarray:
    """Intrinsics for an image resampled from (w0, h0) to (w1, h1).

    With pixel centres at +0.5, continuous coordinates scale exactly by the size ratio per axis,
    which stays right when the size does not divide evenly (round(W / r) != W / r).
    """
    S = np.diag([w1 / w0, h1 / h0, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


def target_size(width: int, height: int, downscale: float) -> tuple[int, int]:
    """Training size for a downscale factor: (round(W / r), round(H / r)) as in 3DGS."""
    return max(1, int(round(width / downscale))), max(1, int(round(height / downscale)))


def check_downscale(downscale) -> float:
    try:
        r = float(downscale)
    except (TypeError, ValueError):
        raise DatasetError(f"downscale factor must be a number, got {downscale!r}") from None
    if not np.isfinite(r) or r < 1:
        raise DatasetError(f"downscale factor must be >= 1, got {downscale!r}")
    return r


def llff_split(n: int, eval_split: bool, hold: int = LLFF_HOLD) -> np.ndarray:
    """Boolean (n,) test mask over name-sorted views: every ``hold``-th (index % hold == 0)."""
    idx = np.arange(n)
    return (idx % hold == 0) if eval_split else np.zeros(n, dtype=bool)


def build_scene(
    fmt: str,
    root: Path,
    views: list[View],
    is_test: np.ndarray,
    points: np.ndarray,
    colors: np.ndarray,
    background,
    **kw,
) -> Scene:
    """Assemble a ``Scene``: train uids 0..n_train-1, test uids continue after them."""
    names = [v.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise DatasetError(f"{root}: duplicate image names {dup[:5]}")
    train = [v for v, t in zip(views, is_test) if not t]
    test = [v for v, t in zip(views, is_test) if t]
    if len(train) < 2:
        log.warning(
            "%s: %d training view(s): Gaussians fitted to one photo reproduce it and "
            "say nothing of the shape; a mesh needs many overlapping views",
            root,
            len(train),
        )
    cams_train, cams_test = [], []
    for uid, v in enumerate(train + test):
        cam = Camera(
            K=torch.as_tensor(v.K, dtype=torch.float64),
            viewmat=torch.as_tensor(v.viewmat, dtype=torch.float64),
            width=v.width,
            height=v.height,
            name=v.name,
            uid=uid,
            image_path=str(v.source.image_path),
            mask_path=str(v.source.mask_path) if v.source.mask_path else None,
        )
        (cams_train if uid < len(train) else cams_test).append(cam)
    return Scene(
        format=fmt,
        root=root,
        train_cameras=cams_train,
        test_cameras=cams_test,
        points=points,
        point_colors=colors,
        background=background,
        sources={v.name: v.source for v in views},
        **kw,
    )


def background_color(white_background, default_white: bool) -> np.ndarray:
    white = default_white if white_background is None else bool(white_background)
    return np.ones(3, np.float32) if white else np.zeros(3, np.float32)


# -- point clouds -----------------------------------------------------------------------------
def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) float32 xyz and (M, 3) float32 colours in [0, 1] (0.5 grey when absent)."""
    from plyfile import PlyData

    try:
        v = PlyData.read(str(path))["vertex"]
        xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    except Exception as e:
        raise DatasetError(f"{path}: not a readable point cloud PLY ({e})") from None
    names = v.data.dtype.names
    if all(c in names for c in ("red", "green", "blue")):
        rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.float32)
        rgb = rgb / (255.0 if v["red"].dtype == np.uint8 or rgb.max(initial=0) > 1 else 1.0)
    else:
        rgb = np.full_like(xyz, 0.5)
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"{path}: point cloud has NaN or inf coordinates")
    return xyz, rgb


def write_points_ply(
    path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None, normals: np.ndarray | None = None
) -> None:
    """Binary PLY point cloud: float xyz, optional float normals, uchar rgb (rgb in [0, 1])."""
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz, np.float32)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.empty(len(xyz), dtype=fields)
    arr["x"], arr["y"], arr["z"] = xyz.T
    if normals is not None:
        n = np.asarray(normals, np.float32)
        arr["nx"], arr["ny"], arr["nz"] = n.T
    if rgb is not None:
        c = np.clip(np.round(np.asarray(rgb) * 255), 0, 255).astype(np.uint8)
        arr["red"], arr["green"], arr["blue"] = c.T
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


def random_points(n: int, lo, hi, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform points in the box [lo, hi] with uniform random colours (seeded)."""
    rng = np.random.default_rng(seed)
    lo, hi = (
        np.broadcast_to(np.asarray(lo, np.float64), 3),
        np.broadcast_to(np.asarray(hi, np.float64), 3),
    )
    xyz = (lo + rng.random((n, 3)) * (hi - lo)).astype(np.float32)
    return xyz, rng.random((n, 3)).astype(np.float32)


def find_image(folder: Path, name: str) -> Path | None:
    """The file for a dataset image name in ``folder``: as named, then by basename."""
    p = folder / name
    if p.is_file():
        return p
    p = folder / Path(name).name
    return p if p.is_file() else None


def missing_error(where, folder: Path, missing: list[str], total: int) -> DatasetError:
    shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
    return DatasetError(
        f"{where}: {len(missing)} of {total} images named in the model are missing "
        f"from {folder}: {shown}"
    )


def synthetic_gt(root: Path) -> dict:
    """Ground truth a ``triags.data.synthetic`` scene carries (``meta.json`` beside the data):
    returns Scene keyword arguments (gt, center, radius), or {} for other folders."""
    import json

    p = Path(root) / "meta.json"
    if not p.is_file():
        return {}
    try:
        meta = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{p}: unreadable metadata ({e})") from None
    if not isinstance(meta, dict) or meta.get("generator") != "triags.data.synthetic":
        return {}
    files = meta.get("files", {})
    gt = {
        "meta": meta,
        "scoring_box": tuple(np.asarray(b, np.float64) for b in meta["scoring_box"]),
    }
    for key, rel in (
        ("mesh", files.get("gt_mesh")),
        ("points", files.get("gt_points")),
        ("depth_dir", files.get("depth_dir")),
        ("scene_mesh", files.get("gt_scene_mesh")),
    ):
        if rel and (Path(root) / rel).exists():
            gt[key] = Path(root) / rel
    if meta.get("scale_mat") is not None:
        gt["scale_mat"] = np.asarray(meta["scale_mat"], np.float64)
    sph = meta.get("object_sphere") or {}
    out = {"gt": gt}
    if sph:
        out["center"] = np.asarray(sph["center"], np.float64)
        out["radius"] = float(sph["radius"])
    return out
