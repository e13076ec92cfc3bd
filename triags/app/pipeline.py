"""The whole run: scene folder -> trained model, test renders, mesh, metrics, report.

Run folder layout (fixed; the suite runner and ``triags eval`` read it)::

    OUT/config.json            everything needed to rerun (scene path, resolved config)
    OUT/point_cloud.ply        the Gaussians, 3DGS layout (+ filter_3D)
    OUT/mesh.ply               TSDF mesh (unless mesh=False)
    OUT/metrics.json           numbers (images, geometry, speed, memory)
    OUT/report.html            self-contained report
    OUT/checkpoints/           step_<n>.pt
    OUT/renders/test/<name>.png, OUT/renders/test_gt/<name>.png
    OUT/cameras_refined.json   refined training poses (pose_opt)
    OUT/cameras_test_fitted.json  test poses fitted to the frozen model (pose_opt; the test
                               renders and scores use them, renders/test_given_poses the given)
    OUT/log.csv                training curves
"""

from __future__ import annotations

import dataclasses
import json
import math
import resource
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError, DatasetError, OutputError
from ..outputs import atomic_write, ensure_dir, write_json
from ..train.config import DEFAULT_METHOD, TrainConfig, build_config, load_config, validate
from ..train.threads import configure_threads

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


def _reader_options(scene_path, cfg: TrainConfig) -> dict:
    """The config's reader options (``skip_missing``) for the scene's reader, only where that
    reader takes them (its signature names them): other readers are not handed them."""
    if not cfg.skip_missing:
        return {}
    import importlib
    import inspect

    from ..data.loader import _READERS, detect_format

    module, func = _READERS[detect_format(Path(scene_path).expanduser())]
    reader = getattr(importlib.import_module(module), func)
    return {"skip_missing": True} if "skip_missing" in inspect.signature(reader).parameters else {}


def prepare_scene(scene_path, cfg: TrainConfig):
    """Load the scene at the config's resolution; fills ``cfg.downscale`` when it was None."""
    from ..data import load_scene

    kw = dict(eval_split=cfg.eval_split, white_background=cfg.white_background)
    kw.update(_reader_options(scene_path, cfg))
    if cfg.invert_masks:  # every reader takes it (a Scene option)
        kw["invert_masks"] = True
    if cfg.downscale is None:
        probe = load_scene(scene_path, downscale=1, **kw)
        w = probe.train_cameras[0].width
        cfg.downscale = max(1, math.ceil(w / cfg.max_width))
        if cfg.downscale == 1:
            return probe
    return load_scene(scene_path, downscale=cfg.downscale, **kw)


# Keys a resumed run may change: they do not alter what was trained so far.
RESUME_MAY_CHANGE = {
    "iterations",
    "device",
    "backend",
    "checkpoint_interval",
    "keep_checkpoints",
    "log_interval",
    "divergence_factor",
    "max_rollbacks",
    "rollback_lr_factor",
    "mesh",
    "test_pose_fit",
    "test_pose_fit_steps",
}


# The empty file triags suite leaves in the run folders it made (it may clear only those); a
# folder holding nothing else counts as empty here.
SUITE_MARKER = ".triags_suite_run"


