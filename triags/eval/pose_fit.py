"""Test-view pose fitting: the novel-view protocol of pose-refining methods (BARF, NeRF--,
nerfstudio's camera optimiser).

When training corrects its cameras, the trained model no longer lives exactly in the frame of
the input poses, and an unseen test camera's input pose carries the same kind of error the
training poses had. Scoring a render at that pose measures the pose error as much as the model.
So, with the model frozen, each test camera gets its own SE(3) increment
(:class:`triags.model.poses.PoseCorrections`), fitted to its photo by the training image loss
(``(1 - lambda) L1 + lambda D-SSIM``), and PSNR is taken at the fitted pose.

Two steps:

1. Frame: the similarity that best carries the training cameras as given onto their refined
   poses (:func:`frame_similarity`) carries every test camera into the model's frame first (the
   refined frame can drift from the input one by a small rotation, translation and scale: only
   one view is held fixed, and the common scale is free).
2. Fit: Adam on the increment, coarse to fine (the image downsampled by each of ``levels`` in
   turn, which widens the basin and is cheap), the learning rate decaying geometrically within
   each level; at the full-resolution level the lowest-loss iterate is kept, so a camera whose
   start is already the model's best pose ends where it started, up to the last step's noise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F

from ..cameras import Camera, camera_center
from ..losses.photometric import photometric_loss, ssim, ssim_target_stats
from ..model.poses import PoseCorrections
from ..render import render_camera

__all__ = [
    "PoseFit",
    "fit_test_poses",
    "fit_pose",
    "frame_similarity",
    "map_cameras",
    "frozen_renderer",
]


@dataclass
class PoseFit:
    """What :func:`fit_test_poses` returns.

    Attributes:
        cameras: the fitted test cameras (float64 poses, in the model's frame).
        mapped: the test cameras carried into the model's frame, before the fit (the given ones
            when there was no frame to map).
        loss_given / loss_mapped / loss_fitted: the full-resolution photometric loss per view
            at the given, mapped and fitted poses.
        similarity: ``(s, R, t)`` input frame -> model frame, or None.
        seconds: wall time per view.
    """

    cameras: list
    mapped: list
    loss_given: list = field(default_factory=list)
    loss_mapped: list = field(default_factory=list)
    loss_fitted: list = field(default_factory=list)
    similarity: tuple | None = None
    seconds: list = field(default_factory=list)


def _detached(v):
    if isinstance(v, torch.Tensor):
        return v.detach()
    if isinstance(v, (tuple, list)):  # the SH as the model's (DC, rest) pair
        return tuple(_detached(t) for t in v)
    return v


def frozen_renderer(inputs: dict, background=None, *, backend="auto", kernel_size=0.0):
    """``render(cam)`` of fixed Gaussians: ``inputs`` (``GaussianModel.render_inputs()``) are
    detached once, so the fit's backward pass computes the pose gradient alone and leaves the
    model's ``.grad`` untouched."""
    frozen = {k: _detached(v) for k, v in inputs.items()}

    def render(cam):
        return render_camera(frozen, cam, background, backend=backend, kernel_size=kernel_size)

    return render


