"""Adaptive density control (the GOF/RaDe-GS variant of 3DGS) as a strategy object.

The trainer calls three methods and nothing else::

    strategy.update_stats(model, render, width, height)   # after backward, every step
    strategy.step_post_backward(step, model, optimizer, cameras)  # densify/prune/reset/3D filter

``optimizer`` must hold one param group per model parameter, named like it (``group["name"]``):
the helpers here keep Adam's moments aligned with the rows of each parameter as N changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..cameras import qvec_to_rotmat
from .gaussians import GaussianModel, inverse_sigmoid

__all__ = ["DensifyConfig", "DensifyStrategy", "extend_params", "keep_params"]


@dataclass
class DensifyConfig:
    """Concrete step numbers and thresholds (the trainer fills it from the rescaled schedule)."""

    densify_from_iter: int = 500
    densify_until_iter: int = 15000
    densification_interval: int = 100
    opacity_reset_interval: int = 3000
    filter_3d_interval: int = 100
    iterations: int = 30000
    grad_threshold: float = 2e-4  # NDC units
    percent_dense: float = 0.001
    prune_opacity: float = 0.05
    max_screen: float = 20.0  # pixels
    max_world_frac: float = 0.1  # of the scene extent
    white_background: bool = False
    filter_3d: bool = True
    max_gaussians: int | None = None


# -- optimiser surgery ------------------------------------------------------------------------
def _groups(optimizer: torch.optim.Optimizer) -> dict[str, dict]:
    return {g["name"]: g for g in optimizer.param_groups if "name" in g}


def _swap(optimizer, group, old: nn.Parameter, new: nn.Parameter, fix_state) -> None:
    state = optimizer.state.pop(old, None)
    if state:
        for k in ("exp_avg", "exp_avg_sq"):
            if k in state:
                state[k] = fix_state(state[k])
        optimizer.state[new] = state
    group["params"][0] = new


def extend_params(model: GaussianModel, optimizer, new: dict[str, torch.Tensor]) -> None:
    """Append rows ``new[name]`` to every parameter; their Adam moments start at zero."""
    groups = _groups(optimizer)
    for name, old in list(model.params.items()):
        add = new[name].detach().to(old.dtype)
        p = nn.Parameter(torch.cat([old.detach(), add], dim=0))
        if name in groups:
            _swap(
                optimizer,
                groups[name],
                old,
                p,
                lambda s, a=add: torch.cat([s, torch.zeros_like(a)], dim=0),
            )
        model.params[name] = p


def keep_params(model: GaussianModel, optimizer, keep: torch.Tensor) -> None:
    """Keep only the rows where ``keep`` (N,) bool is true, Adam moments included."""
    groups = _groups(optimizer)
    for name, old in list(model.params.items()):
        p = nn.Parameter(old.detach()[keep].contiguous())
        if name in groups:
            _swap(optimizer, groups[name], old, p, lambda s: s[keep].contiguous())
        model.params[name] = p


def reset_param_state(optimizer, name: str) -> None:
    """Zero Adam's moments of one parameter (opacity reset)."""
    g = _groups(optimizer)[name]
    st = optimizer.state.get(g["params"][0])
    if st:
        for k in ("exp_avg", "exp_avg_sq"):
            if k in st:
                st[k].zero_()


