"""Does the TGGC consensus residual measure real geometric error? (a diagnosis)

For a finished run on a synthetic scene (exact GT depth per view), renders every training view,
then for each reference view computes, per pixel with depth:

* the true error of the rendered median depth along the ray, ``|d - d_gt| * |ray|`` (world units);
* the TGGC ``consensus`` residual ``||X_r - X*||`` with all ``k`` neighbours' rendered depths;
* the PGSR forward-backward error (pixels) against the nearest neighbour;

and reports their Spearman correlations with the true error, the fraction of pixels where the
sign of ``(X_r - X*) . ray`` matches the sign of the depth error, and writes a PNG triptych
(true error | TGGC residual | PGSR error) per view::

    python bench/tggc_diagnose.py RUN_DIR --out bench/results/diagnose --views 3
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--out", default=None)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--k", type=int, default=12)
    args = ap.parse_args(argv)

    from scipy.stats import spearmanr

    from triags.app.pipeline import load_run
    from triags.cameras import backproject_depth
    from triags.losses.multiview import forward_backward
    from triags.losses.neighbors import select_neighbors
    from triags.losses.triangulation import TGGCConfig, tggc_loss
    from triags.render import render_camera

    cfg, scene, model = load_run(args.run_dir, device="cpu")
    cams = list(scene.train_cameras)
    root = Path(cfg.scene_path)
    with torch.no_grad():
        inputs = model.render_inputs(use_filter_3d=cfg.filter_3d)
        D = [
            render_camera(
                inputs, c, scene.background, backend=cfg.backend, kernel_size=cfg.kernel_size
            )
            .median_depth[..., 0]
            .double()
            for c in cams
        ]
    nbs = select_neighbors(cams, scene.extent, k=args.k)
    tcfg = TGGCConfig(k=args.k, n_pixels=10**9)
    sigma = tcfg.sigma_end_rel * scene.extent
    out = Path(args.out) if args.out else None
    rows = []
    step = max(len(cams) // max(args.views, 1), 1)
    for i in range(0, len(cams), step)[: args.views]:
        c = cams[i]
        gt = torch.from_numpy(np.load(root / "depth" / f"{Path(c.name).stem}.npy")).double()
        _, info = tggc_loss(
            c,
            D[i],
            [cams[j] for j in nbs[i]],
            [D[j] for j in nbs[i]],
            extent=scene.extent,
            cfg=tcfg,
            sigma=sigma,
        )
        pix, v = info["pixels"], info["valid"]
        g = gt[pix[:, 1], pix[:, 0]]
        d = D[i][pix[:, 1], pix[:, 0]]
        uv = pix.double() + 0.5
        ray = backproject_depth(torch.ones_like(d), c.K, c.viewmat, uv) - c.center
        true_err = (d - g).abs() * ray.norm(dim=-1)
        signed = ((backproject_depth(d, c.K, c.viewmat, uv) - info["X_star"]) * ray).sum(-1)
        fb, fbv = forward_backward(c, D[i], cams[nbs[i][0]], D[nbs[i][0]])
        fbe = fb[pix[:, 1], pix[:, 0]]
        ok = v & (g > 0) & fbv[pix[:, 1], pix[:, 0]]
        big = ok & (true_err > sigma)
        row = {
            "view": c.name,
            "pixels": int(ok.sum()),
            "median_true_err": float(true_err[ok].median()),
            "median_tggc_residual": float(info["residual"][ok].median()),
            "spearman_tggc_vs_true": float(spearmanr(info["residual"][ok], true_err[ok]).statistic),
            "spearman_pgsr_vs_true": float(spearmanr(fbe[ok], true_err[ok]).statistic),
            "sign_agreement_where_err_gt_sigma": float(
                (torch.sign(signed[big]) == torch.sign(d - g)[big]).double().mean()
            )
            if big.any()
            else None,
            "mean_views": float(info["n_views"][ok].double().mean()),
        }
        rows.append(row)
        print(json.dumps(row))
        if out is not None:
            from PIL import Image

            out.mkdir(parents=True, exist_ok=True)
            H, W = c.height, c.width
            maps = []
            for vals, scale in ((true_err, 3 * sigma), (info["residual"], 3 * sigma), (fbe, 3.0)):
                m = np.zeros((H, W))
                p = pix[ok].numpy()
                m[p[:, 1], p[:, 0]] = np.clip(vals[ok].numpy() / scale, 0, 1)
                maps.append(m)
            img = (np.concatenate(maps, 1) * 255).astype(np.uint8)
            Image.fromarray(img).resize((img.shape[1] * 3, img.shape[0] * 3), Image.NEAREST).save(
                out / f"diagnose_{Path(c.name).stem}.png"
            )
    if out is not None:
        (out / "diagnose.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
