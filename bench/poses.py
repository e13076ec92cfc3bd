"""Camera refinement bench (issue 17): Chamfer and pose error with and without ``pose_opt``.

Scenes: DTU-like synthetic scenes (``triags.data.synthetic.make_scene``, layout ``dtu``) with
their written poses perturbed by ``--noise`` degrees of rotation (std) and, in proportion,
``--trans-per-deg`` of the camera distance of centre noise per degree; the same scene with exact
poses; and, unless ``--no-sfm``, a scene posed by ``triags process`` from the renders alone
(larger renders, ``--sfm-res``: SIFT needs the pixels), trained at ``--res``.

Rows per method (``--methods``): the exact-pose run (refinement off and on: refinement must cost
nothing there), then per noise level and for the SfM scene a run without and with refinement;
for triags at 1 degree also the row with TGGC's gradient to the poses cut
(``tggc.pose_gradient false``). Every run goes through ``run_pipeline`` (train, TSDF mesh).

Scoring: Chamfer against the scene's ground-truth points, as the other benches do, twice. As
trained: a synthetic scene's mesh is in the true frame (its sparse points are exact). Aligned:
the mesh carried by the similarity after which the run's cameras project the true surface
points where the true cameras do (``triags.eval.poses.reprojection_similarity``), the protocol
of pose-refining methods, whose frame is fixed only up to a similarity that no image sees. The
SfM scene is scored aligned only (its frame is arbitrary), fused with the exact-pose run's voxel
size carried into SfM units; its Chamfer is not comparable with the synthetic rows' (SIFT seeds
few points on the object: in --quick the run starts from a few hundred), only its off / on pair
is. Pose error: mean rotation error (degrees) and mean centre error (scene units) after a
similarity alignment of the centres (``triags.eval.poses.pose_errors``).

Quick check (a few minutes on 2 cores)::

    python bench/poses.py --quick

The full run: 37 runs of 3000 steps at 128x96, 32 views, plus SfM on 49 renders at 320x240;
about 2 h on 2 quiet cores (measured 2026-12-24: 2-4 minutes a run)::

    python bench/poses.py --out ~/.cache/triags/bench/poses \\
        --md bench/results/poses.md --json bench/results/poses.json
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_paths import work_dir  # noqa: E402

DIST = 2.4  # camera distance of the synthetic dtu layout (scene units)


def _res(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def noisy_scene(root: Path, deg: float, args) -> Path:
    """The dtu scene with ``deg`` degrees of rotation noise (0: exact poses), cached by size."""
    from triags.data.synthetic import make_scene

    w, h = args.res
    trans = args.trans_per_deg * deg * DIST / math.sqrt(3)  # per-axis std: |dc| ~ frac * dist
    path = root / f"dtu{args.seed}_{w}x{h}_v{args.views}_noise{deg:g}"
    if not (path / "meta.json").is_file():
        make_scene(
            path,
            layout="dtu",
            seed=args.seed,
            width=w,
            height=h,
            n_views=args.views,
            n_gt_points=50_000,
            pose_noise_deg=deg,
            pose_noise_trans=trans,
        )
    return path


def sfm_scene(root: Path, args) -> tuple[Path, Path]:
    """(exact scene, SfM scene): renders at ``--sfm-res`` posed by ``triags process``."""
    from triags.capture import process
    from triags.data.synthetic import make_scene

    w, h = args.sfm_res
    gt = root / f"sfm{args.seed}_{w}x{h}_v{args.sfm_views}_gt"
    if not (gt / "meta.json").is_file():
        # COLMAP keeps the principal point at the centre: an off-centre one would bias it
        make_scene(
            gt,
            layout="dtu",
            seed=args.seed,
            width=w,
            height=h,
            n_views=args.sfm_views,
            n_gt_points=50_000,
            principal_offset=(0.0, 0.0),
        )
    scene = gt.parent / (gt.name[:-2] + "sfm")
    if not (scene / "process.json").is_file():
        photos = gt.parent / (gt.name[:-2] + "photos")
        if not photos.is_dir():
            shutil.copytree(gt / "images", photos)  # the renders alone: no poses, no points
        # the object masks go through undistortion with the photos: the mesh is carved to them
        # as the synthetic scenes' meshes are (the ground truth is the object alone)
        process(photos, scene, max_size=max(w, h), masks=gt / "mask")
    return gt, scene


def _viewmats(cameras) -> dict[str, np.ndarray]:
    return {Path(c.name).stem: c.viewmat.double().cpu().numpy() for c in cameras}


def true_poses(scene_dir: Path) -> dict[str, np.ndarray]:
    meta = json.loads((scene_dir / "meta.json").read_text())
    return {
        Path(v["name"]).stem: np.array(v["viewmat_true"])
        for v in meta["views"]
        if v["split"] == "train"
    }


def run_cameras(run: Path, scene) -> dict[str, np.ndarray]:
    """The poses a run ended with: cameras_refined.json when it refined them, else the scene's."""
    from triags.app.pipeline import load_refined_cameras

    cams = load_refined_cameras(run / "cameras_refined.json", scene.train_cameras)
    return _viewmats(cams or scene.train_cameras)


