"""``triags mesh RUN_DIR``: fuse a trained run's median depth maps into a mesh (TSDF)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Render the median depth of every training view of a trained run "
        "(RUN_DIR/point_cloud.ply + config.json), fuse it with a TSDF and write "
        "RUN_DIR/mesh.ply (or -o). Voxel size and truncation follow the scene's "
        "scale unless given."
    )
    p.add_argument("run_dir", help="a folder written by 'triags train'")
    p.add_argument(
        "-o", "--out", default=None, help="mesh file to write (default RUN_DIR/mesh.ply)"
    )
    p.add_argument("--voxel-size", type=float, default=None, help="TSDF voxel (scene units)")
    p.add_argument("--sdf-trunc", type=float, default=None, help="truncation (default 5 voxels)")
    p.add_argument(
        "--depth-trunc",
        type=float,
        default=None,
        help="ignore depth beyond this (default 2x the focus-sphere radius)",
    )
    p.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="voxels across the object when --voxel-size is not given",
    )
    p.add_argument(
        "--num-cluster",
        type=int,
        default=None,
        help="keep clusters as large as the n-th largest (1 = the largest only)",
    )
    p.add_argument(
        "--consistency",
        type=int,
        default=None,
        metavar="N",
        help="fuse a pixel's depth only where at least N of its neighbouring views confirm it "
        "(multi-view consistency, as MVS fusion; 0: off, the default)",
    )
    p.add_argument(
        "--single-layer",
        type=float,
        default=None,
        metavar="REL",
        help="do not fuse pixels whose median and expected depths differ by more than REL of "
        "the depth (rays through a floating layer; fewer floaters, more holes; how far a "
        "model's surfaces are single-layer varies: a warning says when most pixels go; 0: off, "
        "the default)",
    )
    p.add_argument(
        "--crop",
        default=None,
        help="box to mesh: 'auto', 'x0,y0,z0,x1,y1,z1' or 'none'; default: the run's own "
        "(RUN_DIR/crop.json, e.g. as saved by 'triags view')",
    )
    p.add_argument("--unbounded", action="store_true", help="360 scenes: no focus-sphere crop")
    p.add_argument("--no-color", action="store_true", help="fuse geometry only")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from triags.app.pipeline import mesh_run

    ov = {
        k: v
        for k, v in {
            "voxel_size": args.voxel_size,
            "sdf_trunc": args.sdf_trunc,
            "depth_trunc": args.depth_trunc,
            "resolution": args.resolution,
            "num_cluster": args.num_cluster,
            "consistency_views": args.consistency,
            "spread_max_rel": args.single_layer,
        }.items()
        if v is not None
    }
    if args.crop is not None:
        from triags.mesh.crop import parse_crop

        ov["crop"] = parse_crop(args.crop)
    if args.unbounded:
        ov["unbounded"] = True
    if args.no_color:
        ov["color"] = False
    info = mesh_run(
        args.run_dir, args.out, device=args.device, overrides=ov, progress=not args.quiet
    )
    print(
        f"mesh: {info['path']} ({info['triangles']} triangles, voxel "
        f"{info['tsdf']['voxel_size']:.4g})"
    )
    geo = info.get("geometry") or {}
    if "chamfer" in geo:
        print(f"  Chamfer {geo['chamfer']:.4f}, F1 {geo['f1']:.3f} @ {geo['threshold']:.4g}")
    return 0
