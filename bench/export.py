"""What `triags export` keeps of a trained run: texture fidelity and decimation loss.

    python bench/export.py                       # trains a synthetic DTU-like run first
    python bench/export.py --run RUN_DIR         # an existing run on a scene with ground truth

1. Texture: the run's mesh is exported as a textured OBJ (``--texture``, default 1024), reopened
   with trimesh and ray-cast from every training camera (texture sampled bilinearly); its PSNR
   against the photo is compared with the Gaussian render's PSNR on the same pixels (those the
   mesh covers). Target: the textured mesh within 2 dB of the Gaussians.
2. Decimation: the mesh decimated to 10% of its faces (and 25%, 50%) is scored against the
   scene's ground truth like the run's own mesh. Target: Chamfer within 10% of the full mesh's.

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


def _train(work: Path, iterations: int) -> Path:
    from triags.app.pipeline import run_pipeline
    from triags.data.synthetic import make_scene

    scene = work / "scene"
    if not (scene / "meta.json").exists():
        make_scene(scene, width=200, height=150, seed=0)
    run = work / "run"
    if not (run / "metrics.json").exists():
        run_pipeline(scene, run, method="radegs", iterations=iterations, overwrite=True)
    return run


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--run", default=None)
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--texture", type=int, default=1024)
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

    t = time.perf_counter()
    info = export_run(
        run, "obj", texture=a.texture, views=a.views, out=work / "tex" / "mesh.obj", quiet=True
    )
    res["texture"] = {
        "size": a.texture,
        "views_blended": a.views,
        "seconds": round(time.perf_counter() - t, 2),
    }
    tm = trimesh.load(work / "tex" / "mesh.obj", force="mesh", process=False)
    V, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    uv = np.asarray(tm.visual.uv)
    img = (
        tm.visual.material.baseColorTexture
        if hasattr(tm.visual.material, "baseColorTexture")
        else None
    )
    img = img if img is not None else tm.visual.material.image
    texture = np.asarray(img.convert("RGB"), np.float32) / 255.0
    tex_err, gs_err, px = 0.0, 0.0, 0
    per_view = []
    for cam in scene.train_cameras:
        photo = scene.image(cam).numpy()
        out, ok = render_textured(V, F, uv, texture, cam)
        with torch.no_grad():
            r = render_camera(
                model.render_inputs(use_filter_3d=cfg.filter_3d), cam, scene.background
            )
        gs = r.color.clamp(0, 1).numpy()
        e_t = float(((out[ok] - photo[ok]) ** 2).sum())
        e_g = float(((gs[ok] - photo[ok]) ** 2).sum())
        n = int(ok.sum()) * 3
        tex_err, gs_err, px = tex_err + e_t, gs_err + e_g, px + n
        per_view.append((10 * np.log10(n / max(e_t, 1e-12)), 10 * np.log10(n / max(e_g, 1e-12))))
    psnr_t = 10 * np.log10(px / max(tex_err, 1e-12))
    psnr_g = 10 * np.log10(px / max(gs_err, 1e-12))
    res["texture"].update(
        psnr_textured_mesh=round(float(psnr_t), 3),
        psnr_gaussians=round(float(psnr_g), 3),
        gap_db=round(float(psnr_g - psnr_t), 3),
        views=len(per_view),
        seen_fraction=info.get("seen_fraction"),
        faces=info.get("faces"),
    )
    print(f"texture: textured mesh {psnr_t:.2f} dB vs Gaussians {psnr_g:.2f} dB (same pixels)")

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
