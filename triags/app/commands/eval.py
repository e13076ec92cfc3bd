"""``triags eval OUT --gt ...``: re-score a run directory and update its ``metrics.json``.

Protocols (``--protocol``):

* ``generic`` (default): ``OUT/mesh.ply`` against a GT mesh or point cloud (``--gt``): accuracy,
  completeness, Chamfer, precision / recall / F1 at ``--threshold`` (default 1 % of the GT
  bounding-box diagonal), cropped to ``--box`` or to the scene's ``meta.json`` scoring box
  (``--scene``); plus PSNR / SSIM / LPIPS of ``OUT/renders/test`` against ``renders/test_gt``.
* ``dtu``: ``--gt`` = the Offical_DTU_Dataset folder, ``--scene`` = the scan folder (cameras.npz,
  mask/), ``--scan`` = its id (default: from the folder name); ``--no-cull`` for PGSR's convention.
* ``tnt``: ``--gt`` = the scene's GT folder; ``--scene-name`` = its name (default: the folder's).
* ``nerf``: ``--gt`` = the GT mesh, ``--scene`` = the scene folder (its test cameras).
* ``mip360``: image metrics only.

Results are merged into ``OUT/metrics.json`` under ``"eval"`` (other keys are left alone).
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

from triags.errors import ConfigError, DatasetError
from triags.outputs import write_json

PROTOCOLS = ("generic", "dtu", "tnt", "nerf", "mip360")


def add_arguments(p) -> None:
    p.add_argument("run_dir", metavar="OUT", help="a run directory written by `triags train`")
    p.add_argument(
        "--gt", help="ground truth: mesh / points (generic, nerf) or GT folder (dtu, tnt)"
    )
    p.add_argument("--protocol", choices=PROTOCOLS, default="generic")
    p.add_argument("--scene", help="the scene folder (scoring box, cameras, masks)")
    p.add_argument("--mesh", help="mesh to score (default OUT/mesh.ply)")
    p.add_argument("--threshold", type=float, help="generic: F1 distance threshold")
    p.add_argument("--box", help="generic: crop box 'x0,y0,z0,x1,y1,z1' (default: the scene's)")
    p.add_argument("--samples", type=int, default=200_000, help="generic: points per mesh")
    p.add_argument(
        "--distance",
        choices=["surface", "points"],
        default="surface",
        help="generic: measure to the other side's triangles (exact) or to its "
        "nearest sample (point-to-point, has a sampling floor)",
    )
    p.add_argument("--scan", type=int, help="dtu: scan id")
    p.add_argument("--no-cull", action="store_true", help="dtu: skip mask culling (PGSR)")
    p.add_argument("--scene-name", help="tnt: scene name (names the GT files)")
    p.add_argument("--tau", type=float, help="tnt: threshold (default: the official value)")
    p.add_argument("--lpips", choices=("3dgs", "lpips", "none"), default="3dgs")


def _scene_box(scene: str | None):
    if not scene:
        return None
    meta = os.path.join(scene, "meta.json")
    if not os.path.isfile(meta):
        return None
    with open(meta) as f:
        box = json.load(f).get("scoring_box")
    return None if box is None else (np.array(box[0]), np.array(box[1]))


def _parse_box(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError as e:
        raise ConfigError(f"--box {text!r}: expected six comma-separated numbers") from e
    if len(v) != 6:
        raise ConfigError(f"--box {text!r}: expected six numbers, got {len(v)}")
    return np.array(v[:3]), np.array(v[3:])


def _images(run_dir: str, lpips: str | None):
    from triags.eval.images import score_image_dirs

    rd, gd = (os.path.join(run_dir, "renders", s) for s in ("test", "test_gt"))
    if not (os.path.isdir(rd) and os.path.isdir(gd)):
        return None
    r = score_image_dirs(rd, gd, lpips=lpips)
    write_json(os.path.join(run_dir, "per_view.json"), r["per_view"], "per-view scores")
    return {k: v for k, v in r.items() if k != "per_view"}


def evaluate_run(args) -> dict:
    """The ``eval`` block for a run directory (see the module docstring)."""
    run_dir = args.run_dir
    if not os.path.isdir(run_dir):
        raise DatasetError(f"{run_dir}: run directory not found")
    mesh = args.mesh or os.path.join(run_dir, "mesh.ply")
    lpips = None if args.lpips == "none" else args.lpips
    out: dict = {"protocol": args.protocol}
    if args.protocol != "mip360" and not args.gt:
        raise ConfigError(f"--protocol {args.protocol} needs --gt")
    if args.protocol == "generic":
        from triags.eval.geometry import read_points, score_geometry

        box = _parse_box(args.box) if args.box else _scene_box(args.scene)
        thr = args.threshold
        if thr is None:
            g = read_points(args.gt)
            thr = 0.01 * float(np.linalg.norm(g.max(0) - g.min(0)))
            out["threshold_rule"] = "1% of the GT bounding-box diagonal"
        out["geometry"] = score_geometry(
            mesh, args.gt, threshold=thr, box=box, n_samples=args.samples, distance=args.distance
        )
    elif args.protocol == "dtu":
        from triags.eval.dtu import evaluate_scan

        if not args.scene:
            raise ConfigError("--protocol dtu needs --scene (the scan folder with cameras.npz)")
        scan = args.scan
        if scan is None:
            m = re.search(r"scan(\d+)", os.path.basename(os.path.normpath(args.scene)))
            if not m:
                raise ConfigError(f"{args.scene}: cannot tell the scan id; pass --scan")
            scan = int(m.group(1))
        out["dtu"] = evaluate_scan(
            mesh,
            scan,
            args.scene,
            args.gt,
            os.path.join(run_dir, "eval_dtu"),
            cull=not args.no_cull,
        )
    elif args.protocol == "tnt":
        from triags.eval.tnt import evaluate_scene

        name = args.scene_name or os.path.basename(os.path.normpath(args.gt))
        r = evaluate_scene(mesh, name, args.gt, os.path.join(run_dir, "eval_tnt"), tau=args.tau)
        out["tnt"] = {k: v for k, v in r.items() if not k.startswith("transform")}
    elif args.protocol == "nerf":
        from triags.data import load_scene
        from triags.eval.nerf import evaluate_mesh

        if not args.scene:
            raise ConfigError("--protocol nerf needs --scene (for its test cameras)")
        out["nerf"] = evaluate_mesh(
            mesh,
            args.gt,
            load_scene(args.scene).test_cameras,
            out_dir=os.path.join(run_dir, "eval_nerf"),
        )
    img = _images(run_dir, lpips)
    if img is not None:
        out["images"] = img
    return out


def run(args) -> int:
    result = evaluate_run(args)
    path = os.path.join(args.run_dir, "metrics.json")
    metrics = {}
    if os.path.isfile(path):
        try:
            with open(path) as f:
                metrics = json.load(f)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e}); move it away to re-score") from e
    metrics["eval"] = result
    write_json(path, metrics, "metrics", default=float)
    print(json.dumps(result, indent=2, default=float))
    return 0
