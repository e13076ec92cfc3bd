"""``triags synth OUT --layout dtu|blender --seed N ...``: write a ground-truth synthetic scene."""

from __future__ import annotations

import argparse
import logging
import sys


def _pose_noise(text: str) -> tuple[float, float | None]:
    """``DEG`` or ``DEG,TRANS`` -> (degrees, scene units or None)."""
    parts = text.split(",")
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        vals = []
    if len(vals) not in (1, 2) or any(v < 0 for v in vals):
        raise argparse.ArgumentTypeError(
            f"--pose-noise takes DEG or DEG,TRANS (non-negative numbers), got {text!r}"
        )
    return vals[0], (vals[1] if len(vals) == 2 else None)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output scene folder (created)")
    p.add_argument(
        "--layout",
        choices=("dtu", "blender"),
        default="dtu",
        help="dtu: frontal views over a ground plane (COLMAP + DTU files); "
        "blender: 360 views on transparent background (NeRF-Synthetic JSON)",
    )
    p.add_argument("--seed", type=int, default=0, help="object, texture and camera seed")
    p.add_argument("--width", type=int, default=200)
    p.add_argument("--height", type=int, default=150)
    p.add_argument(
        "--views",
        type=int,
        default=None,
        help="number of (training) views (default 49 dtu, 100 blender)",
    )
    p.add_argument("--test-views", type=int, default=None, help="blender test views")
    p.add_argument("--supersample", type=int, default=2, help="rays per pixel edge (anti-aliasing)")
    p.add_argument(
        "--pose-noise",
        type=_pose_noise,
        default=None,
        metavar="DEG[,TRANS]",
        help="noise on the written poses: rotation std in degrees and, optionally, camera-centre "
        "std in scene units (the exact poses stay in meta.json for scoring); the same as "
        "--pose-noise-deg DEG --pose-noise-trans TRANS",
    )
    p.add_argument(
        "--pose-noise-deg",
        type=float,
        default=0.0,
        help="std of the rotation noise put on the written poses (degrees)",
    )
    p.add_argument(
        "--pose-noise-trans",
        type=float,
        default=0.0,
        help="std of the camera-centre noise on the written poses (scene units)",
    )
    p.add_argument(
        "--sparse-on",
        choices=["near", "object"],
        default="near",
        help="where the SfM-like points lie: the objects and the ground near them (default), "
        "or the objects only, as SfM gives when the ground is too plain to match",
    )
    p.add_argument(
        "--objects",
        choices=["tabletop", "statue", "blocks"],
        default="tabletop",
        help="object family: five small parts (default), one tall figure on a plinth, or "
        "boxes and cylinders with one stacked",
    )
    p.add_argument(
        "--ground-texture",
        type=float,
        default=1.0,
        metavar="S",
        help="texture strength of the ground (and wall), 0 plain to 1 full (default 1; dtu)",
    )
    p.add_argument(
        "--back-wall",
        action="store_true",
        help="a textured wall behind the objects: background at a second depth (dtu)",
    )


def run(args) -> int:
    from triags.data.synthetic import make_scene

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    deg, trans = args.pose_noise_deg, args.pose_noise_trans
    if args.pose_noise is not None:
        if deg or trans:
            print(
                "triags synth: give --pose-noise or --pose-noise-deg/--pose-noise-trans, not both",
                file=sys.stderr,
            )
            return 2
        deg, trans = args.pose_noise[0], args.pose_noise[1] or 0.0
    out = make_scene(
        args.out,
        layout=args.layout,
        seed=args.seed,
        width=args.width,
        height=args.height,
        n_views=args.views,
        n_test=args.test_views,
        supersample=args.supersample,
        pose_noise_deg=deg,
        pose_noise_trans=trans,
        sparse_on=args.sparse_on,
        objects=args.objects,
        ground_texture=args.ground_texture,
        back_wall=args.back_wall,
    )
    print(out)
    return 0
