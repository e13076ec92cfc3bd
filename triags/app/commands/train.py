"""``triags train SCENE -o OUT``: train, mesh, score and report in one command.

Examples::

    triags train data/scan24 -o runs/scan24                  # preset from the folder (dtu)
    triags train data/lego -o runs/lego --method 3dgs --eval # held-out test views
    triags train data/scan24 -o runs/scan24 --resume         # continue a killed run
"""

from __future__ import annotations

import argparse
import json

from triags.train.config import DATASET_PRESETS, DEFAULT_METHOD, METHODS


def _kv(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k, json.loads(v)
    except json.JSONDecodeError:
        return k, v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Train Gaussians on a scene folder (COLMAP, DTU, Blender, Tanks and Temples, "
        "Mip-NeRF 360, nerfstudio), then fuse a mesh and write OUT/{point_cloud.ply, mesh.ply, "
        "metrics.json, report.html, config.json, checkpoints/, renders/, log.csv}.\n\n"
        "On a CPU the 'cpu' scale applies unless you pass --iterations/-r yourself: 3000 "
        "steps, images at most 256 px wide."
    )
    p.add_argument("scene", help="scene folder (its layout is detected)")
    p.add_argument("-o", "--out", required=True, help="run folder to write (created)")
    p.add_argument(
        "--method",
        choices=list(METHODS),
        default=None,
        help="3dgs: photometric only; radegs: + depth-normal consistency; "
        "pgsr: + multi-view geometry/NCC; triags: + triangulation consensus "
        f"(default: {DEFAULT_METHOD}; with --resume, the run's own)",
    )
    p.add_argument(
        "--preset",
        choices=["auto", "none", *DATASET_PRESETS],
        default=None,
        help="dataset recipe (resolution, schedule, appearance model); auto (the "
        "default) picks it from the scene's layout",
    )
    p.add_argument("--iterations", type=int, default=None, help="training steps")
    p.add_argument(
        "-r",
        "--resolution",
        type=int,
        default=None,
        dest="downscale",
        help="downscale images by this integer factor",
    )
    p.add_argument(
        "--eval",
        action="store_true",
        default=None,
        dest="eval_split",
        help="hold out test views (every 8th; Blender's test split)",
    )
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in OUT from its newest checkpoint; --iterations may "
        "extend it, options that would change what was trained are refused",
    )
    p.add_argument(
        "--pose-opt",
        choices=["on", "off"],
        default=None,
        help="correct the cameras' poses while training (default off; the refined poses go to "
        "OUT/cameras_refined.json and into the mesh)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="clear OUT first (only a triags run folder); without it a non-empty OUT is refused",
    )
    p.add_argument("--no-mesh", action="store_true", help="skip TSDF meshing at the end")
    p.add_argument(
        "--no-cpu-scale",
        action="store_true",
        help="on CPU, use the full recipe instead of the reduced 'cpu' scale",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument(
        "--set",
        type=_kv,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config key, e.g. --set lambda_depth_normal=0.1 "
        "--set mesh='{\"resolution\": 384}' (repeatable)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from triags.app.pipeline import run_pipeline

    ov = dict(args.set)
    if args.pose_opt is not None:
        ov["pose_opt"] = args.pose_opt == "on"
    if args.seed is not None:
        ov["seed"] = args.seed
    m = run_pipeline(
        args.scene,
        args.out,
        method=args.method,
        preset=args.preset,
        iterations=args.iterations,
        downscale=args.downscale,
        eval_split=args.eval_split,
        device=args.device,
        resume=args.resume,
        overwrite=args.overwrite,
        mesh=not args.no_mesh,
        overrides=ov,
        progress=not args.quiet,
        cpu_scale=False if args.no_cpu_scale else None,
    )
    print(summary(m, args.out))
    return 0


def summary(m: dict, out) -> str:
    im, geo, tr = m.get("images") or {}, m.get("geometry") or {}, m.get("train") or {}
    lines = [
        f"run folder: {out}",
        f"  {im.get('split', 'test')} views: PSNR {im.get('psnr', float('nan')):.2f} dB, "
        f"SSIM {im.get('ssim', float('nan')):.4f}, LPIPS "
        + (
            f"{im['lpips']:.4f}"
            if im.get("lpips") is not None
            else "n/a (no local VGG/LPIPS weights; see metrics.json)"
        ),
        f"  training: {tr.get('seconds', 0):.0f} s, {tr.get('its_per_s', 0):.1f} it/s, "
        f"{tr.get('n_gaussians', 0)} Gaussians",
    ]
    if "chamfer" in geo:
        lines.append(
            f"  mesh: Chamfer {geo['chamfer']:.4f} (acc {geo['accuracy']:.4f}, comp "
            f"{geo['completeness']:.4f}), F1 {geo['f1']:.3f} @ {geo['threshold']:.4g}"
        )
    elif geo:
        lines.append(f"  mesh: {geo.get('status')}")
    lines.append(f"  report: {out}/report.html")
    return "\n".join(lines)