def pose_error(est: dict, truth: dict) -> dict:
    from triags.eval.poses import pose_errors

    names = sorted(set(est) & set(truth))
    e = pose_errors(np.stack([est[n] for n in names]), np.stack([truth[n] for n in names]))
    return {"rot_deg": e["mean_rotation_deg"], "centre": float(e["position"].mean())}


def reprojection_px(est: dict, truth: dict, scene_dir: Path, scene) -> float | None:
    """Mean over cameras of the mean image distance (pixels) between the ground-truth points
    projected by the estimated and by the true pose, in the true frame (no alignment): the
    error the mesh sees. None for a scene whose frame is not the true one (SfM)."""
    import open3d as o3d

    pc = scene_dir / "gt_points.ply"
    if not pc.is_file():
        return None
    P = np.asarray(o3d.io.read_point_cloud(str(pc)).points)[::10]
    Ks = {Path(c.name).stem: c.K.double().numpy() for c in scene.train_cameras}
    errs = []
    for n in sorted(set(est) & set(truth)):

        def proj(V, K=Ks[n]):
            u = (P @ V[:3, :3].T + V[:3, 3]) @ K.T
            return u[:, :2] / u[:, 2:]

        errs.append(np.linalg.norm(proj(est[n]) - proj(truth[n]), axis=1).mean())
    return float(np.mean(errs))


def aligned_chamfer(run: Path, est: dict, truth: dict, scene, gt_dir: Path, gt_scene) -> float:
    """Chamfer of the run's mesh carried into the true frame by the similarity after which the
    run's cameras project the true surface points where the true cameras do
    (``triags.eval.poses.reprojection_similarity``): a pose-refining run (and SfM) fixes its
    frame only up to a similarity, which no image can tell."""
    import open3d as o3d

    from triags.app.pipeline import score_mesh
    from triags.eval.poses import reprojection_similarity

    names = sorted(set(est) & set(truth))
    Ks = {Path(c.name).stem: c.K.double().numpy() for c in scene.train_cameras}
    ref_Ks = {Path(c.name).stem: c.K.double().numpy() for c in gt_scene.train_cameras}
    pts = np.asarray(o3d.io.read_point_cloud(str(gt_dir / "gt_points.ply")).points)[::10]
    s, R, t = reprojection_similarity(
        np.stack([est[n] for n in names]),
        np.stack([truth[n] for n in names]),
        np.stack([Ks[n] for n in names]),
        pts,
        ref_Ks=np.stack([ref_Ks[n] for n in names]),
    )
    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    mesh.vertices = o3d.utility.Vector3dVector(s * np.asarray(mesh.vertices) @ R.T + t)
    out = run / "mesh_aligned.ply"
    o3d.io.write_triangle_mesh(str(out), mesh)
    geo = score_mesh(out, gt_scene, {"triangles": len(mesh.triangles)}) or {}
    return geo.get("chamfer")


def train(scene: Path, out: Path, method: str, refine: bool, args, extra=None) -> dict:
    from triags.app.pipeline import run_pipeline

    extra = dict(extra or {})
    ov = {
        "pose_opt": refine,
        "mesh": {"num_cluster": 50, **extra.pop("mesh", {})},
        "max_width": args.res[0],
        "mask_mode": "mesh",  # every scene as the dtu preset trains: full images, carved mesh
        "seed": args.seed if args.train_seed is None else args.train_seed,
        **extra,
    }
    if (out / "metrics.json").is_file():
        return json.loads((out / "metrics.json").read_text())
    if out.exists():
        shutil.rmtree(out)  # an unfinished run of an earlier call
    return run_pipeline(
        scene, out, method=method, iterations=args.steps, device="cpu", progress=False, overrides=ov
    )