def prepare_run_dir(out: Path, *, resume: bool, overwrite: bool, scene_path=None) -> list[str]:
    """Check that ``out`` can take one run: new or empty, or (``resume``) the run folder to go
    on with, or (``overwrite``) a run folder to clear. Anything else is refused: a run folder
    holds one run. Returns the entries ``overwrite`` will clear (:func:`clear_run_dir`, once
    the new run's config and scene have loaded); nothing is deleted here."""
    if resume and overwrite:
        raise ConfigError(
            "--resume and --overwrite exclude each other: continue the run in the "
            "folder, or replace it"
        )
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: cannot use it as the run folder: it is a file")
    entries = (
        sorted(p.name for p in out.iterdir() if p.name != SUITE_MARKER) if out.is_dir() else []
    )
    is_run = False
    if (out / "config.json").is_file():
        try:
            load_config(out / "config.json")
            is_run = True
        except ConfigError:
            pass
    if scene_path is not None and out.is_dir():
        sp, op = Path(scene_path).resolve(), out.resolve()
        if sp == op or op in sp.parents:
            raise ConfigError(
                f"{out}: the scene {scene_path} is inside the run folder; give another -o"
            )
    if entries and resume and not is_run:
        raise ConfigError(
            f"{out}: --resume needs a triags run folder, and this one has no config.json"
        )
    if entries and not resume:
        if not overwrite:
            shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
            raise ConfigError(
                f"{out}: the run folder is not empty ({shown}); pass --resume to "
                f"continue the run in it, --overwrite to replace it, or give "
                f"another -o"
            )
        if not is_run:
            raise ConfigError(
                f"{out}: --overwrite clears only a triags run folder (one with a readable "
                f"config.json), and this is not one; give an empty or new -o"
            )
        return entries
    return []


def clear_run_dir(out: Path, entries: list[str]) -> None:
    """Delete ``entries`` of ``out`` (links themselves, never what they point to) and make sure
    the folder exists and is writable."""
    for name in entries:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
    ensure_dir(out, "run folder")


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _resume_config(
    out: Path,
    scene_path: Path,
    method,
    preset,
    iterations,
    downscale,
    eval_split,
    overrides,
    notes: list,
) -> TrainConfig:
    """The stored config of the run in ``out`` with what the user asks now applied where a
    resumed run can take it (:data:`RESUME_MAY_CHANGE`); anything else that differs is refused
    with the reason. What was applied is appended to ``notes``."""
    cfg = load_config(out / "config.json")
    where = out / "config.json"
    if cfg.scene_path and Path(cfg.scene_path).resolve() != scene_path.resolve():
        raise ConfigError(
            f"{where}: this run was trained on {cfg.scene_path}, not on "
            f"{scene_path}; a resumed run keeps its scene (use a new -o)"
        )
    if method is not None and method != cfg.method:
        raise ConfigError(
            f"{where}: this run trains method {cfg.method!r}; a resumed run keeps "
            f"its method (asked: {method!r}; use a new -o)"
        )
    if preset not in (None, "auto") and preset != cfg.preset:
        raise ConfigError(
            f"{where}: this run uses preset {cfg.preset!r}; a resumed run keeps "
            f"its preset (asked: {preset!r})"
        )
    asked = _flat(dict(overrides or {}))
    if iterations is not None:
        asked["iterations"] = int(iterations)
    if downscale is not None:
        asked["downscale"] = int(downscale)
    if eval_split is not None:
        asked["eval_split"] = bool(eval_split)
    have = _flat(cfg.to_dict())
    changes = {}
    for key, value in asked.items():
        if key not in have:
            raise ConfigError(f"unknown config key {key!r}")
        if have[key] == value:
            continue
        if key.split(".")[0] not in RESUME_MAY_CHANGE:
            raise ConfigError(
                f"{where}: {key} is {have[key]!r} in this run; a resumed run "
                f"cannot change it to {value!r} (it would no longer be the run that "
                f"was trained; use a new -o)"
            )
        changes[key] = value
    if not changes:
        return cfg
    d = cfg.to_dict()
    for key, value in changes.items():
        node, *rest = key.split(".")
        if rest:
            d[node] = dict(d[node], **{rest[0]: value})
        else:
            d[node] = value
    new = TrainConfig.from_dict(d)
    validate(new)
    notes += [
        f"resume: {key} {have[key]!r} -> {value!r} (applied)" for key, value in changes.items()
    ]
    if "iterations" in changes:
        notes.append(
            "resume: the schedule (densification, opacity resets, learning-rate decay, the "
            "geometric terms' start) is rescaled to the new length from here on"
        )
    return new


