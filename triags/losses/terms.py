"""The multi-view terms of one training step (PGSR's pairwise terms, TriaGS's TGGC), as
functions of explicit inputs.

:class:`MultiViewTerms` holds the settings (the two typed configs, the run length and the step
the terms start after); :class:`MultiViewState` holds what they carry from step to step (the
neighbour lists, the depth cache of every view's last rendered median depth, the pixel sampler,
timings). A step of the trainer::

    terms.observe(state, step, i, render)               # the reference render joins the cache
    j = terms.pick_neighbor(state, step, i, generator)  # None: nothing to do this step
    if j is not None:
        pix = terms.region_pixels(state, render, generator)  # None: every pixel
        mask = terms.neighbor_pixels(cameras[i], render, cameras[j], pix)
        nb_render = render(cameras[j], mask)            # the only extra render, as in PGSR/TriaGS
        loss, log = terms(state, step, cameras, i, render, j, nb_render, image_i, image_j,
                          generator, pixels=pix)

PGSR's terms run against the rendered neighbour; TGGC triangulates from the ``k`` nearest
neighbours, the rendered one carrying gradient and the others read from the depth cache.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from ..cameras import camera_tensors
from ..render import pixel_tiles, sample_pixels
from .multiview import MultiViewConfig, _hw, multiview_losses, neighbor_footprint, to_gray
from .neighbors import save_neighbors, select_neighbors
from .triangulation import (
    DepthCache,
    TGGCConfig,
    residual_image,
    tggc_active,
    tggc_loss,
    tggc_sigma,
)

__all__ = ["MultiViewTerms", "MultiViewState"]

log = logging.getLogger("triags.losses")


@dataclass
class MultiViewState:
    """What the multi-view terms carry between steps; ``state_dict`` is what a checkpoint keeps
    so that a resumed run continues bit-for-bit."""

    neighbors: list[list[int]]
    """Per training view, its neighbour views, nearest first."""
    cache: DepthCache = field(default_factory=DepthCache)
    """Each view's last rendered median depth (detached)."""
    sampler: torch.Generator | None = None
    """CPU generator of the sampled pixels, seeded from the trainer's generator on first use."""
    timing: dict = field(default_factory=lambda: {"mv_s": 0.0, "tggc_s": 0.0, "steps": 0})
    """Seconds spent in the PGSR terms and in TGGC, and the steps that ran them."""
    tggc_loss: torch.Tensor | None = None
    """This step's weighted TGGC loss with its graph (the trainer's pose-gradient cut reads
    it); None when TGGC did not run. Never checkpointed."""
    rerendered: int = 0
    """Stale cached neighbour depths rendered again (``tggc.stale_cache`` rerender)."""
    gray: dict = field(default_factory=dict)
    """Per view, its photo's grey image for the NCC patches (the photos never change), while
    every view's fits ``GRAY_CACHE_BYTES``. Never checkpointed."""

    GRAY_CACHE_BYTES = 64 * 2**20  # 256x192 x 49 views = 9.6 MB

    def gray_image(self, view: int, image: torch.Tensor, n_views: int) -> torch.Tensor:
        """``to_gray(image)`` of training view ``view``, kept while all views fit the budget."""
        g = self.gray.get(view)
        if g is None or g.shape != image.shape[:2]:
            g = to_gray(image)
            if g.numel() * g.element_size() * n_views <= self.GRAY_CACHE_BYTES:
                self.gray[view] = g
        return g

    def state_dict(self) -> dict:
        return {
            "cache": self.cache.state_dict(),
            "gen": None if self.sampler is None else self.sampler.get_state(),
        }

    def load_state_dict(self, s: dict, device=None) -> None:
        self.cache.load_state_dict(s["cache"], device)
        self.sampler = None
        if s.get("gen") is not None:
            self.sampler = torch.Generator()
            self.sampler.set_state(s["gen"])


