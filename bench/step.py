"""Training-step bench: every method on one fixed COLMAP-layout scene, with a per-phase split.

    python bench/step.py                       # all methods, writes bench/results/step.md
    python bench/step.py --methods radegs triags --alternations 2
    python bench/step.py --profile triags      # torch.profiler table of one method's step
    python bench/step.py --methods radegs triags triags_pose   # the cost of pose refinement

The scene: the synthetic DTU-like capture (seed 0) at 256x192, 49 views, read through the COLMAP
reader (``sparse/0``); 20,000 initial Gaussians on its surface points (jittered copies, so the
screen coverage is a trained model's), densification off, SH degree 3, the multi-view terms on
from the first step. Each method's timing is the median over ``--steps`` steps after one pass
over the views; ``--alternations`` repeats the method loop so that load drifting during the run
shows up as spread instead of as a ratio. The ratios to radegs come from a finer interleaving
after that: ``--rounds`` rounds of ``--block`` steps of every method in turn, the ratio of block
medians taken per round, and its median and quartiles over the rounds reported (this VM's speed
drifts by more than 1.25x within minutes, which a 30-step alternation cannot tell from a ratio).

The split of a pgsr/triags step: main render (forward), neighbour render (forward), PGSR's
geometric + NCC terms, TGGC, the rest of the losses, backward (all of it: the rasterizer's
backward for both views is inside), optimiser. ``--profile`` breaks the backward down further.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_paths import work_dir  # noqa: E402

METHODS = ("3dgs", "radegs", "pgsr", "triags", "triags_pose")
# the bench's default set; triags_pose is triags with the pose increments trained from the
# first step (what a COLMAP scene gets by default), on the CPU the TGGC definitions' path
DEFAULT_METHODS = METHODS[:4]


def scene_dir(work: Path) -> Path:
    from triags.data.synthetic import make_scene

    d = work / "dtu_s0_256"
    if not (d / "meta.json").is_file():
        make_scene(d, layout="dtu", seed=0, width=256, height=192, n_views=49, n_gt_points=50_000)
    return d


def make_trainer(work: Path, method: str, n_gauss: int, sh_degree: int):
    import numpy as np

    from triags.data import load_scene
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    sc = load_scene(scene_dir(work), format="colmap")
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(sc.points), n_gauss)
    sc.points = (sc.points[idx] + rng.normal(0, 0.01, (n_gauss, 3))).astype(np.float32)
    sc.point_colors = sc.point_colors[idx]
    pose = method == "triags_pose"
    cfg = build_config(
        "triags" if pose else method,
        "none",
        device="cpu",
        overrides={
            "iterations": 100000,
            "regularization_from_iter": 0,
            "densify_from_iter": 10**9,
            "densify_until_iter": 0,
            "checkpoint_interval": 10**9,
            "use_decoupled_appearance": False,
            "pose_opt": pose,
            "pose_from_frac": 0.0,
            "pose_relocalize_frac": 0.0,
            "pose_relocalize_early_ratio": 0.0,
        },
    )
    tr = Trainer(cfg, sc, progress=False)
    assert tr.model.num == n_gauss
    tr.model.active_sh_degree = min(sh_degree, tr.model.max_sh_degree)
    return tr, sc


def time_method(tr, n_views: int, steps: int) -> dict:
    import numpy as np

    for _ in range(max(5, n_views)):  # one pass: caches (SSIM stats, TGGC depths) filled
        tr.train_step()
    tr.timing = dict.fromkeys(tr.timing, 0.0)
    tr.timed_steps = 0
    tr.timing_mv_render = 0.0
    st = tr._mv_state.timing if tr._mv_state is not None else None
    if st is not None:
        for k in st:
            st[k] = 0.0
    per = []
    for _ in range(steps):
        t0 = time.perf_counter()
        tr.train_step()
        per.append(time.perf_counter() - t0)
    split = {k: 1e3 * v / steps for k, v in tr.timing.items()}
    nb = 1e3 * tr.timing_mv_render / steps
    mv = 1e3 * st["mv_s"] / steps if st is not None else 0.0
    tg = 1e3 * st["tggc_s"] / steps if st is not None else 0.0
    return {
        "median_ms": 1e3 * float(np.median(per)),
        "mean_ms": 1e3 * float(np.mean(per)),
        "phases_ms": {
            "main render": split["render"],
            "neighbour render": nb,
            "PGSR geo+NCC": mv,
            "TGGC": tg,
            "other losses": split["losses"] - nb - mv - tg,
            "backward": split["backward"],
            "optimiser": split["optimizer"] + split["densify"],
        },
    }


def interleaved(trainers: dict, rounds: int, block: int) -> dict:
    """Per method, the ratio to radegs of each round's block median: ``{method: [ratio, ...]}``."""
    import numpy as np

    out: dict[str, list[float]] = {m: [] for m in trainers}
    for _ in range(rounds):
        med = {}
        for m, (tr, _sc) in trainers.items():
            per = []
            for _ in range(block):
                t0 = time.perf_counter()
                tr.train_step()
                per.append(time.perf_counter() - t0)
            med[m] = float(np.median(per))
        for m in trainers:
            out[m].append(med[m] / med["radegs"])
    return out


