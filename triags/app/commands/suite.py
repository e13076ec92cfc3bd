"""``triags suite``: train, mesh and score every scene of a benchmark, then print the paper's
tables (:mod:`triags.app.suite` says what is read and written)."""

from __future__ import annotations

import argparse

from triags.app.suite import DATASETS, DEFAULT_TRAIN, run_suite


def add_arguments(p) -> None:
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--root", required=True, help="folder holding one sub-folder per scene")
    p.add_argument("-o", "--out", required=True, help="output folder (one run dir per scene)")
    p.add_argument("--method", default="triags", help="method preset (triags, pgsr, radegs, 3dgs)")
    p.add_argument("--scenes", nargs="+", help="only these scenes (DTU: 24 or scan24)")
    p.add_argument(
        "--gt-root",
        help="ground-truth folder (DTU: Offical_DTU_Dataset; TnT: one "
        "sub-folder per scene; NeRF: <scene>/<scene>.ply)",
    )
    p.add_argument("--iterations", type=int, help="training iterations (default: the preset's)")
    p.add_argument("--downscale", type=int, help="image downscale (default: the paper's)")
    p.add_argument(
        "--no-cull",
        action="store_true",
        help="DTU: skip mask culling (the PGSR convention); default culls (2DGS)",
    )
    p.add_argument(
        "--dtu-density",
        type=float,
        default=0.2,
        help="DTU sampling/thinning step in mm (the protocol's 0.2; coarser only for "
        "quick checks, and it is printed in the table)",
    )
    p.add_argument(
        "--dtu-dilation",
        type=int,
        default=24,
        help="DTU mask dilation radius in px (the protocol's 24, at 1600x1200)",
    )
    p.add_argument("--tau", type=float, help="TnT threshold for scenes without an official tau")
    p.add_argument(
        "--tnt-points",
        choices=("vertices", "vertices+centroids"),
        default="vertices",
        help="TnT: mesh to points as the official toolbox / PGSR (vertices) or 2DGS",
    )
    p.add_argument("--nerf-points", type=int, default=2_500_000)
    p.add_argument("--nerf-squared", action="store_true", help="NeRF CD with squared distances")
    p.add_argument("--nerf-combine", choices=("sum", "mean"), default="sum")
    p.add_argument("--lpips", choices=("3dgs", "lpips", "none"), default="3dgs")
    p.add_argument("--ablation-k", type=int, nargs="+", help="TnT: also run these k values")
    p.add_argument("--jobs", type=int, help="scenes in parallel (default: one per visible GPU)")
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="dispatch scenes to Ray ('local', 'auto', or ray://host:port)",
    )
    p.add_argument("--force", action="store_true", help="retrain and rescore finished scenes")
    p.add_argument("--rescore", action="store_true", help="rescore without retraining")
    p.add_argument("--train-fn", default=DEFAULT_TRAIN, help=argparse.SUPPRESS)


def run(args) -> int:
    score_opts = {
        "cull": not args.no_cull,
        "density": args.dtu_density,
        "dilation": args.dtu_dilation,
        "tau": args.tau,
        "points": args.tnt_points,
        "n_points": args.nerf_points,
        "squared": args.nerf_squared,
        "combine": args.nerf_combine,
        "lpips": None if args.lpips == "none" else args.lpips,
    }
    res = run_suite(
        args.dataset,
        args.root,
        args.out,
        method=args.method,
        scenes=args.scenes,
        gt_root=args.gt_root,
        train_fn=args.train_fn,
        iterations=args.iterations,
        downscale=args.downscale,
        score_opts=score_opts,
        jobs=args.jobs,
        ray_address=args.ray,
        force=args.force,
        rescore=args.rescore,
        ablation_k=args.ablation_k,
    )
    with open(res["markdown"]) as f:
        print(f.read())
    print(f"tables: {res['markdown']}, {res['csv']}")
    return 0 if all(r.get("status") == "done" for r in res["rows"]) else 1
