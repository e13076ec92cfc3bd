"""TGGC ablation on synthetic scenes with exact ground truth.

Every variant trains with the same step budget on the same scenes through the full pipeline
(``triags.train.pipeline.run_pipeline``: train, test renders, TSDF mesh, Chamfer/F1 against the
scene's ground-truth points) and reports mesh Chamfer, F1, test PSNR and iterations/s.

Variants (``--variants``, comma separated; default all):
    3dgs, radegs, pgsr            method presets (pgsr: one rendered neighbour per step, pairwise)
    triags_k1/_k4/_k8/_k12        TGGC consensus with k neighbours (+ the PGSR terms)
    triags_l2                     k=12 with L2 (r^2/sigma^2) instead of Geman-McClure
    triags_detached               k=12 with the consensus X* detached (a fixed target)
    literal                       the paper's formulation read literally (degenerate; control)
    released                      the released code's sign handling (ablation of the bug)
Scenes (``--scenes``): ``dtu:<seed>`` / ``blender:<seed>``, a dtu scene optionally with
``:<opt>+<opt>...`` from ``statue`` / ``blocks`` (object family; default the tabletop parts),
``wall`` (a textured back wall), ``obj`` (SfM-like points on the objects only, as an
object-focused capture gives), ``tex<S>`` (ground texture strength S in [0, 1]);
``--seeds 0,1,2`` repeats every spec with each seed instead of its own. ``--noise-scene dtu:0``
adds a copy with 0.5 degree rotation noise on the written poses, trained with
``--noise-variants``.

Per dtu run also the mesh's per-pixel depth error against the exact depth maps, split by the
masks into object and background pixels (``floaters.depth_errors``); the summary table gives
each variant's mean and 95% interval (Student t over the scenes x seeds) per metric.

Runs train at ``--width`` x ``--height`` (the CPU scale's ``max_width`` is raised to it). A small
CPU version, then the run behind ``bench/results/ablation_320.md`` (about 2 h on 2 cores)::

    python bench/ablation.py --steps 300 --width 128 --height 96 --views 20 \\
        --scenes dtu:0,dtu:1,dtu:2,blender:0 --out /tmp/ablation --md bench/results/ablation.md
    python bench/ablation.py --steps 1000 --width 320 --height 240 --views 32 --floor \\
        --variants 3dgs,radegs,pgsr,triags_k1,triags_k4,triags_k8,triags_k12,triags_l2,triags_detached,literal \\
        --out /tmp/ablation320 --md bench/results/ablation_320.md

The background benchmark (six scene kinds x three seeds, the CPU defaults; about 72 default runs,
~6 h on 2 quiet cores here)::

    python bench/ablation.py --steps 3000 --width 200 --height 150 --views 49 --noise-scene '' \\
        --scenes dtu:0:obj,dtu:0:obj+wall,dtu:0:statue+obj,dtu:0:blocks+obj+wall,dtu:0:obj+tex0.3,dtu:0 \\
        --seeds 1,2,3 --variants 3dgs,radegs,pgsr,triags_k12 --mask-mode off \\
        --out /tmp/background --md bench/results/background.md

Timings on a shared 2-core machine are noisy; the table says so.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_paths import work_dir  # noqa: E402

VARIANTS: dict[str, tuple[str, dict]] = {
    "3dgs": ("3dgs", {}),
    "radegs": ("radegs", {}),
    "pgsr": ("pgsr", {}),
    "triags_k1": ("triags", {"tggc": {"k": 1}}),
    "triags_k4": ("triags", {"tggc": {"k": 4}}),
    "triags_k8": ("triags", {"tggc": {"k": 8}}),
    "triags_k12": ("triags", {"tggc": {"k": 12}}),
    "triags_l2": ("triags", {"tggc": {"k": 12, "robust": "l2"}}),
    "triags_detached": ("triags", {"tggc": {"k": 12, "detach_consensus": True}}),
    "literal": ("triags", {"tggc": {"k": 12, "mode": "literal"}}),
    "released": ("triags", {"tggc": {"k": 12, "mode": "released"}}),
}
# Not a method: the exact ground-truth depth maps through the same TSDF fusion and scoring. No
# trained model can score better than this with this mesher at this resolution (the floor).
FLOOR = "gt_depth_tsdf"


def scene_options(opts: str) -> dict:
    """``make_scene`` keywords of a spec's ``+``-joined options (module doc)."""
    kw: dict = {}
    for o in (o for o in opts.split("+") if o):
        if o in ("statue", "blocks", "tabletop"):
            kw["objects"] = o
        elif o == "wall":
            kw["back_wall"] = True
        elif o == "obj":
            kw["sparse_on"] = "object"
        elif o.startswith("tex"):
            try:
                kw["ground_texture"] = float(o[3:])
            except ValueError:
                raise SystemExit(f"ablation: scene option {o!r}: tex takes a number (tex0.3)")
        else:
            raise SystemExit(
                f"ablation: unknown scene option {o!r} (statue, blocks, wall, obj, tex<S>)"
            )
    return kw


