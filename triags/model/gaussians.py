"""The Gaussian model: parameters, activations, initialisation, the Mip-Splatting 3D filter.

Parameters are stored raw, as in 3DGS, and activated on read:

====================  ===========  =====================================
name                  shape        activation
====================  ===========  =====================================
``means``             (N, 3)       none
``sh_dc``             (N, 1, 3)    none (SH degree-0 coefficient)
``sh_rest``           (N, K-1, 3)  none, K = (max_sh_degree + 1)^2
``log_scales``        (N, 3)       exp
``quats``             (N, 4)       L2 normalise, (w, x, y, z)
``opacity_logits``    (N,)         sigmoid
====================  ===========  =====================================

The model is a plain container of ``nn.Parameter`` (the densifier swaps them as N changes), usable
without the trainer: ``model.render_inputs()`` gives exactly what ``triags.render.rasterize`` takes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..cameras import Camera

__all__ = ["GaussianModel", "SH_C0", "rgb_to_sh", "sh_to_rgb", "inverse_sigmoid"]

SH_C0 = 0.28209479177387814
PARAM_NAMES = ("means", "sh_dc", "sh_rest", "log_scales", "quats", "opacity_logits")


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh: torch.Tensor) -> torch.Tensor:
    return sh * SH_C0 + 0.5


def inverse_sigmoid(x: torch.Tensor) -> torch.Tensor:
    return torch.log(x / (1 - x))


def geometry_inputs(inputs: dict) -> dict:
    """:meth:`GaussianModel.render_inputs` for a render whose depth, normals and alpha are used
    and whose colour is not: one constant zero colour channel instead of the SH (no SH
    evaluation, one channel to composite) and the same geometry tensors, so that a step's colour
    and geometry renders share their activations."""
    n = inputs["means"].shape[0]
    return dict(inputs, colors=inputs["means"].new_zeros(n, 1), sh_degree=None)


class GaussianModel:
    """A set of 3D Gaussians.

    Args:
        params: raw tensors keyed by :data:`PARAM_NAMES` (wrapped into ``nn.Parameter``).
        max_sh_degree: highest SH degree the model stores (``sh_rest`` has ``(d+1)^2 - 1`` rows).
    """

    def __init__(self, params: dict[str, torch.Tensor], max_sh_degree: int = 3):
        missing = [n for n in PARAM_NAMES if n not in params]
        if missing:
            raise ValueError(f"GaussianModel: missing parameters {missing}")
        self.params: dict[str, nn.Parameter] = {
            n: nn.Parameter(params[n].detach().clone().contiguous()) for n in PARAM_NAMES
        }
        self.max_sh_degree = int(max_sh_degree)
        self.active_sh_degree = 0
        n = self.num
        self.filter_3d = torch.zeros(n, device=self.device)

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_points(
        cls,
        points,
        colors=None,
        *,
        sh_degree: int = 3,
        init_opacity: float = 0.1,
        device="cpu",
    ) -> "GaussianModel":
        """Initialise from a point cloud (3DGS's ``create_from_pcd``).

        Args:
            points: (M, 3) positions; colors: (M, 3) RGB in [0, 1] (grey when None).
        Scales are isotropic: sqrt of the mean squared distance to the 3 nearest neighbours.
        """
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("GaussianModel.from_points: the point cloud is empty")
        cols = (
            np.full_like(pts, 0.5)
            if colors is None
            else np.asarray(colors, np.float64).reshape(-1, 3)
        )
        if cols.max(initial=0.0) > 1.0:  # 0-255 colours
            cols = cols / 255.0
        k = min(4, len(pts))
        if k > 1:
            d, _ = cKDTree(pts).query(pts, k=k)
            mean_sq = (d[:, 1:] ** 2).mean(axis=1)
        else:
            mean_sq = np.full(len(pts), 1e-2)
        log_s = np.log(np.sqrt(np.maximum(mean_sq, 1e-7)))
        n = len(pts)
        nrest = (sh_degree + 1) ** 2 - 1
        f = dict(dtype=torch.float32, device=device)
        params = {
            "means": torch.tensor(pts, **f),
            "sh_dc": rgb_to_sh(torch.tensor(cols, **f))[:, None, :],
            "sh_rest": torch.zeros(n, nrest, 3, **f),
            "log_scales": torch.tensor(log_s, **f)[:, None].repeat(1, 3),
            "quats": torch.tensor([1.0, 0.0, 0.0, 0.0], **f).repeat(n, 1),
            "opacity_logits": inverse_sigmoid(torch.full((n,), float(init_opacity), **f)),
        }
        return cls(params, max_sh_degree=sh_degree)

    # -- accessors ---------------------------------------------------------------------------
    @property
    def num(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    @property
    def means(self) -> torch.Tensor:
        return self.params["means"]

    @property
    def scales(self) -> torch.Tensor:
        """(N, 3) linear scales, without the 3D filter."""
        return torch.exp(self.params["log_scales"])

    @property
    def quats(self) -> torch.Tensor:
        """(N, 4) unit quaternions (w, x, y, z)."""
        return torch.nn.functional.normalize(self.params["quats"], dim=-1)

    @property
    def opacities(self) -> torch.Tensor:
        """(N,) opacities in [0, 1], without the 3D filter."""
        return torch.sigmoid(self.params["opacity_logits"])

    @property
    def sh(self) -> torch.Tensor:
        """(N, K, 3) all SH coefficients."""
        return torch.cat([self.params["sh_dc"], self.params["sh_rest"]], dim=1)

    def filter_coefficient(self) -> torch.Tensor:
        """(N,) the opacity factor sqrt(prod s^2 / prod(s^2 + f^2)) of the 3D filter."""
        s2 = self.scales.square()
        f2 = self.filter_3d.square()[:, None]
        return torch.sqrt(torch.prod(s2 / (s2 + f2), dim=1))

    def filtered_scales(self) -> torch.Tensor:
        return torch.sqrt(self.scales.square() + self.filter_3d.square()[:, None])

    def filtered_opacities(self) -> torch.Tensor:
        return self.opacities * self.filter_coefficient()

    def render_inputs(
        self, sh_degree: int | None = None, use_filter_3d: bool = True, geometry_only: bool = False
    ) -> dict:
        """Keyword arguments for ``triags.render.rasterize`` (activated parameters).

        The SH come as the stored pair (DC, rest) with ``sh_degree`` the active degree: the
        rasterizer evaluates only the first ``(d+1)^2`` coefficients.
        ``use_filter_3d=False`` leaves the Mip-Splatting 3D filter out; with it, the filter is
        applied here (dilated scales, scaled opacities; ``filter_3d`` is None in the result), so
        that renders of several views in one step can share one set of activations and one
        backward through them (:func:`geometry_inputs`). The quaternions are passed as stored:
        the rasterizer normalises them and differentiates through that. ``geometry_only``: see
        :func:`geometry_inputs`.
        """
        from ..render.projection import apply_filter_3d

        f3d = self.filter_3d if use_filter_3d else None
        scales, opacities = apply_filter_3d(self.scales, self.opacities, f3d)
        d = self.active_sh_degree if sh_degree is None else int(sh_degree)
        inputs = dict(
            means=self.means,
            quats=self.params["quats"],
            scales=scales,
            opacities=opacities,
            colors=None,
            sh_degree=d,
            filter_3d=None,
        )
        if geometry_only:
            return geometry_inputs(inputs)
        # the stored tensors as they are: joined (and cut to the active degree) they would be
        # copied every step and their gradients split into copies; the rasterizer reads only
        # the active degree's coefficients and gives the rows above it a zero gradient (and
        # the rest none at all at degree 0, so the optimiser leaves it alone until then)
        inputs["colors"] = (self.params["sh_dc"], self.params["sh_rest"])
        return inputs

    def oneup_sh_degree(self) -> None:
        self.active_sh_degree = min(self.active_sh_degree + 1, self.max_sh_degree)

    # -- Mip-Splatting 3D filter ----------------------------------------------------------------
    @torch.no_grad()
    def compute_filter_3d(self, cameras: list[Camera], near: float = 0.2) -> None:
        """Set ``filter_3d`` from the training cameras' sampling rate.

        f = (min depth over cameras that see the centre) / (max focal) * sqrt(0.2). A camera sees
        a centre when z > ``near`` and it projects inside the image grown by 15% on each side.
        Centres seen by no camera get the largest distance of the seen ones.
        """
        xyz = self.means.detach()
        n = xyz.shape[0]
        dist = torch.full((n,), float("inf"), device=xyz.device)
        focal = 0.0
        for cam in cameras:
            R = cam.R.to(xyz.device, torch.float32)
            t = cam.t.to(xyz.device, torch.float32)
            K = cam.K.to(xyz.device, torch.float32)
            xc = xyz @ R.T + t
            z = xc[:, 2]
            zs = z.clamp_min(1e-6)
            u = K[0, 0] * xc[:, 0] / zs + K[0, 1] * xc[:, 1] / zs + K[0, 2]
            v = K[1, 1] * xc[:, 1] / zs + K[1, 2]
            W, H = cam.width, cam.height
            ok = (
                (z > near) & (u >= -0.15 * W) & (u <= 1.15 * W) & (v >= -0.15 * H) & (v <= 1.15 * H)
            )
            dist = torch.where(ok, torch.minimum(dist, z), dist)
            focal = max(focal, cam.fx)
        seen = torch.isfinite(dist)
        if seen.any():
            dist[~seen] = dist[seen].max()
        else:
            dist[:] = 1.0
        self.filter_3d = dist / max(focal, 1e-9) * math.sqrt(0.2)

    def reset_filter_3d(self) -> None:
        self.filter_3d = torch.zeros(self.num, device=self.device)

    # -- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "params": {n: p.detach().clone() for n, p in self.params.items()},
            "filter_3d": self.filter_3d.clone(),
            "max_sh_degree": self.max_sh_degree,
            "active_sh_degree": self.active_sh_degree,
        }

    @classmethod
    def from_state_dict(cls, state: dict, device="cpu") -> "GaussianModel":
        m = cls({k: v.to(device) for k, v in state["params"].items()}, state["max_sh_degree"])
        m.filter_3d = state["filter_3d"].to(device)
        m.active_sh_degree = int(state["active_sh_degree"])
        return m

    def save_ply(self, path) -> None:
        """Write the 3DGS PLY layout (plus ``filter_3D``) via ``triags.model.ply``."""
        from .ply import write_gaussian_ply

        p = {k: v.detach().cpu() for k, v in self.params.items()}
        sh = torch.cat([p["sh_dc"], p["sh_rest"]], dim=1)
        write_gaussian_ply(
            path,
            p["means"].numpy(),
            p["log_scales"].numpy(),
            p["quats"].numpy(),
            p["opacity_logits"].numpy(),
            sh.numpy(),
            extras={"filter_3D": self.filter_3d.detach().cpu().numpy()},
        )

    @classmethod
    def load_ply(cls, path, device="cpu") -> "GaussianModel":
        """Read a 3DGS-layout PLY (our own or another 3DGS trainer's)."""
        from .ply import read_gaussian_ply

        g = read_gaussian_ply(path)
        sh = torch.as_tensor(np.asarray(_get(g, "sh")), dtype=torch.float32)
        deg = int(round(math.sqrt(sh.shape[1]))) - 1
        params = {
            "means": _t(_get(g, "means")),
            "sh_dc": sh[:, :1],
            "sh_rest": sh[:, 1:],
            "log_scales": _t(_get(g, "log_scales")),
            "quats": _t(_get(g, "quats")),
            "opacity_logits": _t(_get(g, "opacity_logits")).reshape(-1),
        }
        m = cls({k: v.to(device) for k, v in params.items()}, max_sh_degree=deg)
        m.active_sh_degree = deg
        extras = _get(g, "extras", {}) or {}
        if "filter_3D" in extras:
            m.filter_3d = _t(extras["filter_3D"]).reshape(-1).to(device)
        return m


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32)


def _get(obj, key, default=None):
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)