def lane_use(tr, cameras, n_views: int = 10) -> dict:
    """Composited / evaluated Gaussian-pixel lanes of full renders of the first ``n_views``
    training views (the C++ forward's counters, ``triags.native.cpu.STATS``)."""
    import torch

    from triags.native import cpu as native_cpu

    native_cpu.STATS = {}
    try:
        with torch.no_grad():
            for cam in cameras[:n_views]:
                tr.render(cam)
        s = native_cpu.STATS
    finally:
        native_cpu.STATS = None
    return {"composited": s["composited"], "evaluated": s["evaluated"], "views": n_views}


def profile(work: Path, method: str, n_gauss: int, sh: int, threads: int) -> str:
    import torch
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as tprofile

    torch.set_num_threads(threads)
    tr, sc = make_trainer(work, method, n_gauss, sh)
    for _ in range(len(sc.train_cameras)):
        tr.train_step()
    with tprofile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(20):
            tr.train_step()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=40)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--work", default=work_dir("step"))
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=METHODS)
    ap.add_argument("--gaussians", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--sh-degree", type=int, default=3)
    ap.add_argument("--alternations", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=12, help="interleaved ratio rounds (0: none)")
    ap.add_argument("--block", type=int, default=5, help="steps per method per round")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--profile", metavar="METHOD", choices=METHODS)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "step.md"))
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    if a.profile:
        print(profile(work, a.profile, a.gaussians, a.sh_degree, a.threads))
        return 0

    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    trainers = {m: make_trainer(work, m, a.gaussians, a.sh_degree) for m in a.methods}
    runs: dict[str, list[dict]] = {m: [] for m in a.methods}
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load0 = os.getloadavg()[0]
    for alt in range(a.alternations):
        for m in a.methods:
            tr, sc = trainers[m]
            r = time_method(tr, len(sc.train_cameras), a.steps)
            runs[m].append(r)
            print(f"[{alt + 1}/{a.alternations}] {m}: {r['median_ms']:.1f} ms/step", flush=True)
    ratios = {}
    if a.rounds > 0 and "radegs" in trainers:
        ratios = interleaved(trainers, a.rounds, a.block)
    tr0, sc0 = trainers[a.methods[0]]
    lanes = lane_use(tr0, sc0.train_cameras)
    cam = sc0.train_cameras[0]
    lines = [
        f"# Training step, {cam.width}x{cam.height}, {a.gaussians} Gaussians, SH {a.sh_degree}",
        "",
        f"{started}, {platform.processor() or platform.machine()}, {a.threads} threads, "
        f"load average {load0:.1f} at the start; `python bench/step.py "
        f"--methods {' '.join(a.methods)} --alternations {a.alternations} --rounds {a.rounds} "
        f"--block {a.block}`",
        "",
        "| method | ms/step (median per alternation) | "
        + " | ".join(runs[a.methods[0]][0]["phases_ms"])
        + " |",
        "|---|---|" + "---|" * len(runs[a.methods[0]][0]["phases_ms"]),
    ]
    for m in a.methods:
        med = " / ".join(f"{r['median_ms']:.1f}" for r in runs[m])
        ph = {k: np.mean([r["phases_ms"][k] for r in runs[m]]) for k in runs[m][0]["phases_ms"]}
        lines.append(f"| {m} | {med} | " + " | ".join(f"{v:.1f}" for v in ph.values()) + " |")
    if "radegs" in runs:
        base = [r["median_ms"] for r in runs["radegs"]]
        lines += ["", "Ratio to radegs, per alternation:"]
        for m in a.methods:
            rat = " / ".join(f"{r['median_ms'] / b:.2f}" for r, b in zip(runs[m], base))
            lines.append(f"- {m}: {rat}")
    if ratios:
        lines += [
            "",
            f"Ratio to radegs, interleaved ({a.rounds} rounds of {a.block} steps of each method "
            "in turn; median over the rounds [quartiles]):",
        ]
        for m in a.methods:
            q = np.percentile(ratios[m], [25, 50, 75])
            lines.append(f"- {m}: **{q[1]:.2f}** [{q[0]:.2f}, {q[2]:.2f}]")
    lines += [
        "",
        f"Phases: mean over the alternations (ms). Lane utilisation of a full render of "
        f"{lanes['views']} training views ({a.methods[0]}'s model after the runs): "
        f"{100 * lanes['composited'] / lanes['evaluated']:.1f}% of the evaluated Gaussian-pixel "
        f"lanes composited.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    out.with_suffix(".json").write_text(
        json.dumps({"runs": runs, "lanes": lanes, "interleaved_ratios": ratios}, indent=1)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
