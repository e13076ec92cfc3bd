"""What TGGC adds to a CPU training step (target: <= 15% of a step at k = 12).

Trains a synthetic DTU-like scene with the ``triags`` preset and, after a warm-up, alternates
steps with TGGC on and off on the same trainer (so model size, densification state and machine
load are shared), then compares the median step times. Also reports the forward-only TGGC time
measured inside the multi-view terms. Run on a quiet machine for numbers worth quoting::

    python bench/tggc_cost.py --width 128 --height 96 --views 20 --steps 60 --k 12
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_paths import work_dir  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--steps", type=int, default=60, help="measured steps (half with TGGC)")
    ap.add_argument("--warmup", type=int, default=25)
    ap.add_argument("--k", type=int, default=12)
    ap.add_argument("--n-pixels", type=int, default=4096)
    ap.add_argument("--solver", default="normal")
    ap.add_argument("--out", default=work_dir("tggc_cost"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from triags.data import load_scene
    from triags.data.synthetic import make_scene
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    root = Path(args.out)
    scene_dir = root / f"dtu0_{args.width}x{args.height}_{args.views}"
    if not (scene_dir / "meta.json").is_file():
        make_scene(
            scene_dir,
            layout="dtu",
            seed=0,
            width=args.width,
            height=args.height,
            n_views=args.views,
            n_gt_points=20_000,
        )
    scene = load_scene(scene_dir)
    total = args.warmup + args.steps
    cfg = build_config(
        "triags",
        scene_format=scene.format,
        device="cpu",
        overrides={
            "iterations": 10 * total,
            "regularization_from_iter": 0,
            "tggc": {
                "k": args.k,
                "n_pixels": args.n_pixels,
                "cpu_n_pixels": args.n_pixels,
                "solver": args.solver,
            },
        },
    )
    tr = Trainer(cfg, scene, None, progress=False)
    for _ in range(args.warmup):
        tr.train_step()
    tg, state = tr.mv_terms.tggc, tr.mv_state
    on, off, on_cpu, off_cpu = [], [], [], []
    fwd0, n0 = state.timing["tggc_s"], 0
    for i in range(args.steps):
        tg.enabled = i % 2 == 0
        t, c = time.perf_counter(), time.process_time()
        tr.train_step()
        (on if tg.enabled else off).append(time.perf_counter() - t)
        # process CPU time is less sensitive than wall time to other jobs on a shared machine
        (on_cpu if tg.enabled else off_cpu).append(time.process_time() - c)
        n0 += tg.enabled
    tg.enabled = True
    fwd = (state.timing["tggc_s"] - fwd0) / max(n0, 1)
    m_on, m_off = statistics.median(on), statistics.median(off)
    c_on, c_off = statistics.median(on_cpu), statistics.median(off_cpu)
    res = {
        "image": [args.width, args.height],
        "views": args.views,
        "k": args.k,
        "n_pixels": args.n_pixels,
        "solver": args.solver,
        "n_gaussians": tr.model.num,
        "step_s_with_tggc": round(m_on, 4),
        "step_s_without": round(m_off, 4),
        "tggc_added_s": round(m_on - m_off, 4),
        "tggc_added_frac_of_step": round((m_on - m_off) / m_on, 3),
        "cpu_s_with_tggc": round(c_on, 4),
        "cpu_s_without": round(c_off, 4),
        "tggc_added_cpu_frac_of_step": round((c_on - c_off) / c_on, 3),
        "tggc_forward_s": round(fwd, 4),
        "tggc_forward_frac_of_step": round(fwd / m_on, 3),
        "cache_views": len(state.cache),
        "cache_mb": round(state.cache.nbytes / 2**20, 2),
    }
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