def _config_for(
    scene_path,
    out: Path,
    method,
    preset,
    iterations,
    downscale,
    eval_split,
    device,
    resume,
    overrides,
    cpu_scale=None,
    notes=None,
) -> TrainConfig:
    from ..data import detect_format

    if resume and (out / "config.json").is_file():
        if cpu_scale is not None:
            raise ConfigError(
                f"{out / 'config.json'}: a resumed run keeps its recipe; --no-cpu-scale applies "
                f"to new runs only"
            )
        return _resume_config(
            out,
            scene_path,
            method,
            preset,
            iterations,
            downscale,
            eval_split,
            overrides,
            [] if notes is None else notes,
        )
    fmt = detect_format(Path(scene_path).expanduser())
    ov = dict(overrides or {})
    if iterations is not None:
        ov["iterations"] = int(iterations)
    if downscale is not None:
        ov["downscale"] = int(downscale)
    if eval_split is not None:
        ov["eval_split"] = bool(eval_split)
    return build_config(
        method or DEFAULT_METHOD,
        preset or "auto",
        scene_format=fmt,
        device=device,
        cpu_scale=cpu_scale,
        overrides=ov,
    )


def run_pipeline(
    scene_path,
    out_dir,
    *,
    method: str | None = None,
    preset: str | None = None,
    iterations: int | None = None,
    downscale: int | None = None,
    eval_split: bool | None = None,
    device: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    mesh: bool = True,
    overrides: dict | None = None,
    progress: bool = True,
    cpu_scale: bool | None = None,
    on_step=None,
) -> dict:
    """Train, render the test views, mesh, score and report. Returns the metrics dict
    (also written to ``OUT/metrics.json``). See the module docstring for the folder layout.

    ``method`` / ``preset``: None means :data:`~triags.train.config.DEFAULT_METHOD` / ``auto``
    for a new run, and the stored ones on ``resume``. ``out_dir`` must be new or empty unless
    ``resume`` (continue the run in it; options it cannot take are refused, see
    :func:`_resume_config`) or ``overwrite`` (clear the run folder first).
    ``cpu_scale``: None applies the reduced CPU recipe when training on the CPU (see
    ``triags.train.config.CPU_SCALE``); False forces the full recipe.
    ``on_step``: called as ``on_step(trainer, step)`` after every training step (the live
    viewer of ``--view``, :class:`triags.app.viewer.LiveView`).
    Raises TriagsError subclasses for anything the user can fix (bad scene, bad option).
    """
    from ..train.trainer import Trainer

    t_start = time.perf_counter()
    configure_threads()  # TRIAGS_THREADS
    out = Path(out_dir).expanduser()
    scene_path = Path(scene_path).expanduser()
    device = _pick_device(device)
    to_clear = prepare_run_dir(out, resume=resume, overwrite=overwrite, scene_path=scene_path)
    notes: list[str] = []
    cfg = _config_for(
        scene_path,
        out,
        method,
        preset,
        iterations,
        downscale,
        eval_split,
        device,
        resume,
        overrides,
        cpu_scale,
        notes,
    )
    if resume and cfg.device != device and device:
        cfg.device = device
    scene = prepare_scene(scene_path, cfg)
    clear_run_dir(out, to_clear)  # only now: a bad scene or option must not cost the old run
    cfg.scene_path, cfg.scene_format = str(scene_path.resolve()), scene.format
    c0 = scene.train_cameras[0]
    _say(
        f"{scene.format} scene {scene_path}: {len(scene.train_cameras)} train / "
        f"{len(scene.test_cameras)} test views at {c0.width}x{c0.height}; method {cfg.method}, "
        f"preset {cfg.preset}, {cfg.iterations} steps on {cfg.device}",
        progress,
    )

    trainer = Trainer(cfg, scene, out, progress=progress, resume=resume)
    trainer.on_step = on_step
    if trainer.step > cfg.iterations:
        raise ConfigError(
            f"{out}: the run is at step {trainer.step}; {cfg.iterations} "
            f"iterations would end before it"
        )
    cfg.save(out / "config.json")  # only once the run it describes can go on
    for note in notes:
        _say(note, progress)
    if resume and trainer.step:
        _say(f"resuming at step {trainer.step} ({trainer.resumed_from.name})", progress)
    t0 = time.perf_counter()
    start_step = trainer.step
    trainer.train()
    train_s = time.perf_counter() - t0
    model = trainer.model
    model.save_ply(out / "point_cloud.ply")
    cameras = trainer.refined_cameras()
    if trainer.poses is not None:
        save_refined_cameras(out / "cameras_refined.json", scene.train_cameras, cameras)

    metrics: dict = {
        "scene": str(scene_path),
        "format": scene.format,
        "method": cfg.method,
        "preset": cfg.preset,
        "device": cfg.device,
        "iterations": cfg.iterations,
        "resolution": [c0.width, c0.height],
        "downscale": cfg.downscale,
        "train": {
            "seconds": round(trainer.elapsed, 3),
            "wall_seconds_this_session": round(train_s, 3),
            "its_per_s": round((trainer.step - start_step) / max(train_s, 1e-9), 3),
            "n_gaussians": model.num,
            "step_time_split_s": {k: round(v, 6) for k, v in trainer.timing_split().items()},
            "final_loss": trainer.loss_ema,
            "events": trainer.events,
            "densification": trainer.densifier.history[-1] if trainer.densifier.history else None,
            "pruned_contradicted": sum(e.get("contradicted", 0) for e in trainer.densifier.history),
            "relocalized": trainer.relocalized if trainer.poses is not None else None,
            "focal_scale": trainer.poses.focal_scale() if trainer.poses is not None else None,
        },
    }
    views, metrics["images"] = evaluate_views(
        trainer, scene, cfg, out, cameras if trainer.poses is not None else None, progress
    )
    mesh_obj = None
    if mesh:
        from ..mesh.extract import extract_mesh

        _say("fusing depth maps into a mesh (TSDF)", progress)
        t = time.perf_counter()
        crop = run_crop(out, cfg.mesh.crop, scene)
        mesh_obj, info = extract_mesh(
            model,
            scene,
            cfg.mesh,
            backend=cfg.backend,
            kernel_size=cfg.kernel_size,
            use_filter_3d=cfg.filter_3d,
            progress=progress,
            out_path=out / "mesh.ply",
            cameras=cameras,
            masks=cfg.mask_mode != "off",
            crop=crop,
        )
        info["seconds"] = round(time.perf_counter() - t, 3)
        metrics["mesh"] = info
        metrics["geometry"] = score_mesh(out / "mesh.ply", scene, info)
    metrics["memory"] = peak_memory(cfg.device)
    metrics["total_seconds"] = round(time.perf_counter() - t_start, 3)
    write_json(out / "metrics.json", _jsonable(metrics), "metrics")

    from .report import write_report

    write_report(
        out,
        metrics=metrics,
        log_rows=trainer.log_rows,
        views=views,
        mesh=mesh_obj,
        config=cfg.to_dict(),
        cameras=scene.train_cameras,
        center=scene.center,
        radius=scene.radius,
    )
    _say(f"done in {metrics['total_seconds']:.0f} s: {out}/report.html", progress)
    return metrics


