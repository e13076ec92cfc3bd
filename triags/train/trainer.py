"""The training loop: one camera per step, photometric + depth-normal losses, Adam,
densification on the rescaled schedule, checkpoints, divergence rollback.

Use::

    trainer = Trainer(cfg, scene, out_dir)      # or resume=True to continue from OUT/checkpoints
    trainer.train()                              # tqdm bar, OUT/log.csv, checkpoints
    trainer.model                                # the trained GaussianModel

The library pieces stay usable without this class: ``GaussianModel``, ``DensifyStrategy``,
``triags.render.rasterize`` and ``triags.losses``.
"""

from __future__ import annotations

import copy
import csv
import io
import logging
import math
import random
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from ..cameras import camera_tensors
from ..errors import CheckpointError, TriagsError
from ..losses.terms import MultiViewState, MultiViewTerms
from ..model.appearance import DecoupledAppearance, ExposureModel
from ..model.densify import DensifyConfig, DensifyStrategy
from ..model.gaussians import GaussianModel, geometry_inputs
from ..model.poses import PoseCorrections
from ..outputs import write_text
from ..render import render_camera
from .checkpoint import load_latest, save_checkpoint
from .config import TrainConfig, resolve_mask_mode, resolve_pose_gauge, resolve_pose_opt
from .memory import keep_freed_memory

__all__ = ["Trainer", "TrainingDiverged", "expon_lr"]

log = logging.getLogger("triags.train")

PHASES = ("render", "losses", "backward", "densify", "optimizer")
LOG_FIELDS = (
    "step",
    "loss",
    "l1",
    "ssim",
    "depth_normal",
    "multiview",
    "psnr",
    "n_gaussians",
    "lr_means",
    "sh_degree",
    "elapsed_s",
)


class TrainingDiverged(TriagsError):
    """The loss kept blowing up after every allowed rollback."""


def expon_lr(step: int, lr_init: float, lr_final: float, max_steps: int) -> float:
    """Log-linear interpolation from ``lr_init`` to ``lr_final`` over ``max_steps`` (no delay)."""
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


