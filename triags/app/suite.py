"""``triags suite``: train, mesh and score every scene of a benchmark, then print the paper's tables.

    triags suite --dataset dtu|tnt|nerf|mip360 --root PATH -o OUT [--method triags]
                 [--scenes 24 37 ...] [--gt-root PATH] [--no-cull] [--jobs N] [--ray ADDRESS]

Per scene: ``OUT/<scene>/`` is the pipeline's run directory; the protocol's outputs go to
``OUT/<scene>/eval_<dataset>/`` and the scene's row to ``OUT/<scene>/suite_result.json``. A scene
whose ``suite_result.json`` says done is skipped (resumable); one whose training finished
(``metrics.json`` and the mesh / renders exist) is only re-scored. At the end
``OUT/results.md`` and ``OUT/results.csv`` hold our numbers beside the published ones.

Scenes run in parallel, one per GPU (``--jobs`` defaults to the number of visible GPUs, 1 on a CPU
machine). ``--ray ADDRESS`` ("local" starts a local Ray instance, "auto" joins a running cluster)
dispatches the scenes as Ray tasks with one GPU each when the cluster has GPUs; the dataset and
output folders must then be on storage every node sees.

Dataset layouts read (``--root``):

* dtu: ``scan<id>/`` IDR-style folders (``images/``, ``mask/``, ``cameras.npz``, ``sparse/``); GT
  in ``--gt-root`` (default ``<root>/Offical_DTU_Dataset``) with ``Points/stl`` and ``ObsMask``.
* tnt: ``<Scene>/`` COLMAP folders; GT files (``<Scene>.ply``, ``.json``, ``_trans.txt``,
  ``_COLMAP_SfM.log``) in ``--gt-root/<Scene>/`` (default: the scene folder itself).
* nerf: ``<scene>/`` Blender folders; GT mesh ``--gt-root/<scene>/<scene>.{ply,obj}`` or the
  scene's own ``gt_mesh.ply``; test cameras from ``transforms_test.json``.
* mip360: ``<scene>/`` folders; ``images_4`` outdoor, ``images_2`` indoor, every 8th image test.

The train step is injectable (``run_suite(train_fn=...)``): by default it is
``triags.app.pipeline.run_pipeline``.
"""

from __future__ import annotations

import csv
import importlib
import io
import json
import os
import re
import shutil
import time
import traceback
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import ConfigError, DatasetError, TriagsError
from ..eval import published
from ..outputs import write_json, write_text
from .pipeline import SUITE_MARKER

DATASETS = ("dtu", "tnt", "nerf", "mip360")
PRESETS = {"dtu": "dtu", "tnt": "tnt", "nerf": "blender", "mip360": "mip360"}
DEFAULT_TRAIN = "triags.app.pipeline:run_pipeline"
RESULT_FILE = "suite_result.json"


@dataclass
class Job:
    """Everything one scene needs, picklable so it can cross a process or a Ray task."""

    dataset: str
    scene: str
    scene_dir: str
    run_dir: str
    gt: dict
    method: str = "triags"
    train: str = DEFAULT_TRAIN  # "module:function", or a callable
    train_kwargs: dict = field(default_factory=dict)
    score: dict = field(default_factory=dict)
    device: str | None = None
    force: bool = False
    rescore: bool = False
    ablation_k: int | None = None  # set on the k-ablation runs (Table 5)


# -- discovery ----------------------------------------------------------------------------------
def _pick(names: list[str], wanted, canon) -> list[str]:
    if not wanted:
        return names
    want = {canon(str(w)) for w in wanted}
    missing = want - {canon(n) for n in names}
    if missing:
        raise DatasetError(
            f"scenes not found under the root: {', '.join(sorted(missing))} "
            f"(found: {', '.join(names) or 'none'})"
        )
    return [n for n in names if canon(n) in want]