# -- refined cameras ---------------------------------------------------------------------------
def run_crop(run_dir: Path, value, scene, *, reuse: bool = False, write: bool = True):
    """The crop box of a run: resolved from the config value (None, "auto", 6 numbers) and
    written to ``crop.json``; with ``reuse``, the box already in ``crop.json`` (what the run was
    meshed with, or what a viewer saved there) wins."""
    from ..mesh.crop import CropBox, resolve_crop

    path = Path(run_dir) / "crop.json"
    if reuse and path.is_file():
        try:
            d = json.loads(path.read_text())
            return CropBox(d["min"], d["max"], source=d.get("source", "explicit"))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"{path}: not a crop box ({e}); delete it or give --crop") from None
    box = resolve_crop(value, scene)
    if box is not None and write:
        write_json(path, box.to_dict(), "crop box")
    return box


def save_refined_cameras(path: Path, initial, refined) -> None:
    """``cameras_refined.json``: per training view its intrinsics and the world-to-camera pose
    as given and as refined (OpenCV axes, as triags.cameras), and the refined intrinsics
    (``K_refined``: the given ones unless the focal length was refined)."""
    write_json(
        path,
        {
            "convention": "world-to-camera 4x4, OpenCV axes, pixel centres at +0.5",
            "views": [
                {
                    "name": a.name,
                    "K": a.K.tolist(),
                    "K_refined": b.K.tolist(),
                    "viewmat_initial": a.viewmat.tolist(),
                    "viewmat_refined": b.viewmat.tolist(),
                }
                for a, b in zip(initial, refined)
            ],
        },
        "refined cameras",
    )


