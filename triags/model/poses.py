"""Per-camera pose corrections: a small SE(3) increment per training view, trained with the
Gaussians so that the rendered views, and every multi-view term that projects through the
cameras, see the corrected poses.

A view's corrected pose is ``exp(xi) @ viewmat``: the increment acts in the camera's own frame
(``xi = (omega, v)``: a rotation vector and a translation, both in camera axes), starts at the
identity, and its gradient is the rasterizer's exact viewmat gradient pulled through the
exponential map.

Gauge: a joint similarity motion of every camera and the Gaussians (rotation, translation,
scale) changes no image, so nothing in the loss stops the rig and the model from drifting
together, and a drifted model is a wrong model in the input frame (which is the frame of the
scene's units, of a crop box, of ground truth). :meth:`PoseCorrections.remove_common_motion`
takes that component out of the corrections after every step, so the cameras keep the input's
mean frame; alternatively one view is held fixed (its own error then goes into every other).

Focal length: optionally one correction shared by every view (``focal=True``), a log-scale
``log_focal`` applied to ``fx``, ``fy`` and the skew with the principal point held: SfM estimates
one focal length per capture, and its error is common to every view. Its gradient is the
rasterizer's exact intrinsics gradient.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import nn

from ..cameras import Camera

__all__ = ["se3_exp", "se3_log", "scale_focal", "PoseCorrections"]


def scale_focal(K: torch.Tensor, factor: torch.Tensor | float) -> torch.Tensor:
    """``K`` (3, 3) with ``fx``, ``fy`` and the skew multiplied by ``factor`` (the principal
    point held); differentiable in both."""
    f = torch.as_tensor(factor, dtype=K.dtype, device=K.device).reshape(())
    scaled = torch.tensor(
        [[True, True, False], [False, True, False], [False, False, False]], device=K.device
    )
    return K * torch.where(scaled, f, torch.ones_like(f))


def _skew(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """``(..., 6)`` increments ``(omega, v)`` -> ``(..., 4, 4)`` rigid transforms.

    The exact exponential (Rodrigues for the rotation, the left Jacobian for the translation),
    with Taylor expansions near zero so that the identity is exact and its gradient finite."""
    w, v = xi[..., :3], xi[..., 3:]
    th2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = th2 < 1e-8
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2s)
    c = torch.where(small, 1 / 6 - th2 / 120, (th - torch.sin(th)) / (th2s * th))
    W = _skew(w)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a * W + b * W2
    Jl = eye + b * W + c * W2
    t = (Jl @ v[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """``(4, 4)`` rigid transform -> its ``(6,)`` increment ``(omega, v)``, the inverse of
    :func:`se3_exp` for rotations below pi (float64 inside)."""
    T = T.double()
    R, t = T[:3, :3], T[:3, 3]
    W = (R - R.T) / 2  # sin(th) * skew(axis)
    w_hat = torch.stack([W[2, 1], W[0, 2], W[1, 0]])
    th = torch.atan2(w_hat.norm(), (torch.trace(R) - 1) / 2)  # accurate at small angles
    if th < 1e-6:
        w = w_hat * (1 + th * th / 6)
    else:
        w = w_hat * (th / torch.sin(th))
    Wm = _skew(w)
    th2 = float((w * w).sum())
    if th2 < 1e-4:  # the closed form cancels there
        c = 1 / 12 + th2 / 720
    else:
        thf = th2**0.5
        c = (1 - thf * math.sin(thf) / (2 * (1 - math.cos(thf)))) / th2
    Jinv = torch.eye(3, dtype=T.dtype) - Wm / 2 + c * (Wm @ Wm)
    return torch.cat([w, Jinv @ t])


class PoseCorrections(nn.Module):
    """One SE(3) increment per view (``delta``, ``(n_views, 6)``, zeros at the start).

    Args:
        n_views: training views; ``fixed``: the view whose pose is never corrected (None:
            none, when something else pins the gauge); ``trans_scale``: the unit of the
            translation parameters (the scene extent); ``focal``: also learn ``log_focal``,
            one focal-length scale shared by every view (None otherwise).
    """

    def __init__(
        self, n_views: int, fixed: int | None = 0, trans_scale: float = 1.0, focal: bool = False
    ):
        super().__init__()
        self.delta = nn.Parameter(torch.zeros(n_views, 6))
        self.log_focal = nn.Parameter(torch.zeros(())) if focal else None
        self.fixed = fixed
        # translations are learned in units of the scene extent: one learning rate fits both
        self.register_buffer("scale", torch.tensor([1.0, 1.0, 1.0] + [float(trans_scale)] * 3))
        mask = torch.ones(n_views, 1)
        if fixed is not None:
            mask[fixed] = 0
        self.register_buffer("mask", mask)
        self._gauge: tuple[torch.Tensor, torch.Tensor] | None = None

    def set_gauge(self, viewmats: torch.Tensor, scale: bool = False) -> None:
        """Prepare :meth:`remove_common_motion` for the input poses ``viewmats`` ((n, 4, 4)
        world-to-camera).

        A world motion ``G`` of every camera, ``V_k -> V_k G``, is the camera-frame increment
        ``V_k G V_k^-1``: to first order the twist ``Ad(V_k) Xi`` of the world twist ``Xi`` (and,
        for a common scale ``1 + s`` about the origin, the translation ``s t_k``). Stacked over
        the views these 7 columns (6 without ``scale``) span the corrections that change no
        image; their least-squares projection is removed."""
        V = viewmats.detach().double().cpu()
        if V.shape != (self.delta.shape[0], 4, 4):
            raise ValueError(f"set_gauge needs ({self.delta.shape[0]}, 4, 4) poses, got {V.shape}")
        R, t = V[:, :3, :3], V[:, :3, 3]
        ts = float(self.scale[3])
        A = torch.zeros(len(V), 6, 7, dtype=torch.float64)
        A[:, :3, :3] = R
        A[:, 3:, :3] = _skew(t) @ R / ts
        A[:, 3:, 3:6] = R / ts
        A[:, 3:, 6] = t / ts
        A = A.reshape(-1, 7)
        if not scale:
            A = A[:, :6]
        dev = self.delta.device
        self._gauge = (A.to(dev), torch.linalg.pinv(A).to(dev))

    @torch.no_grad()
    def remove_common_motion(self) -> None:
        """Take the joint motion out of the corrections (see :meth:`set_gauge`)."""
        if self._gauge is None:
            raise RuntimeError("remove_common_motion needs set_gauge(viewmats) first")
        A, A_pinv = self._gauge
        d = self.delta.double().reshape(-1)
        self.delta.copy_((d - A @ (A_pinv @ d)).reshape(self.delta.shape).to(self.delta.dtype))

    def increment(self, view: int) -> torch.Tensor:
        """The (4, 4) correction of ``view`` (the identity for the fixed view)."""
        return se3_exp(self.delta[view] * self.mask[view] * self.scale)

    @torch.no_grad()
    def compose(self, view: int, T: torch.Tensor) -> None:
        """Move ``view``'s correction by the rigid ``T`` ((4, 4), applied in the camera frame
        after the current one): a pose fitted elsewhere (:meth:`Trainer.relocalize`) taken in."""
        if self.mask[view] == 0:
            return
        cur = se3_exp((self.delta[view] * self.scale).double())
        xi = se3_log(T.double().to(cur.device) @ cur)
        self.delta[view] = (xi / self.scale.double()).to(self.delta.dtype)

    def viewmat(self, view: int, viewmat: torch.Tensor) -> torch.Tensor:
        """The corrected world-to-camera pose of ``view`` (differentiable in ``delta``)."""
        return self.increment(view).to(viewmat.dtype) @ viewmat.to(self.delta.device)

    def focal_scale(self) -> float:
        """The learned focal-length factor (1 without a focal correction)."""
        return 1.0 if self.log_focal is None else float(self.log_focal.detach().exp())

    def intrinsics(self, K: torch.Tensor) -> torch.Tensor:
        """``K`` with the shared focal correction (``K`` itself without one; differentiable in
        ``log_focal``)."""
        if self.log_focal is None:
            return K
        return scale_focal(K.to(self.log_focal.device), self.log_focal.exp().to(K.dtype))

    def camera(self, cam: Camera, view: int) -> Camera:
        """``cam`` with its corrected pose (and focal length), float32 like the renders,
        carrying the gradient."""
        vm = self.viewmat(view, cam.viewmat.to(torch.float32))
        if self.log_focal is None:
            return replace(cam, viewmat=vm)
        return replace(cam, viewmat=vm, K=self.intrinsics(cam.K.to(torch.float32)))

    @torch.no_grad()
    def corrected(self, cameras) -> list[Camera]:
        """Detached corrected cameras in the input's precision (outputs, meshing, scoring)."""
        xi = (self.delta * self.mask * self.scale).double()
        out = [
            replace(c, viewmat=se3_exp(xi[i]) @ c.viewmat.double()) for i, c in enumerate(cameras)
        ]
        return out if self.log_focal is None else self.unseen(out)

    @torch.no_grad()
    def unseen(self, cameras) -> list[Camera]:
        """``cameras`` with the shared focal correction and their poses as given: views that
        were not trained (test views, whose poses are fitted separately), and the last step of
        :meth:`corrected`."""
        if self.log_focal is None:
            return list(cameras)
        f = self.focal_scale()
        return [replace(c, K=scale_focal(c.K.double(), f).to(c.K.dtype)) for c in cameras]
