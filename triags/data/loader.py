"""``load_scene``: detect a folder's layout and dispatch to its reader."""

from __future__ import annotations

import importlib
import logging
from pathlib import Path

from ..errors import DatasetError
from .scene import FORMATS, Scene

log = logging.getLogger("triags.data")

# format -> (module, function)
_READERS = {
    "colmap": ("triags.data.colmap", "load_colmap"),
    "blender": ("triags.data.blender", "load_blender"),
    "dtu": ("triags.data.dtu", "load_dtu"),
    "tnt": ("triags.data.tnt", "load_tnt"),
    "mip360": ("triags.data.mip360", "load_mip360"),
    "nerfstudio": ("triags.data.nerfstudio", "load_nerfstudio"),
}


def detect_format(root: Path) -> str:
    """Name the layout of a scene folder from its contents.

    Order: Blender JSON splits; nerfstudio ``transforms.json``; a COLMAP ``sparse/`` model,
    refined by what lies beside it (``cameras.npz`` -> dtu, TnT ``*_trans.txt`` / ``*_COLMAP_SfM.log``
    -> tnt, ``images_2|4|8/`` -> mip360); a bare ``cameras.npz`` (IDR/NeuS DTU) -> dtu.
    """
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"{root}: scene folder not found")
    if not root.is_dir():
        raise DatasetError(f"{root}: is a file, expected a scene folder")
    if (root / "transforms_train.json").is_file():
        return "blender"
    if (root / "transforms.json").is_file():
        return "nerfstudio"
    if (root / "sparse").is_dir():
        if (root / "cameras.npz").is_file():
            return "dtu"
        if any(root.glob("*_trans.txt")) or any(root.glob("*_COLMAP_SfM.log")):
            return "tnt"
        if any((root / f"images_{r}").is_dir() for r in (2, 4, 8)):
            return "mip360"
        return "colmap"
    if (root / "cameras.npz").is_file():
        return "dtu"
    found = ", ".join(sorted(p.name for p in root.iterdir())[:10]) or "nothing"
    raise DatasetError(
        f"{root}: cannot tell the scene layout (expected a COLMAP sparse/ model, "
        f"transforms_train.json (Blender), transforms.json (nerfstudio) or cameras.npz (DTU); "
        f"found: {found})"
    )


def load_scene(
    path,
    format: str = "auto",
    downscale=1,
    eval_split: bool = False,
    white_background: bool | None = None,
    **kw,
) -> Scene:
    """Read a scene folder into a ``Scene``.

    Args:
        path: the scene folder.
        format: "auto" (detect) or one of ``FORMATS``.
        downscale: image downscale factor (-r); intrinsics follow exactly.
        eval_split: hold out a test split (every 8th view for COLMAP-family scenes; Blender uses
            transforms_test.json).
        white_background: composite RGBA images on white (True) or black (False); None picks
            the format's default (white for Blender, black otherwise).
        **kw: reader-specific options (e.g. ``images="images"`` for COLMAP folders).
    """
    root = Path(path).expanduser()
    fmt = detect_format(root) if format in (None, "auto") else format
    if fmt not in _READERS:
        raise DatasetError(f"unknown scene format {format!r} (choose auto or {', '.join(FORMATS)})")
    if not root.is_dir():
        raise DatasetError(f"{root}: scene folder not found")
    module, func = _READERS[fmt]
    reader = getattr(importlib.import_module(module), func)
    scene = reader(
        root, downscale=downscale, eval_split=eval_split, white_background=white_background, **kw
    )
    log.info("%r", scene)
    return scene
