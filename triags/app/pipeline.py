"""The whole run: scene folder -> trained model, test renders, mesh, metrics, report.

Run folder layout (fixed; the suite runner and ``triags eval`` read it)::

    OUT/config.json            everything needed to rerun (scene path, resolved config)
    OUT/point_cloud.ply        the Gaussians, 3DGS layout (+ filter_3D)
    OUT/mesh.ply               TSDF mesh (unless mesh=False)
    OUT/metrics.json           numbers (images, geometry, speed, memory)
    OUT/report.html            self-contained report
    OUT/checkpoints/           step_<n>.pt
    OUT/renders/test/<name>.png, OUT/renders/test_gt/<name>.png
    OUT/log.csv                training curves
"""

from __future__ import annotations

import json
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, DatasetError
from ..train.config import DEFAULT_METHOD, TrainConfig, build_config, load_config

__all__ = ["run_pipeline", "render_run", "load_run", "prepare_scene"]


def _say(msg: str, progress: bool) -> None:
    if progress:
        print(f"[triags] {msg}", file=sys.stderr, flush=True)


def _pick_device(device: str | None) -> str:
    if device in (None, "", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda was asked for, but PyTorch sees no CUDA device here")
    if str(device) not in ("cpu",) and not str(device).startswith("cuda"):
        raise ConfigError(f"unknown device {device!r}; use cpu or cuda")
    return str(device)


def prepare_scene(scene_path, cfg: TrainConfig):
    """Load the scene at the config's resolution; fills ``cfg.downscale`` when it was None."""
    from ..data import load_scene

    kw = dict(eval_split=cfg.eval_split, white_background=cfg.white_background)
    if cfg.downscale is None:
        probe = load_scene(scene_path, downscale=1, **kw)
        w = probe.train_cameras[0].width
        cfg.downscale = max(1, math.ceil(w / cfg.max_width))
        if cfg.downscale == 1:
            return probe
    return load_scene(scene_path, downscale=cfg.downscale, **kw)


def _config_for(scene_path, out: Path, method, preset, iterations, downscale, eval_split, device,
                resume, overrides, cpu_scale=None) -> TrainConfig:
    from ..data import detect_format

    if resume and (out / "config.json").is_file():
        cfg = load_config(out / "config.json")
        return cfg
    fmt = detect_format(Path(scene_path).expanduser())
    ov = dict(overrides or {})
    if iterations is not None:
        ov["iterations"] = int(iterations)
    if downscale is not None:
        ov["downscale"] = int(downscale)
    if eval_split is not None:
        ov["eval_split"] = bool(eval_split)
    return build_config(method, preset, scene_format=fmt, device=device, cpu_scale=cpu_scale,
                        overrides=ov)


def run_pipeline(scene_path, out_dir, *, method: str = DEFAULT_METHOD, preset: str = "auto",
                 iterations: int | None = None, downscale: int | None = None,
                 eval_split: bool | None = None, device: str | None = None, resume: bool = False,
                 mesh: bool = True, overrides: dict | None = None, progress: bool = True,
                 cpu_scale: bool | None = None) -> dict:
    """Train, render the test views, mesh, score and report. Returns the metrics dict
    (also written to ``OUT/metrics.json``). See the module docstring for the folder layout.

    ``cpu_scale``: None applies the reduced CPU recipe when training on the CPU (see
    ``triags.train.config.CPU_SCALE``); False forces the full recipe.
    Raises TriagsError subclasses for anything the user can fix (bad scene, bad option).
    """
    from ..train.trainer import Trainer

    t_start = time.perf_counter()
    out = Path(out_dir).expanduser()
    scene_path = Path(scene_path).expanduser()
    device = _pick_device(device)
    cfg = _config_for(scene_path, out, method, preset, iterations, downscale, eval_split, device,
                      resume, overrides, cpu_scale)
    if resume and cfg.device != device and device:
        cfg.device = device
    scene = prepare_scene(scene_path, cfg)
    out.mkdir(parents=True, exist_ok=True)
    _write_config(out, cfg, scene_path, scene)
    c0 = scene.train_cameras[0]
    _say(f"{scene.format} scene {scene_path}: {len(scene.train_cameras)} train / "
         f"{len(scene.test_cameras)} test views at {c0.width}x{c0.height}; method {cfg.method}, "
         f"preset {cfg.preset}, {cfg.iterations} steps on {cfg.device}", progress)

    trainer = Trainer(cfg, scene, out, progress=progress, resume=resume)
    if resume and trainer.step:
        _say(f"resuming at step {trainer.step}", progress)
    t0 = time.perf_counter()
    start_step = trainer.step
    trainer.train()
    train_s = time.perf_counter() - t0
    model = trainer.model
    model.save_ply(out / "point_cloud.ply")

    metrics: dict = {
        "scene": str(scene_path), "format": scene.format, "method": cfg.method,
        "preset": cfg.preset, "device": cfg.device, "iterations": cfg.iterations,
        "resolution": [c0.width, c0.height], "downscale": cfg.downscale,
        "train": {
            "seconds": round(trainer.elapsed, 3),
            "wall_seconds_this_session": round(train_s, 3),
            "its_per_s": round((trainer.step - start_step) / max(train_s, 1e-9), 3),
            "n_gaussians": model.num,
            "step_time_split_s": {k: round(v, 6) for k, v in trainer.timing_split().items()},
            "final_loss": trainer.loss_ema,
            "events": trainer.events,
            "densification": trainer.densifier.history[-1] if trainer.densifier.history else None,
        },
    }
    views = render_views(trainer, scene, out, progress)
    metrics["images"] = _score_images(out, views, cfg.device)
    mesh_obj = None
    if mesh:
        from ..mesh.extract import extract_mesh

        _say("fusing depth maps into a mesh (TSDF)", progress)
        t = time.perf_counter()
        mesh_obj, info = extract_mesh(model, scene, cfg.mesh, backend=cfg.backend,
                                      kernel_size=cfg.kernel_size, use_filter_3d=cfg.filter_3d,
                                      progress=progress, out_path=out / "mesh.ply")
        info["seconds"] = round(time.perf_counter() - t, 3)
        metrics["mesh"] = info
        metrics["geometry"] = score_mesh(out / "mesh.ply", scene, info)
    metrics["memory"] = peak_memory(cfg.device)
    metrics["total_seconds"] = round(time.perf_counter() - t_start, 3)
    (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2) + "\n")

    from .report import write_report

    write_report(out, metrics=metrics, log_rows=trainer.log_rows, views=views, mesh=mesh_obj,
                 config=cfg.to_dict(), cameras=scene.train_cameras, center=scene.center,
                 radius=scene.radius)
    _say(f"done in {metrics['total_seconds']:.0f} s: {out}/report.html", progress)
    return metrics


