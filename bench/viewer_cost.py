"""What the live viewer (``triags train --view``) costs a training step.

    python bench/viewer_cost.py                      # 20k Gaussians, a drain client connected
    python bench/viewer_cost.py --gaussians 200000   # the most the viewer sends
    python bench/viewer_cost.py --no-client          # nobody watching

One process, one Trainer on the 256x192 DTU-like scene of ``bench/pipeline.py --step-only``
(radegs, SH degree 3, Gaussians on the scene's surface points, no densification, so every step
does the same work). Steps 1-100 warm up (and the viewer's one-off set-up, cameras and photos,
happens there and is reported apart); steps 100-300 run in blocks of ``--block-steps``
alternating without and with the :class:`triags.app.viewer.LiveView` hook (ABBA order, so a
drift in the machine's speed falls on both), the hook called after every step exactly as
``Trainer.train`` calls it. Step time includes the hook. With a client connected (a websocket
reader in a subprocess that takes every message, as a browser would, without drawing), viser's
thread also encodes and sends each update, inside the timed steps; what a browser then spends
drawing is not counted (it is on the watcher's machine).

Prints the mean and median step times of both arms, their ratios and the median ratio of
neighbouring off/on block pairs (robust to other jobs on a shared machine), the hook's own time per
update and how often it fired; writes bench/results/viewer_cost.md.
"""

from __future__ import annotations

import argparse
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
from pipeline import _scene  # noqa: E402  (the step bench's scene, cached)

DRAIN = r"""
import sys, viser
from websockets.sync.client import connect
with connect(sys.argv[1], subprotocols=["viser-v" + viser.__version__], max_size=None) as ws:
    print("connected", flush=True)
    n = 0
    try:
        while True:
            ws.recv()
            n += 1
    except Exception:
        pass
print("messages", n, flush=True)
"""


def _trainer(work: Path, n_gauss: int, threads: int):
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from triags.data import load_scene
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    sc = load_scene(_scene(work, "dtu", 0, 256, 49))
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
            "max_init_points": n_gauss,
        },
    )
    tr = Trainer(cfg, sc, progress=False)
    assert tr.model.num == n_gauss, tr.model.num
    tr.model.active_sh_degree = min(3, tr.model.max_sh_degree)
    return tr, sc


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--work", default=work_dir("pipeline"))
    ap.add_argument("--gaussians", type=int, default=20000)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--warmup", type=int, default=100, help="steps before the timed ones")
    ap.add_argument("--steps", type=int, default=200, help="timed steps (100-300)")
    ap.add_argument("--block-steps", type=int, default=10)
    ap.add_argument("--interval", type=float, default=1.5, help="LiveView interval (s)")
    ap.add_argument("--no-client", action="store_true", help="no websocket client connected")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "viewer_cost.md"))
    a = ap.parse_args()
    import numpy as np

    from triags.app.viewer import LiveView, ViewerServer

    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    tr, sc = _trainer(work, a.gaussians, a.threads)
    vs = ViewerServer(port=0)
    client = None
    try:
        if not a.no_client:
            url = vs.url.replace("http://", "ws://")
            client = subprocess.Popen(
                [sys.executable, "-c", DRAIN, url], stdout=subprocess.PIPE, text=True
            )
            assert client.stdout.readline().strip() == "connected", "drain client failed"
            t0 = time.time()
            while not vs.server.get_clients() and time.time() - t0 < 10:
                time.sleep(0.05)
        live = LiveView(vs, interval_s=a.interval)
        for _ in range(a.warmup):
            tr.train_step()
        t = time.perf_counter()
        live(tr, tr.step)  # the one-off set-up (cameras, photos) and the first cloud
        setup_s = time.perf_counter() - t
        live.updates, live.update_s = 0, 0.0
        times = {False: [], True: []}
        blocks = []  # (on, median step time of the block)
        nb = max(2, a.steps // a.block_steps)
        order = [(b % 4) in (1, 2) for b in range(nb)]  # ABBA: off, on, on, off, ...
        t_on = 0.0
        for on in order:
            block = []
            for _ in range(a.block_steps):
                t0 = time.perf_counter()
                tr.train_step()
                if on:
                    live(tr, tr.step)
                dt = time.perf_counter() - t0
                times[on].append(dt)
                block.append(dt)
                if on:
                    t_on += dt
            blocks.append((on, float(np.median(block))))
        # neighbouring blocks (one of each arm, ABBA pairs 0-1, 2-3, ...) share the machine's
        # state: the median of their ratios is robust to other jobs starting or stopping
        pairs = [
            (blocks[i + 1][1] / blocks[i][1])
            if blocks[i + 1][0]
            else (blocks[i][1] / blocks[i + 1][1])
            for i in range(0, len(blocks) - 1, 2)
        ]
        off, on_ = np.asarray(times[False]), np.asarray(times[True])
        res = {
            "gaussians": tr.model.num,
            "size": [sc.train_cameras[0].width, sc.train_cameras[0].height],
            "steps": f"{a.warmup}-{tr.step}",
            "off_mean_ms": 1e3 * off.mean(),
            "on_mean_ms": 1e3 * on_.mean(),
            "off_median_ms": 1e3 * np.median(off),
            "on_median_ms": 1e3 * np.median(on_),
            "ratio_mean": on_.mean() / off.mean(),
            "ratio_median": np.median(on_) / np.median(off),
            "ratio_paired": float(np.median(pairs)),
            "pairs": len(pairs),
            "updates": live.updates,
            "updates_per_s": live.updates / max(t_on, 1e-9),
            "hook_ms_per_update": 1e3 * live.update_s / max(live.updates, 1),
            "setup_s": setup_s,
            "client": not a.no_client,
            "failed": live.failed,
        }
    finally:
        vs.stop()
        if client is not None:
            try:
                client.wait(timeout=10)
            except subprocess.TimeoutExpired:
                client.kill()
    lines = [
        f"# Live viewer cost ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
        "",
        f"`python bench/viewer_cost.py {' '.join(sys.argv[1:])}`".replace(" `", "`")
        + f"; {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch "
        f"threads {a.threads}, load average {os.getloadavg()[0]:.1f} at the end.",
        "",
        f"{res['size'][0]}x{res['size'][1]}, {res['gaussians']} Gaussians, radegs, steps "
        f"{res['steps']} in blocks of {a.block_steps} (ABBA), LiveView every {a.interval} s, "
        + ("a websocket client draining every message" if res["client"] else "no client")
        + ".",
        "",
        "| arm | mean ms/step | median ms/step |",
        "|---|---|---|",
        f"| without the hook | {res['off_mean_ms']:.1f} | {res['off_median_ms']:.1f} |",
        f"| with the hook | {res['on_mean_ms']:.1f} | {res['on_median_ms']:.1f} |",
        f"| ratio | {res['ratio_mean']:.3f} | {res['ratio_median']:.3f} |",
        "",
        f"**Paired ratio** (median over {res['pairs']} neighbouring off/on block pairs of the "
        f"ratio of their median step times): **{res['ratio_paired']:.3f}**.",
        "",
        f"{res['updates']} updates ({res['updates_per_s']:.2f}/s of hooked training), "
        f"{res['hook_ms_per_update']:.1f} ms in the hook per update; one-off set-up "
        f"(49 frusta with photos + first cloud) {res['setup_s']:.2f} s."
        + (f" The hook failed: {res['failed']}" if res["failed"] else ""),
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        with open(a.out, "a") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