def expand_specs(specs: list[str], seeds: list[int] | None) -> list[str]:
    """Every spec once per seed of ``seeds`` (its own seed replaced), or as given."""
    if not seeds:
        return specs
    out = []
    for spec in specs:
        layout, _, rest = spec.split(":", 2) + [""] * (2 - spec.count(":"))
        out += [":".join([layout, str(s)] + ([rest] if rest else [])) for s in seeds]
    return out


def scene_kind(name: str) -> str:
    """A scene name without its seed: the runs a summary row pools."""
    head, _, opts = name.partition("_")
    return head.rstrip("0123456789") + (f"_{opts}" if opts else "")


def make_scenes(specs, root: Path, width: int, height: int, views: int | None, noise_spec=None):
    from triags.data.synthetic import make_scene

    scenes = {}
    for spec, noisy in [(s, False) for s in specs] + ([(noise_spec, True)] if noise_spec else []):
        layout, seed, *rest = spec.split(":")
        opts = rest[0] if rest else ""
        kw = scene_options(opts)
        if kw and layout != "dtu":
            raise SystemExit(f"ablation: scene options are for dtu scenes, not {spec!r}")
        name = f"{layout}{seed}" + (f"_{opts.replace('+', '_')}" if opts else "")
        name += "_noise0.5deg" if noisy else ""
        path = root / name
        meta = path / "meta.json"
        if meta.is_file():  # a cached scene is reused only if it was made at this size
            m = json.loads(meta.read_text())
            if (m.get("width"), m.get("height")) != (width, height):
                raise SystemExit(
                    f"ablation: {path} holds a {m.get('width')}x{m.get('height')} "
                    f"scene, not {width}x{height}: use another --out"
                )
        else:
            make_scene(
                path,
                layout=layout,
                seed=int(seed),
                width=width,
                height=height,
                n_views=views,
                n_gt_points=50_000,
                pose_noise_deg=0.5 if noisy else 0.0,
                **kw,
            )
        scenes[name] = path
    return scenes


def _geometry(geo: dict) -> dict:
    return {k: geo.get(k) for k in ("chamfer", "f1", "accuracy", "completeness")}


