"""Mip-NeRF 360 image-metric protocol (3DGS ``full_eval.py`` / 2DGS ``m360_eval.py``).

* Outdoor scenes train and test on ``images_4`` (the dataset's x4 JPEGs), indoor on ``images_2``.
* Split: cameras sorted by image name, index % 8 == 0 is test (``llffhold = 8``), the rest train.
* PSNR / SSIM / LPIPS per test image (``images.py``), averaged over images, then over scenes
  within the outdoor and indoor groups (the paper's Table 4 columns).
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import DatasetError
from .images import score_image_dirs

__all__ = [
    "OUTDOOR",
    "INDOOR",
    "MIP360_SCENES",
    "image_folder",
    "downscale_for",
    "llff_split",
    "evaluate_run",
    "group_means",
]

OUTDOOR = ("bicycle", "flowers", "garden", "stump", "treehill")
INDOOR = ("room", "counter", "kitchen", "bonsai")
MIP360_SCENES = OUTDOOR + INDOOR
LLFF_HOLD = 8


def downscale_for(scene: str) -> int:
    """4 for the outdoor scenes, 2 for the indoor ones."""
    if scene in OUTDOOR:
        return 4
    if scene in INDOOR:
        return 2
    raise DatasetError(f"{scene}: not a Mip-NeRF 360 scene ({', '.join(MIP360_SCENES)})")


def image_folder(scene: str) -> str:
    """``images_4`` (outdoor) or ``images_2`` (indoor)."""
    return f"images_{downscale_for(scene)}"


def llff_split(names, hold: int = LLFF_HOLD) -> tuple[list[str], list[str]]:
    """``(train, test)`` names: sorted, every ``hold``-th (index 0, 8, 16, ...) is test."""
    names = sorted(names)
    test = [n for i, n in enumerate(names) if i % hold == 0]
    train = [n for i, n in enumerate(names) if i % hold != 0]
    return train, test


def evaluate_run(run_dir: str, *, lpips: str | None = "3dgs", device: str = "cpu") -> dict:
    """Score a run directory's ``renders/test`` against ``renders/test_gt``."""
    rd = os.path.join(run_dir, "renders", "test")
    gd = os.path.join(run_dir, "renders", "test_gt")
    if not os.path.isdir(rd) or not os.path.isdir(gd):
        raise DatasetError(f"{run_dir}: needs renders/test and renders/test_gt to score images")
    return score_image_dirs(rd, gd, lpips=lpips, device=device)


def group_means(per_scene: dict) -> dict:
    """``{"outdoor": {psnr, ssim, lpips, n}, "indoor": {...}}`` from ``{scene: metrics}``; LPIPS
    is None for a group where any scene lacks it (never averaged over a subset)."""
    out = {}
    for group, scenes in (("outdoor", OUTDOOR), ("indoor", INDOOR)):
        rows = [per_scene[s] for s in scenes if s in per_scene]
        if not rows:
            continue
        lp = [r.get("lpips") for r in rows]
        out[group] = {
            "psnr": float(np.mean([r["psnr"] for r in rows])),
            "ssim": float(np.mean([r["ssim"] for r in rows])),
            "lpips": float(np.mean(lp)) if all(v is not None for v in lp) else None,
            "n_scenes": len(rows),
        }
    return out
