"""Real photographs in, meshes out: ``triags run`` on captures nobody here rendered.

    python bench/real.py                                  # every scene and method preset
    python bench/real.py --scenes sceaux_castle --methods radegs,triags --iterations 3000

Scenes come from the folder ``--data`` names (default ``$TRIAGS_REAL_DATA``): one subfolder per
capture (``fox/``, ``sceaux_castle/``, ``sacre_coeur/``, each with its ``images/``); the
photographs are not in the repository, and the benchmark skips with a message when no such
folder is given (a user's clone has none). For each photo folder (the fox's
poses are discarded too) the first method runs ``triags run PHOTOS -o WORK/<scene>`` (structure
from motion, then training), the other methods ``triags run WORK/<scene>/scene`` on the posed
scene; ``fox_transforms`` is ``triags train`` on the fox's own published transforms
(``--skip-missing``). Every run holds out every 8th image (``--eval``) and meshes with
``--crop auto`` (the transforms run: the focus sphere, it has no SfM points).

Recorded in ``bench/results/real.json``: images registered, SfM reprojection error and track
length, test-view PSNR / SSIM per method, wall time per stage (SfM stages, training, meshing),
Gaussians and mesh size. Pictures, per scene, of one test view for every method: the photo,
the render, depth, normals and the mesh shaded from the same camera, in the work folder
(``real_<scene>.png``: it shows the photographs, so it stays out of the repository), and the
geometry alone (depth, normals, shaded mesh) in ``bench/results/real_<scene>_geometry.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_paths import work_dir  # noqa: E402

PHOTO_SCENES = {
    "fox": "fox/images",
    "sceaux_castle": "sceaux_castle/images",
    "sacre_coeur": "sacre_coeur/images",
}
SCENES = [*PHOTO_SCENES, "fox_transforms"]
METHODS = ["3dgs", "radegs", "pgsr", "triags"]


def _cli(args: list[str], log: Path) -> float:
    t = time.perf_counter()
    with open(log, "w") as f:
        r = subprocess.run(
            [sys.executable, "-m", "triags", *args], stdout=f, stderr=subprocess.STDOUT, cwd=ROOT
        )
    if r.returncode != 0:
        tail = log.read_text().splitlines()[-15:]
        raise RuntimeError(
            f"triags {' '.join(args)} failed (exit {r.returncode}):\n" + "\n".join(tail)
        )
    return time.perf_counter() - t


def _shade(mesh_path: Path, cam) -> np.ndarray:
    """(H, W, 3) Lambertian shading of the mesh seen from ``cam`` (light at the camera)."""
    import open3d as o3d

    from triags.cameras import pixel_rays

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    H, W = cam.height, cam.width
    out = np.ones((H, W, 3), np.float32)
    if len(mesh.triangles) == 0:
        return out
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    dirs = pixel_rays(cam).numpy().reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = cam.center.double().numpy()
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    n = hit["primitive_normals"].numpy()
    ok = np.isfinite(hit["t_hit"].numpy())
    lam = np.abs((n * dirs).sum(1))
    shade = np.where(ok, 0.15 + 0.85 * lam, 1.0).reshape(H, W)
    out = np.repeat(shade[..., None], 3, axis=2).astype(np.float32)
    out[~ok.reshape(H, W)] = [1.0, 1.0, 1.0]
    return out


def _views(run_dir: Path):
    """The first test view of a run: photo, render, depth, normal, shaded mesh (H, W, 3 each)."""
    import matplotlib

    matplotlib.use("Agg")
    import torch

    from triags.app.pipeline import load_run
    from triags.render import render_camera

    cfg, scene, model = load_run(run_dir, "cpu")
    cams = scene.test_cameras or scene.train_cameras
    cam = cams[0]
    with torch.no_grad():
        r = render_camera(model.render_inputs(use_filter_3d=cfg.filter_3d), cam, scene.background)
    photo = scene.image(cam).numpy()
    color = r.color.clamp(0, 1).numpy()
    alpha = r.alpha[..., 0].numpy()
    depth = r.median_depth[..., 0].numpy()
    ok = alpha > 0.5
    lo, hi = np.percentile(depth[ok], [2, 98]) if ok.any() else (0.0, 1.0)
    dn = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    dimg = matplotlib.colormaps["turbo"](1 - dn)[..., :3].astype(np.float32)
    dimg[~ok] = 1.0
    nrm = r.normal.numpy()
    nimg = (0.5 - 0.5 * nrm).astype(np.float32)  # camera-facing normals, OpenCV axes
    nimg[~ok] = 1.0
    shaded = _shade(run_dir / "mesh.ply", cam)
    return cam.name, [photo, color, dimg, nimg, shaded]


def _figure(rows: dict, path: Path, columns: list[str], pick: list[int], dpi: int = 110) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    h, w = next(iter(rows.values()))[1][0].shape[:2]
    cw = 2.4  # inches per image column
    fig, axes = plt.subplots(n, len(pick), figsize=(len(pick) * cw + 0.3, n * cw * h / w + 0.4))
    axes = np.atleast_2d(axes)
    for i, (method, (name, imgs)) in enumerate(rows.items()):
        for j, k in enumerate(pick):
            ax = axes[i, j]
            ax.imshow(np.clip(imgs[k], 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(columns[k], fontsize=9)
            if j == 0:
                ax.set_ylabel(method, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", default=os.environ.get("TRIAGS_REAL_DATA", ""))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--iterations", type=int, default=3000)
    ap.add_argument("--work", default=work_dir("real"))
    ap.add_argument("--results", default=str(ROOT / "bench" / "results"))
    ap.add_argument("--fresh", action="store_true", help="delete earlier runs of these scenes")
    a = ap.parse_args()
    data = Path(a.data) if a.data else None
    if data is None or not data.is_dir():
        where = f"at {data}" if data else "given (--data or TRIAGS_REAL_DATA)"
        print(f"bench/real.py: skipped: no folder of real photographs {where}")
        return 0
    work, results = Path(a.work), Path(a.results)
    work.mkdir(parents=True, exist_ok=True)
    results.mkdir(parents=True, exist_ok=True)
    methods = [m for m in a.methods.split(",") if m]
    out_json = results / "real.json"
    record = json.loads(out_json.read_text()) if out_json.exists() else {"scenes": {}}
    record.update(
        date=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        machine=f"{platform.processor() or platform.machine()}, {_cpu_name()}",
        iterations=a.iterations,
        command="python bench/real.py " + " ".join(sys.argv[1:]),
    )
    for scene in [s for s in a.scenes.split(",") if s]:
        base = work / scene
        if a.fresh and base.exists():
            import shutil

            shutil.rmtree(base)
        base.mkdir(parents=True, exist_ok=True)
        rec = {"methods": {}}
        common = ["--eval", "--iterations", str(a.iterations), "--quiet"]
        for i, m in enumerate(methods):
            if scene == "fox_transforms":
                run_dir = base / m
                args = [
                    "train",
                    str(data / "fox"),
                    "-o",
                    str(run_dir),
                    "--skip-missing",
                    "--method",
                    m,
                ]
            elif i == 0:
                run_dir = base / "run"
                args = ["run", str(data / PHOTO_SCENES[scene]), "-o", str(base), "--method", m]
                if scene == "sacre_coeur":
                    args += ["--camera", "per-image"]
            else:
                run_dir = base / m
                args = ["run", str(base / "scene"), "-o", str(run_dir), "--method", m]
            if (run_dir / "metrics.json").exists():
                print(f"[real] {scene}/{m}: kept from an earlier run ({run_dir})")
            else:
                print(f"[real] {scene}/{m}: triags {' '.join(args[:3])} ...", flush=True)
                wall = _cli([*args, *common], base / f"{m}.log")
                print(f"[real] {scene}/{m}: {wall:.0f} s", flush=True)
            mt = json.loads((run_dir / "metrics.json").read_text())
            im, tr, mesh = mt.get("images") or {}, mt.get("train") or {}, mt.get("mesh") or {}
            rec["methods"][m] = {
                "run": str(run_dir),
                "psnr": im.get("psnr"),
                "ssim": im.get("ssim"),
                "test_views": im.get("n_images"),
                "train_s": tr.get("seconds"),
                "s_per_step": (tr.get("seconds") or 0) / max(1, a.iterations),
                "mesh_s": mesh.get("seconds"),
                "gaussians": tr.get("n_gaussians"),
                "triangles": mesh.get("triangles"),
                "crop": mesh.get("crop"),
            }
        proc = base / "scene" / "process.json"
        if scene != "fox_transforms" and proc.exists():
            p = json.loads(proc.read_text())["stats"]
            rec["sfm"] = {
                k: p[k]
                for k in (
                    "images",
                    "registered",
                    "points",
                    "mean_reprojection_error",
                    "mean_track_length",
                    "matcher",
                    "mapper",
                    "camera",
                    "unregistered",
                    "seconds",
                )
            }
        rows = {}
        for m in methods:
            rows[m] = _views(Path(rec["methods"][m]["run"]))
        cols = ["photo", "render", "depth", "normals", "mesh (shaded)"]
        _figure(rows, work / f"real_{scene}.png", cols, [0, 1, 2, 3, 4])
        _figure(rows, results / f"real_{scene}_geometry.png", cols, [2, 3, 4], dpi=60)
        rec["picture_view"] = next(iter(rows.values()))[0]
        record["scenes"][scene] = rec
        out_json.write_text(json.dumps(record, indent=2) + "\n")
        print(f"[real] {scene}: pictures in {work / f'real_{scene}.png'}", flush=True)
    print(
        json.dumps(
            {
                s: {m: round(v["psnr"] or 0, 2) for m, v in r["methods"].items()}
                for s, r in record["scenes"].items()
            },
            indent=1,
        )
    )
    return 0


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f", {__import__('os').cpu_count()} cores"
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    sys.exit(main())
