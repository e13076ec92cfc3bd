"""What the TGGC consensus does to the background (a diagnosis, on synthetic scenes).

For a finished ``pgsr`` run of ``bench/ablation.py`` on a scene with exact depth, normal and
mask maps (a ``triags synth`` dtu scene, e.g. ``statue+obj+wall``), two measurements:

``force``: from one of the run's checkpoints, every second training view is rendered (fresh
median depths, no cache) and for every pixel the consensus of its ``k`` neighbours is solved as
in training. Per part of the scene (object, ground, wall: by the mask and the true normal) it
prints the net direction of the Geman-McClure pull along the ray (+1: every pixel pulled back,
-1: every pixel pulled forward; weighted by the size of the pull at the given sigma), overall,
for the pixels rendered in front of the truth and for those already on it.

``continue``: from that checkpoint the run is trained on to its end once per variant (TGGC off,
on, or on with TGGC overrides), each from the same state, and the median signed relative depth
error of each part is printed (rendered median depth against the exact depth). One variant
costs the remaining steps of the run (500 at the CPU defaults: about a minute here)::

    python bench/tggc_background.py force RUN_DIR SCENE_DIR --checkpoint step_002500.pt
    python bench/tggc_background.py continue RUN_DIR SCENE_DIR --checkpoint step_002500.pt \\
        --variants '{"off": null, "on": {}, "light": {"weight": 0.03}}'

``maps``: a PNG of the signed depth error of the final models of RUN_DIR and ``--against``
runs, per view, beside the photo::

    python bench/tggc_background.py maps PGSR_RUN SCENE_DIR --against TRIAGS_RUN --png OUT.png

``RUN_DIR`` must hold ``checkpoints/`` (the ablation keeps the last two) and
``multi_view.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import torch


def _parts(scene_dir: Path, cam):
    """(true depth, part map: 0 object, 1 ground, 2 wall, -1 none) of one view."""
    import imageio.v2 as imageio

    stem = Path(cam.name).stem
    gt = np.load(scene_dir / "depth" / f"{stem}.npy").astype(np.float64)
    n = np.load(scene_dir / "normal" / f"{stem}.npy").astype(np.float32)
    m = imageio.imread(scene_dir / "mask" / f"{stem}.png") > 127
    m = m[..., 0] if m.ndim == 3 else m
    part = np.where(m, 0, np.where(n[..., 2] > 0.9, 1, 2))  # the ground is the z-up plane
    part = np.where(np.isfinite(gt) & (gt > 0), part, -1)
    return gt, part


NAMES = ("object", "ground", "wall")


def _depth_errors(renderer, scene, scene_dir: Path) -> dict:
    """Per part: median signed relative error of the rendered median depth, and the share
    more than 1% in front."""
    errs = {k: [] for k in NAMES}
    for cam in scene.train_cameras[::2]:
        gt, part = _parts(scene_dir, cam)
        with torch.no_grad():
            d = renderer.render(cam).median_depth[..., 0].double().numpy()
        e = (d - gt) / np.where(gt > 0, gt, 1.0)
        for i, k in enumerate(NAMES):
            errs[k].append(e[(part == i) & (d > 0)])
    out = {}
    for k, v in errs.items():
        v = np.concatenate(v)
        out[k] = {
            "median": round(float(np.median(v)), 5),
            "front_1pc": round(float((v < -0.01).mean()), 3),
        }
    return out


def _load(run: Path, checkpoint: str):
    from triags.app.pipeline import _ModelRenderer, load_run
    from triags.model.gaussians import GaussianModel

    cfg, scene, _ = load_run(run, "cpu")
    state = torch.load(run / "checkpoints" / checkpoint, weights_only=False, map_location="cpu")
    model = GaussianModel.from_state_dict(state["model"])
    return cfg, scene, state, _ModelRenderer(cfg, scene, model)


def force(args) -> dict:
    from triags.losses.triangulation import TGGCConfig, tggc_loss

    run, scene_dir = Path(args.run_dir), Path(args.scene_dir)
    cfg, scene, state, renderer = _load(run, args.checkpoint)
    cams = scene.train_cameras
    nbrs = json.loads((run / "multi_view.json").read_text())["neighbors"]
    extent = float(scene.extent)
    tg = TGGCConfig(enabled=True, k=args.k)
    sigma = args.sigma_rel * extent
    with torch.no_grad():
        depths = [renderer.render(c).median_depth[..., 0] for c in cams]
    acc = {k: {"push": [], "size": [], "err": []} for k in NAMES}
    for v in range(0, len(cams), 2):
        gt, part = _parts(scene_dir, cams[v])
        d = depths[v]
        rows, cols = np.nonzero((part >= 0) & (d.numpy() > 0))
        pix = torch.from_numpy(np.stack([cols, rows], -1))
        ids = nbrs[v][: tg.k]
        with torch.no_grad():
            _, info = tggc_loss(
                cams[v],
                d,
                [cams[u] for u in ids],
                [depths[u] for u in ids],
                extent=extent,
                cfg=tg,
                sigma=sigma,
                pixels=pix,
            )
        V = cams[v].viewmat.float()
        z_star = (info["X_star"].float() @ V[:3, :3].T + V[:3, 3])[:, 2].double().numpy()
        dd = d[rows, cols].double().numpy()
        r = info["residual"].double().numpy()
        size = 2 * r * sigma**2 / (r**2 + sigma**2) ** 2  # |d rho / d r| of Geman-McClure
        valid = info["valid"].numpy()
        err = (dd - gt[rows, cols]) / gt[rows, cols]
        for i, k in enumerate(NAMES):
            sel = valid & (part[rows, cols] == i)
            acc[k]["push"].append(np.sign(z_star - dd)[sel])
            acc[k]["size"].append(size[sel])
            acc[k]["err"].append(err[sel])
    out = {"checkpoint": args.checkpoint, "step": int(state["step"]), "sigma_rel": args.sigma_rel}
    for k, a in acc.items():
        push, size, err = (np.concatenate(a[n]) for n in ("push", "size", "err"))

        def net(sel):
            return round(float((push * size)[sel].sum() / max(size[sel].sum(), 1e-30)), 3)

        out[k] = {
            "pixels": int(len(push)),
            "net_pull": net(np.ones_like(push, bool)),
            "in_front_share": round(float((err < -0.005).mean()), 3),
            "net_pull_in_front": net(err < -0.005),
            "net_pull_on_surface": net(np.abs(err) < 0.002),
        }
    return out


def continue_(args) -> dict:
    from triags.train.trainer import Trainer

    run, scene_dir = Path(args.run_dir), Path(args.scene_dir)
    cfg0, scene, state, renderer = _load(run, args.checkpoint)
    out = {"checkpoint": args.checkpoint, "start": _depth_errors(renderer, scene, scene_dir)}
    print("start", out["start"], flush=True)
    from triags.app.pipeline import _ModelRenderer

    for name, tg in json.loads(args.variants).items():
        cfg = copy.deepcopy(cfg0)
        cfg.checkpoint_interval = 10**9
        cfg.tggc.enabled = tg is not None
        for key, val in (tg or {}).items():
            if not hasattr(cfg.tggc, key):
                raise SystemExit(f"--variants {name}: tggc has no field {key!r}")
            setattr(cfg.tggc, key, val)
        tr = Trainer(cfg, scene, None, progress=False)
        tr.load_state(copy.deepcopy(state))
        tr.train()
        out[name] = _depth_errors(_ModelRenderer(cfg, scene, tr.model), scene, scene_dir)
        print(name, out[name], flush=True)
    return out


def maps(args) -> dict:
    """A PNG: per view, the signed relative depth error of each run's final model (blue behind,
    red in front) beside the photo."""
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from triags.app.pipeline import _ModelRenderer, load_run

    runs = [Path(args.run_dir)] + [Path(r) for r in args.against.split(",") if r]
    scene_dir = Path(args.scene_dir)
    views = [int(v) for v in args.views.split(",")]
    fig, ax = plt.subplots(
        len(views), len(runs) + 1, figsize=(3.2 * (len(runs) + 1), 2.6 * len(views)), squeeze=False
    )
    out = {}
    for j, run in enumerate(runs):
        cfg, scene, model = load_run(run, "cpu")
        renderer = _ModelRenderer(cfg, scene, model)
        for i, v in enumerate(views):
            cam = scene.train_cameras[v]
            gt, part = _parts(scene_dir, cam)
            with torch.no_grad():
                d = renderer.render(cam).median_depth[..., 0].double().numpy()
            e = np.where((part >= 0) & (d > 0), (d - gt) / np.where(gt > 0, gt, 1.0), np.nan)
            im = ax[i, j].imshow(e, cmap="RdBu", vmin=-0.01, vmax=0.01)
            ax[i, j].set_title(f"{run.name}, view {v}", fontsize=8)
            ax[i, j].axis("off")
            out[f"{run.name}/{v}"] = round(float(np.nanmedian(e[part > 0])), 5)
            if j == 0:
                photo = imageio.imread(scene_dir / "images" / cam.name)
                ax[i, -1].imshow(photo[..., :3])
                ax[i, -1].axis("off")
    fig.colorbar(im, ax=ax.ravel().tolist(), shrink=0.6, label="(depth - true) / true")
    fig.savefig(args.png, dpi=80)
    out["png"] = args.png
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("what", choices=["force", "continue", "maps"])
    ap.add_argument("run_dir")
    ap.add_argument("scene_dir")
    ap.add_argument("--checkpoint", default="step_002500.pt")
    ap.add_argument("--k", type=int, default=12, help="force: neighbours in the consensus")
    ap.add_argument("--sigma-rel", type=float, default=0.003, help="force: Geman-McClure scale")
    ap.add_argument("--variants", default='{"off": null, "on": {}}', help="continue: JSON")
    ap.add_argument("--against", default="", help="maps: more run folders, comma separated")
    ap.add_argument("--views", default="0,24", help="maps: training views")
    ap.add_argument("--png", default="tggc_background.png", help="maps: the picture")
    ap.add_argument("--json", default=None, help="write the figures here too")
    args = ap.parse_args(argv)
    res = {"force": force, "continue": continue_, "maps": maps}[args.what](args)
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
