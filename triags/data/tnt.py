"""Tanks and Temples: a COLMAP scene (``images/`` + ``sparse/``) plus, when present, the official
evaluation files, exposed to the evaluator in ``scene.gt``:

    <scene>_COLMAP_SfM.log  -> gt["tnt_log"]        (camera trajectory of the reference SfM)
    <scene>_trans.txt       -> gt["tnt_trans"]      (reference COLMAP frame -> GT scan frame)
    <scene>.json            -> gt["tnt_crop_json"]  (Open3D SelectionPolygonVolume crop)
    <scene>.ply             -> gt["tnt_gt_ply"]     (ground-truth laser scan)

``<scene>`` is the folder name, or the prefix of a ``*_trans.txt`` / ``*_COLMAP_SfM.log`` file.
"""

from __future__ import annotations

from pathlib import Path

from .colmap import load_colmap
from .scene import Scene


def scene_name(root: Path) -> str:
    for pattern, suffix in (("*_trans.txt", "_trans.txt"), ("*_COLMAP_SfM.log", "_COLMAP_SfM.log")):
        hits = sorted(root.glob(pattern))
        if hits:
            return hits[0].name[: -len(suffix)]
    return root.name


def tnt_gt_files(root: Path) -> dict:
    name = scene_name(root)
    files = {
        "tnt_log": f"{name}_COLMAP_SfM.log",
        "tnt_trans": f"{name}_trans.txt",
        "tnt_crop_json": f"{name}.json",
        "tnt_gt_ply": f"{name}.ply",
    }
    gt = {k: root / v for k, v in files.items() if (root / v).is_file()}
    gt["tnt_scene"] = name
    return gt


def load_tnt(root: Path, downscale=1, eval_split=False, white_background=None, **kw) -> Scene:
    root = Path(root)
    scene = load_colmap(root, downscale, eval_split, white_background, fmt="tnt", **kw)
    scene.gt.update(tnt_gt_files(root))
    return scene
