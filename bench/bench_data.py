"""Scene I/O timings: synthetic scene generation and reading/decoding.

    python bench/bench_data.py [--out bench/results/data.json]

Measures (wall clock, one process, whatever threads the machine gives):
  * make_scene(layout="dtu") at the default 49 views 200x150 and the Blender layout at 100+25
    views 200x150;
  * load_scene on the DTU-like result (header reads only), then decoding every image once
    (cold) and again (LRU-cached).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _t(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    from triags.data import load_scene
    from triags.data.synthetic import make_scene

    res = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg_before": os.getloadavg()[0],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for layout in ("dtu", "blender"):
            times = []
            for r in range(args.repeats):
                _, dt = _t(lambda: make_scene(Path(tmp) / f"{layout}{r}", layout=layout, seed=r))
                times.append(dt)
            res[f"make_scene_{layout}_200x150_s"] = min(times)
        scene, dt = _t(lambda: load_scene(Path(tmp) / "dtu0"))
        res["load_scene_dtu49_s"] = dt
        _, dt = _t(lambda: [scene.image(c) for c in scene.train_cameras])
        res["decode_49_images_cold_s"] = dt
        _, dt = _t(lambda: [scene.image(c) for c in scene.train_cameras])
        res["decode_49_images_cached_s"] = dt
    res["loadavg_after"] = os.getloadavg()[0]
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
