"""Image and mask decoding for scenes: read, composite, resize, undistort; plus a byte-bounded LRU.

Everything here works on numpy arrays (H, W, C) float32 in [0, 1]; the ``Scene`` turns them into
torch tensors. Decoding is lazy: readers only look at file headers (``image_size``) when a scene is
loaded, and pixels are decoded the first time a view is asked for.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from ..errors import DatasetError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".tif", ".tiff", ".exr", ".bmp")


_EXIF_ORIENTATION = 0x0112
_TRANSPOSED = (5, 6, 7, 8)  # EXIF orientations that swap width and height


def _orientation(im) -> int:
    try:
        return int(im.getexif().get(_EXIF_ORIENTATION, 1))
    except Exception:  # a broken EXIF block: the pixels as stored
        return 1


def image_size(path: str | Path, orient: bool = False) -> tuple[int, int]:
    """(width, height) of an image from its header; a PNG is checked for damage on the way
    (every chunk's CRC), so a corrupt one is found when the scene loads, not mid-training.
    DatasetError if unreadable or damaged.

    ``orient``: the size as the EXIF orientation shows it. Off for calibrated scenes: COLMAP
    (and the tools that write COLMAP, nerfstudio and DTU data) calibrate the stored pixels and
    ignore the tag, so honouring it there would pair the pixels with the wrong intrinsics.
    Photos that get their calibration from triags are made upright before SfM sees them."""
    p = Path(path)
    try:
        with Image.open(p) as im:
            w, h = int(im.width), int(im.height)
            transposed = orient and _orientation(im) in _TRANSPOSED
            fmt = im.format
        if fmt == "PNG":  # (JPEGs are not: phones append data after the end marker)
            with Image.open(p) as im:
                im.verify()
    except FileNotFoundError:
        raise DatasetError(f"{p}: image file not found") from None
    except Exception as e:  # PIL raises a zoo of types on broken files
        raise DatasetError(f"{p}: damaged or unreadable image ({e})") from None
    return (h, w) if transposed else (w, h)


def has_alpha(path: str | Path) -> bool:
    """Whether an image file carries an alpha channel (header only)."""
    try:
        with Image.open(path) as im:
            return im.mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in im.info
    except Exception:
        return False


def read_image(path: str | Path, orient: bool = False) -> np.ndarray:
    """Decode an image file to float32 (H, W, C) in [0, 1], C in {1, 3, 4}; ``orient`` applies
    the EXIF orientation (see :func:`image_size` for when).

    8- and 16-bit files are scaled by their integer range; palette and LA images are expanded.
    """
    try:
        with Image.open(path) as im:
            if orient and _orientation(im) != 1:  # as a photo viewer shows it
                im = ImageOps.exif_transpose(im)
            if im.mode in ("P", "PA"):
                im = im.convert("RGBA" if "transparency" in im.info or im.mode == "PA" else "RGB")
            elif im.mode == "LA":
                im = im.convert("RGBA")
            elif im.mode == "CMYK":
                im = im.convert("RGB")
            arr = np.asarray(im)
    except FileNotFoundError:
        raise DatasetError(f"{path}: image file not found") from None
    except Exception as e:
        raise DatasetError(f"{path}: cannot decode image ({e})") from None
    if arr.dtype == np.uint8:
        out = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16 or (arr.dtype.kind in "iu" and arr.max(initial=0) > 255):
        out = arr.astype(np.float32) / 65535.0
    elif arr.dtype == bool:
        out = arr.astype(np.float32)
    else:
        out = arr.astype(np.float32)
    if out.ndim == 2:
        out = out[..., None]
    return out


def resize(arr: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    """Resize float (H, W, C) to (height, width, C).

    Bicubic for colour (the PIL default that the 3DGS family trains with), nearest for labels.
    """
    if arr.shape[1] == width and arr.shape[0] == height:
        return arr
    resample = Image.NEAREST if nearest else Image.BICUBIC
    chans = [
        np.asarray(Image.fromarray(arr[..., c]).resize((width, height), resample=resample))
        for c in range(arr.shape[2])
    ]
    out = np.stack(chans, axis=-1).astype(np.float32)
    return out if nearest else np.clip(out, 0.0, 1.0)


def composite(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Alpha-composite (H, W, 4) straight-alpha RGBA over a (3,) background -> (H, W, 3)."""
    a = rgba[..., 3:4]
    return rgba[..., :3] * a + background[None, None, :] * (1.0 - a)


@dataclass
class Undistorter:
    """Maps images from a distorted COLMAP camera to its pinhole undistortion (pycolmap).

    ``src``/``dst`` are ``pycolmap.Camera`` objects at the resolution of the files on disk.
    """

    src: object
    dst: object

    def __call__(self, arr: np.ndarray, nearest: bool = False) -> np.ndarray:
        import pycolmap

        # pycolmap's undistort_image works on 8-bit grey/RGB bitmaps; run per channel in 8 bits
        # for masks (exact) and on RGB for colour (8-bit is what the files held anyway).
        opts = pycolmap.UndistortCameraOptions()
        if nearest or arr.shape[2] != 3:
            chans = []
            for c in range(arr.shape[2]):
                u8 = np.ascontiguousarray(np.round(arr[..., c] * 255).astype(np.uint8))
                bm, _ = pycolmap.undistort_image(opts, pycolmap.Bitmap.from_array(u8), self.src)
                chans.append(np.asarray(bm.to_array()).reshape(bm.height, bm.width, -1)[..., 0])
            out = np.stack(chans, -1).astype(np.float32) / 255.0
            return (out > 0.5).astype(np.float32) if nearest else out
        u8 = np.ascontiguousarray(np.round(np.clip(arr, 0, 1) * 255).astype(np.uint8))
        bm, _ = pycolmap.undistort_image(opts, pycolmap.Bitmap.from_array(u8), self.src)
        return np.asarray(bm.to_array()).reshape(bm.height, bm.width, 3).astype(np.float32) / 255.0


class LRUCache:
    """Thread-safe LRU keyed by anything hashable, bounded by the total bytes of its values."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._data: OrderedDict = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key][0]
        return None

    def put(self, key, value, nbytes: int):
        with self._lock:
            if key in self._data:
                return
            if nbytes > self.max_bytes:
                return  # never cache something that would evict everything
            self._data[key] = (value, nbytes)
            self._bytes += nbytes
            while self._bytes > self.max_bytes:
                _, (_, nb) = self._data.popitem(last=False)
                self._bytes -= nb

    def __len__(self):
        return len(self._data)

    @property
    def nbytes(self) -> int:
        return self._bytes
