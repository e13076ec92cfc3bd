"""GPU check phases for ``scripts/gpu_check.sh``: timings, one training run, the Markdown table.

``python scripts/gpu_check.py bench --out DIR``: forward and forward+backward wall time of
``rasterize(..., backend="cuda")`` at 100k / 1M Gaussians x 800x600 / 1600x1200 (SH degree 3, a
DTU-like surface scene: an object and a ground plane covered by flat Gaussians), split into the
PyTorch preprocessing and the CUDA compositing, writes ``DIR/bench.json``.

``python scripts/gpu_check.py train --out DIR --steps N``: one ``run_pipeline`` on a synthetic
DTU-like scene (``triags.data.synthetic.make_scene``) on the GPU, writes ``DIR/train.json`` (a
skip note when the pipeline has not landed).

``python scripts/gpu_check.py report --out DIR``: ``DIR/gpu_check.md`` from the JSON files.

Timings are medians of CUDA-event-timed repetitions after warm-up; nothing here asserts them.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# RaDe-GS reports 10 min for 30k DTU iterations at -r 2: 20 ms per whole iteration.
RADEGS_MS_PER_ITER = 10 * 60 * 1000 / 30000
TARGET_FACTOR = 1.2


def surface_scene(n: int, seed: int = 0, sh_degree: int = 3):
    """n flat Gaussians on a sphere (r = 0.8) and a ground plane (z = -0.8), DTU-like.

    In-surface sigma = sqrt(area / n) so neighbours overlap about as in a trained model; the
    normal axis is 10x thinner. Returns CPU tensors (means, quats, scales, opacities, sh).
    """
    import torch

    g = torch.Generator().manual_seed(seed)
    n_sph = n // 2
    d = torch.randn(n_sph, 3, generator=g)
    sph = 0.8 * d / d.norm(dim=-1, keepdim=True)
    pl = torch.rand(n - n_sph, 3, generator=g) * 4 - 2
    pl[:, 2] = -0.8
    means = torch.cat([sph, pl])
    area = 4 * math.pi * 0.64 + 16.0
    s = math.sqrt(area / n)
    scales = s * torch.exp(0.3 * torch.randn(n, 3, generator=g))
    scales[:, 2] *= 0.1
    # Orient the thin axis along the surface normal (sphere: radial; plane: z).
    nrm = torch.cat([sph / 0.8, torch.tensor([[0.0, 0.0, 1.0]]).expand(n - n_sph, 3)])
    z = torch.tensor([0.0, 0.0, 1.0])
    axis = torch.cross(z.expand_as(nrm), nrm, dim=-1)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (nrm * z).sum(-1, keepdim=True)
    half = 0.5 * torch.atan2(sin, cos)
    axis = torch.where(sin > 1e-8, axis / sin.clamp_min(1e-8), torch.tensor([1.0, 0.0, 0.0]))
    quats = torch.cat([torch.cos(half), torch.sin(half) * axis], -1)
    opac = 0.3 + 0.7 * torch.rand(n, generator=g)
    sh = 0.2 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g)
    return means, quats, scales, opac, sh


def _camera(width: int, height: int):
    import torch

    from triags.cameras import look_at

    vm = look_at([0.0, -2.6, 1.2], [0.0, 0.0, -0.2]).float()
    f = 1.1 * width  # DTU's field of view (about 49 degrees horizontally)
    K = torch.tensor([[f, 0.0, width / 2 + 1.5], [0.0, f, height / 2 - 1.0], [0.0, 0.0, 1.0]])
    return vm, K


def _time_ms(fn, reps: int, warmup: int = 3, cuda: bool = True) -> float:
    import torch

    for _ in range(warmup):
        fn()
    if not cuda:  # the CPU dry run: wall clock
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(1000 * (time.perf_counter() - t0))
        return statistics.median(ts)
    torch.cuda.synchronize()
    ts = []
    for _ in range(reps):
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        torch.cuda.synchronize()
        ts.append(a.elapsed_time(b))
    return statistics.median(ts)


def bench(out: Path, reps: int, dry_run: bool = False) -> dict:
    """The timing table; ``dry_run``: the CPU backend on tiny sizes, to test this script."""
    import torch

    from triags.render import rasterize
    from triags.render.projection import preprocess

    dev, backend = ("cpu", "cpu") if dry_run else ("cuda", "cuda")
    counts = (2_000, 5_000) if dry_run else (100_000, 1_000_000)
    sizes = ((80, 60), (160, 120)) if dry_run else ((800, 600), (1600, 1200))
    rows = []
    for n in counts:
        cpu = surface_scene(n)
        leaves = [t.to(dev).requires_grad_(True) for t in cpu]
        means, quats, scales, opac, sh = leaves
        for W, H in sizes:
            vm, K = (t.to(dev) for t in _camera(W, H))

            def fwd():
                return rasterize(
                    means, quats, scales, opac, sh, vm, K, W, H, sh_degree=3, backend=backend
                )

            def loss_of(r):
                return (
                    r.color.sum()
                    + r.depth.sum()
                    + r.median_depth.sum()
                    + r.normal.sum()
                    + r.alpha.sum()
                )

            def fwd_bwd():
                for t in leaves:
                    t.grad = None
                loss_of(fwd()).backward()

            def pre_fwd_bwd():  # the PyTorch preprocessing alone, forward + backward
                for t in leaves:
                    t.grad = None
                p = preprocess(means, quats, scales, opac, sh, vm, K, W, H, sh_degree=3)
                (
                    p.means2d.sum()
                    + p.conic.sum()
                    + p.opacity.sum()
                    + p.plane.sum()
                    + p.normal.sum()
                    + p.colors.sum()
                ).backward()

            cuda = not dry_run
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            r = fwd()
            row = dict(
                n=n,
                width=W,
                height=H,
                visible=int((r.radii > 0).sum()),
                mean_alpha=float(r.alpha.detach().mean()),
            )
            with torch.no_grad():
                row["fwd_nograd_ms"] = _time_ms(fwd, reps, cuda=cuda)
            row["fwd_ms"] = _time_ms(fwd, reps, cuda=cuda)
            row["fwd_bwd_ms"] = _time_ms(fwd_bwd, reps, cuda=cuda)
            row["pre_fwd_bwd_ms"] = _time_ms(pre_fwd_bwd, reps, cuda=cuda)
            row["peak_mem_gib"] = torch.cuda.max_memory_allocated() / 2**30 if cuda else 0.0
            rows.append(row)
            print(json.dumps(row), flush=True)
            del r
        leaves = means = quats = scales = opac = sh = None  # free the GPU copies
        if not dry_run:
            torch.cuda.empty_cache()
    name = "CPU dry run (backend cpu)" if dry_run else torch.cuda.get_device_name()
    res = dict(device=name, torch=torch.__version__, cuda=torch.version.cuda, reps=reps, rows=rows)
    (out / "bench.json").write_text(json.dumps(res, indent=1))
    return res


def train(out: Path, steps: int, width: int, height: int, device: str = "cuda") -> dict:
    import torch

    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    res = dict(steps=steps, width=width, height=height, device=device)
    try:
        from triags.app.pipeline import run_pipeline
        from triags.data.synthetic import make_scene
    except ImportError as exc:
        res["skipped"] = f"pipeline not available ({exc})"
        (out / "train.json").write_text(json.dumps(res, indent=1))
        return res
    scene_dir = out / "train_scene"
    # Written first so that a run cut by the shell's timeout still leaves a row.
    (out / "train.json").write_text(
        json.dumps(dict(res, wall_s=float("nan"), error="did not finish (timeout)"))
    )
    t0 = time.time()
    try:
        make_scene(scene_dir, layout="dtu", seed=0, width=width, height=height)
    except Exception as exc:  # e.g. Open3D missing on the GPU machine
        res.update(
            skipped=f"synthetic scene failed ({type(exc).__name__}: {exc})", wall_s=float("nan")
        )
        (out / "train.json").write_text(json.dumps(res, indent=1))
        return res
    res["scene_s"] = time.time() - t0
    sync()
    t0 = time.time()
    try:
        # downscale=1: the scene is written at the training size (DTU -r 2 is 800x600).
        metrics = run_pipeline(
            scene_dir,
            out / "train_run",
            method="triags",
            iterations=steps,
            downscale=1,
            device=device,
            progress=False,
        )
        metrics = metrics or {}
        tr = metrics.get("train") or {}
        res["train_s"] = tr.get("seconds")
        res["n_gaussians"] = tr.get("n_gaussians")
        res["step_time_split_s"] = tr.get("step_time_split_s")
        # Scalars one level deep (images/psnr, geometry/chamfer, ...), for the record.
        flat = {}
        for k, v in metrics.items():
            if isinstance(v, (int, float)):
                flat[k] = v
            elif isinstance(v, dict):
                flat.update(
                    {
                        f"{k}.{kk}": vv
                        for kk, vv in v.items()
                        if isinstance(vv, (int, float)) and not isinstance(vv, bool)
                    }
                )
        res["metrics"] = flat
    except Exception as exc:  # a failed run is a result to record, not a crash of the check
        res["error"] = f"{type(exc).__name__}: {exc}"
        res["traceback"] = traceback.format_exc()[-4000:]
    sync()
    res["wall_s"] = time.time() - t0
    res["ms_per_step_incl_mesh_eval"] = 1000 * res["wall_s"] / max(steps, 1)
    per_step = 1000 * (res.get("train_s") or res["wall_s"]) / max(steps, 1)
    res["train_ms_per_step"] = per_step
    # 30k training steps plus this run's fixed cost (scene load, render, mesh, eval).
    fixed = res["wall_s"] - (res.get("train_s") or res["wall_s"])
    res["extrapolated_30k_min"] = (per_step * 30000 / 1000 + fixed) / 60
    (out / "train.json").write_text(json.dumps(res, indent=1))
    return res


def report(out: Path) -> str:
    lines = ["# triags GPU check", ""]
    env = out / "env.txt"
    if env.exists():
        lines += ["```", env.read_text().strip(), "```", ""]
    for name, title in (("build.txt", "Build"), ("tests.txt", "CUDA equivalence tests")):
        f = out / name
        if f.exists():
            tail = f.read_text().strip().splitlines()[-6:]
            lines += [f"## {title}", "", "```", *tail, "```", ""]
    b = out / "bench.json"
    if b.exists():
        d = json.loads(b.read_text())
        budget = TARGET_FACTOR * RADEGS_MS_PER_ITER
        lines += [
            f"## Rasterizer timings ({d['device']}, torch {d['torch']}, CUDA {d['cuda']}, "
            f"median of {d['reps']})",
            "",
            "| Gaussians | image | visible | fwd no-grad ms | fwd ms | fwd+bwd ms | "
            "of which torch preprocess fwd+bwd ms | peak GiB |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in d["rows"]:
            lines.append(
                f"| {r['n']:,} | {r['width']}x{r['height']} | {r['visible']:,} | "
                f"{r['fwd_nograd_ms']:.2f} | {r['fwd_ms']:.2f} | {r['fwd_bwd_ms']:.2f} | "
                f"{r['pre_fwd_bwd_ms']:.2f} | {r['peak_mem_gib']:.2f} |"
            )
        big = [r for r in d["rows"] if r["n"] == 1_000_000 and r["width"] == 1600]
        if big:
            ok = big[0]["fwd_bwd_ms"] <= budget
            lines += [
                "",
                f"Target: fwd+bwd at 1M Gaussians, 1600x1200 <= {budget:.1f} ms "
                f"(1.2 x RaDe-GS's {RADEGS_MS_PER_ITER:.0f} ms per iteration): "
                f"{big[0]['fwd_bwd_ms']:.2f} ms, {'met' if ok else 'NOT met'}.",
            ]
        lines.append("")
    t = out / "train.json"
    if t.exists():
        d = json.loads(t.read_text())
        lines += ["## Training run (synthetic DTU-like scene)", ""]
        if "skipped" in d:
            lines.append(f"Skipped: {d['skipped']}.")
        else:
            nan = float("nan")
            f = lambda k: nan if d.get(k) is None else d[k]  # noqa: E731
            lines += [
                "| steps | image | wall s (all) | train s | train ms/step | Gaussians "
                "| 30k extrapolated min | status |",
                "|---|---|---|---|---|---|---|---|",
                f"| {d['steps']} | {d['width']}x{d['height']} | {f('wall_s'):.1f} | "
                f"{f('train_s'):.1f} | {f('train_ms_per_step'):.1f} | "
                f"{d.get('n_gaussians')} | {f('extrapolated_30k_min'):.1f} | "
                f"{'error: ' + d['error'] if 'error' in d else 'ok'} |",
            ]
            if d.get("step_time_split_s"):
                lines += [
                    "",
                    "Step time split (s, whole run): `" + json.dumps(d["step_time_split_s"]) + "`",
                ]
            if "metrics" in d:
                lines += ["", "Metrics: `" + json.dumps(d["metrics"])[:1500] + "`"]
            lines += [
                "",
                "Target: 30k steps in under 12 minutes on an H100 (the extrapolation "
                "is linear in steps; densification makes late steps costlier).",
            ]
        lines.append("")
    text = "\n".join(lines)
    (out / "gpu_check.md").write_text(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="triags GPU check phases")
    ap.add_argument("phase", choices=["bench", "train", "report"])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--width", type=int, default=800)
    ap.add_argument("--height", type=int, default=600)
    ap.add_argument("--device", default="cuda", help="cpu: a dry run of the phase")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.phase == "bench":
        bench(args.out, args.reps, dry_run=args.device == "cpu")
    elif args.phase == "train":
        print(
            json.dumps(train(args.out, args.steps, args.width, args.height, args.device), indent=1)
        )
    else:
        print(report(args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