def run_one(scene_path: Path, out: Path, variant: str, steps: int, extra: dict, dump: bool) -> dict:
    from triags.app.pipeline import run_pipeline
    from triags.train.config import merge_overrides

    method, ov = VARIANTS[variant]
    ov = merge_overrides(ov, extra)
    if dump and method == "triags":
        ov = merge_overrides(
            ov, {"tggc": {"dump_dir": str(out / "residuals"), "dump_every": max(steps // 10, 1)}}
        )
    t = time.perf_counter()
    m = run_pipeline(
        scene_path, out, method=method, iterations=steps, device="cpu", progress=False, overrides=ov
    )
    geo = m.get("geometry") or {}
    return {
        **_geometry(geo),
        **depth_scores(out / "mesh.ply", Path(scene_path)),
        "psnr": (m.get("images") or {}).get("psnr"),
        "its_per_s": m["train"]["its_per_s"],
        "train_s": m["train"]["seconds"],
        "split_s": m["train"].get("step_time_split_s"),
        "wall_s": round(time.perf_counter() - t, 1),
        "n_gaussians": m["train"]["n_gaussians"],
        "events": m["train"].get("events"),
        "steps": steps,
        "resolution": m.get("resolution"),
    }


def depth_scores(mesh_path: Path, scene_path: Path) -> dict:
    """The mesh's per-pixel depth errors against the scene's exact depth maps, split by its masks
    (``floaters.depth_errors``), keyed ``depth_*``; empty without a mesh or masks."""
    if not (mesh_path.is_file() and (scene_path / "mask").is_dir()):
        return {}
    import open3d as o3d
    from floaters import depth_errors

    from triags.data import load_scene

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    return {
        f"depth_{k}": v for k, v in depth_errors(mesh, load_scene(scene_path), scene_path).items()
    }


def remesh_one(run_dir: Path) -> dict:
    """Fuse and score a finished run's mesh again from its saved model (no training)."""
    import datetime

    from triags.app.pipeline import mesh_run

    geo = mesh_run(run_dir, device="cpu", progress=False).get("geometry") or {}
    return {
        **_geometry(geo),
        "remeshed": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


def tsdf_floor(scene_path: Path) -> dict:
    """Chamfer/F1 of the TSDF of the scene's exact depth maps, meshed and scored as a run is."""
    import dataclasses

    import numpy as np
    import open3d as o3d

    from triags.app.pipeline import score_mesh
    from triags.data import load_scene
    from triags.data.synthetic import exact_depth_paths
    from triags.mesh.extract import params_for_scene
    from triags.mesh.tsdf import clean_mesh, crop_to_sphere, fuse
    from triags.train.config import build_config

    scene_path = Path(scene_path)
    sc = load_scene(scene_path)
    depth_of = exact_depth_paths(scene_path)
    mcfg = dataclasses.replace(build_config("triags", scene_format=sc.format).mesh, num_cluster=50)
    params = params_for_scene(sc, mcfg)

    def frames():
        for cam in sc.train_cameras:
            d = np.load(depth_of[cam.name]).astype(np.float32).copy()
            d[~np.isfinite(d)] = 0.0
            m = sc.mask(cam) if sc.has_masks() else None
            if m is not None:
                d[~m.cpu().numpy().astype(bool).reshape(d.shape)] = 0.0
            yield cam, d, None

    mesh = fuse(frames(), params, color=False)
    crop_to_sphere(mesh, params.center, params.radius)
    mesh = clean_mesh(mesh, num_cluster=mcfg.num_cluster, min_triangles=mcfg.min_cluster_triangles)
    out = scene_path / "gt_depth_tsdf.ply"
    o3d.io.write_triangle_mesh(str(out), mesh)
    geo = score_mesh(out, sc, {"triangles": len(mesh.triangles)}) or {}
    return {**_geometry(geo), "psnr": None, "its_per_s": None, "voxel_size": params.voxel_size}


def _fmt(x, nd=4):
    return "-" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def interval(xs: list[float]) -> tuple[float, float] | None:
    """Mean and the half-width of its 95% Student-t interval (None for fewer than 2)."""
    import numpy as np
    from scipy import stats

    x = np.asarray([v for v in xs if v is not None], float)
    if len(x) < 2:
        return None
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))


SUMMARY = (
    ("chamfer", 5),
    ("f1", 3),
    ("depth_object_median", 4),
    ("depth_background_median", 4),
    ("depth_background_in_front", 3),
)


def summary_lines(results: dict) -> list[str]:
    """Per variant, mean +- 95% half-interval over every (non-noise) dtu scene and seed, and per
    scene kind (the seeds of one spec) for Chamfer and the two depth errors."""
    dtu = sorted({s for s, _ in results if s.startswith("dtu") and "noise" not in s})
    variants = [v for v in VARIANTS if any(v == vv for _, vv in results)]
    if not dtu or not variants:
        return []
    out = [
        f"## Summary: mean and 95% interval over {len(dtu)} dtu scenes (scene kinds x seeds)",
        "",
        "| variant | n | " + " | ".join(m for m, _ in SUMMARY) + " |",
        "|---|---|" + "---|" * len(SUMMARY),
    ]
    for v in variants:
        cells, n = [], 0
        for metric, nd in SUMMARY:
            xs = [results.get((s, v), {}).get(metric) for s in dtu]
            n = max(n, sum(x is not None for x in xs))
            ci = interval(xs)
            cells.append("-" if ci is None else f"{ci[0]:.{nd}f} +- {ci[1]:.{nd}f}")
        out.append(f"| {v} | {n} | " + " | ".join(cells) + " |")
    kinds = sorted({scene_kind(s) for s in dtu})
    if len(kinds) < len(dtu):
        for metric, nd in SUMMARY[:1] + SUMMARY[2:4]:
            out += [
                "",
                f"### {metric} per scene kind (mean +- 95% over its seeds)",
                "",
                "| variant | " + " | ".join(kinds) + " |",
                "|---|" + "---|" * len(kinds),
            ]
            for v in variants:
                cells = []
                for k in kinds:
                    xs = [results.get((s, v), {}).get(metric) for s in dtu if scene_kind(s) == k]
                    ci = interval(xs)
                    cells.append("-" if ci is None else f"{ci[0]:.{nd}f} +- {ci[1]:.{nd}f}")
                out.append(f"| {v} | " + " | ".join(cells) + " |")
    return out + [""]


def write_markdown(results: dict, path: Path, args) -> None:
    scenes = sorted({s for s, _ in results})
    variants = [v for v in list(VARIANTS) + [FLOOR] if any(v == vv for _, vv in results)]
    lines = [
        "# TGGC ablation (small CPU run)",
        "",
        f"Steps {args.steps}, images {args.width}x{args.height}, {args.views or 'default'} views per scene, "
        "CPU, 2 cores (iterations/s are noisy when runs share the machine: see the notes).",
        "",
    ]
    per_run = (("chamfer", 5), ("f1", 3), ("psnr", 2), ("its_per_s", 2))
    if any("depth_background_median" in r for r in results.values() if isinstance(r, dict)):
        per_run += (("depth_object_median", 4), ("depth_background_median", 4))
    for metric, nd in per_run:
        lines += [
            f"## {metric}",
            "",
            "| variant | " + " | ".join(scenes) + " | mean DTU-like |",
            "|---|" + "---|" * (len(scenes) + 1),
        ]
        for v in variants:
            vals = [results.get((s, v), {}).get(metric) for s in scenes]
            dtu = [
                x
                for s, x in zip(scenes, vals)
                if s.startswith("dtu") and "noise" not in s and x is not None
            ]
            n_dtu = sum(1 for s in scenes if s.startswith("dtu") and "noise" not in s)
            mean = _fmt(sum(dtu) / len(dtu), nd) if dtu else "-"
            if dtu and len(dtu) < n_dtu:
                mean += f" (n={len(dtu)})"  # not comparable with full rows
            lines.append(f"| {v} | " + " | ".join(_fmt(x, nd) for x in vals) + f" | {mean} |")
        lines.append("")
    lines += summary_lines(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    # hand-written notes below the marker survive regeneration of the tables
    marker = "<!-- notes: kept when the tables are regenerated -->"
    notes = ""
    if path.is_file() and marker in path.read_text():
        notes = path.read_text().split(marker, 1)[1]
    path.write_text("\n".join(lines) + "\n" + marker + notes)


def common_overrides(args) -> dict:
    """Config overrides every variant trains with (from the command line)."""
    # The synthetic object has several separate parts: keep every mesh cluster (the dtu preset's
    # num_cluster=1 keeps only the largest part, and completeness then measures the missing parts,
    # not the geometry).
    # Train at the size the table names: without max_width the CPU scale (max_width 256) quietly
    # halves a 320-wide scene.
    extra = {"mesh": {"num_cluster": 50}, "max_width": args.width}
    if args.mask_mode:
        extra["mask_mode"] = args.mask_mode
    if args.n_pixels:
        extra["tggc"] = {"n_pixels": args.n_pixels, "cpu_n_pixels": args.n_pixels}
    if args.overrides:
        from triags.train.config import merge_overrides

        try:
            extra = merge_overrides(extra, json.loads(args.overrides))
        except ValueError as e:
            raise SystemExit(f"ablation: --overrides is not JSON ({e})")
    return extra


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenes", default="dtu:0,dtu:1,dtu:2,blender:0")
    ap.add_argument(
        "--seeds", default=None, help="run every scene spec with each of these seeds (0,1,2)"
    )
    ap.add_argument(
        "--mask-mode",
        default=None,
        help="mask_mode for every run (off: train on the full images, background included)",
    )
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument(
        "--noise-scene", default="dtu:0", help="scene copied with 0.5 deg pose noise ('' = none)"
    )
    ap.add_argument("--noise-variants", default="3dgs,pgsr,triags_k12")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument(
        "--n-pixels", type=int, default=None, help="TGGC pixels per step (default: TGGCConfig)"
    )
    ap.add_argument(
        "--overrides",
        default=None,
        help="config overrides for every variant, JSON (e.g. '{\"filter_3d\": false}')",
    )
    ap.add_argument("--out", default=work_dir("ablation"))
    ap.add_argument("--md", default="bench/results/ablation.md")
    ap.add_argument(
        "--dump-residuals", action="store_true", help="write TGGC residual maps (PNG + npy)"
    )
    ap.add_argument(
        "--remesh",
        action="store_true",
        help="re-fuse and re-score the finished runs' meshes from their saved models "
        "(training is not repeated; use after a change to the mesher or scoring)",
    )
    ap.add_argument(
        "--floor",
        action="store_true",
        help=f"add the '{FLOOR}' row: the exact depth maps through the same TSDF and scoring",
    )
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    root = Path(args.out)
    specs = [s for s in args.scenes.split(",") if s]
    seeds = [int(x) for x in args.seeds.split(",") if x] if args.seeds else None
    specs = expand_specs(specs, seeds)
    scenes = make_scenes(
        specs, root / "scenes", args.width, args.height, args.views, args.noise_scene or None
    )
    extra = common_overrides(args)
    res_path = root / "results.json"
    results = {}
    if res_path.is_file():  # resume: skip finished runs (of the same step budget only)
        results = {tuple(k.split("|")): v for k, v in json.loads(res_path.read_text()).items()}
        steps = {r.get("steps") for r in results.values() if isinstance(r, dict)}
        if steps - {None, args.steps}:
            raise SystemExit(
                f"ablation: {res_path} holds runs of {sorted(s for s in steps if s)} "
                f"steps, not {args.steps}: use another --out"
            )
    jobs = [(s, v) for s in scenes if "noise" not in s for v in args.variants.split(",") if v]
    if args.noise_scene:
        jobs += [
            (s, v) for s in scenes if "noise" in s for v in args.noise_variants.split(",") if v
        ]
    if args.remesh:
        for key in sorted(k for k, r in results.items() if k[1] != FLOOR and "chamfer" in r):
            results[key].update(remesh_one(root / "runs" / key[0] / key[1]))
            print(
                f"[ablation] {'/'.join(key)} re-meshed: chamfer {results[key]['chamfer']:.5f}",
                file=sys.stderr,
                flush=True,
            )
        for key in [k for k in results if k[1] == FLOOR]:
            del results[key]  # the floor is a mesh too: fuse it again below
        res_path.write_text(json.dumps({"|".join(k): r for k, r in results.items()}, indent=1))
    if args.floor or args.remesh:
        for s in scenes:
            if (s, FLOOR) not in results:
                results[(s, FLOOR)] = tsdf_floor(scenes[s])
                print(
                    f"[ablation] {s} / {FLOOR}: {results[(s, FLOOR)]}", file=sys.stderr, flush=True
                )
        res_path.write_text(json.dumps({"|".join(k): r for k, r in results.items()}, indent=1))
    for s, v in jobs:
        if (s, v) in results:
            continue
        print(f"[ablation] {s} / {v} ...", file=sys.stderr, flush=True)
        try:
            results[(s, v)] = run_one(
                scenes[s], root / "runs" / s / v, v, args.steps, extra, args.dump_residuals
            )
        except Exception as e:  # one failing variant must not lose the others
            results[(s, v)] = {"error": f"{type(e).__name__}: {e}"}
        print(f"[ablation] {s} / {v}: {results[(s, v)]}", file=sys.stderr, flush=True)
        res_path.write_text(json.dumps({"|".join(k): r for k, r in results.items()}, indent=1))
        write_markdown(results, Path(args.md), args)
    write_markdown(results, Path(args.md), args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
