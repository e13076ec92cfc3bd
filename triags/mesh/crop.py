"""The crop box: the part of a scene a mesh is made of.

A capture from photos has no notion of "the object": SfM returns the table, the walls and the
trees behind it too, and a TSDF over all of it spends its voxels on background and wraps the
object in a shell of what the Gaussians did there. The crop box bounds the fusion volume and the
final mesh. It is axis-aligned in the scene's world frame, given explicitly as
``x0,y0,z0,x1,y1,z1`` or found with ``auto``:

``auto`` keeps the SfM points that many cameras look at: a point counts for a camera when it lies
in front of it and inside the central 60% of its image (width and height), and points so seen by
at least ``min_frac`` (30%) of the cameras are the object. In an object capture (cameras around
it, all aimed at it) that is the object and the ground right under it; the far walls and the sky
are seen by few cameras, or only at the image borders. The box is the 2nd-98th percentile of
those points per axis, grown by 10% of its size on every side. When fewer than 50 points pass
(cameras inside a room looking outward: nothing is central to a third of them), the best-viewed
half of the points is used instead, so a mesh of what is near comes out, never an empty or a
sky-sized one. The choice is logged and written to the run (``crop.json``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ["CropBox", "auto_crop", "parse_crop", "resolve_crop"]

log = logging.getLogger("triags.mesh")


@dataclass
class CropBox:
    """Axis-aligned box ``lo``..``hi`` (scene units, world frame)."""

    lo: np.ndarray
    hi: np.ndarray
    source: str = "explicit"

    def __post_init__(self):
        self.lo = np.asarray(self.lo, np.float64).reshape(3)
        self.hi = np.asarray(self.hi, np.float64).reshape(3)
        if not (np.all(np.isfinite(self.lo)) and np.all(np.isfinite(self.hi))):
            raise ConfigError(f"crop box {self.lo}..{self.hi}: not finite")
        if np.any(self.hi <= self.lo):
            raise ConfigError(
                f"crop box: every max must exceed its min (got min {self.lo.tolist()}, "
                f"max {self.hi.tolist()})"
            )

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    @property
    def radius(self) -> float:
        """Half the diagonal: the sphere the box fits in."""
        return float(0.5 * np.linalg.norm(self.hi - self.lo))

    def contains(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts)
        return np.all((pts >= self.lo) & (pts <= self.hi), axis=-1)

    def to_list(self) -> list[float]:
        return [float(x) for x in (*self.lo, *self.hi)]

    def to_dict(self) -> dict:
        return {"min": self.lo.tolist(), "max": self.hi.tolist(), "source": self.source}


def parse_crop(value) -> str | list[float] | None:
    """``--crop`` text (or a config value) -> None, "auto" or 6 floats; ConfigError otherwise."""
    if value is None or value == "" or value == "none" or value == "off":
        return None
    if isinstance(value, str):
        if value.strip().lower() == "auto":
            return "auto"
        parts = [p for p in value.replace(" ", ",").split(",") if p]
        try:
            nums = [float(p) for p in parts]
        except ValueError:
            nums = []
        if len(nums) != 6:
            raise ConfigError(
                f"--crop {value!r}: give 'auto' or six numbers x0,y0,z0,x1,y1,z1 "
                "(the box's min and max corners in scene units)"
            )
        value = nums
    vals = [float(v) for v in value]
    if len(vals) != 6:
        raise ConfigError(f"crop {value!r}: needs six numbers (min and max corners)")
    CropBox(vals[:3], vals[3:])  # validates
    return vals


def auto_crop(
    cameras,
    points: np.ndarray,
    *,
    min_frac: float = 0.3,
    central: float = 0.6,
    pad: float = 0.1,
) -> CropBox:
    """The box around the SfM points most cameras look at (see the module docstring)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 10:
        raise ConfigError(f"--crop auto: the scene has {len(pts)} points; give the box explicitly")
    seen = np.zeros(len(pts), np.int64)
    margin = 0.5 * (1.0 - central)
    for cam in cameras:
        V = cam.viewmat.double().cpu().numpy()
        K = cam.K.double().cpu().numpy()
        pc = pts @ V[:3, :3].T + V[:3, 3]
        z = pc[:, 2]
        front = z > 1e-9
        uv = pc[:, :2] / np.where(front, z, 1.0)[:, None] * np.diag(K)[:2] + K[:2, 2]
        u, v = uv[:, 0] / cam.width, uv[:, 1] / cam.height
        inside = front & (u > margin) & (u < 1 - margin) & (v > margin) & (v < 1 - margin)
        seen += inside
    frac = seen / max(1, len(cameras))
    keep = frac >= min_frac
    how = f"seen centrally by >= {100 * min_frac:.0f}% of the cameras"
    if keep.sum() < 50:
        keep = frac >= np.median(frac)
        how = "the best-viewed half (no point is central to enough cameras)"
    sel = pts[keep]
    lo, hi = np.percentile(sel, 2, axis=0), np.percentile(sel, 98, axis=0)
    size = np.maximum(hi - lo, 1e-6 * max(1.0, float(np.abs(sel).max())))
    box = CropBox(lo - pad * size, hi + pad * size, source="auto")
    log.info(
        "crop auto: %d of %d points %s; box %s .. %s",
        int(keep.sum()),
        len(pts),
        how,
        np.round(box.lo, 4).tolist(),
        np.round(box.hi, 4).tolist(),
    )
    return box


def resolve_crop(value, scene) -> CropBox | None:
    """A config's crop (None, "auto", 6 numbers) as a box for ``scene``."""
    value = parse_crop(value)
    if value is None:
        return None
    if value == "auto":
        return auto_crop(scene.train_cameras, scene.points)
    return CropBox(value[:3], value[3:])
