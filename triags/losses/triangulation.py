"""TriaGS triangulation-guided geometric consistency (TGGC), built so that it carries signal.

The paper (section 4.2-4.3) triangulates observations that are projections of the rendered point
``X_r`` itself, so ``A [X_r; 1] = 0`` and the consensus equals ``X_r`` identically (docs/method.md).
Three modes:

* ``consensus`` (default): each neighbour ``j`` contributes an observation that comes from *its own*
  rendered depth. ``p'_j = pi_j(X_r)``; the neighbour's surface point ``X_j`` is its depth at ``p'_j``
  back-projected; the observation is ``pi_j`` of the point of the reference ray nearest to ``X_j``
  (it lies on the epipolar line of the reference pixel). With the reference observation ``p`` the
  ``2(k+1) x 4`` DLT system is solved per pixel, optionally re-solved with robust per-view weights
  (IRLS), and ``rho(||X_r - X*||^2)`` is penalised. When every depth map is right ``X* = X_r``; when the
  reference depth is off by ``delta`` along its ray, ``X*`` sits where the neighbours put the surface
  and the residual is ``~delta``.
* ``literal``: the paper's formulation, correctly signed. Its residual is round-off (kept to document
  the degeneracy; the tests assert it).
* ``released``: ABLATION ONLY, the released code's arithmetic: world-frame DLT, float32 SVD,
  ``h[:3] / |h4|`` (drops the sign, so ``X* = -X_r`` for the pixels where the SVD returns ``h4 < 0``),
  per-coordinate Geman-McClure with a fixed sigma and the ``1/D`` weights.

Numerics (consensus): the system is solved in a per-point frame centred on the detached ``X_r`` and
scaled by its depth (Hartley-style conditioning), where the solution is ``(~0, 1)`` and ``h4`` is far
from zero; the normal equations are solved in float64 (see the tests for
the comparison against a float64 SVD reference and bench/ for timings). The default solver
fixes ``h4 = 1`` in that frame and solves the 3x3 normal equations in closed form (``eigh`` and
``svd`` are kept and tested: batched LAPACK on 4x4 systems is 40-75 ms per 4096 points on CPU).

The returned loss already carries ``cfg.weight``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from triags.cameras import backproject_depth, camera_tensors, project
from triags.errors import ConfigError
from triags.losses.multiview import _from_dict, _hw
from triags.native._checks import kernel_input

__all__ = [
    "TGGCConfig",
    "DepthCache",
    "tggc_loss",
    "tggc_sigma",
    "tggc_active",
    "solve_dlt",
    "dlt_rows",
    "residual_image",
]

_MODES = ("consensus", "literal", "released")


@dataclass
class TGGCConfig:
    """The triangulation consensus term (``tggc`` in a run's config). Distances are relative to
    the scene extent unless named ``_px``."""

    enabled: bool = False
    """Run the term (the ``triags`` preset switches it on)."""
    mode: str = "consensus"
    """``consensus`` (ours), ``literal`` (the paper's, degenerate) or ``released`` (the released
    code's arithmetic); the last two are ablations."""
    weight: float = 0.1
    """Weight of the term."""
    k: int = 12
    """Neighbours in the consensus: the rendered one and ``k - 1`` from the depth cache."""
    n_pixels: int = 4096
    """Reference pixels sampled per step."""
    cpu_n_pixels: int = 1024
    """Reference pixels sampled per step when training on the CPU."""
    sigma_start_rel: float = 0.03
    """Geman-McClure scale at the start of the TGGC phase."""
    sigma_end_rel: float = 0.003
    """Geman-McClure scale at the end of the run (exponential decay from the start)."""
    robust: str = "gm"
    """``gm`` (Geman-McClure) or ``l2`` (ablation: ``r^2 / sigma^2``, no saturation)."""
    detach_consensus: bool = False
    """True: the consensus is a fixed target; False: the gradient also moves it."""
    irls_iters: int = 2
    """Re-solves of the consensus with robust per-view weights."""
    irls_scale_sigma: float = 0.5
    """Cauchy scale of a view's 3D disagreement in the re-solves, in units of sigma."""
    occlusion_px: float = 4.0
    """Forward-backward disagreement (px) above which a neighbour counts as occluded."""
    edge_rel: float = 0.1
    """Neighbour depth samples whose bilinear taps differ by more than this are dropped."""
    min_views: int = 1
    """Valid neighbours a pixel needs to count."""
    spread_max_rel: float = 0.0
    """Depth reliability gate (0: off). A view's pixel whose median and expected depths differ
    by more than this fraction of the median takes no part in the consensus, neither as a
    reference pixel nor as a neighbour's observation: its ray crosses more than one layer
    (typically a thin semi-transparent population in front of the surface), and a consensus
    built from such depths spreads that layer's bias into the views that were right
    (docs/method.md, "Where the consensus is trusted")."""
    spread_behind_only: bool = False
    """With ``spread_max_rel``: distrust only the pixels whose median lies behind their expected
    depth (mass in front of the median's surface); a median in front of the mass is kept."""
    solver: str = "normal"
    """``normal`` (h4 = 1, closed-form 3x3), ``eigh`` (4x4 normal matrix) or ``svd`` (full A)."""
    solve_dtype: str = "float64"
    """Precision of the PyTorch solve (the fused CPU solve is float32 in a conditioned frame)."""
    max_residual_rel: float = 0.5
    """A consensus farther than this from the rendered point is discarded as broken."""
    start_frac: float | None = None
    """TGGC starts after this fraction of the run; None: with PGSR's terms, at the trainer's
    regularisation start (the paper: 15k of 30k steps)."""
    released_sigma: float = 0.1
    """Fixed Geman-McClure scale in world units (``released`` mode only)."""
    pose_gradient: bool = True
    """False: the term's gradient is cut from the camera pose increments (``pose_opt``); the
    Gaussians still get it. The ablation of the triangulation residual as a pose signal."""
    stale_cache: str = "reproject"
    """What a cached neighbour depth is paired with once that neighbour's pose has moved
    (``pose_opt``): ``reproject`` the pose it was rendered with (the depth stays a consistent
    observation of the surface), ``rerender`` it with the current pose when it moved by more than
    ``stale_tol``, or ``keep`` (the current pose; the old behaviour)."""
    stale_tol: float = 1e-3
    """Pose change that makes a cached depth stale under ``rerender``: rotation angle (radians)
    plus camera-centre shift in scene extents."""
    dump_dir: str | None = None
    """Write residual maps (PNG + npy) here, for diagnosis."""
    dump_every: int = 100
    """Steps between residual dumps."""

    @classmethod
    def from_dict(cls, d: dict | None) -> "TGGCConfig":
        """From the trainer config's ``tggc`` dict; unknown keys are a ConfigError."""
        return _from_dict(cls, d or {}, "tggc").validate()

    def validate(self) -> "TGGCConfig":
        if self.mode not in _MODES:
            raise ConfigError(f"tggc.mode must be one of {_MODES}, got {self.mode!r}")
        if self.robust not in ("gm", "l2"):
            raise ConfigError(f"tggc.robust must be 'gm' or 'l2', got {self.robust!r}")
        if self.solver not in ("normal", "eigh", "svd"):
            raise ConfigError(f"tggc.solver must be normal, eigh or svd, got {self.solver!r}")
        if self.solve_dtype not in ("float32", "float64"):
            raise ConfigError(
                f"tggc.solve_dtype must be float32 or float64, got {self.solve_dtype!r}"
            )
        if self.stale_cache not in ("reproject", "rerender", "keep"):
            raise ConfigError(
                f"tggc.stale_cache must be reproject, rerender or keep, got {self.stale_cache!r}"
            )
        tau = self.spread_max_rel
        if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not 0 <= tau < math.inf:
            raise ConfigError(
                f"tggc.spread_max_rel must be a number >= 0 (0: off), got {self.spread_max_rel!r}"
            )
        if self.k < 1 or self.n_pixels < 1:
            raise ConfigError(
                f"tggc.k and tggc.n_pixels must be >= 1, got {self.k}, {self.n_pixels}"
            )
        if not (0 < self.sigma_end_rel <= self.sigma_start_rel):
            raise ConfigError(
                f"tggc sigma must satisfy 0 < end <= start, got {self.sigma_start_rel}, {self.sigma_end_rel}"
            )
        return self


def _start(cfg: TGGCConfig, total_steps: int, start_step: int | None) -> float:
    if cfg.start_frac is not None:
        return cfg.start_frac * total_steps
    return 0.5 * total_steps if start_step is None else start_step


def tggc_active(
    cfg: TGGCConfig, step: int, total_steps: int, start_step: int | None = None
) -> bool:
    """Whether TGGC runs at ``step`` (1-based): strictly after the warm-up.

    The warm-up ends at ``cfg.start_frac * total_steps`` when set, else at ``start_step`` (the
    trainer's rescaled regularization start), else at half the run.
    """
    return step > _start(cfg, total_steps, start_step)


def tggc_sigma(
    cfg: TGGCConfig, step: int, total_steps: int, extent: float, start_step: int | None = None
) -> float:
    """Geman-McClure sigma in world units: exponential decay from start to end over the TGGC phase."""
    t0 = _start(cfg, total_steps, start_step)
    f = min(max((step - t0) / max(total_steps - t0, 1.0), 0.0), 1.0)
    rel = math.exp((1 - f) * math.log(cfg.sigma_start_rel) + f * math.log(cfg.sigma_end_rel))
    return rel * extent


class DepthCache:
    """Each view's last rendered median depth, detached, for the neighbours not rendered this step.

    Memory: one float32 (H, W) map per view that has been rendered, ``n_views * H * W * 4`` bytes
    (49 DTU views at 800x600: 94 MB). Staleness: a view's map is as old as the last step it was
    rendered (as reference or as the rendered neighbour); with one random view per step and one
    neighbour it is refreshed about every ``n_views / 2`` steps. ``age`` reports it.
    """

    def __init__(self):
        self._depth: dict[int, torch.Tensor] = {}
        self._step: dict[int, int] = {}
        self._viewmat: dict[int, torch.Tensor] = {}  # the pose each map was rendered with

    def update(self, uid: int, depth: torch.Tensor, step: int, viewmat=None) -> None:
        self._depth[int(uid)] = _hw(depth).detach().to(torch.float32)
        self._step[int(uid)] = int(step)
        if viewmat is not None:
            # its own precision: with fixed poses the pair is exactly the camera's
            self._viewmat[int(uid)] = viewmat.detach().clone()
        else:
            self._viewmat.pop(int(uid), None)

    def get(self, uid: int) -> torch.Tensor | None:
        return self._depth.get(int(uid))

    def viewmat(self, uid: int) -> torch.Tensor | None:
        """The world-to-camera pose the cached map of ``uid`` was rendered with (None: unknown)."""
        return self._viewmat.get(int(uid))

    def stale(self, uid: int, viewmat: torch.Tensor, extent: float, tol: float) -> bool:
        """Whether ``uid``'s cached map was rendered with a pose more than ``tol`` away from
        ``viewmat`` (rotation angle in radians plus centre shift in units of ``extent``)."""
        old = self._viewmat.get(int(uid))
        if old is None:
            return False
        return pose_shift(old, viewmat.detach().to(old.device), extent) > tol

    def age(self, uid: int, step: int) -> int | None:
        s = self._step.get(int(uid))
        return None if s is None else int(step) - s

    def __contains__(self, uid) -> bool:
        return int(uid) in self._depth

    def __len__(self) -> int:
        return len(self._depth)

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self._depth.values())

    def state_dict(self) -> dict:
        # the maps are replaced on update, never written in place: no copy needed
        return {
            "depth": dict(self._depth),
            "step": dict(self._step),
            "viewmat": dict(self._viewmat),
        }

    def load_state_dict(self, s: dict, device=None) -> None:
        self._depth = {
            int(k): v.to(device) if device is not None else v for k, v in s["depth"].items()
        }
        self._step = {int(k): int(v) for k, v in s["step"].items()}
        self._viewmat = {
            int(k): v.to(device) if device is not None else v
            for k, v in (s.get("viewmat") or {}).items()
        }

    def gather(self, uids, live: dict | None = None):
        """Depths for ``uids``: the live (differentiable) map where given, else the cached one.

        Returns ``(kept_uids, depths)`` leaving out views with neither.
        """
        live = live or {}
        kept, depths = [], []
        for u in uids:
            d = live.get(u)
            if d is None:
                d = self.get(u)
            if d is not None:
                kept.append(u)
                depths.append(d)
        return kept, depths


def pose_shift(a: torch.Tensor, b: torch.Tensor, extent: float) -> float:
    """Distance between two world-to-camera poses: the rotation angle between them (radians)
    plus the distance of their camera centres in units of ``extent``."""
    a, b = a.double(), b.double()
    Ra, Rb = a[:3, :3], b[:3, :3]
    cos = ((Ra.T @ Rb).trace() - 1) / 2
    ang = float(torch.arccos(cos.clamp(-1.0, 1.0)))
    ca, cb = -Ra.T @ a[:3, 3], -Rb.T @ b[:3, 3]
    return ang + float((ca - cb).norm()) / max(float(extent), 1e-12)


# -- DLT -------------------------------------------------------------------------------------
def dlt_rows(P: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """DLT rows of observations ``uv (..., 2)`` under ``P (..., 3, 4)``: ``(..., 2, 4)``.

    ``(u P3 - P1, v P3 - P2)``, the 2x4 block of each view divided by its Frobenius norm (so every
    view weighs the same whatever its distance and focal length).
    """
    r1 = uv[..., 0:1] * P[..., 2, :] - P[..., 0, :]
    r2 = uv[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    A = torch.stack([r1, r2], dim=-2)
    return A / A.flatten(-2).norm(dim=-1).clamp_min(1e-30)[..., None, None]


def solve_dlt(
    A: torch.Tensor,
    view_weights: torch.Tensor | None = None,
    solver: str = "eigh",
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Unit null vectors ``(P, 4)`` of ``A (P, V, 2, 4)`` in the least-squares sense.

    ``view_weights (P, V)`` scale each view's squared residual. ``eigh`` takes the eigenvector of the
    smallest eigenvalue of ``A^T W A`` (4x4); ``svd`` the last right singular vector of
    ``sqrt(W) A``; ``normal`` fixes ``h4 = 1`` and solves the 3x3 normal equations in closed form
    (the inhomogeneous DLT: equal to the others to first order in a frame where the solution is
    near ``(0, 0, 0, 1)``, the conditioned frame of the consensus mode). Sign is arbitrary:
    dehomogenise by dividing by the signed ``h4``.
    """
    Pn, V = A.shape[:2]
    Ad = A.to(dtype)
    if view_weights is not None:
        Ad = Ad * view_weights.to(dtype).clamp_min(0).sqrt()[..., None, None]
    Ad = Ad.reshape(Pn, 2 * V, 4)
    if solver == "normal":
        # Inhomogeneous DLT: fix h4 = 1 and solve the 3x3 normal equations in closed form
        # (Cramer's rule, fully vectorised). Only meaningful in a conditioned frame where the
        # solution is near (0, 0, 0, 1); batched LAPACK eigh/svd loop over tiny matrices and cost
        # ~40-75 ms per 4096 systems on CPU, this costs ~1 ms.
        M = Ad.transpose(1, 2) @ Ad
        x, ok = _solve3(M[:, :3, :3], M[:, :3, 3])
        h = torch.cat([-x, ok[:, None].to(x.dtype)], -1)  # h4 = 0 marks a singular system
        h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    elif solver == "eigh":
        M = Ad.transpose(1, 2) @ Ad
        _, vecs = torch.linalg.eigh(M)
        h = vecs[..., 0]
    else:
        _, _, Vh = torch.linalg.svd(Ad, full_matrices=False)
        h = Vh[..., -1, :]
    return h.to(A.dtype)


def _solve3(M: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched ``M^-1 b`` for (P, 3, 3) symmetric M, by cofactors. Returns ``(x, ok)``; x = 0 where
    M is singular."""
    r0, r1, r2 = M[:, 0], M[:, 1], M[:, 2]
    c0 = torch.linalg.cross(r1, r2, dim=-1)
    c1 = torch.linalg.cross(r2, r0, dim=-1)
    c2 = torch.linalg.cross(r0, r1, dim=-1)
    det = (r0 * c0).sum(-1, keepdim=True)
    # singular systems (a pixel left with only its own ray) get a safe denominator, so that no
    # inf/nan reaches the backward pass through the rows that are masked out later
    scale = (M.diagonal(dim1=-2, dim2=-1).abs().sum(-1, keepdim=True) / 3) ** 3
    ok = det.abs() > 1e-10 * scale
    det = torch.where(ok, det, torch.ones_like(det))
    # inverse = [c0 c1 c2] / det (columns); M^-1 b = (c0 b0 + c1 b1 + c2 b2) / det
    x = (c0 * b[:, :1] + c1 * b[:, 1:2] + c2 * b[:, 2:3]) / det
    return torch.where(ok, x, torch.zeros_like(x)), ok[:, 0]


class _ConsensusSolve(torch.autograd.Function):
    """``x (P, 3)`` and ``ok (P,)`` of the conditioned normal-equation DLT in C++
    (``native/csrc/losses/consensus.cpp``), differentiable in the observations ``O`` only (the
    cameras, ``X0``, ``s`` and the weights are constants of the solve). Equal to
    ``_solve3`` on ``dlt_rows(_conditioned_P(P, X0, s), O)`` with ``solve_dlt``'s weights."""

    @staticmethod
    def forward(ctx, O, P, w, X0, s):
        from ..native import cpu as kernels

        O, P, w, X0, s = (t.detach().to(torch.float32).contiguous() for t in (O, P, w, X0, s))
        x, ok = kernels.consensus_solve(O, P, w, X0, s)
        ctx.save_for_backward(O, P, w, X0, s)
        ctx.mark_non_differentiable(ok)
        return x, ok.bool()

    @staticmethod
    def backward(ctx, g_x, _g_ok):
        from ..native import cpu as kernels

        O, P, w, X0, s = ctx.saved_tensors
        return (
            kernels.consensus_solve_backward(O, P, w, X0, s, g_x.to(torch.float32)),
            None,
            None,
            None,
            None,
        )


class _ConsensusIRLS(torch.autograd.Function):
    """The IRLS loop of :func:`consensus_point_irls` in C++ (``consensus_irls``): ``x`` and
    ``ok`` of the last solve, differentiable in ``O`` through that solve alone (its weights are
    detached, as the PyTorch loop's)."""

    @staticmethod
    def forward(ctx, O, P, w, X0, s, Y, scale, iters):
        from ..native import cpu as kernels

        O, P, w, X0, s, Y = (t.detach().to(torch.float32).contiguous() for t in (O, P, w, X0, s, Y))
        x, ok, w_last = kernels.consensus_irls(O, P, w, X0, s, Y, scale, iters)
        ctx.save_for_backward(O, P, w_last, X0, s)
        ctx.mark_non_differentiable(ok)
        return x, ok.bool()

    @staticmethod
    def backward(ctx, g_x, _g_ok):
        from ..native import cpu as kernels

        O, P, w, X0, s = ctx.saved_tensors
        g_O = kernels.consensus_solve_backward(O, P, w, X0, s, g_x.to(torch.float32))
        return g_O, None, None, None, None, None, None, None


def _consensus_x(O, x, ok, X0, s):
    # as the homogeneous path: h4 = 1 / |(-x, 1)| must exceed 1e-6
    ok = ok & ((x.detach() * x.detach()).sum(-1) < 1e12)
    return X0 - s[:, None] * torch.where(ok[:, None], x, torch.zeros_like(x)), ok


def consensus_point_irls(O, P, w, X0, s, Y, scale: float, iters: int, fused: bool | None = None):
    """:func:`consensus_point` followed by ``iters`` re-weighted solves: after each, neighbour
    view ``v`` gets ``w / (1 + (|X* - Y_v| / scale)^2)`` (``Y (P, V - 1, 3)`` its point on the
    reference ray, :func:`_irls_weights`). Only the last solve carries gradient. ``fused``
    (default: float32 CPU with the extension) runs the whole loop in C++."""
    if fused is None:
        from .. import native

        fused = O.device.type == "cpu" and O.dtype == torch.float32 and native.available()
    if fused:
        x, ok = _ConsensusIRLS.apply(O, P, w, X0, s, Y, float(scale), int(iters))
        return _consensus_x(O, x.to(O.dtype), ok, X0, s)
    X_star, ok = consensus_point(O, P, w, X0, s, fused=False)
    for _ in range(iters):
        w_it = _irls_weights_scaled(w, X_star.detach(), Y, scale)
        X_star, ok = consensus_point(O, P, w_it, X0, s, fused=False)
    return X_star, ok


def consensus_point(O, P, w, X0, s, fused: bool | None = None):
    """The consensus ``X* (P, 3)`` and ``ok (P,)`` of the conditioned inhomogeneous DLT.

    ``O (P, V, 2)`` observations in the views ``P (V, 3, 4)``, ``w (P, V)`` view weights,
    ``X0 (P, 3)`` / ``s (P,)`` the conditioning (detached). ``fused`` (default: float32 CPU with
    the extension) runs the C++ solve; otherwise ``solve_dlt(solver="normal")`` in float64.
    """
    if fused is None:
        from .. import native

        fused = O.device.type == "cpu" and O.dtype == torch.float32 and native.available()
    if fused:
        x, ok = _ConsensusSolve.apply(O, P, w, X0, s)
        x = x.to(O.dtype)
    else:
        h = solve_dlt(dlt_rows(_conditioned_P(P, X0, s), O), w, "normal", torch.float64)
        ok = h[:, 3].abs() > 0
        x = -h[:, :3] / torch.where(ok, h[:, 3], torch.ones_like(h[:, 3]))[:, None]
    return _consensus_x(O, x, ok, X0, s)


def _conditioned_P(P: torch.Tensor, X0: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """``P_v @ T_p`` with ``T_p = [[s_p I, X0_p], [0, 1]]``: (V, 3, 4), (P, 3), (P,) -> (P, V, 3, 4)."""
    M = P[None, :, :, :3] * s[:, None, None, None]
    c = torch.einsum("vij,pj->pvi", P[:, :, :3], X0) + P[None, :, :, 3]
    return torch.cat([M, c[..., None]], dim=-1)


def _project_many(X: torch.Tensor, Ks: torch.Tensor, Vs: torch.Tensor):
    """Pixels and z of points ``X (P, k, 3)`` in views ``k``: ((P, k, 2), (P, k)); +0.5 centres."""
    Xc = torch.einsum("kij,pkj->pki", Vs[:, :3, :3], X) + Vs[None, :, :3, 3]
    z = Xc[..., 2]
    zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    x, y = Xc[..., 0] / zs, Xc[..., 1] / zs
    u = Ks[None, :, 0, 0] * x + Ks[None, :, 0, 1] * y + Ks[None, :, 0, 2]
    v = Ks[None, :, 1, 1] * y + Ks[None, :, 1, 2]
    return torch.stack([u, v], -1), z


def _backproject_many(depth: torch.Tensor, Ks: torch.Tensor, Vs: torch.Tensor, uv: torch.Tensor):
    """World points from z-depths ``(P, k)`` at pixels ``uv (P, k, 2)`` of views ``k``: (P, k, 3)."""
    fx, fy, cx, cy, sk = (
        Ks[None, :, 0, 0],
        Ks[None, :, 1, 1],
        Ks[None, :, 0, 2],
        Ks[None, :, 1, 2],
        Ks[None, :, 0, 1],
    )
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - sk * y) / fx
    Xc = torch.stack([x, y, torch.ones_like(x)], -1) * depth[..., None]
    return torch.einsum("kji,pkj->pki", Vs[:, :3, :3], Xc - Vs[None, :, :3, 3])


def _stack_maps(maps: list) -> torch.Tensor:
    """(k, H, W) from maps of possibly different sizes, zero-padded (zero = no depth)."""
    H = max(m.shape[0] for m in maps)
    W = max(m.shape[1] for m in maps)
    if all(m.shape == (H, W) for m in maps):
        return torch.stack(maps)
    return torch.stack([F.pad(m, (0, W - m.shape[1], 0, H - m.shape[0])) for m in maps])


def _sample_depth_many(Dn: torch.Tensor, uv: torch.Tensor, rel: float):
    """Depth of k maps ``(k, H, W)`` at ``uv (P, k, 2)``: ((P, k) z, (P, k) bool ok).

    Bilinear in inverse depth (as :func:`triags.losses.multiview.sample_depth`) from the four taps
    gathered directly (no full-map passes: cost scales with the samples, not the images). A
    sample is ok when all four taps are inside the image with positive depth and agree within
    ``1 + rel`` (max / min): at a depth discontinuity the interpolated depth belongs to no
    surface, and the forward-backward gate only catches that when the jump is large in pixels.
    """
    k, H, W = Dn.shape
    fx, fy = uv[..., 0] - 0.5, uv[..., 1] - 0.5
    x0f, y0f = fx.detach().floor(), fy.detach().floor()
    ax, ay = fx - x0f, fy - y0f  # bilinear weights (carry the gradient of uv)
    x0, y0 = x0f.long(), y0f.long()
    inside = (x0 >= 0) & (x0 + 1 < W) & (y0 >= 0) & (y0 + 1 < H)
    x0, y0 = x0.clamp(0, max(W - 2, 0)), y0.clamp(0, max(H - 2, 0))
    base = torch.arange(k, device=Dn.device)[None] * (H * W) + y0 * W + x0  # (P, k)
    offs = torch.tensor([0, 1, W, W + 1], device=Dn.device)
    taps = Dn.reshape(-1)[base[..., None] + offs]  # (P, k, 4): one gather, one scatter back
    td = taps.detach()
    lo, hi = td.min(-1).values, td.max(-1).values
    ok = inside & (lo > 0) & (hi <= (1.0 + rel) * lo)
    inv = 1.0 / torch.where(ok[..., None], taps, torch.ones_like(taps))
    wts = torch.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], -1)
    s_inv = (wts * inv).sum(-1)
    z = torch.where(
        ok, 1.0 / torch.where(ok, s_inv, torch.ones_like(s_inv)), torch.zeros_like(s_inv)
    )
    return z, ok


def consensus_observations(
    X_r, ray, uv, K, Vm, Ks, Vs, maps, rel: float, occ_px: float, fused: bool | None = None
):
    """Each neighbour's observation of the reference pixels' surface points (TGGC consensus).

    For reference points ``X_r (P, 3)`` on the unit rays ``ray (P, 3)`` through the pixels
    ``uv (P, 2)`` of the reference view ``(K, Vm)`` and ``k`` neighbours ``Ks (k, 3, 3)``,
    ``Vs (k, 4, 4)`` with depth maps ``maps`` (k tensors (H_j, W_j); a map that requires grad
    receives it): the neighbour's own surface point ``X_j`` along its ray through ``X_r`` (depth
    bilinear in inverse depth from four taps), ``Y_j`` the point of the reference ray nearest to
    it, and ``o_j = pi_j(Y_j)``. Views are gated out (``ok`` False) off the image, behind a
    camera, across a depth edge (taps differing by more than ``1 + rel``) or occluded (``X_j``
    back in the reference more than ``occ_px`` from the pixel).

    Returns ``o (P, k, 2)`` (differentiable in ``X_r`` and the maps), ``Y (P, k, 3)`` (detached)
    and ``ok (P, k)``; entries of gated-out views are finite and carry no gradient.
    ``fused`` (default: float32 CPU with the extension) runs ``native/csrc/losses/tggc_obs.cpp``;
    otherwise the PyTorch definition below.
    """
    if fused is None:
        from .. import native

        fused = (
            X_r.device.type == "cpu"
            and X_r.dtype == torch.float32
            and native.available()
            and all(m.device.type == "cpu" for m in maps)
        )
    sizes = torch.tensor([[m.shape[1], m.shape[0]] for m in maps], device=X_r.device)
    if fused:
        consts = (ray, uv, K, Vm, Ks, Vs, sizes, float(rel), float(occ_px))
        return _ConsensusObservations.apply(X_r, consts, *maps)
    dt = X_r.dtype
    Dn = _stack_maps([m.to(dt) for m in maps])  # (k, H, W), zero-padded
    C_r = -(Vm[:3, :3].T @ Vm[:3, 3])
    uv_j, z_j = _project_many(X_r[:, None].expand(-1, len(maps), -1), Ks, Vs)  # (P, k, 2), (P, k)
    inside = (uv_j >= 0.5).all(-1) & (uv_j <= sizes.to(dt) - 0.5).all(-1)
    dj, dok = _sample_depth_many(Dn, uv_j, rel)  # no blends across depth edges
    X_j = _backproject_many(dj, Ks, Vs, uv_j)  # each neighbour's own surface point
    t = ((X_j - C_r) * ray[:, None]).sum(-1)
    Y_j = C_r + t[..., None] * ray[:, None]  # nearest points of the reference ray
    o_j, zy = _project_many(Y_j, Ks, Vs)
    back, _ = project(X_j, K, Vm)
    fb = (back - uv[:, None]).norm(dim=-1)
    ok = inside & (z_j > 0) & dok & (t > 0) & (zy > 0) & (fb < occ_px)
    return o_j, Y_j.detach(), ok


class _ConsensusObservations(torch.autograd.Function):
    """:func:`consensus_observations` in C++: differentiable in ``X_r`` and the depth maps."""

    @staticmethod
    def forward(ctx, X_r, consts, *maps):
        from ..native import cpu as kernels

        ray, uv, K, Vm, Ks, Vs, _sizes, rel, occ = consts
        f32 = [t.detach().to(torch.float32) for t in (X_r, ray, uv, K, Vm, Ks, Vs)]
        ms = [m.detach().to(torch.float32) for m in maps]
        a = kernels.observation_inputs(*f32, ms, rel, occ)
        o, Y, ok = kernels.tggc_observations(a)
        ctx.inputs = a
        ctx.mark_non_differentiable(Y, ok)
        return o.to(X_r.dtype), Y.to(X_r.dtype), ok.bool()

    @staticmethod
    def backward(ctx, g_o, _g_Y, _g_ok):
        from ..native import cpu as kernels

        a = ctx.inputs
        g_X, g_taps, base = kernels.tggc_observations_backward(a, g_o.to(torch.float32))
        g_maps = []
        for j, m in enumerate(a.maps):
            if not ctx.needs_input_grad[2 + j]:
                g_maps.append(None)
                continue
            W = m.shape[1]
            idx = base[:, j, None] + torch.tensor([0, 1, W, W + 1])
            g = torch.zeros(m.numel()).index_add_(0, idx.reshape(-1), g_taps[:, j].reshape(-1))
            g_maps.append(g.view_as(m))
        return (g_X, None, *g_maps)


class _TGGCFused(torch.autograd.Function):
    """The mean ``rho`` over the valid pixels of the ``consensus`` loss in one C++ pass
    (``native.cpu.tggc_loss_fused``), differentiable in the reference depth ``D (H, W)``, each
    view's ``[R | t]`` (k + 1 float32 (4, 4), reference first; the intrinsics are constants)
    and the neighbour maps. Only what carries a gradient is an input (``tensors``: the poses
    when one of them does, then the maps that do); the rest rides in ``consts``, as autograd
    tracks every input. The pass writes the gradients as it goes (summed into dense maps, and
    over the pixels for the poses when asked), so the backward only scales them by
    ``1 / n_valid``."""

    @staticmethod
    def forward(ctx, D, consts, *tensors):
        from ..native import cpu as kernels

        pix, Ks, Vs, maps, live, kw, info = consts
        n_cam = len(tensors) - len(live)  # 0, or every view's pose
        need = ctx.needs_input_grad
        ctx.cam_grad = any(need[2 : 2 + n_cam])
        ctx.live = [j for q, j in enumerate(live) if need[2 + n_cam + q]]
        out = kernels.tggc_loss_fused(
            D.detach(),
            pix,
            Ks,
            Vs,  # read by address (a forward records no graph)
            [kernel_input(m) for m in maps],
            cam_grad=ctx.cam_grad,
            grad_depth=need[0],
            grad_maps=ctx.live,
            **kw,
        )
        ctx.out, ctx.n_cam, ctx.all_live = out, n_cam, live
        ctx.map_dtypes = [maps[j].dtype for j in live]
        ctx.cam_dtypes = [v.dtype for v in Vs]
        n = out.n_valid
        info.update(raw=out.rho_sum / n if n else 0.0, n_valid=n, views_mean=out.views_mean)
        raw = torch.tensor(info["raw"], dtype=D.dtype)
        side = (out.valid, out.residual, out.X_star, out.n_views, out.view_valid)
        ctx.mark_non_differentiable(*side)
        return (raw, *side)

    @staticmethod
    def backward(ctx, g_raw, *_g_side):
        out = ctx.out
        n = out.n_valid
        c = float(g_raw) / n if n else 0.0
        g_D = out.g_D * c if out.g_D is not None else None
        g_Vs = [None] * ctx.n_cam
        if ctx.cam_grad:
            g_V = torch.zeros(out.g_V.shape[0], 4, 4, dtype=torch.float64)
            g_V[:, :3] = out.g_V * c
            need = ctx.needs_input_grad[2 : 2 + ctx.n_cam]
            g_Vs = [g.to(dt) if w else None for g, dt, w in zip(g_V, ctx.cam_dtypes, need)]
        g_maps = []
        for j, dt in zip(ctx.all_live, ctx.map_dtypes):
            g = out.g_maps.get(j)
            g_maps.append(None if g is None else (g * c).to(dt))
        return (g_D, None, *g_Vs, *g_maps)


def _fused_loss(cfg, mode, sdt, D, fused, ref_cam, views, maps) -> bool:
    """Whether :func:`tggc_loss` runs as one C++ pass (:class:`_TGGCFused`): ``fused`` not
    False, the consensus with the closed-form solve, float32 on the CPU with the extension,
    and intrinsics without gradient (the pass differentiates the poses, not ``K``)."""
    if fused is False or mode != "consensus" or cfg.solver != "normal" or sdt != torch.float64:
        return False
    from .. import native

    return (
        D.device.type == "cpu"
        and D.dtype == torch.float32
        and native.available()
        and all(m.device.type == "cpu" for m in maps)
        and not ref_cam.K.requires_grad
        and not any(c.K.requires_grad for c, _ in views)
    )


def _sample_pixels(D: torch.Tensor, n: int, generator) -> torch.Tensor:
    rows, cols = torch.nonzero(D > 0, as_tuple=True)
    if rows.numel() > n:
        sel = torch.randperm(rows.numel(), generator=generator)[:n].to(rows.device)
        rows, cols = rows[sel], cols[sel]
    return torch.stack([cols, rows], -1)


def residual_image(info: dict, height: int, width: int) -> torch.Tensor:
    """(H, W) map of ``||X_r - X*||`` at the sampled pixels (NaN elsewhere), for diagnosis."""
    img = torch.full((height, width), float("nan"))
    pix = info["pixels"].cpu()
    res = info["residual"].cpu().float()
    ok = info["valid"].cpu()
    img[pix[ok, 1], pix[ok, 0]] = res[ok]
    return img


# -- the loss ----------------------------------------------------------------------------------
def tggc_loss(
    ref_cam,
    ref_depth: torch.Tensor,
    nb_cams,
    nb_depths,
    *,
    extent: float,
    cfg: TGGCConfig | None = None,
    sigma: float | None = None,
    mode: str | None = None,
    pixels: torch.Tensor | None = None,
    pixel_weights: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    fused: bool | None = None,
):
    """Triangulation consistency of the reference depth against ``k`` neighbour views.

    Args:
        ref_cam, nb_cams: :class:`triags.cameras.Camera` of the reference and the neighbours.
        ref_depth: (H, W[, 1]) rendered (median) z-depth of the reference, differentiable.
        nb_depths: per neighbour, an (H_j, W_j[, 1]) depth map (the rendered one carries gradient,
            cached ones are detached) or None to skip that view. ``literal`` and ``released`` do not
            read them.
        extent: scene scale in world units (sigma and thresholds are relative to it).
        sigma: Geman-McClure scale in world units; default ``cfg.sigma_start_rel * extent``
            (``cfg.released_sigma`` in released mode). Use :func:`tggc_sigma` for the schedule.
        mode: overrides ``cfg.mode``.
        pixels: (P, 2) long ``(col, row)`` reference pixels; default ``cfg.n_pixels`` random ones
            with positive depth.
        pixel_weights: optional (H, W) detached per-pixel weights (released mode uses them like
            the released code's geo weights).
        fused: run the term in C++ (default: float32 CPU with the extension; with the
            consensus and the closed-form solve one pass, differentiable in the poses, else the
            batched kernels, which hold the cameras constant and so give way to the
            definitions when a camera carries a gradient); False runs the PyTorch definitions.
    Returns:
        ``(loss, info)``: ``cfg.weight * mean rho`` over valid pixels (a zero tensor when none) and a
        dict: ``residual`` (P,) ``||X_r - X*||`` (detached), ``valid`` (P,) bool, ``pixels`` (P, 2),
        ``n_views`` (P,) valid neighbours, ``view_valid`` (P, k) bool, ``X_star`` (P, 3),
        ``sigma``, ``raw`` (unweighted loss), ``n_valid``, ``views_mean`` (mean of ``n_views``),
        ``flipped_frac`` (released).
    """
    cfg = (cfg or TGGCConfig()).validate()
    mode = mode or cfg.mode
    if mode not in _MODES:
        raise ConfigError(f"tggc mode must be one of {_MODES}, got {mode!r}")
    if not extent > 0:
        raise ConfigError(f"tggc_loss: scene extent must be positive, got {extent}")
    D = _hw(ref_depth)
    dt, dev = D.dtype, D.device
    K, Vm = camera_tensors(ref_cam, dev, dt)
    pix = _sample_pixels(D, cfg.n_pixels, generator) if pixels is None else pixels.to(dev).long()
    if sigma is None:
        sigma = cfg.released_sigma if mode == "released" else cfg.sigma_start_rel * extent

    views = [
        (c, nd) for c, nd in zip(nb_cams, nb_depths) if (nd is not None or mode != "consensus")
    ]
    sdt = torch.float64 if cfg.solve_dtype == "float64" else torch.float32
    maps = [_hw(nd) for _, nd in views] if mode == "consensus" else []
    if len(views) and len(pix) and _fused_loss(cfg, mode, sdt, D, fused, ref_cam, views, maps):
        cams = [(K, Vm)] + [camera_tensors(c, dev, dt) for c, _ in views]
        return _tggc_fused(cfg, D, pix, cams, maps, sigma, extent)
    zero = D.new_zeros(())
    empty = {
        "residual": torch.zeros(len(pix), dtype=dt),
        "valid": torch.zeros(len(pix), dtype=torch.bool),
        "pixels": pix,
        "n_views": torch.zeros(len(pix), dtype=torch.long),
        "sigma": sigma,
        "raw": 0.0,
        "n_valid": 0,
        "views_mean": 0.0,
        "flipped_frac": 0.0,
    }
    if len(views) == 0 or len(pix) == 0:
        return zero, empty

    # All neighbours at once (one op per stage, not per view: op overhead dominated at k = 12).
    # stacked as they are, converted once (one copy each, not one a view)
    Ks = torch.stack([c.K for c, _ in views]).to(dev, dt)  # (k, 3, 3)
    Vs = torch.stack([c.viewmat for c, _ in views]).to(dev, dt)  # (k, 4, 4)
    P_all = torch.cat([(K @ Vm[:3])[None], Ks @ Vs[:, :3]], 0)  # (k+1, 3, 4)
    if fused is None and any(t.requires_grad for t in (K, Vm, Ks, Vs)):
        # refined cameras outside the one pass: the batched C++ kernels hold the cameras
        # constant, the definitions do not
        fused = False
    sizes = torch.tensor([[c.width, c.height] for c, _ in views], device=dev, dtype=dt)  # (k, 2)
    uv = pix.to(dt) + 0.5
    d = D[pix[:, 1], pix[:, 0]]
    X_r = backproject_depth(d, K, Vm, uv)  # (P, 3)
    C_r = -(Vm[:3, :3].T @ Vm[:3, 3])
    ray = backproject_depth(torch.ones_like(d), K, Vm, uv) - C_r
    ray = ray / ray.norm(dim=-1, keepdim=True)
    if mode == "consensus":
        o_j, Y_j, ok = consensus_observations(
            X_r,
            ray,
            uv,
            K,
            Vm,
            Ks,
            Vs,
            [m.to(dt) for m in maps],
            cfg.edge_rel,
            cfg.occlusion_px,
            fused=fused,
        )
    else:
        uv_j, z_j = _project_many(
            X_r[:, None].expand(-1, len(views), -1), Ks, Vs
        )  # (P, k, 2), (P, k)
        inside = (uv_j >= 0.5).all(-1) & (uv_j <= sizes - 0.5).all(-1)
        ok = inside & (z_j > 0)
        o_j, Y_j = uv_j, X_r[:, None].expand(-1, len(views), -1)
    O = torch.cat([uv[:, None], o_j], 1)  # (P, k+1, 2)
    view_valid = ok  # (P, k)
    Y_all = Y_j.detach()  # (P, k, 3) each neighbour's point on the reference ray
    n_views = view_valid.sum(1)
    if mode != "released":
        # drop pixels without enough views before solving: their systems are singular, and a
        # singular eigh/svd poisons the backward pass even for masked-out rows
        keep = n_views >= cfg.min_views
        empty.update(
            n_views=n_views, view_valid=view_valid, views_mean=float(n_views.float().mean())
        )
        if not keep.any():
            return zero, empty
        uv, d, X_r, O, view_valid, Y_all = (t[keep] for t in (uv, d, X_r, O, view_valid, Y_all))
    O = torch.where(
        torch.cat([torch.ones_like(view_valid[:, :1]), view_valid], 1)[..., None], O, uv[:, None]
    )
    w = torch.cat([torch.ones_like(d[:, None]), view_valid.to(dt)], 1).detach()

    if mode == "released":
        return _released(
            cfg, D, pix, d, X_r, P_all, O, w, n_views, view_valid, sigma, pixel_weights, empty
        )

    if mode == "consensus":
        X0 = X_r.detach()
        s = d.detach().clamp_min(1e-8)
        if cfg.detach_consensus:
            O = O.detach()
        if cfg.solver == "normal" and sdt == torch.float64:
            # the closed-form solve and its re-weighting, fused in C++ on the CPU (same
            # arithmetic, float64 inside)
            X_star, h4_ok = consensus_point_irls(
                O, P_all, w, X0, s, Y_all, cfg.irls_scale_sigma * sigma, cfg.irls_iters, fused
            )
        else:
            Pc = _conditioned_P(P_all, X0, s)
            A = dlt_rows(Pc, O)
            h = solve_dlt(A, w, cfg.solver, sdt)
            for _ in range(cfg.irls_iters):
                Xs = X0 + s[:, None] * h[:, :3] / h[:, 3:].where(
                    h[:, 3:].abs() > 1e-12, torch.full_like(h[:, 3:], 1e-12)
                )
                h = solve_dlt(A, _irls_weights(cfg, w, Xs.detach(), Y_all, sigma), cfg.solver, sdt)
            h4 = h[:, 3]
            h4_ok = h4.abs() > 1e-6
            X_star = (
                X0 + s[:, None] * h[:, :3] / torch.where(h4_ok, h4, torch.ones_like(h4))[:, None]
            )
    else:  # literal: the paper, world frame, signed dehomogenisation
        A = dlt_rows(P_all[None].expand(len(O), -1, -1, -1), O)
        h = solve_dlt(A, w, "svd" if cfg.solver == "normal" else cfg.solver, sdt)  # the paper's SVD
        h4 = h[:, 3]
        h4_ok = h4.abs() > 1e-6
        X_star = h[:, :3] / torch.where(h4_ok, h4, torch.ones_like(h4))[:, None]

    r = X_r - X_star
    r2 = (r * r).sum(-1)
    valid = h4_ok & torch.isfinite(r2) & (r2.detach() < (cfg.max_residual_rel * extent) ** 2)
    if cfg.robust == "gm":
        rho = r2 / (r2 + sigma**2)
    else:
        rho = r2 / sigma**2
    raw = rho[valid].mean() if valid.any() else zero
    # results for every sampled pixel (those dropped before solving are invalid, residual 0)
    res_full = torch.zeros(len(pix), dtype=dt, device=dev)
    res_full[keep] = r2.detach().clamp_min(0).sqrt()
    valid_full = torch.zeros(len(pix), dtype=torch.bool, device=dev)
    valid_full[keep] = valid
    xs_full = torch.zeros(len(pix), 3, dtype=dt, device=dev)
    xs_full[keep] = X_star.detach()
    info = {
        "residual": res_full,
        "valid": valid_full,
        "pixels": pix,
        "n_views": n_views,
        "view_valid": empty["view_valid"],
        "X_star": xs_full,
        "sigma": sigma,
        "raw": float(raw.detach()),
        "n_valid": int(valid.sum()),
        "views_mean": float(n_views.float().mean()),
        "flipped_frac": 0.0,
    }
    return cfg.weight * raw, info


def _tggc_fused(cfg, D, pix, cams, maps, sigma, extent):
    """:func:`tggc_loss`'s ``consensus`` result from the one-pass kernel (same ``info``):
    ``cams`` the float32 ``(K, viewmat)`` of the reference, then of each neighbour."""
    kw = dict(
        rel=cfg.edge_rel,
        occ_px=cfg.occlusion_px,
        min_views=cfg.min_views,
        irls_scale=cfg.irls_scale_sigma * sigma,
        irls_iters=cfg.irls_iters,
        sigma=sigma,
        robust=cfg.robust,
        max_r2=(cfg.max_residual_rel * extent) ** 2,
        through_consensus=not cfg.detach_consensus,
    )
    info = {"pixels": pix, "sigma": sigma, "flipped_frac": 0.0}
    Vs = [V for _, V in cams]
    live = [j for j, m in enumerate(maps) if m.requires_grad]
    consts = (pix, [K for K, _ in cams], Vs, maps, live, kw, info)
    posed = Vs if any(V.requires_grad for V in Vs) else []
    raw, valid, residual, X_star, n_views, view_valid = _TGGCFused.apply(
        D, consts, *posed, *(maps[j] for j in live)
    )
    info.update(
        residual=residual, valid=valid, n_views=n_views, view_valid=view_valid, X_star=X_star
    )
    return cfg.weight * raw, info


@torch.no_grad()
def _irls_weights(cfg, w, X_star, Y_all, sigma):
    """Cauchy weights on each neighbour's 3D disagreement with the current consensus, at the
    Geman-McClure scale: a view whose surface point on the reference ray is many sigma away (an
    occluder the forward-backward gate let through) stops pulling X*."""
    return _irls_weights_scaled(w, X_star, Y_all, cfg.irls_scale_sigma * sigma)


@torch.no_grad()
def _irls_weights_scaled(w, X_star, Y_all, scale: float):
    err = (X_star[:, None] - Y_all).norm(dim=-1)  # (P, k)
    w_irls = w.clone()
    w_irls[:, 1:] = w[:, 1:] / (1.0 + (err / scale) ** 2)
    return w_irls


def _released(cfg, D, pix, d, X_r, P_all, O, w, n_views, view_valid, sigma, pixel_weights, empty):
    """The released code's arithmetic, kept as a labelled ablation."""
    A = dlt_rows(P_all[None].expand(len(pix), -1, -1, -1).float(), O.float())
    A = (A * w.float()[..., None, None]).reshape(len(pix), -1, 4)
    _, _, Vh = torch.linalg.svd(A, full_matrices=False)
    h = Vh[..., -1, :].to(D.dtype)
    h4 = h[:, 3:]
    # Bug reproduced: the sign factor is sign(max(h4, 1e-8)) = +1, so X* = h[:3] / |h4|.
    X_star = h[:, :3] / (h4.abs().clamp_min(1e-8) * torch.sign(h4.clamp_min(1e-8)))
    e = X_r - X_star
    rho = ((e * e / 2) / (e * e / 2 + sigma**2)).sum(-1)
    inv = (1.0 / d).detach()
    wt = inv / inv.max()
    if pixel_weights is not None:
        wt = wt * _hw(pixel_weights).detach()[pix[:, 1], pix[:, 0]]
    valid = n_views >= 1
    raw = (wt * rho)[valid].mean() if valid.any() else D.sum() * 0.0
    info = dict(empty)
    info.update(
        residual=e.detach().norm(dim=-1),
        valid=valid,
        n_views=n_views,
        view_valid=view_valid,
        X_star=X_star.detach(),
        raw=float(raw.detach()),
        n_valid=int(valid.sum()),
        views_mean=float(n_views.float().mean()),
        flipped_frac=float((h4[:, 0] < 0)[valid].float().mean()) if valid.any() else 0.0,
    )
    return cfg.weight * raw, info
