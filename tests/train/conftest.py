"""Small scenes for the training tests, made by the tests themselves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from triags.cameras import Camera, look_at


class SphereScene:
    """A duck-typed ``Scene``: 8 views of a colour-by-normal sphere (radius 0.5), rendered
    analytically, plus a point cloud near its surface. Enough for the trainer (no files)."""

    format = "colmap"

    def __init__(self, n=8, W=40, H=30, f=40.0, seed=0):
        rng = np.random.default_rng(seed)
        self.train_cameras, self.test_cameras, self._img = [], [], {}
        for i in range(n):
            e = rng.normal(size=3)
            e = e / np.linalg.norm(e) * 2.5
            V = look_at(e, [0, 0, 0])
            cam = Camera([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], V, W, H, name=f"v{i}", uid=i)
            self.train_cameras.append(cam)
            u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
            d = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1) @ V[:3, :3].numpy()
            a, b, c = (d**2).sum(-1), 2 * d @ e, e @ e - 0.25
            disc = b * b - 4 * a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            P = e + d * t[..., None]
            img = np.where(disc[..., None] > 0, 0.5 + P, 0.1)
            self._img[cam.name] = torch.tensor(np.clip(img, 0, 1), dtype=torch.float32)
        p = rng.normal(size=(600, 3))
        p = p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(0.4, 0.6, (600, 1))
        self.points = p.astype(np.float32)
        self.point_colors = np.full_like(self.points, 0.5)
        self.background = torch.full((3,), 0.1)
        self.extent = 2.75
        self.center = np.zeros(3)
        self.radius = 0.5
        self.gt = {}

    def image(self, cam):
        return self._img[cam.name]

    def mask(self, cam):
        return None

    def has_masks(self):
        return False


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a shared 2-core machine OpenMP spin-waits make the small ops
    here 10-20x slower with two threads under load; results do not depend on it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def sphere_scene():
    return SphereScene()
