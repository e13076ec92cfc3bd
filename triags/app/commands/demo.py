"""``triags demo``: the whole product in one command, on a scene with exact ground truth.

Makes a DTU-like synthetic scene (textured objects on a ground plane, 49 views, masks, a
ground-truth mesh), trains RaDe-GS on it, fuses a mesh, scores it against the ground truth and
writes the report. Sized to finish in a few minutes on a 2-core CPU.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from triags.train.config import DEFAULT_METHOD, METHODS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Make a DTU-like synthetic scene, train on it, mesh it, score the mesh "
        "against the exact ground truth and write a report. Prints where "
        "everything went."
    )
    p.add_argument(
        "-o",
        "--out",
        default="triags_demo",
        help="folder for the scene and the run (default ./triags_demo)",
    )
    p.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS))
    p.add_argument("--iterations", type=int, default=1500)
    p.add_argument("--width", type=int, default=160, help="image width (height is 3/4 of it)")
    p.add_argument("--views", type=int, default=49)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from triags.app.commands.train import summary
    from triags.app.pipeline import run_pipeline
    from triags.data.synthetic import make_scene

    root = Path(args.out).expanduser()
    scene_dir = root / "scene"
    w = int(args.width)
    h = int(round(w * 0.75))
    if not (scene_dir / "meta.json").is_file():
        print(
            f"[triags] writing a synthetic DTU-like scene ({args.views} views, {w}x{h}) to "
            f"{scene_dir}",
            flush=True,
        )
        make_scene(
            scene_dir,
            layout="dtu",
            seed=args.seed,
            width=w,
            height=h,
            n_views=args.views,
            n_gt_points=50_000,
        )
    run_dir = root / f"run_{args.method}"
    m = run_pipeline(
        scene_dir,
        run_dir,
        method=args.method,
        preset="auto",
        iterations=args.iterations,
        device=args.device,
        eval_split=True,
        # constant lighting: the per-image appearance network has nothing to learn
        overrides={
            "seed": args.seed,
            "use_decoupled_appearance": False,
            # the object is several separate parts: keep them all
            "mesh": {"num_cluster": 50},
        },
        # the demo's own folder: each demo run replaces the last one
        overwrite=True,
        progress=not args.quiet,
    )
    print(summary(m, run_dir))
    print(f"  scene with ground truth: {scene_dir} (gt_mesh.ply, gt_points.ply)")
    print(f"  open {run_dir / 'report.html'} in a browser")
    return 0
