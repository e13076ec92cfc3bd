"""How much of the unseeded background the swept ray points reach, and how well, on synthetic
scenes with exact depth (issue 15): the initialisation alone, no training.

    python bench/sweep_check.py SCENE [SCENE ...]            # every 6th view, the defaults
    python bench/sweep_check.py S --std 0.01,0.005 --radius 3,5 --views 8

Per scene (a ``triags synth`` folder: its ``depth/`` and ``mask/`` give the truth) and per
gate setting: of the background pixels that ``triags.model.init`` would draw as candidates
(away from every SfM point), the share whose plane sweep keeps a depth, and those depths'
median |relative error| against the exact depth map and share within 1%. The scene is read
at its own size (no downscale), as ``bench/ablation.py`` trains it. Prints a table; writes
nothing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def check(scene_dir: Path, stds, radii, n_views: int, per_view: int, seed: int) -> list[dict]:
    import imageio.v2 as imageio
    import torch

    from triags.data import load_scene
    from triags.model import init as I

    scene = load_scene(scene_dir)
    cams = list(scene.train_cameras)
    pts = torch.as_tensor(np.asarray(scene.points, np.float64))
    greys: dict[int, torch.Tensor] = {}

    def grey(cam):
        if id(cam) not in greys:
            greys[id(cam)] = scene.image(cam)[..., :3].float().mean(-1).contiguous()
        return greys[id(cam)]

    rng = np.random.default_rng(seed)
    rows = {(s, r): [0, []] for s in stds for r in radii}
    step = max(1, len(cams) // n_views)
    for i in range(0, len(cams), step):
        cam = cams[i]
        stem = Path(cam.name).stem
        truth = np.load(scene_dir / "depth" / f"{stem}.npy")
        mask = imageio.imread(scene_dir / "mask" / f"{stem}.png") > 127
        mask = mask[..., 0] if mask.ndim == 3 else mask
        if truth.shape != (cam.height, cam.width):
            raise SystemExit(f"{scene_dir}: depth {truth.shape} is not the view's size")
        seen = I.seen_points(cam, pts)
        if seen is None:
            continue
        uv_seen, lo, hi = seen
        ix, iy = I._unseeded_pixels(cam, uv_seen, per_view, rng)
        bg = ~mask[iy, ix] & (truth[iy, ix] > 0)  # background the truth has a depth for
        ix, iy = ix[bg], iy[bg]
        nbs = [cams[j] for j in I._neighbours(cams, i, 4)]
        for r in radii:
            depths, score, std = I.sweep_depths(cam, nbs, grey, ix, iy, lo, 1.5 * hi, radius=r)
            for s in stds:
                ok, best = I.distinct_peaks(score, std, s, 0.6, 0.3)
                keep = torch.nonzero(ok)[:, 0].numpy()
                d = I._refine(depths, score[keep], best[keep])
                g = truth[iy[keep], ix[keep]]
                rows[(s, r)][0] += len(ix)
                rows[(s, r)][1].extend(((d - g) / g).tolist())
    out = []
    for (s, r), (n, rel) in rows.items():
        rel = np.abs(np.asarray(rel))
        out.append(
            {
                "scene": scene_dir.name,
                "size": f"{cams[0].width}x{cams[0].height}",
                "min_std": s,
                "radius": r,
                "candidates": n,
                "seeded": len(rel) / max(n, 1),
                "median_rel": float(np.median(rel)) if len(rel) else float("nan"),
                "within_1pct": float((rel < 0.01).mean()) if len(rel) else 0.0,
            }
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--std", default="0.01", help="init_ray_min_std values")
    ap.add_argument("--radius", default="3", help="patch radii (3: the 7x7 patch of init)")
    ap.add_argument("--views", type=int, default=8, help="views checked per scene")
    ap.add_argument("--per-view", type=int, default=200, help="candidate pixels per view")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    stds = [float(x) for x in a.std.split(",")]
    radii = [int(x) for x in a.radius.split(",")]
    print("| scene | size | min_std | patch | candidates | seeded | median error | within 1% |")
    print("|---|---|---|---|---|---|---|---|")
    for sd in a.scenes:
        if not (sd / "depth").is_dir() or not (sd / "mask").is_dir():
            raise SystemExit(f"{sd}: not a triags synth scene (needs depth/ and mask/)")
        for r in check(sd, stds, radii, a.views, a.per_view, a.seed):
            print(
                f"| {r['scene']} | {r['size']} | {r['min_std']} | {2 * r['radius'] + 1} "
                f"| {r['candidates']} | {100 * r['seeded']:.1f}% | {100 * r['median_rel']:.2f}% "
                f"| {100 * r['within_1pct']:.0f}% |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
