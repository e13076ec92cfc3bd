"""The per-step multi-view terms as the trainer calls them (PGSR geo + NCC, TriaGS TGGC).

The trainer's hook holds one :class:`MultiViewTerms` and calls it once per step with the
reference view and its render. Per step after the warm-up it renders ONE random neighbour (the
only extra render, as in PGSR/TriaGS), computes the PGSR terms against it, and runs TGGC on the
``k`` nearest neighbours: the rendered one carries gradient, the others come from the
:class:`~triags.losses.triangulation.DepthCache` (each view's last rendered median depth).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import torch

from triags.losses.multiview import MultiViewConfig, multiview_losses, to_gray
from triags.losses.neighbors import save_neighbors, select_neighbors
from triags.losses.triangulation import DepthCache, TGGCConfig, residual_image, tggc_loss, tggc_sigma

__all__ = ["MultiViewTerms"]

log = logging.getLogger("triags.losses")


class MultiViewTerms:
    """State and per-step evaluation of the multi-view losses.

    Args:
        mv, tggc: the trainer config's ``multi_view`` / ``tggc`` dicts (``enabled`` switches each on).
        cameras: the training cameras; extent: scene scale (world units).
        iterations, start_step: run length and the (rescaled) regularisation start; the terms run
            strictly after ``start_step``.
        out_dir: where ``multi_view.json`` (the neighbour lists) is written, if given.
        dump_residuals: folder to write TGGC residual maps (``.npy``) into every ``dump_every`` steps.
    """

    def __init__(self, mv: dict, tggc: dict, cameras, extent: float, iterations: int, start_step: int,
                 device="cpu", out_dir=None, dump_residuals=None, dump_every: int | None = None):
        self.mv = MultiViewConfig.from_dict(mv) if mv else MultiViewConfig()
        self.tg = TGGCConfig.from_dict(tggc) if tggc else TGGCConfig()
        self.enabled = bool(self.mv.enabled or self.tg.enabled)
        self.cameras = list(cameras)
        self.index = {id(c): i for i, c in enumerate(self.cameras)}
        self.extent = float(extent)
        self.iterations = int(iterations)
        self.start_step = int(start_step)
        self.cpu = str(device).startswith("cpu")
        self.device = device
        k = max(self.mv.num_neighbors, self.tg.k if self.tg.enabled else 1)
        self.neighbors = (
            select_neighbors(self.cameras, self.extent, k, self.mv.max_angle_deg, self.mv.min_dist_rel, self.mv.max_dist_rel)
            if self.enabled else [[] for _ in self.cameras]
        )
        if self.enabled and not any(self.neighbors):
            # e.g. a sparse 360 capture: every pair of views is more than max_angle_deg apart
            log.warning("multi-view terms are on but no view has a neighbour within %.0f degrees and "
                        "%.2f x the scene extent: PGSR/TGGC will not run", self.mv.max_angle_deg,
                        self.mv.max_dist_rel)
        if out_dir is not None and self.enabled:
            save_neighbors(str(Path(out_dir) / "multi_view.json"), self.neighbors, self.cameras)
        self.cache = DepthCache()
        dump = dump_residuals or self.tg.dump_dir
        self.dump_dir = Path(dump) if dump else None
        self.dump_every = int(dump_every or self.tg.dump_every)
        self._gen = None
        self.timing = {"mv_s": 0.0, "tggc_s": 0.0, "nb_render_s": 0.0, "steps": 0}

    def active(self, step: int) -> bool:
        return self.enabled and step > self.start_step

    def __call__(self, trainer, step: int, cam, render):
        """``(weighted loss or None, {name: float})`` for this step."""
        if not self.enabled:
            return None, {}
        i = self.index.get(id(cam))
        if i is None:
            return None, {}
        if self.tg.enabled:
            self.cache.update(i, render.median_depth, step)
        if not self.active(step) or not self.neighbors[i]:
            return None, {}
        nbs = self.neighbors[i]
        j = nbs[int(torch.randint(len(nbs), (1,), generator=trainer.gen, device=trainer.gen.device))]
        nb_cam = self.cameras[j]
        t0 = time.perf_counter()
        nb_render = trainer.render(nb_cam)
        t1 = time.perf_counter()
        if self.tg.enabled:
            self.cache.update(j, nb_render.median_depth, step)
        total = render.median_depth.sum() * 0.0
        terms = {}
        if self.mv.enabled:
            mv = self.mv
            if self.cpu and mv.sample_num > mv.cpu_sample_num:
                from dataclasses import replace

                mv = replace(mv, sample_num=mv.cpu_sample_num)
            ref_gray = to_gray(trainer.gt_image(cam))
            nb_gray = to_gray(trainer.gt_image(nb_cam))
            geo, ncc, info = multiview_losses(cam, render, nb_cam, nb_render, ref_gray, nb_gray, mv,
                                              generator=self._cpu_gen(trainer))
            total = total + geo + ncc
            terms.update(mv_geo=info["geo_raw"], mv_ncc=info["ncc_raw"], mv_valid=info["n_geo"])
        t2 = time.perf_counter()
        if self.tg.enabled:
            ids = nbs[: self.tg.k]
            if j not in ids:  # the rendered neighbour always takes part (it carries gradient)
                ids = ids[: self.tg.k - 1] + [j]
            kept, depths = self.cache.gather(ids, live={j: nb_render.median_depth})
            sigma = tggc_sigma(self.tg, step, self.iterations, self.extent, self.start_step)
            tcfg = self.tg
            if self.cpu and tcfg.n_pixels > tcfg.cpu_n_pixels:
                from dataclasses import replace

                tcfg = replace(tcfg, n_pixels=tcfg.cpu_n_pixels)
            tg, info = tggc_loss(cam, render.median_depth, [self.cameras[u] for u in kept], depths,
                                 extent=self.extent, cfg=tcfg, sigma=sigma, generator=self._cpu_gen(trainer))
            total = total + tg
            ages = [self.cache.age(u, step) for u in kept if u != j]
            terms.update(tggc=info["raw"], tggc_valid=info["n_valid"], tggc_sigma=sigma,
                         tggc_views=float(info["n_views"].float().mean()) if info["n_valid"] else 0.0,
                         tggc_cache_age=float(sum(ages) / len(ages)) if ages else 0.0)
            if self.dump_dir is not None and step % self.dump_every == 0 and info["n_valid"]:
                self._dump(step, cam, info)
        t3 = time.perf_counter()
        self.timing["nb_render_s"] += t1 - t0
        self.timing["mv_s"] += t2 - t1
        self.timing["tggc_s"] += t3 - t2
        self.timing["steps"] += 1
        return total, terms

    def state_dict(self) -> dict:
        """What a resumed run needs to continue bit-for-bit: the depth cache and the sampler."""
        return {"cache": self.cache.state_dict(),
                "gen": None if self._gen is None else self._gen.get_state()}

    def load_state_dict(self, s: dict) -> None:
        self.cache.load_state_dict(s["cache"], self.device)
        self._gen = None
        if s.get("gen") is not None:
            self._gen = torch.Generator()
            self._gen.set_state(s["gen"])

    def _cpu_gen(self, trainer):
        """A CPU generator for pixel sampling (randperm runs on the CPU), seeded from the trainer's."""
        if self._gen is None:
            seed = int(torch.randint(2**31 - 1, (1,), generator=trainer.gen, device=trainer.gen.device))
            self._gen = torch.Generator().manual_seed(seed)
        return self._gen

    def _dump(self, step, cam, info):
        """Residual map of this step: ``.npy`` (world units, NaN = not sampled) and a PNG where
        grey is 0 and white is >= 3 sigma (black = not sampled)."""
        import numpy as np
        from PIL import Image

        self.dump_dir.mkdir(parents=True, exist_ok=True)
        img = residual_image(info, cam.height, cam.width).numpy()
        stem = f"tggc_{step:06d}_{Path(cam.name).stem if cam.name else cam.uid}"
        np.save(self.dump_dir / f"{stem}.npy", img)
        vis = np.where(np.isfinite(img), 0.25 + 0.75 * np.clip(img / (3 * info["sigma"]), 0, 1), 0.0)
        Image.fromarray((vis * 255).astype(np.uint8)).save(self.dump_dir / f"{stem}.png")
        res = info["residual"][info["valid"]]
        meta = {"step": step, "view": cam.name, "sigma": info["sigma"], "n_valid": info["n_valid"],
                "median_residual": float(res.median()), "p90_residual": float(res.quantile(0.9)),
                "mean_views": float(info["n_views"].float().mean())}
        with open(self.dump_dir / "index.jsonl", "a") as f:
            f.write(json.dumps(meta) + "\n")