def frame_similarity(initial, refined) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)``, the world similarity ``X' = s R X + t`` that best carries the training
    cameras as given (``initial``) onto their refined poses (``refined``, same order, >= 2).

    The rotation is the chordal mean of the per-camera orientation changes; only then are scale
    and translation fitted to the centres (least squares with that rotation). A refined
    camera's centre is the weakly observed part of its pose (sliding sideways while turning to
    keep the object in view changes the image little): a similarity fitted to the centres alone
    (Umeyama) turned the frame by 0.8 degrees where the orientations had turned by 0.2, and
    the test views it mapped started worse than unmapped ones (docs/method.md)."""
    Ri = np.stack([c.viewmat.double().cpu().numpy()[:3, :3] for c in initial])
    Rr = np.stack([c.viewmat.double().cpu().numpy()[:3, :3] for c in refined])
    # a refined view V' = V [R^T | .] in rotation: each view votes R = R_refined^T R_initial
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", Rr, Ri))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    a = np.stack([camera_center(c.viewmat.double()).cpu().numpy() for c in initial])
    b = np.stack([camera_center(c.viewmat.double()).cpu().numpy() for c in refined])
    ma, mb = a.mean(0), b.mean(0)
    ra = (a - ma) @ R.T
    den = float(((a - ma) ** 2).sum())
    s = float(((b - mb) * ra).sum() / den) if den > 0 else 1.0
    return s, R, mb - s * R @ ma


def map_cameras(cameras, similarity) -> list:
    """``cameras`` carried by the world similarity ``X' = s R X + t``: the same images (a
    pinhole view is unchanged when the camera frame is scaled with the world)."""
    from .poses import map_viewmats

    cameras = list(cameras)
    if not cameras:
        return []
    s, R, t = similarity
    V = torch.stack([c.viewmat.detach().cpu().double() for c in cameras]).numpy()
    R = torch.as_tensor(R, dtype=torch.float64).numpy()
    t = torch.as_tensor(t, dtype=torch.float64).numpy()
    W = torch.from_numpy(map_viewmats(V, (float(s), R, t)))
    return [replace(c, viewmat=w) for c, w in zip(cameras, W)]


def _downsample(img: torch.Tensor, h: int, w: int) -> torch.Tensor:
    if img.shape[:2] == (h, w):
        return img
    return F.interpolate(img.permute(2, 0, 1)[None], size=(h, w), mode="area")[0].permute(1, 2, 0)


def _loss(render, cam, gt, lambda_dssim, stats=None) -> torch.Tensor:
    img = render(cam).color
    if stats is None:
        return photometric_loss(img, gt, lambda_dssim)
    s = ssim(img, gt, target_stats=stats)
    return (1.0 - lambda_dssim) * (img - gt).abs().mean() + lambda_dssim * (1.0 - s)


def fit_pose(
    render,
    cam: Camera,
    image: torch.Tensor,
    *,
    trans_scale: float,
    steps: int = 50,
    lr: float = 5e-3,
    final_lr_frac: float = 0.05,
    levels=(4, 2, 1),
    lambda_dssim: float = 0.2,
) -> tuple[Camera, float, float]:
    """One camera's pose fitted to ``image`` ((H, W, 3) in [0, 1]) against the frozen model
    behind ``render``; returns ``(fitted camera, loss before, loss after)`` at full resolution.

    ``steps`` Adam steps per level of ``levels`` (downscale factors, coarse first), the
    learning rate (radians; translations in units of ``trans_scale``) falling from ``lr`` to
    ``lr * final_lr_frac`` within each level."""
    gt = image.to(torch.float32)
    # the camera stays on the host (Camera.scaled builds its matrices there, the renderer moves
    # K and the corrected viewmat to the Gaussians' device); the increment lives with the image
    cam32 = cam.to(dtype=torch.float32)
    corr = PoseCorrections(1, fixed=None, trans_scale=trans_scale).to(image.device)
    opt = torch.optim.Adam(corr.parameters(), lr=lr)
    decay = final_lr_frac ** (1.0 / max(steps - 1, 1))
    full_stats = ssim_target_stats(gt)
    with torch.no_grad():
        before = float(_loss(render, cam32, gt, lambda_dssim, full_stats))
    best, best_delta = before, corr.delta.detach().clone()
    for f in levels:
        f = int(f)
        c_l = cam32 if f == 1 else cam32.scaled(f)
        if c_l.width < 8 or c_l.height < 8:  # too coarse to carry a pose signal
            continue
        gt_l = _downsample(gt, c_l.height, c_l.width)
        stats = full_stats if f == 1 else ssim_target_stats(gt_l)
        for g in opt.param_groups:
            g["lr"] = lr
        for _ in range(steps):
            loss = _loss(render, corr.camera(c_l, 0), gt_l, lambda_dssim, stats)
            if f == 1 and float(loss.detach()) < best:  # the loss of the current iterate
                best, best_delta = float(loss.detach()), corr.delta.detach().clone()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for g in opt.param_groups:
                g["lr"] *= decay
    with torch.no_grad():
        last = float(_loss(render, corr.camera(cam32, 0), gt, lambda_dssim, full_stats))
        if last < best:
            best, best_delta = last, corr.delta.detach().clone()
        corr.delta.copy_(best_delta)
    fitted = corr.cpu().corrected([replace(cam, viewmat=cam.viewmat.double().cpu())])[0]
    return fitted, before, best


def fit_test_poses(
    render,
    cameras,
    images,
    *,
    trans_scale: float,
    train_initial=None,
    train_refined=None,
    progress=None,
    **fit_kw,
) -> PoseFit:
    """Fit every test camera's pose against the frozen model behind ``render``.

    Args:
        render: ``render(cam) -> RenderResult`` of the frozen model, differentiable in the
            camera's ``viewmat`` (:func:`frozen_renderer`).
        cameras, images: the test cameras (input frame) and their photos ((H, W, 3) in [0, 1]).
        trans_scale: the unit of the translation increments (the scene extent, as training).
        train_initial, train_refined: the training cameras as given and as refined; with both,
            the test cameras are first carried into the refined frame (:func:`frame_similarity`).
        progress: called as ``progress(i, n)`` after each view.
        fit_kw: :func:`fit_pose`'s schedule (``steps``, ``lr``, ``levels``, ...).
    """
    cameras = list(cameras)
    sim = None
    mapped = cameras
    if train_initial is not None and train_refined is not None and len(train_initial) >= 2:
        sim = frame_similarity(train_initial, train_refined)
        mapped = map_cameras(cameras, sim)
    res = PoseFit(cameras=[], mapped=mapped, similarity=sim)
    lam = fit_kw.get("lambda_dssim", 0.2)
    for i, (given, cam, img) in enumerate(zip(cameras, mapped, images)):
        t0 = time.perf_counter()
        gt = img.to(torch.float32)
        with torch.no_grad():
            given_loss = float(_loss(render, given.to(dtype=torch.float32), gt, lam))
        fitted, before, after = fit_pose(render, cam, gt, trans_scale=trans_scale, **fit_kw)
        res.cameras.append(fitted)
        res.loss_given.append(given_loss)
        res.loss_mapped.append(before)
        res.loss_fitted.append(after)
        res.seconds.append(time.perf_counter() - t0)
        if progress is not None:
            progress(i + 1, len(cameras))
    return res
