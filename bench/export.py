"""What `triags export` keeps of a trained run: texture fidelity and decimation loss.

    python bench/export.py                       # trains a synthetic DTU-like run first
    python bench/export.py --run RUN_DIR         # an existing run on a scene with ground truth

1. Texture: the run's mesh is exported as a textured OBJ (``--texture``, default 2048 as in
   ``triags export``; the bake, then the least-squares fit to the photos), reopened with trimesh and ray-cast from every
   training camera (texture sampled bilinearly); its PSNR against the photo is compared with
   the Gaussian render's PSNR on the same pixels. Two pixel sets: every pixel the mesh covers,
   and its interior (the pixel and its 8 neighbours on the mesh, no depth edge among them):
   a silhouette pixel's photo colour mixes the object with what lies behind it, which a
   carved object mesh does not hold, so only the interior measures the texture. Beside it the
   bake alone (``--no-fit``) and held-out views: the texture made from 6 of every 7 views,
   scored on the 7th. Target: the textured mesh within 2 dB of the Gaussians.
2. Decimation: the mesh decimated to 10% of its faces (and 25%, 50%) is scored against the
   scene's ground truth like the run's own mesh. Target: Chamfer within 10% of the full mesh's.

The run's mesh keeps every connected part (``mesh.num_cluster`` 50): the DTU preset keeps only
the largest, which drops whole objects of this multi-object scene.

Writes ``bench/results/export.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_paths import work_dir  # noqa: E402

from triags.app.commands.export import DEFAULT_TEXTURE  # noqa: E402


def _train(work: Path, iterations: int) -> Path:
    from triags.app.pipeline import run_pipeline
    from triags.data.synthetic import make_scene

    scene = work / "scene"
    if not (scene / "meta.json").exists():
        make_scene(scene, width=200, height=150, seed=0)
    run = work / "run_all_parts"
    if not (run / "metrics.json").exists():
        run_pipeline(
            scene,
            run,
            method="radegs",
            iterations=iterations,
            overwrite=True,
            overrides={"mesh": {"num_cluster": 50}},
        )
    return run


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--run", default=None)
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--texture", type=int, default=DEFAULT_TEXTURE)
    ap.add_argument("--views", type=int, default=3, help="photos blended per texel")
    ap.add_argument("--work", default=work_dir("export"))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "export.json"))
    a = ap.parse_args()
    import torch
    import trimesh

    from tests.helpers.textured import render_textured
    from triags.app.commands.export import export_run
    from triags.app.pipeline import load_run, score_mesh
    from triags.render import render_camera

    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    run = Path(a.run) if a.run else _train(work, a.iterations)
    cfg, scene, model = load_run(run, "cpu")
    res: dict = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": platform.processor() or platform.machine(),
        "run": str(run),
        "command": "python bench/export.py " + " ".join(sys.argv[1:]),
    }

    from triags.mesh import export as ex
    from triags.mesh.texture import _interior, fit_texture

    cams = list(scene.train_cameras)
    gs, interior = {}, {}

    def psnrs(V, F, uv, texture, views, rc) -> dict:
        """PSNR of the textured render and of the Gaussians, on covered and interior pixels."""
        acc = np.zeros((2, 3))
        for i in views:
            cam = cams[i]
            photo = scene.image(cam).numpy()
            out, ok = render_textured(V, F, uv, texture, cam)
            if i not in gs:
                with torch.no_grad():
                    r = render_camera(
                        model.render_inputs(use_filter_3d=cfg.filter_3d), cam, scene.background
                    )
                gs[i] = r.color.clamp(0, 1).numpy()
                interior[i] = _interior(ex.mesh_depth(rc, cam), 0.05)
            for row, m in enumerate((ok, ok & interior[i])):
                acc[row] += [
                    ((out[m] - photo[m]) ** 2).sum(),
                    ((gs[i][m] - photo[m]) ** 2).sum(),
                    3 * m.sum(),
                ]
        p = 10 * np.log10(acc[:, 2:3] / np.maximum(acc[:, :2], 1e-12))
        return {
            "covered": {"textured": round(p[0, 0], 3), "gaussians": round(p[0, 1], 3)},
            "interior": {"textured": round(p[1, 0], 3), "gaussians": round(p[1, 1], 3)},
            "interior_share": round(acc[1, 2] / acc[0, 2], 4),
        }

    # the file a user gets: exported, written, reopened
    t = time.perf_counter()
    info = export_run(
        run, "obj", texture=a.texture, views=a.views, out=work / "tex" / "mesh.obj", quiet=True
    )
    res["texture"] = {
        "size": a.texture,
        "views_blended": a.views,
        "seconds": round(time.perf_counter() - t, 2),
        "seen_fraction": info.get("seen_fraction"),
        "faces": info.get("faces"),
        "fit": info.get("fit"),
    }
    tm = trimesh.load(work / "tex" / "mesh.obj", force="mesh", process=False)
    V, F, uv = np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(tm.visual.uv)
    mat = tm.visual.material
    img = getattr(mat, "baseColorTexture", None) or mat.image
    texture = np.asarray(img.convert("RGB"), np.float32) / 255.0
    rc = ex._raycaster(V, F)
    allv = list(range(len(cams)))
    res["texture"]["exported"] = psnrs(V, F, uv, texture, allv, rc)

    # the same atlas in memory: bake alone vs fitted, on all views and on held-out ones
    mesh = ex.load_mesh(run / "mesh.ply")
    normals = ex.vertex_normals(mesh.vertices, mesh.faces)
    V, F, uv, vmap = ex.uv_atlas(mesh.vertices, mesh.faces, size=a.texture)
    rc = ex._raycaster(V, F)
    gs.clear()
    interior.clear()
    held = allv[::7]
    kept = [i for i in allv if i not in held]
    for name, views in (("all views", allv), ("held out", kept)):
        sub = [cams[i] for i in views]
        baked = ex.bake_texture(
            V, F, uv, sub, scene.image, a.texture, normals=normals[vmap], views=a.views
        ).texture
        fitted = fit_texture(V, F, uv, sub, scene.image, baked).texture
        score_on = allv if name == "all views" else held
        res["texture"][name] = {
            "scored_views": len(score_on),
            "baked": psnrs(V, F, uv, baked, score_on, rc),
            "fitted": psnrs(V, F, uv, fitted, score_on, rc),
        }
    e = res["texture"]["exported"]
    for px in ("covered", "interior"):
        g = e[px]["gaussians"] - e[px]["textured"]
        print(
            f"texture, {px} pixels: textured mesh {e[px]['textured']:.2f} dB vs Gaussians "
            f"{e[px]['gaussians']:.2f} dB (gap {g:.2f} dB)"
        )
    for name in ("all views", "held out"):
        r = res["texture"][name]
        print(
            f"  {name}: interior baked {r['baked']['interior']['textured']:.2f} -> fitted "
            f"{r['fitted']['interior']['textured']:.2f} dB; covered "
            f"{r['baked']['covered']['textured']:.2f} -> {r['fitted']['covered']['textured']:.2f}"
        )

    full = score_mesh(run / "mesh.ply", scene, {"triangles": 1})
    n0 = info.get("faces")
    res["decimation"] = {"full": {"faces": n0, "chamfer": full["chamfer"], "f1": full["f1"]}}
    for frac in (0.5, 0.25, 0.1):
        target = max(100, int(n0 * frac))
        d = export_run(run, "ply", faces=target, out=work / f"dec_{frac}.ply", quiet=True)
        s = score_mesh(Path(d["path"]), scene, {"triangles": 1})
        res["decimation"][str(frac)] = {
            "faces": d["faces"],
            "chamfer": s["chamfer"],
            "f1": s["f1"],
            "chamfer_ratio": round(s["chamfer"] / full["chamfer"], 4),
        }
        print(
            f"decimation {frac:.0%}: {d['faces']} faces, Chamfer {s['chamfer']:.5f} "
            f"({s['chamfer'] / full['chamfer']:.3f}x full)"
        )
    Path(a.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
