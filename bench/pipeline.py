"""Pipeline benchmark: 3dgs vs radegs on seeded synthetic scenes, and the training-step speed.

    python bench/pipeline.py                 # both parts, writes bench/results/pipeline.md
    python bench/pipeline.py --quick         # smaller scenes / fewer steps (a smoke run)
    python bench/pipeline.py --step-only     # only the 256x192 / 20k-Gaussian step timing

Part 1 trains each (scene, method) in its own process (so peak memory is per run) through
``run_pipeline`` and reports training time, it/s, Gaussian count, peak RSS, test PSNR/SSIM,
mesh Chamfer and F1 against the exact ground truth.

Part 2 times full training steps (render with depth and normals, photometric + depth-normal
losses, backward, Adam) at 256x192 with 20k Gaussians and no densification, split by phase.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_paths import work_dir  # noqa: E402


def _scene(work: Path, layout: str, seed: int, width: int, views: int | None) -> Path:
    from triags.data.synthetic import make_scene

    d = work / f"{layout}_s{seed}_{width}"
    if not (d / "meta.json").is_file():
        make_scene(
            d,
            layout=layout,
            seed=seed,
            width=width,
            height=width * 3 // 4 if layout == "dtu" else width,
            n_views=views,
            n_gt_points=50_000,
        )
    return d


def one_run(scene: str, method: str, out: str, iterations: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from triags.app.pipeline import run_pipeline

    return run_pipeline(
        scene,
        out,
        method=method,
        iterations=iterations,
        eval_split=True,
        progress=False,
        overrides={"use_decoupled_appearance": False, "mesh": {"num_cluster": 50}},
    )


def step_timing(
    work: Path, threads: int, n_gauss: int = 20000, steps: int = 30, sh_degree: int = 3
) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from triags.data import load_scene
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    sc = load_scene(_scene(work, "dtu", 0, 256, 49))
    # 20k Gaussians on the scene's surface points (jittered copies): a realistic screen coverage
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(sc.points), n_gauss)
    sc.points = (sc.points[idx] + rng.normal(0, 0.01, (n_gauss, 3))).astype(np.float32)
    sc.point_colors = sc.point_colors[idx]
    cfg = build_config(
        "radegs",
        "none",
        device="cpu",
        overrides={
            "iterations": 100000,
            "regularization_from_iter": 0,
            "densify_from_iter": 10**9,
            "checkpoint_interval": 10**9,
            "use_decoupled_appearance": False,
        },
    )
    tr = Trainer(cfg, sc, progress=False)
    assert tr.model.num == n_gauss
    # SH degree 3 is what a step costs from step 3000 of 30k on (the degree rises every 1000
    # steps); timing the first steps' degree 0 would flatter the figure
    tr.model.active_sh_degree = min(sh_degree, tr.model.max_sh_degree)
    # warm-up: one pass over the views (allocator, extension load, and the per-view caches
    # filled as they are after the first epoch of a real run)
    for _ in range(max(5, len(sc.train_cameras))):
        tr.train_step()
    per = []
    tr.timing = dict.fromkeys(tr.timing, 0.0)
    tr.timed_steps = 0
    for _ in range(steps):
        t0 = time.perf_counter()
        tr.train_step()
        per.append(time.perf_counter() - t0)
    split = tr.timing_split()
    c = sc.train_cameras[0]
    return {
        "size": [c.width, c.height],
        "gaussians": tr.model.num,
        "steps": steps,
        "median_ms": 1e3 * float(np.median(per)),
        "mean_ms": 1e3 * float(np.mean(per)),
        "split_ms": {k: 1e3 * v for k, v in split.items()},
        "threads": threads,
        "sh_degree": tr.model.active_sh_degree,
    }


def _fmt_table(rows: list[dict]) -> list[str]:
    out = [
        "| scene | method | steps | train s | it/s | Gaussians | peak RSS MB | PSNR | SSIM | "
        "Chamfer | acc | comp | F1 (thr) |",
        "|" + "---|" * 13,
    ]
    for r in rows:
        m = r["metrics"]
        g, im, tr = m.get("geometry", {}), m["images"], m["train"]
        out.append(
            f"| {r['scene']} | {r['method']} | {m['iterations']} | {tr['seconds']:.0f} | "
            f"{tr['its_per_s']:.1f} | {tr['n_gaussians']} | {m['memory']['peak_rss_mb']:.0f} | "
            f"{im['psnr']:.2f} | {im['ssim']:.4f} | {g.get('chamfer', float('nan')):.4f} | "
            f"{g.get('accuracy', float('nan')):.4f} | {g.get('completeness', float('nan')):.4f} | "
            f"{g.get('f1', float('nan')):.3f} ({g.get('threshold', float('nan')):.3g}) |"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--work", default=work_dir("pipeline"))
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--quick", action="store_true", help="96 px, 300 steps")
    ap.add_argument("--step-only", action="store_true")
    ap.add_argument("--sh-degree", type=int, default=3, help="active SH degree of the step timing")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "pipeline.md"))
    ap.add_argument("--one", nargs=3, metavar=("SCENE", "METHOD", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    if a.one:
        m = one_run(*a.one, iterations=a.iterations, threads=a.threads)
        print("RESULT " + json.dumps(m))
        return 0
    if a.quick:
        a.width, a.iterations = 96, 300

    lines = [
        f"# Pipeline benchmark ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"torch threads {a.threads}. Shared machine: timings are noisy (other jobs ran "
        f"alongside); the load average at the start was {os.getloadavg()[0]:.1f}.",
        "",
    ]
    rows = []
    if not a.step_only:
        scenes = {
            "dtu-like (seed 0)": _scene(work, "dtu", 0, a.width, 49),
            "blender-like (seed 1)": _scene(work, "blender", 1, a.width, 60),
        }
        for sname, sdir in scenes.items():
            for method in ("3dgs", "radegs"):
                out = work / "runs" / f"{sdir.name}_{method}"
                cmd = [
                    sys.executable,
                    __file__,
                    "--one",
                    str(sdir),
                    method,
                    str(out),
                    "--iterations",
                    str(a.iterations),
                    "--threads",
                    str(a.threads),
                ]
                print(f"[bench] {sname} / {method} ...", flush=True)
                res = subprocess.run(cmd, capture_output=True, text=True)
                line = [x for x in res.stdout.splitlines() if x.startswith("RESULT ")]
                if res.returncode or not line:
                    print(res.stderr[-3000:], file=sys.stderr)
                    return 1
                rows.append({"scene": sname, "method": method, "metrics": json.loads(line[0][7:])})
                print("   ", _fmt_table(rows[-1:])[-1], flush=True)
        lines += [
            "## 3dgs vs radegs",
            "",
            f"Each run: `run_pipeline(..., iterations={a.iterations}, eval_split=True)` on a "
            f"{a.width}px synthetic scene, CPU scale otherwise (depth-normal from 40-50% of "
            "the run per the preset), TSDF at resolution 256 with up to 50 clusters; "
            "inside the scene's scoring box, accuracy = distance of mesh samples to the "
            "exact GT surface, completeness = distance of the visible-surface GT points to "
            "the mesh, F1 threshold 2% of the object radius.",
            "",
        ]
        lines += _fmt_table(rows) + [""]
        for sname in scenes:
            by = {
                r["method"]: r["metrics"].get("geometry", {}).get("chamfer")
                for r in rows
                if r["scene"] == sname
            }
            if None not in by.values():
                verdict = "radegs better" if by["radegs"] < by["3dgs"] else "3dgs better"
                lines.append(
                    f"- {sname}: Chamfer 3dgs {by['3dgs']:.4f} vs radegs "
                    f"{by['radegs']:.4f} ({verdict}, "
                    f"{100 * (by['3dgs'] - by['radegs']) / by['3dgs']:+.0f}%)"
                )
        lines.append("")
    print("[bench] step timing at 256x192 with 20k Gaussians ...", flush=True)
    st = step_timing(work, a.threads, sh_degree=a.sh_degree)
    lines += [
        "## Training step at 256x192, 20k Gaussians",
        "",
        "Full step: render (colour, expected and median depth, normals), 0.8 L1 + 0.2 "
        "D-SSIM + 0.05 depth-normal, backward, Adam; densification off; "
        f"SH degree {st['sh_degree']}. "
        f"{st['steps']} timed steps after a warm-up pass over all views, torch threads {st['threads']}.",
        "",
        f"- median {st['median_ms']:.1f} ms/step, mean {st['mean_ms']:.1f} ms (target < 40 ms; "
        "OpenSplat's CPU trainer measured 200 ms at this size, colour only)",
        "",
        "| phase | ms/step |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.2f} |" for k, v in st["split_ms"].items()]
    lines.append(f"| total | {sum(st['split_ms'].values()):.2f} |")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