def discover(dataset: str, root: str, scenes=None, gt_root: str | None = None) -> list[dict]:
    """``[{scene, scene_dir, gt: {...}}]`` for every scene of ``dataset`` under ``root``."""
    if dataset not in DATASETS:
        raise ConfigError(f"unknown dataset {dataset!r} (choose {', '.join(DATASETS)})")
    if not os.path.isdir(root):
        raise DatasetError(f"{root}: dataset root not found")
    dirs = sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d)))
    out = []
    if dataset == "dtu":
        names = sorted((d for d in dirs if re.fullmatch(r"scan\d+", d)), key=lambda d: int(d[4:]))
        names = _pick(names, scenes, lambda s: "scan" + s.lower().removeprefix("scan"))
        gt_dir = gt_root or os.path.join(root, "Offical_DTU_Dataset")
        for n in names:
            out.append(
                {
                    "scene": n,
                    "scene_dir": os.path.join(root, n),
                    "gt": {"gt_dir": gt_dir, "scan": int(n[4:])},
                }
            )
    elif dataset == "tnt":
        names = [
            d
            for d in dirs
            if os.path.isdir(os.path.join(root, d, "sparse"))
            or os.path.isfile(os.path.join(root, d, f"{d}_COLMAP_SfM.log"))
        ]
        names = _pick(names, scenes, str)
        for n in names:
            out.append(
                {
                    "scene": n,
                    "scene_dir": os.path.join(root, n),
                    "gt": {
                        "gt_dir": os.path.join(gt_root, n) if gt_root else os.path.join(root, n)
                    },
                }
            )
    elif dataset == "nerf":
        names = [d for d in dirs if os.path.isfile(os.path.join(root, d, "transforms_test.json"))]
        names = _pick(names, scenes, str)
        for n in names:
            cands = (
                [os.path.join(gt_root, n, f"{n}{e}") for e in (".ply", ".obj")] if gt_root else []
            ) + [os.path.join(root, n, "gt_mesh.ply")]
            mesh = next((c for c in cands if os.path.isfile(c)), cands[0])
            out.append({"scene": n, "scene_dir": os.path.join(root, n), "gt": {"mesh": mesh}})
    else:
        names = [
            d
            for d in dirs
            if any(
                os.path.isdir(os.path.join(root, d, s))
                for s in ("images", "images_2", "images_4", "sparse")
            )
        ]
        names = _pick(names, scenes, str)
        for n in names:
            out.append({"scene": n, "scene_dir": os.path.join(root, n), "gt": {}})
    if not out:
        raise DatasetError(
            f"{root}: no {dataset} scenes found (see `triags suite --help` for the expected layout)"
        )
    return out


def train_kwargs_for(
    dataset: str, scene: str, *, iterations=None, downscale=None, overrides=None, preset=None
) -> dict:
    """The paper's settings for one scene as ``run_pipeline`` keywords (presets in
    ``triags.train.config``; Mip-NeRF 360 picks images_4 / images_2 per scene)."""
    kw = {
        "preset": preset or PRESETS[dataset],
        "iterations": iterations,
        "downscale": downscale,
        "eval_split": None,
        "overrides": overrides,
    }
    if dataset == "mip360":
        from ..eval.mip360 import MIP360_SCENES, downscale_for

        if downscale is None and scene in MIP360_SCENES:
            kw["downscale"] = downscale_for(scene)
        kw["eval_split"] = True
    return kw


