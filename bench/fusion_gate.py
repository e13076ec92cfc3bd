"""The fusion-time layer gate (``mesh.spread_max_rel``) on finished ``bench/ablation.py`` runs.

A pixel whose rendered median and expected depths part crosses more than one layer; with the
gate on, the TSDF does not fuse it. This re-fuses every run of an ablation folder (its saved
model; nothing is trained) once per gate value and scores each mesh as the ablation does:
Chamfer / F1 / accuracy / completeness, and the per-pixel depth error against the exact depth
maps, split into object and background (``floaters.depth_errors``)::

    python bench/fusion_gate.py --runs /tmp/bg320_sw --gates 0,0.002,0.005,0.01 \\
        --json bench/results/fusion_gate.json --key statue_wall_320

Gate 0 re-fuses the run as trained (a check that the figures match its ablation row). Only
finished runs (with ``metrics.json``) are read.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def score(run_dir: Path, scene_dir: Path, gate: float, tmp: Path) -> dict:
    from ablation import _geometry, depth_scores

    from triags.app.pipeline import mesh_run

    out = tmp / f"mesh_{gate:g}.ply"
    info = mesh_run(run_dir, out, device="cpu", overrides={"spread_max_rel": gate}, progress=False)
    return {
        **_geometry(info.get("geometry") or {}),
        **depth_scores(out, scene_dir),
        "triangles": info.get("triangles"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", required=True, help="an ablation --out folder (runs/, scenes/)")
    ap.add_argument("--gates", default="0,0.002,0.005,0.01")
    ap.add_argument("--variants", default=None, help="only these variants (comma separated)")
    ap.add_argument("--json", default=None, help="merge the results into this file, under --key")
    ap.add_argument("--key", default=None)
    args = ap.parse_args(argv)
    root = Path(args.runs)
    gates = [float(g) for g in args.gates.split(",") if g]
    variants = set(args.variants.split(",")) if args.variants else None
    runs = sorted(
        p
        for p in (root / "runs").glob("*/*")
        if (p / "metrics.json").is_file() and (variants is None or p.name in variants)
    )
    if not runs:
        raise SystemExit(f"fusion_gate: no finished runs under {root / 'runs'}")
    results = {}
    with tempfile.TemporaryDirectory() as td:
        for run in runs:
            scene, variant = run.parent.name, run.name
            for g in gates:
                r = score(run, root / "scenes" / scene, g, Path(td))
                results[f"{scene}|{variant}|{g:g}"] = r
                print(
                    f"[fusion_gate] {scene} / {variant} / gate {g:g}: chamfer {r['chamfer']:.5f} "
                    f"object {100 * r['depth_object_median']:.3f}% "
                    f"background {100 * r['depth_background_median']:.3f}%",
                    file=sys.stderr,
                    flush=True,
                )
    if args.json:
        path = Path(args.json)
        stored = json.loads(path.read_text()) if path.is_file() else {}
        stored[args.key or root.name] = {
            "when": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "runs": str(root),
            "results": results,
        }
        path.write_text(json.dumps(stored, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