def focal_factor(initial, refined) -> float:
    """The focal-length factor a run learned (1.0 unless it refined the focal length): the
    ratio of the first refined training camera's ``fx`` to the given one's."""
    if not refined:
        return 1.0
    return float(refined[0].K[0, 0]) / float(initial[0].K[0, 0])


def load_refined_cameras(path: Path, cameras):
    """The training cameras with the poses (and intrinsics) of ``cameras_refined.json`` (None
    without one)."""
    if not path.is_file():
        return None
    try:
        views = {v["name"]: v for v in json.loads(path.read_text())["views"]}
        return [
            dataclasses.replace(
                c,
                viewmat=torch.tensor(views[c.name]["viewmat_refined"], dtype=torch.float64),
                K=torch.tensor(views[c.name].get("K_refined", c.K.tolist()), dtype=c.K.dtype),
            )
            for c in cameras
        ]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable refined-camera file ({e})") from None


# -- pieces ------------------------------------------------------------------------------------
def _safe(name: str) -> str:
    stem = Path(name).with_suffix("").as_posix() if "." in Path(name).name else name
    return stem.replace("/", "_").replace("\\", "_")


def render_views(
    trainer,
    scene,
    out: Path,
    progress: bool = False,
    max_grid: int = 4,
    cameras=None,
    folder: str = "test",
) -> dict:
    """Render the test split (or, without one, a few train views) to ``OUT/renders/<folder>``
    (the targets to ``OUT/renders/test_gt``); ``cameras``: the cameras to render instead of
    the scene's test (or, without a test split, training) cameras, in the same order.

    Returns ``{"split": "test"|"train", "names": [...], "grid": [per-view dict of arrays]}``.
    """
    import imageio.v2 as imageio

    split = "test" if scene.test_cameras else "train"
    if scene.test_cameras:
        cams = list(cameras or scene.test_cameras)
    else:
        cams = list(cameras or scene.train_cameras)
        cams = cams[:: max(1, len(cams) // max_grid)][:max_grid]
    rdir, gdir = out / "renders" / folder, out / "renders" / "test_gt"
    rdir.mkdir(parents=True, exist_ok=True)
    gdir.mkdir(parents=True, exist_ok=True)
    names, grid = [], []
    step = max(1, len(cams) // max_grid)
    for i, cam in enumerate(cams):
        with torch.no_grad():
            r = trainer.render(cam)
        img = r.color.clamp(0, 1).cpu().numpy()
        # the target the run trained for (mask_mode background: the object on the background)
        gt_of = getattr(trainer, "gt_image", None) or scene.image
        gt = gt_of(cam).cpu().numpy()
        name = _safe(cam.name)
        for folder, a in ((rdir, img), (gdir, np.clip(gt, 0, 1))):
            atomic_write(
                folder / f"{name}.png",
                lambda p, a=a: imageio.imwrite(p, (a * 255 + 0.5).astype(np.uint8)),
                "rendered view",
            )
        names.append(name)
        if i % step == 0 and len(grid) < max_grid:
            grid.append(
                {
                    "name": name,
                    "gt": gt,
                    "render": img,
                    "depth": r.median_depth[..., 0].cpu().numpy(),
                    "alpha": r.alpha[..., 0].cpu().numpy(),
                    "normal": r.normal.cpu().numpy(),
                }
            )
    return {"split": split, "names": names, "grid": grid}


def _score_images(out: Path, views: dict, device: str, folder: str = "test") -> dict:
    from ..eval.images import score_image_dirs

    res = score_image_dirs(
        str(out / "renders" / folder), str(out / "renders" / "test_gt"), lpips="3dgs", device="cpu"
    )
    res["split"] = views["split"]
    if views["split"] == "train":
        res["note"] = "no test split in this scene (use --eval): scored on training views"
    return res


def evaluate_views(
    renderer, scene, cfg, out: Path, refined, progress: bool = False, reuse_fit: bool = False
):
    """Render and score the test views: ``(views, image metrics)``.

    ``refined``: the refined training cameras when the run corrected its poses (else None);
    without a test split the training views are then rendered at them. With a test split and
    ``cfg.test_pose_fit``, the test poses are first fitted against the frozen model
    (:mod:`triags.eval.pose_fit`), written to ``OUT/cameras_test_fitted.json`` and the headline
    scores are taken at them; the renders at the given poses go to ``renders/test_given_poses``
    and their scores to ``images.test_poses``. ``reuse_fit``: a ``cameras_test_fitted.json``
    already in ``out`` for the same views is used as it is (the model it was fitted to must be
    the one rendered)."""
    fitted = info = None
    if refined is not None and scene.test_cameras and cfg.test_pose_fit:
        fitted, info = fit_test_cameras(renderer, scene, cfg, out, refined, progress, reuse_fit)
    if refined is not None and not scene.test_cameras:
        fitted = refined  # training views are scored at the poses the model was trained with
    views = render_views(renderer, scene, out, progress, cameras=fitted)
    res = _score_images(out, views, cfg.device)
    if info is not None:
        render_views(renderer, scene, out, progress, folder="test_given_poses")
        given = _score_images(out, views, cfg.device, folder="test_given_poses")
        info.update(
            psnr_given=given["psnr"],
            ssim_given=given["ssim"],
            lpips_given=given["lpips"],
            psnr_fitted=res["psnr"],
            ssim_fitted=res["ssim"],
            lpips_fitted=res["lpips"],
        )
        res["test_poses"] = info
        _say(
            f"test PSNR {given['psnr']:.2f} dB at the given poses, {res['psnr']:.2f} dB at "
            f"the fitted ones",
            progress,
        )
    return views, res


def fit_test_cameras(
    renderer, scene, cfg, out: Path, refined, progress: bool = False, reuse: bool = False
):
    """The test cameras fitted against ``renderer``'s frozen model (``renderer.model``,
    ``renderer.bg``) after the frame mapping from the training cameras to ``refined``, and a
    summary for the metrics; ``OUT/cameras_test_fitted.json`` is written (or, with ``reuse``,
    read when it holds the same views)."""
    from ..eval.pose_fit import fit_test_poses, frozen_renderer
    from ..model.poses import scale_focal

    path = out / "cameras_test_fitted.json"
    reused = load_fitted_test_cameras(path, scene.test_cameras) if reuse else None
    if reused is not None:
        cams, info = reused
        return cams, {**info, "reused": True}
    gt_of = getattr(renderer, "gt_image", None) or scene.image
    model = renderer.model
    dev = model.means.device
    render = frozen_renderer(
        model.render_inputs(use_filter_3d=cfg.filter_3d),
        renderer.bg,
        backend=cfg.backend,
        kernel_size=cfg.kernel_size,
    )
    n = len(scene.test_cameras)
    _say(f"fitting the {n} test poses against the frozen model (refined training poses)", progress)
    # the focal correction is shared by the capture: the test views take it too
    f = focal_factor(scene.train_cameras, refined)
    test_cams = [dataclasses.replace(c, K=scale_focal(c.K, f)) for c in scene.test_cameras]
    fit = fit_test_poses(
        render,
        test_cams,
        [gt_of(c).to(dev, torch.float32) for c in scene.test_cameras],
        trans_scale=float(scene.extent),
        train_initial=scene.train_cameras,
        train_refined=refined,
        steps=cfg.test_pose_fit_steps,
        lambda_dssim=cfg.lambda_dssim,
    )
    per_view = [
        {
            "name": a.name,
            "K": a.K.tolist(),
            "K_fitted": b.K.tolist(),
            "viewmat_given": a.viewmat.tolist(),
            "viewmat_mapped": m.viewmat.tolist(),
            "viewmat_fitted": b.viewmat.tolist(),
            "loss_given": lg,
            "loss_mapped": lm,
            "loss_fitted": lf,
            "seconds": round(t, 3),
        }
        for a, m, b, lg, lm, lf, t in zip(
            scene.test_cameras,
            fit.mapped,
            fit.cameras,
            fit.loss_given,
            fit.loss_mapped,
            fit.loss_fitted,
            fit.seconds,
        )
    ]
    sim = None
    if fit.similarity is not None:
        s, R, t = fit.similarity
        sim = {"scale": float(s), "R": np.asarray(R).tolist(), "t": np.asarray(t).tolist()}
    info = {
        "fitted": True,
        "file": path.name,
        "steps_per_level": cfg.test_pose_fit_steps,
        "seconds_per_view": round(float(np.mean(fit.seconds)), 3),
        "loss_given": float(np.mean(fit.loss_given)),
        "loss_mapped": float(np.mean(fit.loss_mapped)),
        "loss_fitted": float(np.mean(fit.loss_fitted)),
    }
    write_json(
        path,
        {
            "convention": "world-to-camera 4x4, OpenCV axes, pixel centres at +0.5",
            "protocol": "test poses fitted to their photos against the frozen model "
            "(triags.eval.pose_fit); viewmat_mapped: the given pose carried into the "
            "refined frame by the training cameras' similarity, the fit's start",
            "frame_similarity": sim,
            "summary": info,
            "views": per_view,
        },
        "fitted test cameras",
    )
    return fit.cameras, info


def load_fitted_test_cameras(path: Path, cameras):
    """``(test cameras with the fitted poses of cameras_test_fitted.json, its summary)``, or
    None without a file that names every one of ``cameras`` with the same given pose."""
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        views = {v["name"]: v for v in d["views"]}
        out = []
        for c in cameras:
            v = views[c.name]
            if not np.allclose(np.array(v["viewmat_given"]), c.viewmat.double().numpy()):
                return None
            V = torch.tensor(v["viewmat_fitted"], dtype=torch.float64)
            K = torch.tensor(v.get("K_fitted", c.K.tolist()), dtype=c.K.dtype)
            out.append(dataclasses.replace(c, viewmat=V, K=K))
        return out, dict(d.get("summary") or {})
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        return None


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
    thr = float(
        gt.get("f1_threshold")
        or (gt.get("meta") or {}).get("f1_threshold")
        or 0.02 * float(scene.radius)
    )
    box = gt.get("scoring_box")
    # the visible-surface points say where completeness is measured; accuracy goes to the exact
    # object surface when the scene has it (see triags.eval.geometry on point-to-point floors)
    surf = gt.get("mesh") if gt.get("points") else None
    res = score_geometry(
        str(mesh_path),
        str(ref),
        threshold=thr,
        box=box,
        n_samples=100_000,
        gt_surface_path=None if surf is None else str(surf),
    )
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
        raise DatasetError(
            f"{run / 'config.json'}: the scene it was trained on ({scene_path}) "
            f"is not there any more"
        )
    if device:
        cfg.device = _pick_device(device)
    ply = run / "point_cloud.ply"
    if not ply.is_file():
        raise DatasetError(f"{ply}: no trained model here (did training finish?)")
    from ..data import load_scene

    scene = load_scene(
        scene_path,
        downscale=cfg.downscale or 1,
        eval_split=cfg.eval_split,
        white_background=cfg.white_background,
        **_reader_options(scene_path, cfg),
        **({"invert_masks": True} if cfg.invert_masks else {}),
    )
    model = GaussianModel.load_ply(ply, device=cfg.device)
    return cfg, scene, model


class _ModelRenderer:
    """The ``render(cam)`` interface of the trainer, for a loaded model."""

    def __init__(self, cfg, scene, model):
        self.cfg, self.scene, self.model = cfg, scene, model
        self.bg = scene.background

    def render(self, cam):
        from ..render import render_camera

        return render_camera(
            self.model.render_inputs(use_filter_3d=self.cfg.filter_3d),
            cam,
            self.scene.background,
            backend=self.cfg.backend,
            kernel_size=self.cfg.kernel_size,
        )


def render_run(run_dir, out_dir=None, *, device: str | None = None, progress: bool = True) -> dict:
    """Re-render a trained run's test views (``triags render RUN_DIR``) and score them.

    Writes ``<out_dir or RUN_DIR>/renders/test{,_gt}/*.png``; returns the image metrics. A run
    that refined its poses is scored at its fitted test poses (``cameras_test_fitted.json``,
    fitted now if the run has none), as :func:`evaluate_views` says.
    """
    cfg, scene, model = load_run(run_dir, device)
    out = Path(out_dir or run_dir)
    refined = load_refined_cameras(Path(run_dir) / "cameras_refined.json", scene.train_cameras)
    fitted = Path(run_dir) / "cameras_test_fitted.json"
    if refined is not None and out.resolve() != Path(run_dir).resolve() and fitted.is_file():
        ensure_dir(out)
        atomic_write(out / fitted.name, lambda p: shutil.copyfile(fitted, p), "fitted test cameras")
    views, res = evaluate_views(
        _ModelRenderer(cfg, scene, model), scene, cfg, out, refined, progress, reuse_fit=True
    )
    _say(
        f"rendered {len(views['names'])} {views['split']} views to {out / 'renders'}: PSNR "
        f"{res['psnr']:.2f} dB, SSIM {res['ssim']:.4f}",
        progress,
    )
    return res


def mesh_run(
    run_dir,
    out_path=None,
    *,
    device: str | None = None,
    overrides: dict | None = None,
    progress: bool = True,
) -> dict:
    """Fuse a trained run's depth maps into a mesh (``triags mesh RUN_DIR``)."""
    from ..mesh.extract import extract_mesh

    cfg, scene, model = load_run(run_dir, device)
    mcfg = dataclasses.replace(cfg.mesh, **(overrides or {}))
    validate(dataclasses.replace(cfg, mesh=mcfg))  # the overrides get the training checks
    out_path = Path(out_path or Path(run_dir) / "mesh.ply")
    # an explicit --crop (or "auto") replaces the run's box; otherwise the run's own crop.json
    crop = run_crop(
        Path(run_dir), mcfg.crop, scene, reuse="crop" not in (overrides or {}), write=False
    )
    _, info = extract_mesh(
        model,
        scene,
        mcfg,
        backend=cfg.backend,
        kernel_size=cfg.kernel_size,
        use_filter_3d=cfg.filter_3d,
        progress=progress,
        out_path=out_path,
        cameras=load_refined_cameras(Path(run_dir) / "cameras_refined.json", scene.train_cameras),
        masks=cfg.mask_mode != "off",
        crop=crop,
    )
    info["path"] = str(out_path)
    info["geometry"] = score_mesh(out_path, scene, info)
    return info
