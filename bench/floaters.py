"""Background that SfM did not seed: how far the mesh lies from the true surface on the object
and on the background, with and without the remedies (issue 15, first part).

    python bench/floaters.py                          # seeds 1 and 2, ray points 0 and 0.5
    python bench/floaters.py --seeds 1 --ray 0,0.25,0.5 --consistency 0,2
    python bench/floaters.py --seeds 1,3 --placement sweep,uniform
    python bench/floaters.py --seeds 1 --ray 0,0.5 --prune 1   # free-space pruning on

Scenes: ``triags synth`` DTU-like scenes (200x150, 49 views) whose SfM-like points lie on the
objects only (``sparse_on="object"``, as SfM gives when the ground is too plain to match), so
the ground the cameras see starts with no Gaussians. Each run: ``radegs`` with the CPU defaults
(3000 steps), trained on the full images (``mask_mode off``: the ground is part of the scene),
meshed with every connected part kept (``num_cluster`` 50), once per ``--consistency`` value
(fusion-time multi-view consistency, ``mesh.consistency_views``); ``--prune`` 0/1 trains
without / with free-space pruning (``prune_contradicted``).

Scores per mesh: Chamfer / F1 against the objects' ground truth (the other benches' scoring),
and the per-pixel depth error of the mesh (ray cast from every training camera) against the
exact depth maps, split by the scene's masks into object and background pixels: the median
relative error, the share of background pixels the mesh puts more than 1% in front of the true
surface, and the share with no mesh at all (holes).

Writes ``bench/results/floaters.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_paths import work_dir  # noqa: E402


def depth_errors(mesh, scene, scene_dir: Path) -> dict:
    """Median |relative depth error| on object and background pixels, and the background's
    in-front and hole shares."""
    import imageio.v2 as imageio

    from triags.mesh import export as ex

    rc = ex._raycaster(np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    obj, bg = [], []
    for cam in scene.train_cameras:
        stem = Path(cam.name).stem
        gt = np.load(scene_dir / "depth" / f"{stem}.npy")
        m = imageio.imread(scene_dir / "mask" / f"{stem}.png") > 127
        m = m[..., 0] if m.ndim == 3 else m
        d = ex.mesh_depth(rc, cam)
        ok = np.isfinite(gt) & (gt > 0)
        rel = np.where(np.isfinite(d), (d - gt) / np.maximum(gt, 1e-9), np.nan)
        obj.append(rel[ok & m])
        bg.append(rel[ok & ~m])
    o, b = np.concatenate(obj), np.concatenate(bg)
    of, bf = o[np.isfinite(o)], b[np.isfinite(b)]
    return {
        "object_median": float(np.median(np.abs(of))),
        "background_median": float(np.median(np.abs(bf))),
        "background_in_front": float((bf < -0.01).mean()),
        "background_holes": float(np.isnan(b).mean()),
        "object_holes": float(np.isnan(o).mean()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--ray", default="0,0.5", help="init_ray_points values")
    ap.add_argument(
        "--placement",
        default="sweep",
        help="init_ray_placement values for the runs with ray points (sweep, uniform)",
    )
    ap.add_argument("--consistency", default="0", help="mesh.consistency_views values")
    ap.add_argument("--prune", default="0", help="prune_contradicted values (0, 1)")
    ap.add_argument(
        "--sparse-on",
        choices=["object", "near"],
        default="object",
        help="where the scenes' SfM-like points lie (near: the objects and the ground around "
        "them, the generator's default: does the remedy cost anything where SfM did seed?)",
    )
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--method", default="radegs")
    ap.add_argument("--work", default=work_dir("floaters"))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "floaters.json"))
    a = ap.parse_args()

    from triags.app.pipeline import load_run, run_pipeline, score_mesh
    from triags.data.synthetic import make_scene
    from triags.mesh.extract import extract_mesh

    work = Path(a.work)
    res: dict = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": platform.processor() or platform.machine(),
        "command": "python bench/floaters.py " + " ".join(sys.argv[1:]),
        "rows": [],
    }
    for seed in (int(s) for s in a.seeds.split(",")):
        scene_dir = work / f"scene_{a.sparse_on}_seeded_{seed}"
        if not (scene_dir / "meta.json").exists():
            make_scene(scene_dir, seed=seed, sparse_on=a.sparse_on)
        rays = [float(r) for r in a.ray.split(",")]
        placements = [p for p in a.placement.split(",") if p]
        combos = [(0.0, "sweep")] * (0.0 in rays) + [
            (r, p) for r in rays if r > 0 for p in placements
        ]
        for (ray, placement), prune in [
            (c, bool(int(q))) for c in combos for q in a.prune.split(",")
        ]:
            tag = "" if a.sparse_on == "object" else f"{a.sparse_on}_"
            pl = f"_{placement}" if ray > 0 else ""
            pl += "_prune" if prune else ""
            run = work / f"run_{a.method}_{tag}{seed}_ray{ray:g}{pl}_{a.steps}"
            if not (run / "metrics.json").exists():
                run_pipeline(
                    scene_dir,
                    run,
                    method=a.method,
                    iterations=a.steps,
                    overwrite=True,
                    progress=False,
                    overrides={
                        "mask_mode": "off",
                        "init_ray_points": ray,
                        "init_ray_placement": placement,
                        "prune_contradicted": prune,
                        "mesh": {"num_cluster": 50},
                    },
                )
            cfg, scene, model = load_run(run, "cpu")
            for cv in (int(c) for c in a.consistency.split(",")):
                t = time.perf_counter()
                path = run / f"mesh_consistency{cv}.ply"
                mesh, info = extract_mesh(
                    model,
                    scene,
                    replace(cfg.mesh, consistency_views=cv),
                    use_filter_3d=cfg.filter_3d,
                    masks=False,
                    out_path=path,
                )
                s = score_mesh(path, scene, {"triangles": len(mesh.triangles)})
                row = {
                    "sparse_on": a.sparse_on,
                    "seed": seed,
                    "init_ray_points": ray,
                    "placement": placement if ray > 0 else None,
                    "prune_contradicted": prune,
                    "pruned": json.loads((run / "metrics.json").read_text())["train"].get(
                        "pruned_contradicted", 0
                    ),
                    "train_seconds": json.loads((run / "metrics.json").read_text())["train"][
                        "seconds"
                    ],
                    "consistency_views": cv,
                    "chamfer": s["chamfer"],
                    "f1": s["f1"],
                    "mesh_seconds": round(time.perf_counter() - t, 1),
                    **depth_errors(mesh, scene, scene_dir),
                }
                res["rows"].append(row)
                print(
                    f"{a.sparse_on}-seeded, seed {seed} ray {ray:g}{pl} consistency {cv}: "
                    f"Chamfer {row['chamfer']:.4f}, "
                    f"F1 {row['f1']:.3f}, depth error object {row['object_median']:.2%} / "
                    f"background {row['background_median']:.2%}, background in front "
                    f"{row['background_in_front']:.0%}",
                    flush=True,
                )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