def bench(args) -> dict:
    from triags.data import load_scene
    from triags.train.config import merge_overrides

    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    rows = []

    def add(label, method, refine, scene_dir, truth, gt_dir=None, extra=None, deg=None):
        cut = not ((extra or {}).get("tggc") or {}).get("pose_gradient", True)
        tag = f"{label}_{method}_{'refine' if refine else 'plain'}" + ("_cut" if cut else "")
        # the scenes are per seed: so are the runs (seed 0 keeps the earlier names)
        tag += f"_s{args.seed}" if args.seed else ""
        tag += "" if args.train_seed is None else f"_ts{args.train_seed}"
        tag += f"_{args.tag}" if args.overrides else ""
        out = root / "runs" / tag
        t = time.perf_counter()
        m = train(
            scene_dir, out, method, refine, args, merge_overrides(args.overrides, extra or {})
        )
        sc = load_scene(scene_dir)
        est = run_cameras(out, sc)
        sfm = gt_dir is not None
        gt_scene = load_scene(gt_dir) if sfm else sc
        # an SfM frame is arbitrary: its mesh is scored aligned only
        chamfer = None if sfm else (m.get("geometry") or {}).get("chamfer")
        aligned = aligned_chamfer(out, est, truth, sc, gt_dir or scene_dir, gt_scene)
        row = {
            "scene": label,
            "noise_deg": deg,
            "method": method,
            "refine": refine,
            "tggc_pose_gradient": not cut,
            "train_seed": args.seed if args.train_seed is None else args.train_seed,
            "chamfer": chamfer,
            "chamfer_aligned": aligned,
            **pose_error(est, truth),
            "input": pose_error(_viewmats(sc.train_cameras), truth),
            "px": None if sfm else reprojection_px(est, truth, scene_dir, sc),
            "input_px": None
            if sfm
            else reprojection_px(_viewmats(sc.train_cameras), truth, scene_dir, sc),
            "s_per_step": (m.get("train") or {}).get("seconds", 0) / max(args.steps, 1),
            "wall_s": round(time.perf_counter() - t, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)

    exact = noisy_scene(root, 0.0, args)
    for method in args.methods:
        for refine in (False, True):
            add("exact", method, refine, exact, true_poses(exact), deg=0.0)
    for deg in args.noise:
        sc = noisy_scene(root, deg, args)
        for method in args.methods:
            for refine in (False, True):
                add(f"noise{deg:g}", method, refine, sc, true_poses(sc), deg=deg)
            if method == "triags" and deg == 1.0:
                cut = {"tggc": {"pose_gradient": False}}
                add(f"noise{deg:g}", method, True, sc, true_poses(sc), extra=cut, deg=deg)
    if args.sfm:
        gt, sc = sfm_scene(root, args)
        truth = true_poses(gt)
        mesh = sfm_mesh(root, _viewmats(load_scene(sc).train_cameras), truth, args.seed)
        for method in args.methods:
            for refine in (False, True):
                ov = {"mesh": mesh(method)}
                add("sfm", method, refine, sc, truth, gt_dir=gt, extra=ov)
    return {
        "command": "python bench/poses.py " + " ".join(sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "steps": args.steps,
        "res": list(args.res),
        "views": args.views,
        "threads": args.threads,
        "overrides": args.overrides,
        "rows": rows,
    }


def sfm_mesh(root: Path, est: dict, truth: dict, seed: int = 0):
    """Per method, the TSDF voxel and truncation of its exact-pose run, in the SfM scene's units
    (its scale is arbitrary: the default, relative to its camera extent, would mesh it coarser
    than the synthetic scenes and score the mesher, not the poses)."""
    from triags.eval.poses import umeyama

    names = sorted(set(est) & set(truth))
    centre = lambda V: -V[:3, :3].T @ V[:3, 3]  # noqa: E731
    s, _, _ = umeyama(
        np.stack([centre(est[n]) for n in names]), np.stack([centre(truth[n]) for n in names])
    )

    def for_method(method: str) -> dict:
        tag = f"exact_{method}_plain" + (f"_s{seed}" if seed else "")
        m = root / "runs" / tag / "metrics.json"
        tsdf = (json.loads(m.read_text()).get("mesh") or {}).get("tsdf") or {}
        if not tsdf.get("voxel_size"):
            return {}
        return {"voxel_size": tsdf["voxel_size"] / s, "sdf_trunc": tsdf["sdf_trunc"] / s}

    return for_method


def _f(x, nd):
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(res: dict) -> str:
    w, h = res["res"]
    lines = [
        "# Camera refinement (bench/poses.py)",
        "",
        f"{res['steps']} steps, {w}x{h}, {res['views']} views, {res.get('threads', 1)} "
        "thread(s). Chamfer against the scene's ground truth: in the true frame as trained, and "
        "aligned (the mesh carried by the similarity after which the run's cameras project the "
        "true points where the true cameras do; a refined or SfM frame is fixed only up to a "
        "similarity, so the SfM scene is scored aligned only); pose error after a similarity "
        "alignment of the centres (input = the poses the run was given); reprojection: the mean "
        "image distance of the true points between the estimated and the true camera, unaligned.",
        "",
        "| scene | method | refine | Chamfer | aligned | rot err (deg) | centre err "
        "| input rot / centre | reprojection px (input) | s/step |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        ref = ("on" if r["refine"] else "off") + ("" if r["tggc_pose_gradient"] else " (TGGC cut)")
        lines.append(
            f"| {r['scene']} | {r['method']} | {ref} | {_f(r['chamfer'], 5)} | "
            f"{_f(r.get('chamfer_aligned'), 5)} | "
            f"{_f(r['rot_deg'], 3)} | {_f(r['centre'], 4)} | {_f(r['input']['rot_deg'], 3)} / "
            f"{_f(r['input']['centre'], 4)} | {_f(r.get('px'), 2)} ({_f(r.get('input_px'), 2)}) | "
            f"{_f(r['s_per_step'], 3)} |"
        )
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--res", type=_res, default=(128, 96), help="training size WxH")
    ap.add_argument("--views", type=int, default=32)
    ap.add_argument("--methods", default="radegs,pgsr,triags")
    ap.add_argument("--noise", default="0.25,0.5,1,2", help="rotation noise levels (degrees)")
    ap.add_argument(
        "--trans-per-deg",
        type=float,
        default=0.01,
        help="centre noise per degree of rotation noise, as a fraction of the camera distance",
    )
    ap.add_argument("--sfm", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--sfm-res", type=_res, default=(320, 240), help="render size SfM poses")
    ap.add_argument("--sfm-views", type=int, default=49)
    ap.add_argument("--seed", type=int, default=0, help="scene seed (and training seed)")
    ap.add_argument(
        "--train-seed",
        type=int,
        default=None,
        help="training seed, when it should differ from the scene's: run-to-run spread on the "
        "same scenes",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads per run")
    ap.add_argument(
        "--overrides",
        type=json.loads,
        default={},
        help="JSON config overrides for every run, e.g. "
        "'{\"pose_relocalize_early_ratio\": 0.5}' (the runs' names then end in --tag)",
    )
    ap.add_argument("--tag", default="ov", help="run-name suffix of runs with --overrides")
    ap.add_argument("--out", default=work_dir("poses"))
    ap.add_argument("--json", default=None, help="results JSON (default OUT/poses.json)")
    ap.add_argument("--md", default=None, help="also write the markdown table here")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="a few minutes: 200 steps at 64x48, 12 views, triags only, 1 degree, a small SfM scene",
    )
    a = ap.parse_args(argv)
    if a.quick:
        a.steps, a.res, a.views, a.methods, a.noise = 200, (64, 48), 12, "triags", "1"
        a.sfm_res, a.sfm_views = (256, 192), 20
        if a.out == work_dir("poses"):
            a.out = work_dir("poses_quick")
    a.methods = [m for m in a.methods.split(",") if m]
    a.noise = [float(x) for x in a.noise.split(",") if x]
    return a


def main(argv=None) -> int:
    import torch

    args = parse_args(argv)
    torch.set_num_threads(args.threads)  # 1: the bench machine's other runs; timings per core
    res = bench(args)
    out = Path(args.json or Path(args.out) / "poses.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    md = markdown(res)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