@dataclass
class MultiViewTerms:
    """Settings and per-step evaluation of the multi-view losses (stateless: the state is
    passed in)."""

    mv: MultiViewConfig
    """PGSR's geometric and NCC terms, and neighbour selection."""
    tggc: TGGCConfig
    """The triangulation consensus term."""
    extent: float
    """Scene scale (world units); neighbour distances and TGGC's sigma are relative to it."""
    iterations: int
    """Steps in the run (TGGC's sigma schedule spans the steps after its start)."""
    start_step: int
    """The terms run strictly after this step (the trainer's rescaled regularisation start);
    TGGC starts later when ``tggc.start_frac`` says so."""
    cpu: bool = True
    """Training on the CPU: the smaller per-step sample counts (``cpu_sample_num``,
    ``cpu_n_pixels``) apply."""

    @property
    def enabled(self) -> bool:
        return bool(self.mv.enabled or self.tggc.enabled)

    def mv_active(self, step: int) -> bool:
        return bool(self.mv.enabled) and step > self.start_step

    def tggc_active(self, step: int) -> bool:
        return bool(self.tggc.enabled) and tggc_active(
            self.tggc, step, self.iterations, self.start_step
        )

    def active(self, step: int) -> bool:
        """Whether any term runs at ``step`` (and so a neighbour is rendered)."""
        return self.mv_active(step) or self.tggc_active(step)

    def initialize_state(self, cameras, out_dir=None) -> MultiViewState:
        """Neighbour lists for ``cameras`` (written to ``out_dir/multi_view.json`` if given)."""
        cameras = list(cameras)
        if not self.enabled:
            return MultiViewState([[] for _ in cameras])
        mv = self.mv
        k = max(mv.num_neighbors, self.tggc.k if self.tggc.enabled else 1)
        nbs = select_neighbors(
            cameras, self.extent, k, mv.max_angle_deg, mv.min_dist_rel, mv.max_dist_rel
        )
        if not any(nbs):
            # e.g. a sparse 360 capture: every pair of views is more than max_angle_deg apart
            log.warning(
                "multi-view terms are on but no view has a neighbour within %.0f degrees "
                "and %.2f x the scene extent: PGSR/TGGC will not run",
                mv.max_angle_deg,
                mv.max_dist_rel,
            )
        if out_dir is not None:
            save_neighbors(str(Path(out_dir) / "multi_view.json"), nbs, cameras)
        return MultiViewState(nbs)

    def observe(self, state: MultiViewState, step: int, view: int, render, viewmat=None) -> None:
        """Cache the reference view's render (TGGC reads it when the view is a neighbour), with
        the pose it was rendered with (``viewmat``) when the poses move."""
        if self.tggc.enabled:
            state.cache.update(view, self.reliable_depth(render), step, viewmat)

    def reliable_depth(self, render, like: torch.Tensor | None = None) -> torch.Tensor:
        """The render's median depth with the pixels ``tggc.spread_max_rel`` distrusts set to
        0 (the consensus reads 0 as no surface). A median-only render has no expected depth:
        ``like`` (the view's cached map from its last full render) then says which pixels."""
        D = render.median_depth
        tau = float(self.tggc.spread_max_rel)
        if tau <= 0:
            return D
        if render.depth is not None:
            med, exp = D.detach(), render.depth.detach()
            gap = med - exp if self.tggc.spread_behind_only else (med - exp).abs()
            keep = gap <= tau * med
        elif like is not None:
            keep = like.reshape(D.shape).to(D.device) > 0
        else:
            return D
        return torch.where(keep, D, torch.zeros_like(D))

    def tggc_views(self, state: MultiViewState, view: int, nb: int) -> list[int]:
        """The neighbours TGGC triangulates ``view`` from when ``nb`` is the rendered one."""
        ids = state.neighbors[view][: self.tggc.k]
        if nb not in ids:  # the rendered neighbour always takes part (it carries gradient)
            ids = ids[: self.tggc.k - 1] + [nb]
        return ids

    def stale_views(self, state: MultiViewState, step: int, view: int, nb: int, cameras):
        """The cached neighbours of this step whose pose moved by more than ``tggc.stale_tol``
        since their map was rendered (empty unless ``tggc.stale_cache`` is rerender)."""
        tg = self.tggc
        if tg.stale_cache != "rerender" or not self.tggc_active(step):
            return []
        return [
            u
            for u in self.tggc_views(state, view, nb)
            if u != nb
            and u in state.cache
            and state.cache.stale(u, cameras[u].viewmat, self.extent, tg.stale_tol)
        ]

    def pick_neighbor(
        self, state: MultiViewState, step: int, view: int, generator: torch.Generator
    ) -> int | None:
        """The neighbour to render this step, drawn from ``generator``; None when no term runs."""
        nbs = state.neighbors[view]
        if not self.active(step) or not nbs:
            return None
        return nbs[int(torch.randint(len(nbs), (1,), generator=generator, device=generator.device))]

    @property
    def region(self) -> float:
        """The share of the reference image the terms use (``multi_view.region``)."""
        return float(self.mv.cpu_region if self.cpu else self.mv.region)

    def region_pixels(
        self, state: MultiViewState, render, generator: torch.Generator
    ) -> torch.Tensor | None:
        """This step's reference pixels ((P, 2) long (col, row)): the rendered-depth pixels of
        random blocks of tiles covering ``region`` of the blocks that hold any depth; None when
        ``region`` is 1 (every pixel)."""
        if self.region >= 1.0:
            return None
        D = render.median_depth.detach()
        D = D[..., 0] if D.dim() == 3 else D
        b = 16 * self.mv.region_block
        fused = D.device.type == "cpu" and D.dtype == torch.float32 and _native()
        has = _depth_blocks(D, b, fused)
        if has.numel() == 0:
            return torch.zeros(0, 2, dtype=torch.long, device=D.device)
        n = max(1, int(round(self.region * has.numel())))
        g = self._sampler(state, generator)
        perm = torch.randperm(has.numel(), generator=g)[:n]
        H, W = D.shape
        by, bx = -(-H // b), -(-W // b)
        if fused:  # the mask built in Python: a few dozen blocks, not three tensor ops
            ids, chosen = has.tolist(), bytearray(by * bx)
            for i in perm.tolist():
                chosen[ids[i]] = 1
            blocks = torch.frombuffer(chosen, dtype=torch.bool)
        else:
            blocks = torch.zeros(by * bx, dtype=torch.bool, device=D.device)
            blocks[has[perm.to(has.device)]] = True
        return _block_pixels(D, b, blocks.reshape(by, bx), fused)

    @staticmethod
    def neighbor_pixels(cam, render, nb_cam, pixels) -> torch.Tensor | None:
        """The neighbour's pixels that the reference ``pixels`` reach through the rendered
        depth (their bilinear taps; a superset by a tap at most where rounding could decide):
        the neighbour render's ``pixel_mask``; None for all."""
        return MultiViewTerms.neighbor_masks(cam, render, nb_cam, pixels)[1]

    @staticmethod
    def neighbor_masks(cam, render, nb_cam, pixels):
        """``(tile_mask, pixel_mask)`` of the neighbour render: :meth:`neighbor_pixels` and
        the 16x16 tiles holding them, or ``(None, None)`` for all."""
        if pixels is None:
            return None, None
        from ..native import cpu as native_cpu

        D = render.median_depth.detach()
        if D.device.type == "cpu" and _native():  # one pass in C++, no graph
            K, V = (t.detach() for t in camera_tensors(cam, D.device, torch.float32))
            Kn, Vn = (t.detach() for t in camera_tensors(nb_cam, D.device, torch.float32))
            return native_cpu.footprint_tiles(
                pixels,
                (D[..., 0] if D.dim() == 3 else D).to(torch.float32),
                K,
                V,
                Kn,
                Vn,
                nb_cam.width,
                nb_cam.height,
                with_pixels=True,
            )
        uv = neighbor_footprint(cam, D, nb_cam, pixels)
        pm = sample_pixels(uv, nb_cam.width, nb_cam.height)
        return pixel_tiles(pm), pm

    def __call__(
        self,
        state: MultiViewState,
        step: int,
        cameras,
        view: int,
        render,
        nb: int,
        nb_render,
        image: torch.Tensor,
        nb_image: torch.Tensor,
        generator: torch.Generator,
        dump_dir=None,
        pixels: torch.Tensor | None = None,
    ):
        """``(weighted loss, {name: float})`` of the reference ``view`` (rendered ``render``,
        photo ``image``) against the rendered neighbour ``nb`` and, for TGGC, the cached ones.
        ``dump_dir`` overrides ``tggc.dump_dir`` (TGGC residual maps every ``dump_every``).
        ``pixels`` (:meth:`region_pixels`) restricts the terms to those reference pixels; the
        neighbour may then be rendered only where they reach, so its map is not cached."""
        cam, nb_cam = cameras[view], cameras[nb]
        state.tggc_loss = None
        nb_depth = None
        if self.tggc.enabled:
            nb_depth = self.reliable_depth(nb_render, state.cache.get(nb))
            if pixels is None:
                state.cache.update(nb, nb_depth, step, nb_cam.viewmat)
        total = render.median_depth.new_zeros(())
        terms = {}
        t1 = time.perf_counter()
        if self.mv_active(step):
            mv = self.mv
            geo, ncc, info = multiview_losses(
                cam,
                render,
                nb_cam,
                nb_render,
                state.gray_image(view, image, len(cameras)),
                state.gray_image(nb, nb_image, len(cameras)),
                mv,
                generator=self._sampler(state, generator),
                pixels=pixels,
                maps=False,
                sample_num=min(mv.sample_num, mv.cpu_sample_num) if self.cpu else None,
            )
            total = total + geo + ncc
            terms.update(mv_geo=info["geo_raw"], mv_ncc=info["ncc_raw"], mv_valid=info["n_geo"])
        t2 = time.perf_counter()
        if self.tggc_active(step):
            tg = self.tggc
            ids = self.tggc_views(state, view, nb)
            kept, depths = state.cache.gather(ids, live={nb: nb_depth})
            sigma = tggc_sigma(tg, step, self.iterations, self.extent, self.start_step)
            # the CPU's pixel count: drawn here from the region pixels, or (every pixel in
            # play) by tggc_loss from the config
            n_pix = min(tg.n_pixels, tg.cpu_n_pixels) if self.cpu else tg.n_pixels
            if pixels is None and n_pix != tg.n_pixels:
                tg = replace(tg, n_pixels=n_pix)
            ref_depth = self.reliable_depth(render)
            tg_pix = None
            if pixels is not None:
                cand = pixels
                if tg.spread_max_rel > 0:  # the distrusted reference pixels are not drawn
                    D = _hw(ref_depth.detach())
                    cand = pixels[D[pixels[:, 1], pixels[:, 0]] > 0]
                g = self._sampler(state, generator)
                sel = torch.randperm(len(cand), generator=g)[:n_pix]
                tg_pix = cand[sel.to(cand.device)]
            loss, info = tggc_loss(
                cam,
                ref_depth,
                [self._observer(state, cameras, u, nb) for u in kept],
                depths,
                extent=self.extent,
                cfg=tg,
                sigma=sigma,
                generator=self._sampler(state, generator),
                pixels=tg_pix,
            )
            total = total + loss
            state.tggc_loss = loss
            ages = [state.cache.age(u, step) for u in kept if u != nb]
            terms.update(
                tggc=info["raw"],
                tggc_valid=info["n_valid"],
                tggc_sigma=sigma,
                tggc_views=info["views_mean"] if info["n_valid"] else 0.0,
                tggc_cache_age=float(sum(ages) / len(ages)) if ages else 0.0,
            )
            dump = dump_dir or tg.dump_dir
            if dump and step % tg.dump_every == 0 and info["n_valid"]:
                _dump(Path(dump), step, cam, info)
        t3 = time.perf_counter()
        state.timing["mv_s"] += t2 - t1
        state.timing["tggc_s"] += t3 - t2
        state.timing["steps"] += 1
        return total, terms

    def _observer(self, state: MultiViewState, cameras, u: int, nb: int):
        """Neighbour ``u``'s camera as its depth map saw it: under ``reproject`` a cached map
        keeps the (detached) pose it was rendered with, so map and pose stay one observation.
        ``cameras`` may offer ``with_pose(u, viewmat)`` (camera ``u``'s intrinsics of this step
        under a given pose), which spares building a corrected pose that is then replaced."""
        old = None
        if u != nb and self.tggc.stale_cache == "reproject":
            old = state.cache.viewmat(u)
        if old is None:
            return cameras[u]
        with_pose = getattr(cameras, "with_pose", None)
        if with_pose is not None:
            return with_pose(u, old)
        cam = cameras[u]
        return replace(cam, viewmat=old.to(cam.viewmat.device, cam.viewmat.dtype))

    @staticmethod
    def _sampler(state: MultiViewState, generator: torch.Generator) -> torch.Generator:
        """The CPU generator of the sampled pixels (randperm runs on the CPU)."""
        if state.sampler is None:
            seed = int(torch.randint(2**31 - 1, (1,), generator=generator, device=generator.device))
            state.sampler = torch.Generator().manual_seed(seed)
        return state.sampler


def _native() -> bool:
    from .. import native

    return native.available()


def _depth_blocks(D: torch.Tensor, b: int, fused: bool) -> torch.Tensor:
    """The row-major ids of the ``b`` x ``b`` pixel blocks of ``D`` (H, W) holding a positive
    depth; ``fused``: the C++ pass, else this PyTorch definition."""
    if fused:
        from ..native import cpu as native_cpu

        return native_cpu.depth_blocks(D, b)
    H, W = D.shape
    by, bx = -(-H // b), -(-W // b)
    pos = torch.zeros(by * b, bx * b, dtype=torch.bool, device=D.device)
    pos[:H, :W] = D > 0
    return pos.reshape(by, b, bx, b).any(3).any(1).reshape(-1).nonzero()[:, 0]


def _block_pixels(D: torch.Tensor, b: int, chosen: torch.Tensor, fused: bool) -> torch.Tensor:
    """The positive-depth pixels ((P, 2) long (col, row), row-major) of ``D`` inside the blocks
    ``chosen`` ((ceil(H/b), ceil(W/b)) bool) marks."""
    if fused:
        from ..native import cpu as native_cpu

        return native_cpu.block_pixels(D, b, chosen)
    H, W = D.shape
    sel = chosen.repeat_interleave(b, 0).repeat_interleave(b, 1)
    rows, cols = torch.nonzero(sel[:H, :W] & (D > 0), as_tuple=True)
    return torch.stack([cols, rows], -1)


def _dump(folder: Path, step: int, cam, info: dict) -> None:
    """This step's TGGC residual map: ``.npy`` (world units, NaN = not sampled) and a PNG where
    grey is 0 and white is >= 3 sigma (black = not sampled), plus a line of ``index.jsonl``."""
    import numpy as np
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    img = residual_image(info, cam.height, cam.width).numpy()
    stem = f"tggc_{step:06d}_{Path(cam.name).stem if cam.name else cam.uid}"
    np.save(folder / f"{stem}.npy", img)
    vis = np.where(np.isfinite(img), 0.25 + 0.75 * np.clip(img / (3 * info["sigma"]), 0, 1), 0.0)
    Image.fromarray((vis * 255).astype(np.uint8)).save(folder / f"{stem}.png")
    res = info["residual"][info["valid"]]
    meta = {
        "step": step,
        "view": cam.name,
        "sigma": info["sigma"],
        "n_valid": info["n_valid"],
        "median_residual": float(res.median()),
        "p90_residual": float(res.quantile(0.9)),
        "mean_views": float(info["n_views"].float().mean()),
    }
    with open(folder / "index.jsonl", "a") as f:
        f.write(json.dumps(meta) + "\n")
