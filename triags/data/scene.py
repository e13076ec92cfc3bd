"""The one ``Scene`` type every reader returns: cameras, lazily decoded images, masks, points.

Camera ``uid``s: train cameras are numbered ``0..n_train-1`` in name order (so a per-view
embedding sized ``len(train_cameras)`` can be indexed by uid), test cameras continue from
``n_train``. Images are looked up by ``cam.name`` (unique within a scene), so a camera moved to
another device or dtype with ``Camera.to`` still finds its pixels; a camera at another size
(``Camera.scaled``) gets the image resized to its size.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..cameras import Camera, camera_center, focus_point
from ..errors import DatasetError
from .images import LRUCache, Undistorter, composite, has_alpha, read_image, resize

log = logging.getLogger("triags.data")

FORMATS = ("colmap", "blender", "dtu", "tnt", "mip360", "nerfstudio")


@dataclass
class ViewSource:
    """Where one view's pixels come from and how to turn them into the training image.

    Attributes:
        image_path: file holding the image (at any size; resized to the camera's).
        mask_path: separate foreground mask file (DTU ``mask/``, COLMAP ``masks/``), or None.
        alpha_mask: take the mask from the image's alpha channel (Blender, RGBA captures).
        undistort: pycolmap undistortion applied at file resolution before resizing, or None.
        mask_nonzero: the mask file is binary by COLMAP's convention: any non-zero value is the
            object (otherwise values above 0.5 are, after resizing).
        mask_scale: the mask file may be this many times the image file's size (within this
            many pixels: a full-size ``masks/`` beside Mip-NeRF 360's ``images_4/``); it is
            resized to the image file's size first.
    """

    image_path: Path
    mask_path: Path | None = None
    alpha_mask: bool = False
    undistort: Undistorter | None = None
    mask_nonzero: bool = False
    mask_scale: float = 1.0


@dataclass
class Scene:
    """A posed image collection. See the module docstring for uid and lookup rules.

    Attributes:
        format: the layout it was read from (one of ``FORMATS``).
        root: the scene folder.
        train_cameras / test_cameras: lists of ``triags.cameras.Camera``.
        points: (M, 3) float32 initial points; point_colors: (M, 3) float32 in [0, 1].
        background: (3,) float32 colour RGBA images are composited on (and renders use).
        center: (3,) focus of the scene; radius: bounding-sphere radius of the object of interest.
        gt: ground truth found next to the data (paths, scale_mat, scoring box, metadata).
        sources: view name -> ViewSource.
        invert_masks: mask files mark the background (white = background): flip them. Alpha
            masks are never flipped.
    """

    format: str
    root: Path
    train_cameras: list[Camera]
    test_cameras: list[Camera]
    points: np.ndarray
    point_colors: np.ndarray
    background: torch.Tensor
    sources: dict[str, ViewSource]
    center: np.ndarray | None = None
    radius: float | None = None
    gt: dict = field(default_factory=dict)
    cache_bytes: int = 2 << 30
    invert_masks: bool = False

    def __post_init__(self):
        self.root = Path(self.root)
        self.points = np.asarray(self.points, dtype=np.float32).reshape(-1, 3)
        self.point_colors = np.asarray(self.point_colors, dtype=np.float32).reshape(-1, 3)
        if len(self.point_colors) != len(self.points):
            raise DatasetError(
                f"{self.root}: {len(self.points)} initial points but {len(self.point_colors)} colours"
            )
        self.background = torch.as_tensor(self.background, dtype=torch.float32).reshape(3)
        if not self.train_cameras:
            raise DatasetError(f"{self.root}: the scene has no training views")
        if self.center is None:
            self.center = self._default_center()
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        if self.radius is None:
            self.radius = self._default_radius()
        self.radius = float(self.radius)
        self._cache = LRUCache(self.cache_bytes)
        self._mask_cache = LRUCache(max(self.cache_bytes // 8, 1 << 24))
        self._no_mask: set[str] = set()  # alpha_mask views whose files turned out to be RGB

    # -- geometry summaries --------------------------------------------------------------------
    @property
    def cameras(self) -> list[Camera]:
        """Train then test cameras."""
        return list(self.train_cameras) + list(self.test_cameras)

    @property
    def extent(self) -> float:
        """3DGS ``cameras_extent``: 1.1 x the largest distance of a train centre from their mean."""
        c = camera_center(torch.stack([cam.viewmat.double().cpu() for cam in self.train_cameras]))
        d = (c - c.mean(0)).norm(dim=-1).max().item()
        return 1.1 * d if d > 0 else 1.0

    def _default_center(self) -> np.ndarray:
        # The point nearest all optical axes (the object of an inward-facing capture). For
        # forward-facing captures the axes are near-parallel and that point runs off; then the
        # median initial point (or the camera mean) is the better centre.
        vms = torch.stack([cam.viewmat.double().cpu() for cam in self.train_cameras])
        cams = camera_center(vms).numpy()
        pool = np.concatenate([cams, self.points.astype(np.float64)]) if len(self.points) else cams
        lo, hi = pool.min(0), pool.max(0)
        pad = 0.5 * (hi - lo).max()
        if len(vms) >= 2:
            p = focus_point(vms).numpy()
            z = (vms[:, 2, :3].numpy() @ p) + vms[:, 2, 3].numpy()  # depth in each view
            if (
                np.all(np.isfinite(p))
                and np.all(p > lo - pad)
                and np.all(p < hi + pad)
                and np.mean(z > 0.05 * max(pad, 1e-9)) > 0.8
            ):
                return p
        return (
            np.median(self.points, axis=0).astype(np.float64)
            if len(self.points) >= 10
            else cams.mean(0)
        )

    def _default_radius(self) -> float:
        # Robust radius of the initial points about the centre, capped by the camera distance so a
        # few far SfM points do not inflate the object's sphere.
        cams = camera_center(torch.stack([c.viewmat.double().cpu() for c in self.train_cameras]))
        cam_dist = float(np.linalg.norm(cams.numpy() - self.center, axis=1).mean())
        if len(self.points) >= 10:
            r = float(np.percentile(np.linalg.norm(self.points - self.center, axis=1), 90))
            return min(r, cam_dist) if cam_dist > 0 else r
        return 0.5 * cam_dist if cam_dist > 0 else 1.0

    def camera(self, name: str) -> Camera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(name)

    # -- pixels --------------------------------------------------------------------------------
    def _source(self, cam: Camera) -> ViewSource:
        try:
            return self.sources[cam.name]
        except KeyError:
            raise DatasetError(f"{self.root}: no image for a camera named {cam.name!r}") from None

    def _decode(self, cam: Camera) -> tuple[np.ndarray, np.ndarray | None]:
        """(H, W, 3) composited image and (H, W) float mask or None, at the camera's size."""
        src = self._source(cam)
        arr = read_image(src.image_path)
        file_hw = arr.shape[:2]
        if src.undistort is not None:
            arr = src.undistort(arr)
        if arr.shape[2] == 1:
            arr = np.repeat(arr, 3, axis=2)
        mask = None
        if arr.shape[2] == 4:
            alpha = arr[..., 3:4]
            rgb = composite(arr, self.background.numpy())
            if src.alpha_mask:
                mask = alpha
        else:
            rgb = arr[..., :3]
        if src.mask_path is not None:
            m = read_image(src.mask_path)
            if src.mask_nonzero:
                m = (m[..., : min(m.shape[2], 3)].max(axis=2, keepdims=True) > 0).astype(np.float32)
            else:
                m = m[..., :1]
            if self.invert_masks:
                m = 1.0 - m
            s, (fh, fw) = src.mask_scale, file_hw
            if s != 1 and abs(m.shape[1] - fw * s) <= s and abs(m.shape[0] - fh * s) <= s:
                m = resize(np.ascontiguousarray(m, dtype=np.float32), fw, fh)
            if src.undistort is not None:
                m = src.undistort(m, nearest=True)
            if m.shape[:2] != rgb.shape[:2]:
                raise DatasetError(
                    f"{src.mask_path}: mask is {m.shape[1]}x{m.shape[0]} but its image "
                    f"{src.image_path.name} is {rgb.shape[1]}x{rgb.shape[0]}"
                )
            mask = m
        rgb = resize(np.ascontiguousarray(rgb, dtype=np.float32), cam.width, cam.height)
        if mask is not None:
            mask = resize(np.ascontiguousarray(mask, dtype=np.float32), cam.width, cam.height)[
                ..., 0
            ]
        return rgb, mask

    def image(self, cam: Camera) -> torch.Tensor:
        """(H, W, 3) float32 in [0, 1] at the camera's size, composited on ``background``.

        The tensor is shared with the cache: copy it before modifying it in place.
        """
        key = (cam.name, cam.width, cam.height)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        rgb, mask = self._decode(cam)
        img = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32))
        self._cache.put(key, img, img.numel() * 4)
        if mask is not None:
            m = torch.from_numpy(mask > 0.5)
            self._mask_cache.put(key, m, m.numel())
        elif self._source(cam).alpha_mask:
            self._no_mask.add(cam.name)
        return img

    def mask(self, cam: Camera) -> torch.Tensor | None:
        """(H, W) bool foreground mask at the camera's size, or None when the data has none."""
        src = self._source(cam)
        if (src.mask_path is None and not src.alpha_mask) or cam.name in self._no_mask:
            return None
        key = (cam.name, cam.width, cam.height)
        hit = self._mask_cache.get(key)
        if hit is not None:
            return hit
        _, mask = self._decode(cam)
        if mask is None:  # alpha_mask set but the file has no alpha channel
            self._no_mask.add(cam.name)
            return None
        m = torch.from_numpy(mask > 0.5)
        self._mask_cache.put(key, m, m.numel())
        return m

    def has_masks(self) -> bool:
        """Whether ``mask`` returns masks: a mask folder, or RGBA images (alpha as the mask).

        Alpha is judged from the first such file's header (datasets do not mix RGB and RGBA).
        """
        if any(s.mask_path is not None for s in self.sources.values()):
            return True
        alpha = [s for s in self.sources.values() if s.alpha_mask]
        return bool(alpha) and has_alpha(alpha[0].image_path)

    def __repr__(self) -> str:
        c = self.train_cameras[0]
        return (
            f"Scene({self.format}, {self.root}, {len(self.train_cameras)} train + "
            f"{len(self.test_cameras)} test views at {c.width}x{c.height}, "
            f"{len(self.points)} points, extent {self.extent:.3f})"
        )
