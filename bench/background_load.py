"""Training-step time alone and beside one busy process (a user's laptop always runs something).

    python bench/background_load.py                    # every setting, writes a JSON summary
    python bench/background_load.py --settings default,passive --steps 20

Each setting runs in its own Python process (OpenMP reads its environment once, at start-up),
times the 256x192 / 20k-Gaussian ``radegs`` step of ``bench/pipeline.py --step-only`` first on
a quiet machine, then beside a busy process, and reports the slowdown. The busy process is one
core-bound Python loop (``--load loop``, a single-threaded program) or a second training of the
same kind under the same setting (``--load train``, two multi-threaded programs). Settings:

* ``default``: what a training run gets (``triags.train.threads`` decides the OpenMP policy);
* ``spin``: OpenMP's spinning wait forced on (``OMP_WAIT_POLICY=ACTIVE``), the behaviour of an
  OpenMP runtime left alone;
* ``passive``: a sleeping wait (``OMP_WAIT_POLICY=PASSIVE``);
* ``one-thread``: a single thread.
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

SETTINGS = {
    "default": {},
    "spin": {"OMP_WAIT_POLICY": "ACTIVE"},
    "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
    "one-thread": {"TRIAGS_THREADS": "1"},
}


def _busy(load: str, work: str) -> subprocess.Popen:
    """The other program: a core-bound loop, or a training that never ends."""
    if load == "loop":
        return subprocess.Popen([sys.executable, "-c", "while True:\n    pass\n"])
    return subprocess.Popen(
        [sys.executable, __file__, "--load-child", "--work", work],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def load_child(work: str) -> None:
    import torch
    from pipeline import step_timing

    import triags  # noqa: F401  (before torch)
    from triags.train.threads import configure_threads

    configure_threads()
    while True:
        step_timing(Path(work), torch.get_num_threads(), steps=1000)


def child(work: str, steps: int, load: str) -> dict:
    """In the measuring process: the step timing, quiet then beside a busy process."""
    import torch
    from pipeline import step_timing

    import triags  # noqa: F401  (before torch: it sets the OpenMP wait policy)
    from triags.train.threads import configure_threads

    configure_threads()
    out = {"threads": torch.get_num_threads(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}
    out["quiet"] = step_timing(Path(work), torch.get_num_threads(), steps=steps)
    busy = _busy(load, work)
    try:
        time.sleep(1.0 if load == "loop" else 8.0)  # the training's own start-up
        out["busy"] = step_timing(Path(work), torch.get_num_threads(), steps=steps)
    finally:
        busy.kill()
        busy.wait()
    out["slowdown"] = out["busy"]["median_ms"] / out["quiet"]["median_ms"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--work", default=work_dir("pipeline"))
    ap.add_argument("--json", default=None, help="write the summary here")
    ap.add_argument("--load", choices=["loop", "train"], default="loop")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--load-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.load_child:
        load_child(args.work)
        return 0
    if args.child:
        print("RESULT " + json.dumps(child(args.work, args.steps, args.load)), flush=True)
        return 0
    rows = {}
    for name in args.settings.split(","):
        env = {
            k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "TRIAGS_THREADS")
        }
        env.update(SETTINGS[name])
        p = subprocess.run(
            [
                sys.executable,
                __file__,
                "--child",
                "--steps",
                str(args.steps),
                "--work",
                args.work,
                "--load",
                args.load,
            ],
            env=env,
            capture_output=True,
            text=True,
        )
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode or not line:
            print(p.stdout[-2000:], p.stderr[-2000:], file=sys.stderr)
            return 1
        r = json.loads(line[-1][7:])
        rows[name] = r
        print(
            f"{name:11s} threads {r['threads']}  quiet {r['quiet']['median_ms']:7.1f} ms  "
            f"busy {r['busy']['median_ms']:7.1f} ms  x{r['slowdown']:.2f}",
            flush=True,
        )
    summary = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "steps": args.steps,
        "load": args.load,
        "rows": rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