class Trainer:
    """Trains a :class:`GaussianModel` on a ``triags.data.Scene``.

    Args:
        cfg: the run's config (``cfg.schedule()`` gives the rescaled step numbers).
        scene: the loaded scene (train cameras at training resolution).
        out_dir: run folder for ``log.csv`` and ``checkpoints/``; None keeps everything in memory.
        progress: show a tqdm bar.
        resume: continue from the newest checkpoint in ``out_dir/checkpoints`` if there is one.
    """

    def __init__(
        self, cfg: TrainConfig, scene, out_dir=None, progress: bool = True, resume: bool = False
    ):
        self.cfg = cfg
        self.sched = cfg.schedule()
        self.scene = scene
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.progress = progress
        self.device = torch.device(cfg.device)
        self._seed_everything(cfg.seed)
        keep_freed_memory()  # freed step buffers stay mapped: no page faults for their reuse

        self.cameras = list(scene.train_cameras)
        self.extent = float(scene.extent)
        self.bg = scene.background.to(self.device, torch.float32)
        self._ssim_cache: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # gt_ssim_stats
        self._masked_gt: dict[int, torch.Tensor] = {}  # gt_image under mask_mode background
        self.mask_mode = resolve_mask_mode(cfg, scene)  # what the masks do to the loss
        if self.mask_mode in ("background", "ignore"):
            if not (hasattr(scene, "has_masks") and scene.has_masks()):
                log.warning(
                    "mask_mode %s: the scene has no masks; training on full images", self.mask_mode
                )
            else:
                log.info("mask_mode %s (asked: %s)", self.mask_mode, cfg.mask_mode)

        pts, cols = scene.points, scene.point_colors
        if cfg.max_init_points and len(pts) > cfg.max_init_points:
            keep = np.sort(self.rng.choice(len(pts), cfg.max_init_points, replace=False))
            pts, cols = pts[keep], cols[keep]
        if cfg.init_ray_points > 0:
            from ..model.init import ray_points

            extra, extra_cols = ray_points(
                self.cameras,
                pts,
                scene.image,
                int(cfg.init_ray_points * len(pts)),
                self.rng,
                placement=cfg.init_ray_placement,
                min_std=cfg.init_ray_min_std,
            )
            log.info(
                "%d initial points along the training rays (%s)", len(extra), cfg.init_ray_placement
            )
            pts = np.concatenate([np.asarray(pts, np.float64), extra])
            cols = np.concatenate([np.asarray(cols, np.float64), extra_cols])
        self.model = GaussianModel.from_points(
            pts,
            cols,
            sh_degree=cfg.sh_degree,
            init_opacity=cfg.init_opacity,
            device=self.device,
        )
        if cfg.filter_3d:
            self.model.compute_filter_3d(self.cameras)
        self.optimizer = self._make_optimizer()
        self.appearance = self.exposure = self.app_optimizer = None
        app_params = []
        if cfg.use_decoupled_appearance:
            self.appearance = DecoupledAppearance(len(self.cameras)).to(self.device)
            app_params += [
                {
                    "params": self.appearance.embeddings.parameters(),
                    "lr": cfg.appearance_embeddings_lr,
                    "name": "app_embeddings",
                },
                {
                    "params": [
                        p
                        for n, p in self.appearance.named_parameters()
                        if not n.startswith("embeddings")
                    ],
                    "lr": cfg.appearance_network_lr,
                    "name": "app_network",
                },
            ]
        if cfg.exposure_compensation:
            self.exposure = ExposureModel(len(self.cameras)).to(self.device)
            app_params.append(
                {"params": self.exposure.parameters(), "lr": 1e-3, "name": "exposure"}
            )
        if app_params:
            self.app_optimizer = torch.optim.Adam(app_params, betas=(0.9, 0.99), eps=1e-15)
        self.poses = self.pose_optimizer = None
        # None (by the scene) made concrete in the config itself: config.json, checkpoints and
        # a resume see the value this run trains with
        cfg.pose_opt = resolve_pose_opt(cfg, scene)
        if cfg.pose_focal and not cfg.pose_opt:
            log.warning("pose_focal needs pose_opt: the focal length is not refined on this scene")
        if cfg.pose_opt:
            cfg.pose_gauge = resolve_pose_gauge(cfg, scene)
            self.poses = PoseCorrections(
                len(self.cameras),
                cfg.pose_fixed_view,
                trans_scale=self.extent,
                focal=cfg.pose_focal,
            ).to(self.device)
            if cfg.pose_gauge != "none":
                self.poses.set_gauge(
                    torch.stack([c.viewmat for c in self.cameras]),
                    scale=cfg.pose_gauge == "similarity",
                )
            groups = [{"params": [self.poses.delta], "lr": cfg.pose_lr, "name": "poses"}]
            if self.poses.log_focal is not None:
                # one scalar that every view sees: its gradient is large and steady, so the
                # plain normalised Adam step (eps small) at its own rate
                groups.append(
                    {
                        "params": [self.poses.log_focal],
                        "lr": cfg.pose_focal_lr,
                        "eps": 1e-8,
                        "name": "focal",
                    }
                )
            self.pose_optimizer = torch.optim.Adam(groups, lr=cfg.pose_lr, eps=cfg.pose_eps)
        self._pose_from = int(round(cfg.pose_from_frac * self.sched.iterations))
        self._relocalize_at = (
            max(int(round(cfg.pose_relocalize_frac * self.sched.iterations)), self._pose_from + 1)
            if self.poses is not None and cfg.pose_relocalize_frac > 0
            else None
        )
        # the early refit: one step before the poses move, while the model is young
        self._relocalize_early_at = (
            self._pose_from - 1
            if self.poses is not None
            and cfg.pose_relocalize_early_ratio > 0
            and self._pose_from > 1
            else None
        )
        self.relocalized: list[dict] = []  # what relocalize() did (metrics.json reports it)
        self.densifier = DensifyStrategy(self._densify_config(), self.extent, generator=self.gen)
        self.mv_terms = MultiViewTerms(
            cfg.multi_view,
            cfg.tggc,
            self.extent,
            self.sched.iterations,
            self.sched.regularization_from_iter,
            cpu=self.device.type == "cpu",
        )
        self._mv_state: MultiViewState | None = None
        self._view_index = {c.uid: i for i, c in enumerate(self.cameras)}
        self._step_inputs = None  # this step's render inputs, shared by its renders
        self.timing_mv_render = 0.0  # seconds rendering the multi-view terms' neighbour views

        self.step = 0
        self.cam_stack: list[int] = []
        self.lr_scale = 1.0
        self.rollbacks = 0
        self.loss_ema: float | None = None
        self.psnr_ema: float | None = None
        self.log_rows: list[dict] = []
        self.events: list[str] = []  # divergence/rollback messages, for the report
        self.timing = dict.fromkeys(PHASES, 0.0)
        self.timed_steps = 0
        self.elapsed = 0.0
        self._last_good: dict | None = None
        self.resumed_from: Path | None = None
        self._stop_signal: int | None = None
        self._committing = False
        # optional hook, called as on_step(trainer, step) after every completed step of train()
        # (the live viewer; it throttles itself)
        self.on_step = None
        if resume and self.out_dir is not None:
            found = load_latest(self.ckpt_dir)
            if found is not None:
                path, state = found
                self._check_compatible(path, state)
                try:
                    self.load_state(state)
                except (KeyError, RuntimeError, ValueError, TypeError) as e:
                    raise CheckpointError(
                        f"{path}: cannot restore this checkpoint into the "
                        f"run ({type(e).__name__}: {e})"
                    ) from None
                self.resumed_from = path
                log.info("resumed from %s (step %d)", path, self.step)

    def _check_compatible(self, path: Path, s: dict) -> None:
        """A checkpoint of another scene or model layout is refused before anything loads."""
        cfg = s.get("config") or {}
        mine, theirs = self.cfg.scene_path, cfg.get("scene_path")
        if mine and theirs and Path(mine).resolve() != Path(theirs).resolve():
            raise CheckpointError(
                f"{path}: this checkpoint was trained on {theirs}, not on "
                f"{mine}; use a new run folder for another scene"
            )
        n = s.get("n_views")
        if n is not None and int(n) != len(self.cameras):
            raise CheckpointError(
                f"{path}: this checkpoint was trained on {n} views, the scene "
                f"now has {len(self.cameras)}; use a new run folder"
            )
        for key in ("sh_degree", "method"):
            if key in cfg and cfg[key] != getattr(self.cfg, key):
                raise CheckpointError(
                    f"{path}: this checkpoint has {key}={cfg[key]!r}, the run "
                    f"asks for {getattr(self.cfg, key)!r}"
                )

    # -- setup -----------------------------------------------------------------------------
    def _seed_everything(self, seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        self.gen = torch.Generator(device=self.device).manual_seed(seed)
        self.rng = np.random.default_rng(seed)

    def _densify_config(self) -> DensifyConfig:
        s, c = self.sched, self.cfg
        return DensifyConfig(
            densify_from_iter=s.densify_from_iter,
            densify_until_iter=s.densify_until_iter,
            densification_interval=s.densification_interval,
            opacity_reset_interval=s.opacity_reset_interval,
            filter_3d_interval=s.filter_3d_interval,
            iterations=s.iterations,
            grad_threshold=c.densify_grad_threshold,
            percent_dense=c.percent_dense,
            prune_opacity=c.prune_opacity,
            max_screen=c.prune_max_screen,
            max_world_frac=c.prune_max_world_frac,
            white_background=bool(self.bg.min() > 0.99),
            filter_3d=c.filter_3d,
            max_gaussians=c.max_gaussians,
        )

    def _base_lrs(self) -> dict[str, float]:
        c = self.cfg
        return {
            "means": c.position_lr_init * self.extent,
            "sh_dc": c.feature_lr,
            "sh_rest": c.feature_lr / c.feature_rest_div,
            "opacity_logits": c.opacity_lr,
            "log_scales": c.scaling_lr,
            "quats": c.rotation_lr,
        }

    def _make_optimizer(self) -> torch.optim.Adam:
        groups = [
            {"params": [self.model.params[n]], "lr": lr, "name": n}
            for n, lr in self._base_lrs().items()
        ]
        try:
            # the fused kernel is ~4x faster than the foreach one on CPU at 20k Gaussians
            return torch.optim.Adam(groups, lr=0.0, eps=self.cfg.adam_eps, fused=True)
        except (RuntimeError, TypeError, ValueError):  # older torch / unsupported device
            return torch.optim.Adam(groups, lr=0.0, eps=self.cfg.adam_eps)

    @property
    def ckpt_dir(self) -> Path:
        return self.out_dir / "checkpoints"

    def _set_lrs(self, step: int) -> float:
        base = self._base_lrs()
        lr_xyz = expon_lr(
            step,
            self.cfg.position_lr_init * self.extent,
            self.cfg.position_lr_final * self.extent,
            self.sched.iterations,
        )
        if self.poses is not None and step > self._pose_from:
            lr_xyz *= self.cfg.pose_means_lr_mult
            c = self.cfg
            for g in self.pose_optimizer.param_groups:
                if g.get("name") == "focal":  # the same schedule, from its own peak
                    decay = c.pose_lr_final / c.pose_lr if c.pose_lr > 0 else 1.0
                    peak, final = c.pose_focal_lr, c.pose_focal_lr * decay
                else:
                    peak, final = c.pose_lr, c.pose_lr_final
                g["lr"] = self._pose_lr(step, peak, final) * self.lr_scale
        for g in self.optimizer.param_groups:
            g["lr"] = (lr_xyz if g["name"] == "means" else base[g["name"]]) * self.lr_scale
        return lr_xyz * self.lr_scale

    def _pose_lr(self, step: int, peak: float, final: float) -> float:
        """Linear warm-up over ``pose_warmup_frac`` of the pose phase, then log-linear decay."""
        c = self.cfg
        span = max(self.sched.iterations - self._pose_from, 1)
        t = (step - self._pose_from) / span
        lr = expon_lr(step - self._pose_from, peak, final, span)
        if c.pose_warmup_frac > 0 and t < c.pose_warmup_frac:
            lr *= t / c.pose_warmup_frac
        return lr

    # -- per-view data -------------------------------------------------------------------------
    def gt_image(self, cam) -> torch.Tensor:
        """(H, W, 3) training image on the device (the scene's LRU cache bounds host memory).

        ``mask_mode`` background: the pixels outside the view's mask are the background colour
        (a new tensor: the scene's cached image is never changed)."""
        img = self._masked_gt.get(cam.uid)
        if img is not None:
            return img
        img = self.scene.image(cam).to(self.device, torch.float32)
        if self.mask_mode == "background":
            m = self.view_mask(cam)
            if m is not None:
                img = torch.where(m[..., None], img, self.bg)
                # the composite is a new tensor per call: keep it while all views fit the
                # budget (a multi-view step asks for two views, each pass for every view)
                if img.numel() * img.element_size() * len(self.cameras) <= self._GT_CACHE_BYTES:
                    self._masked_gt[cam.uid] = img
        return img

    def view_mask(self, cam) -> torch.Tensor | None:
        """(H, W) bool foreground mask of a view on the device, or None (no masks)."""
        get = getattr(self.scene, "mask", None)
        m = get(cam) if get is not None else None
        return None if m is None else m.to(self.device)

    _GT_CACHE_BYTES = 128 * 2**20  # masked training images (256x192 x 49 views = 29 MB)

    # SSIM statistics of the ground truth never change: keep them per view while they are small
    # (6 floats a pixel; 256x192 x 49 views = 58 MB), recompute beyond this budget.
    _SSIM_CACHE_BYTES = 256 * 2**20

    def gt_ssim_stats(self, cam, gt: torch.Tensor):
        from ..losses.photometric import ssim_target_stats

        stats = self._ssim_cache.get(cam.uid)
        if stats is None:
            stats = ssim_target_stats(gt)
            per_view = 2 * stats[0].numel() * stats[0].element_size()
            if per_view * len(self.cameras) <= self._SSIM_CACHE_BYTES:
                self._ssim_cache[cam.uid] = stats
        return stats

    def render(
        self,
        cam,
        sh_degree: int | None = None,
        tile_mask=None,
        geometry_only=False,
        median_only=False,
        pixel_mask=None,
        inputs=None,
        check_finite=True,
        densify_tap=True,
    ):
        """Render one view with the current model (a ``triags.render.RenderResult``);
        ``tile_mask`` / ``pixel_mask`` render only those tiles / pixels
        (``triags.render.rasterize``); ``geometry_only``
        renders depth, normals and alpha with a constant black colour; ``median_only`` the
        median depth alone (the multi-view terms' neighbour views, whose median depth is all
        a loss reads); ``inputs``: the model's render inputs when the caller has them already
        (``geometry_only`` then makes their geometry-only form); ``check_finite`` and
        ``densify_tap`` as ``triags.render.rasterize``."""
        if inputs is None:
            inputs = self.model.render_inputs(
                sh_degree, use_filter_3d=self.cfg.filter_3d, geometry_only=geometry_only
            )
        elif geometry_only:
            inputs = geometry_inputs(inputs)
        return render_camera(
            inputs,
            cam,
            None if geometry_only else self.bg,
            backend=self.cfg.backend,
            kernel_size=self.cfg.kernel_size,
            tile_mask=tile_mask,
            median_only=median_only,
            pixel_mask=pixel_mask,
            check_finite=check_finite,
            densify_tap=densify_tap,
        )

    def _next_camera(self):
        # a shuffled pass over the views, refilled when empty (train.py's viewpoint stack)
        if not self.cam_stack:
            self.cam_stack = self.rng.permutation(len(self.cameras)).tolist()
        return self.cameras[self.cam_stack.pop()]

    # -- losses ----------------------------------------------------------------------------
    def _losses(self, step: int, cam, r) -> tuple[torch.Tensor, dict]:
        from ..losses.depth_normal import depth_normal_loss
        from ..losses.photometric import masked_l1, masked_ssim

        c = self.cfg
        gt = self.gt_image(cam)
        img = r.color
        # mask_mode ignore: the pixels outside the mask take the target's values (no gradient,
        # no error) and the means run over the pixels inside; None: every pixel counts
        mask = self.view_mask(cam) if self.mask_mode == "ignore" else None
        if mask is not None:
            img = torch.where(mask[..., None], img, gt)
        if self.appearance is not None:
            l1 = (
                self.appearance.l1(img, gt, cam.uid)
                if mask is None
                else self._appearance_l1_masked(img, gt, cam.uid, mask)
            )
        elif self.exposure is not None and step > self.sched.sh_increase_interval:
            # PGSR switches exposure on after 1000 of 30k steps: the SH interval, rescaled
            l1 = masked_l1(self.exposure(img, cam.uid), gt, mask)
        else:
            l1 = masked_l1(img, gt, mask)
        s = masked_ssim(
            img, gt, mask, target_stats=self.gt_ssim_stats(cam, gt)
        )  # on the raw render, as the reference does
        loss = (1.0 - c.lambda_dssim) * l1 + c.lambda_dssim * (1.0 - s)
        terms = {
            "l1": float(l1.detach()),
            "ssim": float(s.detach()),
            "depth_normal": 0.0,
            "multiview": 0.0,
        }
        if c.lambda_depth_normal > 0 and step >= self.sched.regularization_from_iter:
            K = camera_tensors(cam, self.device, torch.float32)[0]
            dn = depth_normal_loss(
                r.normal, r.depth, r.median_depth, K, median_weight=c.depth_normal_median_weight
            )
            loss = loss + c.lambda_depth_normal * dn
            terms["depth_normal"] = float(dn.detach())
        mv, mv_terms = self._multiview_terms(step, cam, r)
        if mv is not None:
            loss = loss + mv
            terms["multiview"] = float(mv.detach())
            terms.update(mv_terms)
        with torch.no_grad():
            err = (img.detach().clamp(0, 1) - gt) ** 2
            mse = err.mean().item() if mask is None else masked_l1(err, 0.0 * err, mask).item()
        terms["psnr"] = -10.0 * math.log10(max(mse, 1e-12))
        return loss, terms

    def _appearance_l1_masked(self, img, gt, uid: int, mask) -> torch.Tensor:
        """``DecoupledAppearance.l1`` over the pixels inside ``mask`` only (``img`` already
        holds the target outside it, so the network's input carries no masked-out render)."""
        from ..losses.photometric import masked_l1
        from ..model.appearance import _crop32

        crop = _crop32(img)
        if crop.shape[0] < 32 or crop.shape[1] < 32:  # too small for the network: plain L1
            return masked_l1(img, gt, mask)
        return masked_l1(self.appearance(img, uid) * crop, _crop32(gt), _crop32(mask))

    # -- multi-view terms (PGSR, TGGC) ------------------------------------------------------
    @property
    def mv_state(self) -> MultiViewState:
        """The multi-view terms' state, built on first use (neighbour lists, depth cache)."""
        if self._mv_state is None:
            self._mv_state = self.mv_terms.initialize_state(
                self.cameras, self.out_dir if self.mv_terms.enabled else None
            )
        return self._mv_state

    def _multiview_terms(self, step: int, cam, render) -> tuple[torch.Tensor | None, dict]:
        terms = self.mv_terms
        if not terms.enabled:
            return None, {}
        state, i = self.mv_state, self._view_index[cam.uid]
        terms.observe(state, step, i, render, cam.viewmat if self.poses is not None else None)
        j = terms.pick_neighbor(state, step, i, self.gen)
        if j is None:
            return None, {}
        cams = _PosedViews(self, step)
        pix = terms.region_pixels(state, render, self.gen)
        t0 = time.perf_counter()
        tiles, pixels = terms.neighbor_masks(cams[i], render, cams[j], pix)
        nb_render = self.render(
            cams[j],
            tile_mask=tiles,
            pixel_mask=pixels,
            geometry_only=True,
            median_only=True,
            inputs=self._step_inputs,  # one set of activations (and their backward) per step
            # the main render of this step scanned these inputs already
            check_finite=self._step_inputs is None,
            densify_tap=False,  # densification reads the main view's screen gradients only
        )
        if self.poses is not None:
            # tggc.stale_cache rerender: a cached neighbour whose pose has moved is rendered
            # again (no gradient, as a cached map) so that map and pose agree
            for u in terms.stale_views(state, step, i, j, cams):
                with torch.no_grad():
                    r = self.render(cams[u], geometry_only=True, median_only=True)
                d = terms.reliable_depth(r, state.cache.get(u))
                state.cache.update(u, d, step, cams[u].viewmat)
                state.rerendered += 1
        self.timing_mv_render += time.perf_counter() - t0
        return terms(
            state,
            step,
            cams,
            i,
            render,
            j,
            nb_render,
            self.gt_image(cam),
            self.gt_image(cams[j]),
            self.gen,
            pixels=pix,
        )

    def _tggc_pose_gradient(self) -> torch.Tensor | None:
        """``tggc.pose_gradient`` false: this step's TGGC gradient with respect to the pose
        increments, which the trainer takes back out of their gradient after the backward (one
        extra partial backward; the Gaussians keep the whole gradient)."""
        if self._mv_state is None:
            return None
        tg, self._mv_state.tggc_loss = self._mv_state.tggc_loss, None  # no graph kept past here
        if self.poses is None or self.cfg.tggc.pose_gradient or tg is None or not tg.requires_grad:
            return None
        (g,) = torch.autograd.grad(tg, self.poses.delta, retain_graph=True, allow_unused=True)
        return g

    def _prune_due(self, step: int) -> bool:
        """Free-space pruning runs at the last densification event before each opacity reset
        and at the last one of the run: opacities have then had the longest to recover (right
        after a reset every view sees through everything), and a Gaussian wrongly judged at
        one of ~100 events would be gone for good."""
        s = self.sched
        if step % s.opacity_reset_interval == 0:  # the reset follows this event's densification
            return False
        last = s.densify_until_iter - 1 - (s.densify_until_iter - 1) % s.densification_interval
        nxt = (step // s.opacity_reset_interval + 1) * s.opacity_reset_interval
        return step == last or step + s.densification_interval >= nxt

    @torch.no_grad()
    def prune_contradicted(self) -> int:
        """Free-space pruning (``cfg.prune_contradicted``): drop the Gaussians the training
        views, at their current poses, see through. Returns how many went."""
        from ..model.densify import keep_params
        from ..model.visibility import contradicted

        c = self.cfg
        inputs = geometry_inputs(self.model.render_inputs(None, use_filter_3d=c.filter_3d))

        def depth(cam):
            r = render_camera(
                inputs, cam, None, backend=c.backend, kernel_size=c.kernel_size, median_only=True
            )
            return r.median_depth

        mask, _ = contradicted(
            self.model.means,
            self.refined_cameras(),
            depth,
            scales=inputs["scales"],
            quats=inputs["quats"],
            rel_tol=c.prune_contradicted_tol,
            min_views=c.prune_contradicted_views,
        )
        n = int(mask.sum())
        if n == 0 or n == self.model.num:  # never delete the whole model
            return 0
        keep_params(self.model, self.optimizer, ~mask)
        self.model.filter_3d = self.model.filter_3d[~mask]
        self.densifier.reset_stats(self.model.num, self.model.device)
        return n

    def _posed(self, cam, step: int):
        """``cam`` with its pose correction once the poses move (the same camera otherwise)."""
        if self.poses is None or step <= self._pose_from:
            return cam
        return self.poses.camera(cam, self._view_index[cam.uid])

    def refined_cameras(self) -> list:
        """The training cameras with the learned pose corrections (detached)."""
        return list(self.cameras) if self.poses is None else self.poses.corrected(self.cameras)

    def relocalize(self, step: int, ratio: float | None = None) -> list[dict]:
        """Refit the poses of the views the model explains worst (``pose_relocalize_*``).

        Joint training moves a camera by its loss gradient, which only sees misalignments up to
        about the image's feature size: a view a few pixels off keeps its error (and the model
        grows a ghost to explain it). With the model frozen, every view's photometric loss is
        taken at its current pose; a view above ``ratio`` (default ``pose_relocalize_ratio``)
        times the median has its pose fitted to its photo coarse to fine
        (:func:`triags.eval.pose_fit.fit_pose`, the lowest-loss iterate kept, so a refit never
        raises the view's loss), and the fitted increment is composed into its correction when
        it lowered the loss by ``pose_relocalize_min_gain`` at least. Only the outliers:
        refitting every view against a model that averages their errors lets the weakly observed
        orbit of each camera wander."""
        from ..eval.pose_fit import fit_pose, frozen_renderer
        from ..losses.photometric import photometric_loss

        c = self.cfg
        ratio = c.pose_relocalize_ratio if ratio is None else ratio
        t0 = time.perf_counter()
        inputs = self.model.render_inputs(None, use_filter_3d=c.filter_3d)
        render = frozen_renderer(inputs, self.bg, backend=c.backend, kernel_size=c.kernel_size)
        cams = self.refined_cameras()
        with torch.no_grad():
            losses = [
                float(photometric_loss(render(cam).color, self.gt_image(orig), c.lambda_dssim))
                for cam, orig in zip(cams, self.cameras)
            ]
        med = float(np.median(losses))
        done, kept = [], []  # refitted; flagged but left (the fit gained too little)
        for k in np.flatnonzero(np.asarray(losses) > ratio * med).tolist():
            if self.poses.mask[k] == 0:
                continue
            fitted, before, after = fit_pose(
                render,
                cams[k],
                self.gt_image(self.cameras[k]),
                trans_scale=self.extent,
                steps=c.pose_relocalize_steps,
                lambda_dssim=c.lambda_dssim,
            )
            if after > (1.0 - c.pose_relocalize_min_gain) * before:
                kept.append({"view": k, "loss_before": before, "loss_after": after})
                continue
            T = fitted.viewmat.double() @ torch.linalg.inv(cams[k].viewmat.double())
            self.poses.compose(k, T)
            st = self.pose_optimizer.state.get(self.poses.delta)
            if st:  # the old momentum pointed at the old basin
                st["exp_avg"][k] = 0
            done.append({"view": k, "loss_before": before, "loss_after": after})
        if done and c.pose_gauge != "none":
            self.poses.remove_common_motion()
        self.relocalized.append(
            {
                "step": step,
                "ratio": ratio,
                "median_loss": med,
                "views": done,
                "left": kept,
                "seconds": time.perf_counter() - t0,
            }
        )
        return done

    # -- the loop --------------------------------------------------------------------------
    def train_step(self) -> dict | None:
        """One iteration. Returns the log terms, or None when the step was rolled back."""
        step = self.step + 1
        t0 = time.perf_counter()
        lr_xyz = self._set_lrs(step)
        if step % self.sched.sh_increase_interval == 0:
            self.model.oneup_sh_degree()
        cam = self._posed(self._next_camera(), step)
        self._step_inputs = self.model.render_inputs(None, use_filter_3d=self.cfg.filter_3d)
        r = self.render(cam, inputs=self._step_inputs)
        t1 = time.perf_counter()
        loss, terms = self._losses(step, cam, r)
        t2 = time.perf_counter()
        lv = float(loss.detach())
        if self._diverging(lv):
            self._rollback(step, lv)
            return None
        cut = self._tggc_pose_gradient()
        loss.backward()
        if cut is not None:
            self.poses.delta.grad -= cut
        t3 = time.perf_counter()
        self._committing = True  # from here the step changes the model: no partial-step save
        if step < self.sched.densify_until_iter:
            self.densifier.update_stats(self.model, r, cam.width, cam.height)
        event = self.densifier.step_post_backward(step, self.model, self.optimizer, self.cameras)
        if event is not None and self.cfg.prune_contradicted and self._prune_due(step):
            event["contradicted"] = self.prune_contradicted()
        t4 = time.perf_counter()
        if step < self.sched.iterations:
            self.optimizer.step()
            if self.app_optimizer is not None:
                self.app_optimizer.step()
            if self.pose_optimizer is not None and step > self._pose_from:
                self.pose_optimizer.step()
                if self.cfg.pose_gauge != "none":
                    self.poses.remove_common_motion()
                if step == self._relocalize_at:
                    self.relocalize(step)
            elif step == self._relocalize_early_at:
                self.relocalize(step, self.cfg.pose_relocalize_early_ratio)
        self._step_inputs = None  # the graph's tensors: not kept past the step
        self.optimizer.zero_grad(set_to_none=True)
        if self.app_optimizer is not None:
            self.app_optimizer.zero_grad(set_to_none=True)
        if self.pose_optimizer is not None:
            self.pose_optimizer.zero_grad(set_to_none=True)
        t5 = time.perf_counter()

        for k, dt in zip(PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            self.timing[k] += dt
        self.timed_steps += 1
        self.elapsed += t5 - t0
        self.step = step
        a = 0.9 if self.loss_ema is not None else 0.0
        self.loss_ema = a * (self.loss_ema or 0.0) + (1 - a) * lv
        self.psnr_ema = a * (self.psnr_ema or 0.0) + (1 - a) * terms["psnr"]
        terms.update(
            step=step,
            loss=lv,
            n_gaussians=self.model.num,
            lr_means=lr_xyz,
            sh_degree=self.model.active_sh_degree,
            elapsed_s=self.elapsed,
        )
        if step % self.cfg.log_interval == 0 or step == self.sched.iterations or step == 1:
            self.log_rows.append({k: terms.get(k, 0.0) for k in LOG_FIELDS})
        return terms

    def train(self) -> GaussianModel:
        """Run to ``cfg.iterations`` (from the current step), with checkpoints and a progress bar."""
        from tqdm import tqdm

        total = self.sched.iterations
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        if self._last_good is None:
            self._last_good = self.state_dict()  # rollback target before the first checkpoint
        bar = tqdm(
            total=total,
            initial=self.step,
            disable=not self.progress,
            unit="it",
            dynamic_ncols=True,
            desc=f"train {self.cfg.method}",
        )
        restore = self._defer_signals()
        try:
            while self.step < total:
                if self._stop_signal is not None:
                    self._stop(bar)
                terms = self._guarded_step()
                if terms is None:
                    bar.n = self.step
                    bar.refresh()
                    continue
                bar.update(1)
                if self.on_step is not None:
                    self.on_step(self, self.step)
                if self.step % 10 == 0 or self.step == total:
                    bar.set_postfix(
                        loss=f"{self.loss_ema:.4f}",
                        psnr=f"{self.psnr_ema:.2f}",
                        n=self.model.num,
                        refresh=False,
                    )
                if self.step % self.cfg.checkpoint_interval == 0 and self.step < total:
                    self.checkpoint()
            if self._stop_signal is not None:
                self._stop(bar)
        finally:
            restore()
            bar.close()
        self.checkpoint()
        self.write_log()
        return self.model

    # -- interruptions -------------------------------------------------------------------------
    def _defer_signals(self):
        """SIGINT / SIGTERM during training stop it at the end of the current step, after a
        checkpoint of that step; a second SIGINT stops at once. Returns the undo function."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        old = {}

        def handler(signum, frame):
            if self._stop_signal is not None and signum == signal.SIGINT:
                raise KeyboardInterrupt
            self._stop_signal = signum

        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                old[sig] = signal.signal(sig, handler)
            except (ValueError, OSError):  # not settable here
                pass

        def restore():
            for sig, h in old.items():
                # None: a handler installed outside Python, which cannot be put back; default
                signal.signal(sig, h if h is not None else signal.SIG_DFL)

        return restore

    def _stop(self, bar) -> None:
        signum, self._stop_signal = self._stop_signal, None
        path = self.checkpoint()
        where = f"; checkpoint {path}" if path is not None else ""
        bar.write(
            f"triags train: {signal.Signals(signum).name} at step {self.step}{where}",
            file=sys.stderr,
        )
        if signum == signal.SIGTERM:
            raise SystemExit(128 + signum)
        raise KeyboardInterrupt

    def _guarded_step(self) -> dict | None:
        """One step; if it raises before the model changes, the state is put back to the end of
        the last step and checkpointed, so the work up to there is kept exactly."""
        before = self._step_snapshot()
        self._committing = False
        try:
            return self.train_step()
        except BaseException:
            if not self._committing and self.out_dir is not None and self.step > 0:
                self._restore_snapshot(before)
                try:
                    path = self.checkpoint()
                    log.warning("training stopped at step %d; saved %s", self.step + 1, path)
                except Exception:  # the original error matters more than this one
                    pass
            raise

    def _step_snapshot(self) -> dict:
        return {
            "cam_stack": list(self.cam_stack),
            "rng": self._rng_state(),
            "sh": self.model.active_sh_degree,
            "mv": None if self._mv_state is None else self._mv_state.state_dict(),
        }

    def _restore_snapshot(self, s: dict) -> None:
        self.cam_stack = s["cam_stack"]
        self._set_rng_state(s["rng"])
        self.model.active_sh_degree = s["sh"]
        if s["mv"] is not None:
            self.mv_state.load_state_dict(s["mv"], self.device)
        self._step_inputs = None
        self.optimizer.zero_grad(set_to_none=True)
        if self.app_optimizer is not None:
            self.app_optimizer.zero_grad(set_to_none=True)

    def _rng_state(self) -> dict:
        return {
            "torch": torch.get_rng_state(),
            "gen": self.gen.get_state(),
            "numpy": self.rng.bit_generator.state,
            "np_global": np.random.get_state(),
            "python": random.getstate(),
        }

    def _set_rng_state(self, r: dict) -> None:
        torch.set_rng_state(r["torch"])
        self.gen.set_state(r["gen"])
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = r["numpy"]
        g = r["np_global"]
        np.random.set_state((g[0], np.asarray(g[1], dtype=np.uint32), *g[2:]))
        random.setstate(r["python"])

    # -- robustness ----------------------------------------------------------------------------
    def _diverging(self, lv: float) -> bool:
        if not math.isfinite(lv):
            return True
        if self.loss_ema is None or self.step < 20:
            return False
        # opacity resets legitimately multiply the loss several times; the absolute floor keeps
        # those from counting (a photometric loss of in-range images stays well under 2)
        return lv > max(self.cfg.divergence_factor * self.loss_ema, 2.0)

    def _rollback(self, step: int, lv: float) -> None:
        self.rollbacks += 1
        what = (
            "NaN/inf"
            if not math.isfinite(lv)
            else f"exploding ({lv:.3g} vs mean {self.loss_ema:.3g})"
        )
        if self.rollbacks > self.cfg.max_rollbacks:
            raise TrainingDiverged(
                f"training diverged at step {step}: loss {what}, still after "
                f"{self.cfg.max_rollbacks} rollbacks with lower learning rates; try a lower "
                f"--iterations, another --preset, or check the scene's poses"
            )
        target = self._last_good or self.state_dict()
        rollbacks, scale = self.rollbacks, self.lr_scale * self.cfg.rollback_lr_factor
        self._committing = True  # a failure inside the reload leaves no state worth saving
        self.load_state(target)
        self.rollbacks, self.lr_scale = rollbacks, scale
        # a different camera order from here on, or the same view would diverge the same way
        self.rng = np.random.default_rng(self.cfg.seed + 1000 * rollbacks)
        self.cam_stack = []
        msg = (
            f"step {step}: loss {what}; rolled back to step {self.step} with learning "
            f"rates x{self.lr_scale:g}"
        )
        self.events.append(msg)
        log.warning(msg)
        try:
            from tqdm import tqdm

            tqdm.write(f"triags train: {msg}", file=sys.stderr)
        except ImportError:  # pragma: no cover
            pass

    # -- state -------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            # deep copies: optimiser state dicts alias the live moments, updated in place
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "appearance": None
            if self.appearance is None
            else copy.deepcopy(self.appearance.state_dict()),
            "exposure": None
            if self.exposure is None
            else copy.deepcopy(self.exposure.state_dict()),
            "app_optimizer": None
            if self.app_optimizer is None
            else copy.deepcopy(self.app_optimizer.state_dict()),
            "densifier": self.densifier.state_dict(),
            "cam_stack": list(self.cam_stack),
            "rng": self._rng_state(),
            "n_views": len(self.cameras),
            "lr_scale": self.lr_scale,
            "rollbacks": self.rollbacks,
            "loss_ema": self.loss_ema,
            "psnr_ema": self.psnr_ema,
            "log_rows": [dict(r) for r in self.log_rows],
            "events": list(self.events),
            "elapsed": self.elapsed,
            "config": self.cfg.to_dict(),
            # the multi-view terms' depth cache and pixel sampler (pgsr/triags resume bit-for-bit)
            "multiview": None if self._mv_state is None else self._mv_state.state_dict(),
            "poses": None
            if self.poses is None
            else {
                "delta": self.poses.delta.detach().clone(),
                "log_focal": None
                if self.poses.log_focal is None
                else self.poses.log_focal.detach().clone(),
                "optimizer": copy.deepcopy(self.pose_optimizer.state_dict()),
                "relocalized": copy.deepcopy(self.relocalized),
            },
        }

    def load_state(self, s: dict) -> None:
        self.step = int(s["step"])
        self.model = GaussianModel.from_state_dict(s["model"], self.device)
        self.optimizer = self._make_optimizer()
        self.optimizer.load_state_dict(s["optimizer"])
        if self.appearance is not None and s.get("appearance"):
            self.appearance.load_state_dict(s["appearance"])
        if self.exposure is not None and s.get("exposure"):
            self.exposure.load_state_dict(s["exposure"])
        if self.app_optimizer is not None and s.get("app_optimizer"):
            self.app_optimizer.load_state_dict(s["app_optimizer"])
        self.densifier.load_state_dict(s["densifier"], self.device)
        self.cam_stack = list(s["cam_stack"])
        self._set_rng_state(s["rng"])
        self.lr_scale = float(s["lr_scale"])
        self.rollbacks = int(s["rollbacks"])
        self.loss_ema, self.psnr_ema = s["loss_ema"], s["psnr_ema"]
        self.log_rows = [dict(r) for r in s["log_rows"]]
        self.events = list(s.get("events", []))
        self.elapsed = float(s.get("elapsed", 0.0))
        if self.poses is not None and s.get("poses"):
            with torch.no_grad():
                self.poses.delta.copy_(s["poses"]["delta"])
                if self.poses.log_focal is not None and s["poses"].get("log_focal") is not None:
                    self.poses.log_focal.copy_(s["poses"]["log_focal"])
            self.pose_optimizer.load_state_dict(s["poses"]["optimizer"])
            self.relocalized = copy.deepcopy(s["poses"].get("relocalized", []))
        self._mv_state = None  # rebuilt on first use, then filled from the checkpoint if it has one
        if s.get("multiview") is not None:
            self.mv_state.load_state_dict(s["multiview"], self.device)

    def checkpoint(self) -> Path | None:
        state = self.state_dict()
        self._last_good = state
        if self.out_dir is None:
            return None
        self.write_log()
        return save_checkpoint(self.ckpt_dir, self.step, state, keep=self.cfg.keep_checkpoints)

    def write_log(self) -> Path | None:
        if self.out_dir is None:
            return None
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=LOG_FIELDS)
        w.writeheader()
        w.writerows(self.log_rows)
        return write_text(self.out_dir / "log.csv", buf.getvalue(), "training log")

    def timing_split(self) -> dict[str, float]:
        """Mean seconds per step in each phase."""
        n = max(self.timed_steps, 1)
        return {k: v / n for k, v in self.timing.items()}


class _PosedViews:
    """The training cameras as the multi-view terms see them this step: corrected where the
    poses move, built on access (a step reads the reference, the rendered neighbour and TGGC's
    cached ones)."""

    def __init__(self, trainer: Trainer, step: int):
        self.trainer, self.step, self._done = trainer, step, {}

    def __getitem__(self, k: int):
        if k not in self._done:
            self._done[k] = self.trainer._posed(self.trainer.cameras[k], self.step)
        return self._done[k]

    def with_pose(self, k: int, viewmat: torch.Tensor):
        """Camera ``k`` under ``viewmat`` with this step's intrinsics; its corrected pose is not
        built unless the focal length is refined (the intrinsics come with it then)."""
        tr = self.trainer
        if tr.poses is not None and tr.poses.log_focal is not None and self.step > tr._pose_from:
            cam = self[k]
        else:
            cam = tr.cameras[k]
        return replace(cam, viewmat=viewmat.to(cam.viewmat.device, cam.viewmat.dtype))

    def __len__(self) -> int:
        return len(self.trainer.cameras)
