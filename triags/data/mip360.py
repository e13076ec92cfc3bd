"""Mip-NeRF 360: a COLMAP scene whose ``images_2/``, ``images_4/``, ``images_8/`` hold the
dataset's own pre-downsampled copies. ``downscale`` 2, 4 or 8 reads them (as 3DGS/2DGS do with
``-i images_4``) instead of resizing ``images/``; the intrinsics follow the actual file size,
which the dataset rounds (e.g. 4946 / 4 -> 1237)."""

from __future__ import annotations

import logging
from pathlib import Path

from .colmap import load_colmap
from .common import check_downscale
from .scene import Scene

log = logging.getLogger("triags.data")


def load_mip360(root: Path, downscale=1, eval_split=False, white_background=None, **kw) -> Scene:
    root = Path(root)
    r = check_downscale(downscale)
    if r in (2, 4, 8) and (root / f"images_{int(r)}").is_dir() and "images" not in kw:
        log.info("%s: using the pre-downsampled images_%d/", root, int(r))
        return load_colmap(
            root,
            r,
            eval_split,
            white_background,
            images=f"images_{int(r)}",
            fmt="mip360",
            file_scale=r,
            **kw,
        )
    return load_colmap(root, r, eval_split, white_background, fmt="mip360", **kw)