# -- pieces ------------------------------------------------------------------------------------
def _write_config(out: Path, cfg: TrainConfig, scene_path: Path, scene) -> None:
    cfg.scene_path = str(scene_path.resolve())
    cfg.scene_format = scene.format
    cfg.save(out / "config.json")


def _safe(name: str) -> str:
    stem = Path(name).with_suffix("").as_posix() if "." in Path(name).name else name
    return stem.replace("/", "_").replace("\\", "_")


def render_views(trainer, scene, out: Path, progress: bool = False, max_grid: int = 4) -> dict:
    """Render the test split (or, without one, a few train views) to ``OUT/renders``.

    Returns ``{"split": "test"|"train", "names": [...], "grid": [per-view dict of arrays]}``.
    """
    import imageio.v2 as imageio

    split = "test" if scene.test_cameras else "train"
    cams = list(scene.test_cameras) if scene.test_cameras else \
        list(scene.train_cameras)[:: max(1, len(scene.train_cameras) // max_grid)][:max_grid]
    rdir, gdir = out / "renders" / "test", out / "renders" / "test_gt"
    rdir.mkdir(parents=True, exist_ok=True)
    gdir.mkdir(parents=True, exist_ok=True)
    names, grid = [], []
    step = max(1, len(cams) // max_grid)
    for i, cam in enumerate(cams):
        with torch.no_grad():
            r = trainer.render(cam)
        img = r.color.clamp(0, 1).cpu().numpy()
        gt = scene.image(cam).cpu().numpy()
        name = _safe(cam.name)
        imageio.imwrite(rdir / f"{name}.png", (img * 255 + 0.5).astype(np.uint8))
        imageio.imwrite(gdir / f"{name}.png", (np.clip(gt, 0, 1) * 255 + 0.5).astype(np.uint8))
        names.append(name)
        if i % step == 0 and len(grid) < max_grid:
            grid.append({"name": name, "gt": gt, "render": img,
                         "depth": r.median_depth[..., 0].cpu().numpy(),
                         "alpha": r.alpha[..., 0].cpu().numpy(),
                         "normal": r.normal.cpu().numpy()})
    return {"split": split, "names": names, "grid": grid}


def _score_images(out: Path, views: dict, device: str) -> dict:
    from ..eval.images import score_image_dirs

    res = score_image_dirs(str(out / "renders" / "test"), str(out / "renders" / "test_gt"),
                           lpips="3dgs", device="cpu")
    res["split"] = views["split"]
    if views["split"] == "train":
        res["note"] = "no test split in this scene (use --eval): scored on training views"
    return res


def score_mesh(mesh_path: Path, scene, info: dict) -> dict | None:
    """Chamfer / F1 against the scene's ground truth, when it has one."""
    gt = getattr(scene, "gt", {}) or {}
    ref = gt.get("points") or gt.get("mesh")
    if ref is None:
        return {"status": "no ground truth geometry in this scene"}
    if info.get("triangles", 0) == 0:
        return {"status": "empty mesh: nothing to score"}
    from ..eval.geometry import score_geometry

    # F1 threshold: the scene's own if it names one, else 1% of the object's diameter
    thr = float(gt.get("f1_threshold") or (gt.get("meta") or {}).get("f1_threshold")
                or 0.02 * float(scene.radius))
    box = gt.get("scoring_box")
    # the visible-surface points say where completeness is measured; accuracy goes to the exact
    # object surface when the scene has it (see triags.eval.geometry on point-to-point floors)
    surf = gt.get("mesh") if gt.get("points") else None
    res = score_geometry(str(mesh_path), str(ref), threshold=thr, box=box, n_samples=100_000,
                         gt_surface_path=None if surf is None else str(surf))
    res["reference"] = str(ref)
    return res


def peak_memory(device: str) -> dict:
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"peak_rss_mb": round(rss_kb / 1024, 1)}
    if str(device).startswith("cuda") and torch.cuda.is_available():
        out["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# -- trained runs ------------------------------------------------------------------------------
def load_run(run_dir, device: str | None = None):
    """``(cfg, scene, model)`` of a finished run folder (config.json + point_cloud.ply)."""
    from ..model.gaussians import GaussianModel

    run = Path(run_dir).expanduser()
    if not run.is_dir():
        raise DatasetError(f"{run}: run folder not found")
    cfg = load_config(run / "config.json")
    scene_path = cfg.scene_path
    if not scene_path or not Path(scene_path).exists():
        raise DatasetError(f"{run / 'config.json'}: the scene it was trained on ({scene_path}) "
                           f"is not there any more")
    if device:
        cfg.device = _pick_device(device)
    ply = run / "point_cloud.ply"
    if not ply.is_file():
        raise DatasetError(f"{ply}: no trained model here (did training finish?)")
    from ..data import load_scene

    scene = load_scene(scene_path, downscale=cfg.downscale or 1, eval_split=cfg.eval_split,
                       white_background=cfg.white_background)
    model = GaussianModel.load_ply(ply, device=cfg.device)
    return cfg, scene, model


class _ModelRenderer:
    """The ``render(cam)`` interface of the trainer, for a loaded model."""

    def __init__(self, cfg, scene, model):
        self.cfg, self.scene, self.model = cfg, scene, model

    def render(self, cam):
        from ..render import render_camera

        return render_camera(self.model.render_inputs(use_filter_3d=self.cfg.filter_3d), cam,
                             self.scene.background, backend=self.cfg.backend,
                             kernel_size=self.cfg.kernel_size)


def render_run(run_dir, out_dir=None, *, device: str | None = None, progress: bool = True) -> dict:
    """Re-render a trained run's test views (``triags render RUN_DIR``) and score them.

    Writes ``<out_dir or RUN_DIR>/renders/test{,_gt}/*.png``; returns the image metrics.
    """
    cfg, scene, model = load_run(run_dir, device)
    out = Path(out_dir or run_dir)
    views = render_views(_ModelRenderer(cfg, scene, model), scene, out, progress)
    res = _score_images(out, views, cfg.device)
    _say(f"rendered {len(views['names'])} {views['split']} views to {out / 'renders'}: PSNR "
         f"{res['psnr']:.2f} dB, SSIM {res['ssim']:.4f}", progress)
    return res


def mesh_run(run_dir, out_path=None, *, device: str | None = None, overrides: dict | None = None,
             progress: bool = True) -> dict:
    """Fuse a trained run's depth maps into a mesh (``triags mesh RUN_DIR``)."""
    import dataclasses

    from ..mesh.extract import extract_mesh

    cfg, scene, model = load_run(run_dir, device)
    mcfg = dataclasses.replace(cfg.mesh, **(overrides or {}))
    out_path = Path(out_path or Path(run_dir) / "mesh.ply")
    _, info = extract_mesh(model, scene, mcfg, backend=cfg.backend, kernel_size=cfg.kernel_size,
                           use_filter_3d=cfg.filter_3d, progress=progress, out_path=out_path)
    info["path"] = str(out_path)
    info["geometry"] = score_mesh(out_path, scene, info)
    return info

