"""An analytic sphere: exact per-pixel hits for any camera, and a duck-typed training scene."""

from __future__ import annotations

import numpy as np
import torch

from tests.helpers.cameras import sphere_cameras


def sphere_hits(cam, radius):
    """Where ``cam``'s pixel-centre rays meet the origin-centred sphere of ``radius``:
    (z-depth (H, W), world points (H, W, 3), hit mask (H, W)). Depth and points are the near
    root of the ray's quadratic, meaningless where the mask is False."""
    K, V = cam.K.numpy(), cam.viewmat.numpy()
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    dw = rays @ V[:3, :3]  # camera -> world directions (z-normalised rays)
    c = cam.center.numpy()
    a = (dw**2).sum(-1)
    b = 2 * dw @ c
    disc = b * b - 4 * a * (c @ c - radius**2)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)  # along a z=1 ray, t is the z-depth
    return t, c + dw * t[..., None], disc > 0


class SphereScene:
    """A duck-typed ``Scene``: 8 views of a colour-by-normal sphere (radius 0.5), rendered
    analytically, plus a point cloud near its surface. Enough for the trainer (no files)."""

    format = "colmap"

    def __init__(self, n=8, W=40, H=30, f=40.0, seed=0):
        rng = np.random.default_rng(seed)
        self.train_cameras = sphere_cameras(rng, n, 2.5, W, H, f)
        self.test_cameras, self._img = [], {}
        for cam in self.train_cameras:
            _, P, hit = sphere_hits(cam, 0.5)
            img = np.where(hit[..., None], 0.5 + P, 0.1)
            self._img[cam.name] = torch.tensor(np.clip(img, 0, 1), dtype=torch.float32)
        p = rng.normal(size=(600, 3))
        p = p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.4, 0.6, (600, 1))
        self.points = p.astype(np.float32)
        self.point_colors = np.full_like(self.points, 0.5)
        self.background = torch.full((3,), 0.1)
        self.extent = 2.75
        self.center = np.zeros(3)
        self.radius = 0.5
        # exact poses, as a synthetic scene without pose noise records it (pose_opt stays off)
        self.gt = {"meta": {"pose_noise_deg": 0.0, "pose_noise_trans": 0.0}}

    def image(self, cam):
        return self._img[cam.name]

    def mask(self, cam):
        return None

    def has_masks(self):
        return False