# -- one scene ------------------------------------------------------------------------------------
def _resolve(train):
    if callable(train):
        return train
    mod, _, fn = str(train).partition(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise ConfigError(
            f"train function {train!r} is not available ({e}); the pipeline "
            "(triags.app.pipeline.run_pipeline) may not be installed"
        ) from e


def _trained(job: Job) -> bool:
    if not os.path.isfile(os.path.join(job.run_dir, "metrics.json")):
        return False
    if job.dataset == "mip360":
        return os.path.isdir(os.path.join(job.run_dir, "renders", "test"))
    return os.path.isfile(os.path.join(job.run_dir, "mesh.ply"))


def score(job: Job) -> dict:
    """Run the dataset's official protocol on a finished run directory."""
    mesh = os.path.join(job.run_dir, "mesh.ply")
    ev = os.path.join(job.run_dir, f"eval_{job.dataset}")
    o = job.score
    if job.dataset == "dtu":
        from ..eval import dtu

        r = dtu.evaluate_scan(
            mesh,
            job.gt["scan"],
            job.scene_dir,
            job.gt["gt_dir"],
            ev,
            cull=o.get("cull", True),
            density=o.get("density", 0.2),
            dilation_radius=o.get("dilation", 24),
        )
        return {
            "accuracy": r["mean_d2s"],
            "completeness": r["mean_s2d"],
            "chamfer": r["overall"],
            "culling": r["culling"],
            "units": r["units"],
            "density": r["params"]["downsample_density"],
        }
    if job.dataset == "tnt":
        from ..eval import tnt

        r = tnt.evaluate_scene(
            mesh,
            job.scene,
            job.gt["gt_dir"],
            ev,
            tau=o.get("tau"),
            points=o.get("points", "vertices"),
        )
        return {
            "precision": r["precision"],
            "recall": r["recall"],
            "f1": r["fscore"],
            "tau": r["tau"],
            "points": r["points"],
        }
    if job.dataset == "nerf":
        from ..data import load_scene
        from ..eval import nerf

        cams = load_scene(job.scene_dir).test_cameras
        r = nerf.evaluate_mesh(
            mesh,
            job.gt["mesh"],
            cams,
            n_points=o.get("n_points", 2_500_000),
            squared=o.get("squared", False),
            combine=o.get("combine", "sum"),
            stride=o.get("stride", 1),
            out_dir=ev,
        )
        return {
            "chamfer": r["chamfer"],
            "chamfer_x1e2": r["chamfer_x1e2"],
            "accuracy": r["accuracy"],
            "completeness": r["completeness"],
            "convention": r["convention"],
        }
    from ..eval import mip360

    r = mip360.evaluate_run(job.run_dir, lpips=o.get("lpips", "3dgs"))
    return {k: r[k] for k in ("psnr", "ssim", "lpips", "lpips_status", "n_images")}


MARKER = SUITE_MARKER  # in every run folder the suite made: the ones it may clear


def _fresh_run_dir(job: Job) -> bool:
    """Make the scene's run folder ready to train; True when a started run in it resumes.
    ``--force`` retrains from scratch; a folder where training never started (only an earlier
    attempt's result row or scores) is cleared. Only folders the suite made (its marker) are
    ever cleared; anything else in the way is an error."""
    d = job.run_dir
    started = os.path.isfile(os.path.join(d, "config.json"))
    if job.force or not started:
        if os.path.isdir(d) and os.listdir(d):
            if not os.path.isfile(os.path.join(d, MARKER)):
                raise ConfigError(
                    f"{d}: this folder was not made by triags suite; it will not "
                    f"clear it to train {job.scene} (choose another -o)"
                )
            shutil.rmtree(d)
        os.makedirs(d, exist_ok=True)
        open(os.path.join(d, MARKER), "w").close()
        return False
    return True


def _check_out(out: str, root: str, found: list[dict]) -> None:
    """Refuse an output folder that would put run folders on or inside the dataset."""
    o = os.path.realpath(out)
    for s in found:
        sd = os.path.realpath(s["scene_dir"])
        rd = os.path.realpath(os.path.join(out, s["scene"]))
        if rd == sd or rd.startswith(sd + os.sep) or sd.startswith(rd + os.sep):
            raise ConfigError(
                f"-o {out}: the run folder of {s['scene']} would be {rd}, which "
                f"overlaps its scene folder {sd}; write the results elsewhere"
            )
    if o == os.path.realpath(root):
        raise ConfigError(f"-o {out} is the dataset root; write the results elsewhere")


def run_scene(job: Job) -> dict:
    """Train (unless done), score, and record one scene. Never raises for a scene's own failure:
    the error is recorded in its row so the other scenes still run."""
    res_path = os.path.join(job.run_dir, RESULT_FILE)
    prev = {}
    if os.path.isfile(res_path):
        try:
            with open(res_path) as f:
                prev = json.load(f)
        except json.JSONDecodeError:
            prev = {}  # a half-written row from a killed run: redo the scene
    if not job.force and not job.rescore and prev.get("status") == "done":
        prev["skipped"] = True
        return prev
    os.makedirs(job.run_dir, exist_ok=True)
    row = {
        "dataset": job.dataset,
        "scene": job.scene,
        "method": job.method,
        "scene_dir": job.scene_dir,
        "run_dir": job.run_dir,
        "device": job.device,
    }
    t0 = time.time()
    try:
        if job.force or not _trained(job):
            fn = _resolve(job.train)
            fn(
                job.scene_dir,
                job.run_dir,
                method=job.method,
                device=job.device,
                resume=_fresh_run_dir(job),
                mesh=job.dataset != "mip360",
                progress=False,
                **job.train_kwargs,
            )
            row["trained"] = True
            row["train_seconds"] = round(time.time() - t0, 2)
        else:
            row["trained"] = False  # training had finished before: re-scored only
            row["train_seconds"] = prev.get("train_seconds")
        t1 = time.time()
        row["scores"] = score(job)
        row["score_seconds"] = round(time.time() - t1, 2)
        row["status"] = "done"
    except TriagsError as e:
        row.update(status="failed", error=f"{type(e).__name__}: {e}")
    except Exception as e:  # a bug or a crash in one scene must not lose the others
        row.update(
            status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc()
        )
    write_json(res_path, row, "suite row", default=str)
    return row


# -- dispatch -------------------------------------------------------------------------------------
def _devices(jobs: int | None) -> list[str]:
    try:
        import torch

        n = torch.cuda.device_count()
    except Exception:  # a broken CUDA install still lets the suite run on the CPU
        n = 0
    devs = [f"cuda:{i}" for i in range(n)] or ["cpu"]
    if jobs and jobs > len(devs):
        devs = [devs[i % len(devs)] for i in range(jobs)]
    return devs[: jobs or len(devs)]


def _child(job: Job, log_path: str, conn) -> None:
    """A scene in its own process: output to its log, the row back through ``conn``."""
    import sys

    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # whatever the parent had put there
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    conn.send(run_scene(job))
    conn.close()


def _tail(path: str, n: int = 20) -> list[str]:
    try:
        with open(path, errors="replace") as f:
            return [ln.rstrip("\n") for ln in f.readlines()[-n:]]
    except OSError:
        return []


def _crashed_row(job: Job, exitcode: int, log_path: str) -> dict:
    """The row of a scene whose process died (a segfault, the OOM killer's SIGKILL, an exit)."""
    import signal

    row = {
        "dataset": job.dataset,
        "scene": job.scene,
        "method": job.method,
        "scene_dir": job.scene_dir,
        "run_dir": job.run_dir,
        "device": job.device,
        "status": "crashed",
        "exitcode": exitcode,
        "log": log_path,
        "log_tail": _tail(log_path),
    }
    if exitcode < 0:
        try:
            row["signal"] = signal.Signals(-exitcode).name
        except ValueError:
            row["signal"] = f"signal {-exitcode}"
        row["error"] = f"the scene's process was killed by {row['signal']}"
    else:
        row["error"] = f"the scene's process exited with code {exitcode} before it wrote its row"
    os.makedirs(job.run_dir, exist_ok=True)
    write_json(os.path.join(job.run_dir, RESULT_FILE), row, "suite row", default=str)
    return row


def _run_local(jobs: list[Job], devices: list[str], on_done=None) -> list[dict]:
    """Each scene in its own process, ``len(devices)`` at a time; a scene that crashes is
    recorded as such and the others go on. ``on_done(i, row)`` runs as each scene ends."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    # CUDA cannot be forked: spawn for GPU workers; CPU-only workers fork (seconds faster each)
    ctx = mp.get_context("fork" if all(d == "cpu" for d in devices) else "spawn")
    rows: list[dict | None] = [None] * len(jobs)
    pending, free, running = list(range(len(jobs))), list(devices), {}
    while pending or running:
        while pending and free:
            i = pending.pop(0)
            job = jobs[i]
            job.device = free.pop(0)
            log_path = job.run_dir.rstrip(os.sep) + ".log"
            os.makedirs(os.path.dirname(log_path) or ".", exist_ok=True)
            recv, send = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_child, args=(job, log_path, send), name=f"triags-{job.scene}")
            p.start()
            send.close()
            running[p.sentinel] = {"i": i, "p": p, "recv": recv, "log": log_path, "row": None}
        # read rows as they come (a large one would block its sender until read), reap on exit
        conns = {r["recv"]: s for s, r in running.items() if r["recv"] is not None}
        for ready in wait(list(running) + list(conns)):
            if ready in conns:
                if conns[ready] not in running:  # its process was reaped just before
                    continue
                r = running[conns[ready]]
                try:
                    r["row"] = ready.recv()
                except EOFError:  # died before it could send its row
                    pass
                ready.close()
                r["recv"] = None
                continue
            r = running.pop(ready)
            if r["recv"] is not None:  # exited with a row still in the pipe
                try:
                    r["row"] = r["recv"].recv() if r["recv"].poll() else None
                except EOFError:
                    pass
                r["recv"].close()
            r["p"].join()
            job, row, code = jobs[r["i"]], r["row"], r["p"].exitcode
            if row is None:
                row = _crashed_row(job, code, r["log"])
            elif code != 0:  # the row was sent, then the process died in its teardown
                row["exitcode"] = code
            rows[r["i"]] = row
            free.append(job.device)
            if on_done is not None:
                on_done(r["i"], row)
    return rows


def _run_ray(jobs: list[Job], address: str) -> list[dict]:
    try:
        import ray
    except ImportError as e:
        raise ConfigError("--ray needs the 'ray' package (pip install ray)") from e
    kw = {}
    if address == "local":
        # a local instance's workers see this interpreter's import path (an uninstalled checkout,
        # injected train functions); cluster nodes need triags installed on each of them
        import sys

        kw["runtime_env"] = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}}
    ray.init(
        address=None if address == "local" else address,
        ignore_reinit_error=True,
        include_dashboard=False,
        log_to_driver=False,
        **kw,
    )
    gpus = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
    task = ray.remote(num_gpus=gpus, num_cpus=1)(run_scene)
    for j in jobs:
        j.device = "cuda" if gpus else "cpu"  # Ray sets CUDA_VISIBLE_DEVICES per task
    refs = [task.remote(j) for j in jobs]
    rows = []
    for j, ref in zip(jobs, refs):  # one lost worker costs its scene, not the suite
        try:
            rows.append(ray.get(ref))
        except Exception as e:  # ray's worker-died / task errors
            row = _crashed_row(j, -1, j.run_dir.rstrip(os.sep) + ".log")
            row["error"] = f"the Ray task of this scene failed: {type(e).__name__}: {e}"
            rows.append(row)
    return rows


def run_suite(
    dataset: str,
    root: str,
    out: str,
    *,
    method: str = "triags",
    scenes=None,
    gt_root: str | None = None,
    train_fn=DEFAULT_TRAIN,
    iterations: int | None = None,
    downscale: int | None = None,
    preset: str | None = None,
    overrides: dict | None = None,
    score_opts: dict | None = None,
    jobs: int | None = None,
    ray_address: str | None = None,
    force: bool = False,
    rescore: bool = False,
    ablation_k=None,
) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "markdown": path, "csv": path}``.

    ``ablation_k`` (TnT): also train the first scene once per k in the list with
    ``overrides={"tggc": {"k": k}}`` (the paper's Table 5 uses Truck).
    """
    found = discover(dataset, root, scenes, gt_root)
    _check_out(out, root, found)
    os.makedirs(out, exist_ok=True)
    todo = []
    for s in found:
        kw = train_kwargs_for(
            dataset,
            s["scene"],
            iterations=iterations,
            downscale=downscale,
            overrides=overrides,
            preset=preset,
        )
        todo.append(
            Job(
                dataset,
                s["scene"],
                s["scene_dir"],
                os.path.join(out, s["scene"]),
                s["gt"],
                method,
                train_fn,
                kw,
                dict(score_opts or {}),
                force=force,
                rescore=rescore,
            )
        )
    for k in ablation_k or []:
        base = todo[0]
        ov = json.loads(json.dumps(overrides or {}))
        ov.setdefault("tggc", {})["k"] = int(k)
        kw = dict(base.train_kwargs, overrides=ov)
        todo.append(
            Job(
                dataset,
                base.scene,
                base.scene_dir,
                os.path.join(out, "ablation_k", f"k{k}"),
                base.gt,
                method,
                train_fn,
                kw,
                dict(base.score),
                force=force,
                rescore=rescore,
                ablation_k=int(k),
            )
        )
    done: list[dict | None] = [None] * len(todo)

    def record(i: int, row: dict):
        """Tables and suite.json as each scene ends: a killed suite keeps what finished."""
        if todo[i].ablation_k is not None:
            row["ablation_k"] = todo[i].ablation_k
        done[i] = row
        rows = [r for r in done if r is not None]
        paths = write_tables(dataset, rows, out, method)
        write_json(
            os.path.join(out, "suite.json"),
            {
                "dataset": dataset,
                "root": root,
                "method": method,
                "jobs": [asdict(j) | {"train": str(j.train)} for j in todo],
                "rows": rows,
            },
            "suite summary",
            default=str,
        )
        return paths

    if ray_address:
        for i, row in enumerate(_run_ray(todo, ray_address)):
            record(i, row)
    else:
        _run_local(todo, _devices(jobs), on_done=record)
    md, csv_path = write_tables(dataset, [r for r in done if r is not None], out, method)
    return {"rows": done, "markdown": md, "csv": csv_path}


# -- tables ---------------------------------------------------------------------------------------
def _f(x, nd=2):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def write_tables(dataset: str, rows: list[dict], out: str, method: str = "triags"):
    """Write ``results.md`` and ``results.csv``; returns their paths."""
    main = [r for r in rows if "ablation_k" not in r]
    done = [r for r in main if r.get("status") == "done"]
    ours = f"{method} (this run)"
    csv_rows = []  # (dataset, scene, method, metric, value, source)
    for r in rows:
        for k, v in (r.get("scores") or {}).items():
            if isinstance(v, (int, float)) and v is not None:
                csv_rows.append(
                    (
                        dataset,
                        r["scene"],
                        method + (f" k={r['ablation_k']}" if "ablation_k" in r else ""),
                        k,
                        v,
                        "this run",
                    )
                )
    md = [f"# triags suite: {dataset}", ""]
    per_scene_hdr, per_scene = [], []
    if dataset == "dtu":
        culling = sorted({r["scores"]["culling"] for r in done})
        dens = sorted({r["scores"]["density"] for r in done})
        md.append(
            f"Chamfer distance (mm, DTU world frame), lower is better. Culling: "
            f"{'; '.join(culling) or 'n/a'}. Sampling/thinning density: "
            f"{', '.join(map(str, dens)) or 'n/a'} mm."
        )
        per_scene_hdr = ["scene", "accuracy", "completeness", "chamfer", "status"]
        for r in main:
            s = r.get("scores") or {}
            per_scene.append(
                [
                    r["scene"],
                    _f(s.get("accuracy"), 3),
                    _f(s.get("completeness"), 3),
                    _f(s.get("chamfer"), 3),
                    r.get("status"),
                ]
            )
        if len(done) > 1:
            per_scene.append(
                [
                    f"mean ({len(done)} scenes)",
                    *[
                        _f(np.mean([r["scores"][k] for r in done]), 3)
                        for k in ("accuracy", "completeness", "chamfer")
                    ],
                    "",
                ]
            )
        by = {r["scene"]: r["scores"]["chamfer"] for r in done}
        cols = [f"scan{s}" for s in published.DTU_SCANS]
        ours_vals = [by.get(c) for c in cols]
        have = [v for v in ours_vals if v is not None]
        paper = [
            [m, *[_f(v) for v in vals], _f(published.DTU_MEAN[m]), published.DTU_TIME[m]]
            for m, vals in published.DTU_CD.items()
        ]
        paper.append(
            [
                ours,
                *[_f(v) for v in ours_vals],
                _f(np.mean(have))
                if len(have) == 15
                else (f"{_f(np.mean(have))} ({len(have)}/15)" if have else "–"),
                "",
            ]
        )
        paper_hdr = ["Method", *map(str, published.DTU_SCANS), "Mean", "Time"]
        if not have:
            md.append(
                "\nNone of this run's scenes is one of the 15 benchmark scans, so our row "
                "in the paper's table is empty."
            )
        for m, vals in published.DTU_CD.items():
            csv_rows += [
                (dataset, f"scan{s}", m, "chamfer", v, "paper Table 1")
                for s, v in zip(published.DTU_SCANS, vals)
            ]
    elif dataset == "tnt":
        md.append("F1 at the per-scene tau (official training-set protocol), higher is better.")
        per_scene_hdr = ["scene", "tau", "precision", "recall", "F1", "status"]
        for r in main:
            s = r.get("scores") or {}
            per_scene.append(
                [
                    r["scene"],
                    s.get("tau", "–"),
                    _f(s.get("precision"), 3),
                    _f(s.get("recall"), 3),
                    _f(s.get("f1"), 3),
                    r.get("status"),
                ]
            )
        by = {r["scene"]: r["scores"]["f1"] for r in done}
        ours_vals = [by.get(s) for s in published.TNT_SCENES]
        have = [v for v in ours_vals if v is not None]
        paper = [
            [m, *[_f(v) for v in vals], _f(published.TNT_MEAN[m]), published.TNT_TIME[m]]
            for m, vals in published.TNT_F1.items()
        ]
        paper.append(
            [
                ours,
                *[_f(v) for v in ours_vals],
                _f(np.mean(have)) + ("" if len(have) == 6 else f" ({len(have)}/6)")
                if have
                else "–",
                "",
            ]
        )
        paper_hdr = ["Method", *published.TNT_SCENES, "Mean", "Time"]
        for m, vals in published.TNT_F1.items():
            csv_rows += [
                (dataset, s, m, "f1", v, "paper Table 2")
                for s, v in zip(published.TNT_SCENES, vals)
            ]
    elif dataset == "nerf":
        conv = done[0]["scores"]["convention"] if done else {}
        md.append(
            "Chamfer distance x1e-2 (scene units), lower is better. Convention: "
            f"{conv.get('protocol', 'n/a')}; {conv.get('distance', '')}; "
            f"{conv.get('combine', '')}; {conv.get('n_points', '')} points."
        )
        per_scene_hdr = ["scene", "accuracy", "completeness", "CD x1e-2", "status"]
        for r in main:
            s = r.get("scores") or {}
            per_scene.append(
                [
                    r["scene"],
                    _f(s.get("accuracy"), 4),
                    _f(s.get("completeness"), 4),
                    _f(s.get("chamfer_x1e2")),
                    r.get("status"),
                ]
            )
        by = {r["scene"]: r["scores"]["chamfer_x1e2"] for r in done}
        ours_vals = [by.get(s) for s in published.NERF_SCENES]
        have = [v for v in ours_vals if v is not None]
        paper = [
            [m, *[_f(v) for v in vals], _f(published.NERF_MEAN[m])]
            for m, vals in published.NERF_CD.items()
        ]
        paper.append(
            [
                ours,
                *[_f(v) for v in ours_vals],
                _f(np.mean(have)) + ("" if len(have) == 8 else f" ({len(have)}/8)")
                if have
                else "–",
            ]
        )
        paper_hdr = ["Method", *published.NERF_SCENES, "AVG"]
        for m, vals in published.NERF_CD.items():
            csv_rows += [
                (dataset, s, m, "chamfer_x1e2", v, "paper Table 3")
                for s, v in zip(published.NERF_SCENES, vals)
            ]
    else:
        from ..eval.mip360 import group_means

        md.append(
            "Test views = every 8th image; images_4 outdoor, images_2 indoor. LPIPS: VGG, "
            "3DGS convention ([0,1] input), or n/a when no weights are on disk."
        )
        per_scene_hdr = ["scene", "PSNR", "SSIM", "LPIPS", "status"]
        for r in main:
            s = r.get("scores") or {}
            per_scene.append(
                [
                    r["scene"],
                    _f(s.get("psnr")),
                    _f(s.get("ssim"), 3),
                    _f(s.get("lpips"), 3) if s.get("lpips") is not None else ("n/a" if s else "–"),
                    r.get("status"),
                ]
            )
        g = group_means({r["scene"]: r["scores"] for r in done})
        paper = [
            [m, *[_f(v, 3 if i % 3 else 2) for i, v in enumerate(o + i_)]]
            for m, (o, i_) in published.MIP360.items()
        ]

        def grp(name):
            x = g.get(name)
            if not x:
                return ["–"] * 3
            return [
                _f(x["psnr"]),
                _f(x["ssim"], 3),
                _f(x["lpips"], 3) if x["lpips"] is not None else "n/a",
            ]

        paper.append([ours, *grp("outdoor"), *grp("indoor")])
        paper_hdr = [
            "Method",
            "out PSNR",
            "out SSIM",
            "out LPIPS",
            "in PSNR",
            "in SSIM",
            "in LPIPS",
        ]
    md += ["", "## This run, per scene", "", _md_table(per_scene_hdr, per_scene), ""]
    md += ["## Beside the paper", "", _md_table(paper_hdr, paper), ""]
    abl = [r for r in rows if "ablation_k" in r]
    if abl:
        hdr = ["Variant", "F1 (this run)", "PSNR (paper)", "F1 5mm (paper)", "it/s (paper)"]
        tab = []
        for r in sorted(abl, key=lambda r: r["ablation_k"]):
            p = published.ABLATION_K.get(r["ablation_k"], (None, None, None))
            tab.append(
                [
                    f"k={r['ablation_k']}",
                    _f((r.get("scores") or {}).get("f1"), 3),
                    _f(p[0]),
                    _f(p[1]),
                    _f(p[2], 1),
                ]
            )
        md += ["## Ablation on k (TGGC neighbours)", "", _md_table(hdr, tab), ""]
    failed = [r for r in rows if r.get("status") != "done"]
    if failed:
        md += (
            ["## Failed scenes", ""] + [f"- {r['scene']}: {r.get('error')}" for r in failed] + [""]
        )
    md_path = os.path.join(out, "results.md")
    write_text(md_path, "\n".join(md), "results table")
    csv_path = os.path.join(out, "results.csv")
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(["dataset", "scene", "method", "metric", "value", "source"])
    w.writerows(csv_rows)
    write_text(csv_path, buf.getvalue(), "results CSV")
    return md_path, csv_path