# -- the strategy -----------------------------------------------------------------------------
class DensifyStrategy:
    """Clone/split by the absolute-gradient rule, prune, reset opacity, refresh the 3D filter.

    Args:
        cfg: thresholds and the run's (rescaled) step numbers.
        extent: the scene's ``cameras_extent`` (1.1x the largest camera distance from their mean), the unit of the world-size rules.
        generator: torch RNG for the sampled clone/split positions (reproducible runs).
    """

    def __init__(self, cfg: DensifyConfig, extent: float, generator: torch.Generator | None = None):
        self.cfg = cfg
        self.extent = float(extent)
        self.gen = generator
        self.accum = self.accum_abs = self.denom = self.max_radii = None
        self.history: list[dict] = []  # one row per densification event (for the report)

    # stats --------------------------------------------------------------------------------
    def reset_stats(self, n: int, device) -> None:
        self.accum = torch.zeros(n, device=device)
        self.accum_abs = torch.zeros(n, device=device)
        self.denom = torch.zeros(n, device=device)
        self.max_radii = torch.zeros(n, device=device)

    @torch.no_grad()
    def update_stats(self, model: GaussianModel, render, width: int, height: int) -> None:
        """Accumulate this view's screen-space gradients (call after ``backward``)."""
        if self.accum is None or self.accum.shape[0] != model.num:
            self.reset_stats(model.num, model.device)
        tap = render.grad_tap
        if tap is None or tap.grad is None:
            return
        g = tap.grad
        radii = render.radii.reshape(-1)
        vis = radii > 0
        # culled Gaussians have zero gradients and radius 0, so masked elementwise updates
        # (no boolean indexing: that is several gathers/scatters per step) give the same sums
        # pixels -> NDC, as RaDe-GS/gsplat compare against the 2e-4 threshold in NDC units
        self.accum.add_(torch.hypot(g[:, 0] * (width * 0.5), g[:, 1] * (height * 0.5)))
        # the abs threshold is a quantile, so only the ranking of this column matters
        self.accum_abs.add_(g[:, 2].abs())
        self.denom.add_(vis.to(self.denom.dtype))
        torch.maximum(self.max_radii, radii.to(self.max_radii.dtype), out=self.max_radii)

    # schedule -----------------------------------------------------------------------------
    def step_post_backward(
        self, step: int, model: GaussianModel, optimizer, cameras
    ) -> dict | None:
        """Run whatever the schedule asks at this (1-based) step; returns the event, if any."""
        c = self.cfg
        event = None
        if step < c.densify_until_iter:
            if step > c.densify_from_iter and step % c.densification_interval == 0:
                big_screen = c.max_screen if step > c.opacity_reset_interval else None
                event = self.densify_and_prune(model, optimizer, big_screen)
                event["step"] = step
                self.history.append(event)
                self._refresh_filter(model, cameras)
            if step % c.opacity_reset_interval == 0 or (
                c.white_background and step == c.densify_from_iter
            ):
                self.reset_opacity(model, optimizer)
        elif step % c.filter_3d_interval == 0 and step < c.iterations - c.filter_3d_interval:
            self._refresh_filter(model, cameras)
        return event

    def _refresh_filter(self, model, cameras) -> None:
        if self.cfg.filter_3d:
            model.compute_filter_3d(cameras)

    # operations ---------------------------------------------------------------------------
    @torch.no_grad()
    def densify_and_prune(self, model: GaussianModel, optimizer, max_screen: float | None) -> dict:
        c = self.cfg
        n0 = model.num
        if self.accum is None or self.accum.shape[0] != n0:
            self.reset_stats(n0, model.device)
        d = self.denom.clamp_min(1)
        g = torch.where(self.denom > 0, self.accum / d, torch.zeros_like(d))
        ga = torch.where(self.denom > 0, self.accum_abs / d, torch.zeros_like(d))
        sel = g >= c.grad_threshold
        ratio = sel.float().mean().item()
        if ratio > 0:
            q = torch.quantile(ga, 1.0 - ratio)
            sel |= (ga >= q) & (ga > 0)
        sel = self._cap(sel, g, ga, n0)

        max_s = model.scales.max(dim=1).values
        small = max_s <= c.percent_dense * self.extent
        clone = sel & small
        split = sel & ~small
        n_clone, n_split = int(clone.sum()), int(split.sum())

        # split candidates are decided from the pre-clone stats (clones are appended after)
        if n_clone:
            extend_params(model, optimizer, self._sampled(model, clone, 1, shrink=1.0))
        if n_split:
            split_full = torch.cat(
                [split, torch.zeros(n_clone, dtype=torch.bool, device=split.device)]
            )
            extend_params(model, optimizer, self._sampled(model, split_full, 2, shrink=1.6))
            keep = torch.cat(
                [~split_full, torch.ones(2 * n_split, dtype=torch.bool, device=split.device)]
            )
            keep_params(model, optimizer, keep)

        # prune (raw opacity, without the 3D filter)
        prune = model.opacities < c.prune_opacity
        if max_screen is not None:
            # rows are now [survivors of the first n0 | clones | split children]; new rows have
            # no screen-size history yet
            radii = torch.cat(
                [self.max_radii[~split], self.max_radii.new_zeros(n_clone + 2 * n_split)]
            )
            prune |= radii > max_screen
            prune |= model.scales.max(dim=1).values > c.max_world_frac * self.extent
        n_prune = int(prune.sum())
        if n_prune:
            if n_prune == model.num:  # never delete the whole model: keep the most opaque
                prune[torch.argmax(model.opacities)] = False
                n_prune -= 1
            keep_params(model, optimizer, ~prune)
        model.filter_3d = torch.zeros(model.num, device=model.device)
        self.reset_stats(model.num, model.device)
        return {
            "before": n0,
            "cloned": n_clone,
            "split": n_split,
            "pruned": n_prune,
            "after": model.num,
        }

    def _cap(self, sel, g, ga, n0):
        """Keep at most ``max_gaussians - N`` selections (each adds one net Gaussian)."""
        cap = self.cfg.max_gaussians
        if cap is None:
            return sel
        budget = max(0, cap - n0)
        k = int(sel.sum())
        if k <= budget:
            return sel
        # rank the selection by its larger normalised gradient
        score = torch.maximum(g / g.max().clamp_min(1e-20), ga / ga.max().clamp_min(1e-20))
        score = torch.where(sel, score, torch.full_like(score, -1.0))
        out = torch.zeros_like(sel)
        if budget:
            out[torch.topk(score, budget).indices] = True
        return out

    def _sampled(self, model, mask, copies: int, shrink: float) -> dict[str, torch.Tensor]:
        """``copies`` new Gaussians per selected one at mu + R N(0, s), scales s / shrink."""
        p = {k: v.detach()[mask] for k, v in model.params.items()}
        s = torch.exp(p["log_scales"]).repeat(copies, 1)
        noise = (
            torch.randn(s.shape, generator=self.gen, device=s.device)
            if self.gen is not None
            else torch.randn_like(s)
        )
        R = qvec_to_rotmat(p["quats"].double()).float().repeat(copies, 1, 1)
        out = {k: v.repeat((copies,) + (1,) * (v.dim() - 1)) for k, v in p.items()}
        out["means"] = out["means"] + (R @ (noise * s)[..., None])[..., 0]
        if shrink != 1.0:
            out["log_scales"] = torch.log(s / shrink)
        return out

    @torch.no_grad()
    def reset_opacity(self, model: GaussianModel, optimizer) -> None:
        """Filtered opacity := min(filtered opacity, 0.01), written back as raw logits."""
        coef = model.filter_coefficient().clamp_min(1e-8)
        target = torch.minimum(model.filtered_opacities(), torch.full_like(coef, 0.01))
        raw = (target / coef).clamp(1e-6, 1 - 1e-6)
        model.params["opacity_logits"].data.copy_(inverse_sigmoid(raw))
        reset_param_state(optimizer, "opacity_logits")

    # checkpoint ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        t = lambda x: None if x is None else x.clone()  # noqa: E731
        return {
            "accum": t(self.accum),
            "accum_abs": t(self.accum_abs),
            "denom": t(self.denom),
            "max_radii": t(self.max_radii),
            "history": list(self.history),
        }

    def load_state_dict(self, s: dict, device=None) -> None:
        """``device``: where the statistics go (checkpoints load on the CPU)."""

        def to(t):
            return t if t is None or device is None else t.to(device)

        self.accum, self.accum_abs = to(s["accum"]), to(s["accum_abs"])
        self.denom, self.max_radii = to(s["denom"]), to(s["max_radii"])
        self.history = list(s.get("history", []))
