"""``triags train SCENE -o OUT``: train, mesh, score and report in one command.

Examples::

    triags train data/scan24 -o runs/scan24                  # preset from the folder (dtu)
    triags train data/lego -o runs/lego --method 3dgs --eval # held-out test views
    triags train data/scan24 -o runs/scan24 --resume         # continue a killed run
"""

from __future__ import annotations

import argparse
import json

from triags.train.config import DATASET_PRESETS, DEFAULT_METHOD, MASK_MODES, METHODS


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
    add_train_arguments(p)


def add_train_arguments(p: argparse.ArgumentParser, crop_default: str | None = None) -> None:
    """The training flags, shared by ``train`` and ``run``."""
    p.add_argument(
        "--crop",
        default=crop_default,
        help="box the mesh is made of: 'auto' (around the SfM points most cameras look at), "
        "'x0,y0,z0,x1,y1,z1' in scene units, or 'none' (the cameras' focus sphere)"
        + (f"; default {crop_default}" if crop_default else ""),
    )
    p.add_argument(
        "--method",
        choices=list(METHODS),
        default=None,
        help="3dgs: photometric only; radegs: + depth-normal consistency; "
        "pgsr: + multi-view geometry/NCC; triags: + triangulation consensus. "
        f"Default {DEFAULT_METHOD} (with --resume, the run's own): measured on a CPU, pgsr and "
        "triags take 1.7-2.1x its time per step; they beat it on triags' own synthetic scenes "
        "(-38%% Chamfer) and tie it on real photographs (test PSNR within 0.4 dB; no ground "
        "truth geometry there), so radegs gives the best mesh per minute measured so far "
        "(bench/RESULTS.md)",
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
    p.add_argument(
        "--skip-missing",
        action="store_true",
        help="train on the images present when the scene names some that are missing "
        "(nerfstudio transforms.json frames, COLMAP model images); default: an error",
    )
    p.add_argument(
        "--mask-mode",
        choices=list(MASK_MODES),
        default=None,
        help="what the scene's masks (a COLMAP masks/ or mask/ folder, DTU mask/, RGBA alpha) "
        "do: background = the pixels outside become the background colour, so only the "
        "object is reconstructed; ignore = they are left out of the photometric loss; mesh = "
        "train on the full images, masks only bound the mesh fusion (DTU convention); off = "
        "masks unused; auto (default) = background for COLMAP scenes with a masks/ folder, "
        "else mesh. With masks the mesh is carved to their visual hull (--set mesh="
        "'{\"carve\": false}' keeps everything)",
    )
    p.add_argument(
        "--invert-masks",
        action="store_true",
        default=None,
        help="the mask files are white on the background (and black on the object): flip them",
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
        help="correct the cameras' poses while training (default: by the scene, on for "
        "COLMAP-layout / `triags process` scenes and synthetic scenes with pose noise, off for "
        "exact-pose synthetic, DTU and Blender scenes; the refined poses go to "
        "OUT/cameras_refined.json and into the mesh)",
    )
    p.add_argument(
        "--pose-focal",
        choices=["on", "off"],
        default=None,
        help="with pose correction, also refine one focal length shared by every view "
        "(principal point held; default off)",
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
    p.add_argument(
        "--view",
        action="store_true",
        help="watch it train in the browser (viser, http://127.0.0.1:PORT): the Gaussians and "
        "the loss, redrawn every ~1.5 s, then the finished run; Ctrl-C closes it at the end",
    )
    p.add_argument(
        "--view-port",
        type=int,
        default=8080,
        help="port of --view (default 8080, or the next free)",
    )


def train_overrides(args) -> dict:
    """Config overrides from the training flags (absent flags: a resumed run keeps its own)."""
    ov = dict(args.set)
    if args.crop is not None:
        from triags.mesh.crop import parse_crop

        mesh_ov = dict(ov.get("mesh") or {})
        mesh_ov["crop"] = parse_crop(args.crop)
        ov["mesh"] = mesh_ov
    if args.pose_opt is not None:
        ov["pose_opt"] = args.pose_opt == "on"
    if getattr(args, "pose_focal", None) is not None:
        ov["pose_focal"] = args.pose_focal == "on"
    if args.seed is not None:
        ov["seed"] = args.seed
    if args.mask_mode is not None:
        ov["mask_mode"] = args.mask_mode
    if args.invert_masks:  # absent: a resumed run keeps its own
        ov["invert_masks"] = True
    if args.skip_missing:  # absent: a resumed run keeps its own
        ov["skip_missing"] = True
    return ov


def run(args) -> int:
    m = train_scene(args, args.scene, args.out)
    print(summary(m, args.out))
    return 0


def train_scene(args, scene, out, on_step=None) -> dict:
    from triags.app.pipeline import run_pipeline

    if getattr(args, "view", False) and on_step is None:
        return _train_with_view(args, scene, out)
    return run_pipeline(
        scene,
        out,
        method=args.method,
        preset=args.preset,
        iterations=args.iterations,
        downscale=args.downscale,
        eval_split=args.eval_split,
        device=args.device,
        resume=args.resume,
        overwrite=args.overwrite,
        mesh=not args.no_mesh,
        overrides=train_overrides(args),
        progress=not args.quiet,
        cpu_scale=False if args.no_cpu_scale else None,
        on_step=on_step,
    )


def _train_with_view(args, scene, out) -> dict:
    """``--view``: train with the live viewer as the step hook, then show the finished run
    until Ctrl-C."""
    from triags.app.viewer import LiveView, ViewerServer

    viewer = ViewerServer(port=args.view_port)
    try:
        print(f"live view: {viewer.url}", flush=True)
        live = LiveView(viewer)
        m = train_scene(args, scene, out, on_step=live)
        try:
            live.finish(out)
        except Exception as e:  # the run is written; a viewer failure must not hide that
            print(f"live view: cannot show the finished run ({e})", flush=True)
        print(f"live view: the finished run is at {viewer.url} (Ctrl-C to stop)", flush=True)
        viewer.wait()
        return m
    finally:
        viewer.stop()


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
