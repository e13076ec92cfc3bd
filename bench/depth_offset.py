"""Signed error of a trained run's rendered median depth against the scene's exact depth maps.

For synthetic scenes (``triags synth`` / ``bench/ablation.py`` runs), which ship exact z-depth per
view: renders every ``--every``-th training view of each run, keeps masked pixels with alpha > 0.5,
and reports the median signed error (positive = the rendered surface lies *behind* the true one)
and the mean absolute error, in world units and in pixel footprints (depth / fx) at the object.
This is the "inward offset" of bench/RESULTS.md.

    python bench/depth_offset.py /tmp/ablation/runs/dtu0/3dgs /tmp/ablation/runs/dtu0/triags_k12
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def depth_offset(run_dir: Path, every: int = 4) -> dict:
    from triags.app.pipeline import load_run
    from triags.data.synthetic import exact_depth_paths
    from triags.render import render_camera

    cfg, scene, model = load_run(run_dir, "cpu")
    depth_of = exact_depth_paths(cfg.scene_path)
    err, foot = [], []
    for cam in scene.train_cameras[::every]:
        with torch.no_grad():
            r = render_camera(
                model.render_inputs(use_filter_3d=cfg.filter_3d),
                cam,
                scene.background,
                backend=cfg.backend,
                kernel_size=cfg.kernel_size,
            )
        H, W = r.median_depth.shape[:2]
        gt = np.load(depth_of[cam.name]).astype(np.float64)
        if gt.shape != (H, W):  # exact depth exists only at the pixel centres it was cast at
            raise SystemExit(
                f"depth_offset: {run_dir} trained at {W}x{H}, its scene's exact depth "
                f"is {gt.shape[1]}x{gt.shape[0]}: compare runs trained at full size"
            )
        keep = np.isfinite(gt) & (gt > 0) & (r.alpha[..., 0].numpy() > 0.5)
        mask = scene.mask(cam)
        if mask is not None:
            keep &= mask.cpu().numpy().astype(bool).reshape(H, W)
        err.append((r.median_depth[..., 0].numpy() - gt)[keep])
        foot.append(gt[keep] / cam.fx)
    e, fp = np.concatenate(err), float(np.median(np.concatenate(foot)))
    med = float(np.median(e))
    return {
        "run": str(run_dir),
        "method": cfg.method,
        "resolution": [W, H],
        "pixels": int(e.size),
        "median_signed": med,
        "mean_abs": float(np.mean(np.abs(e))),
        "footprint": fp,
        "median_signed_px": med / fp,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--every", type=int, default=4, help="use every n-th training view")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args(argv)
    from triags.errors import TriagsError

    try:
        rows = [depth_offset(r, args.every) for r in args.runs]
    except TriagsError as e:  # a missing run folder or a scene without exact depth: say which
        raise SystemExit(f"depth_offset: {e}") from None
    print("| run | method | size | median signed error | in footprints | mean abs error |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['run']} | {r['method']} | {r['resolution'][0]}x{r['resolution'][1]} | "
            f"{r['median_signed']:+.5f} | {r['median_signed_px']:+.2f} | {r['mean_abs']:.5f} |"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
