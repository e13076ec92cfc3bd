"""Initial points beyond what SfM gave: samples along the training rays, so that background SfM
could not match (a plain floor, a wall, the sky) starts with Gaussians of its own instead of
being filled by densification from the nearest seeded surface, which leaves them floating in
front of it.

For each training view, pixels are drawn at random; each gets a point on its ray at a depth
drawn uniformly between the nearest SfM point that view sees (its 2nd percentile of depth) and
``far`` times the farthest (98th percentile), coloured with the pixel. Multi-view training then
keeps the ones the other views agree with and prunes the rest (low opacity, as 3DGS's random
initialisation relies on).
"""

from __future__ import annotations

import numpy as np
import torch

from ..cameras import pixel_rays, project

__all__ = ["ray_points"]


def ray_points(cameras, points, images, n: int, rng: np.random.Generator, far: float = 1.5):
    """``(n, 3)`` points and ``(n, 3)`` colours along the rays of ``cameras`` (see module doc).

    ``points``: (P, 3) SfM points (their depths bound the samples per view); ``images``: a
    callable ``images(camera)`` -> (H, W, 3) in [0, 1]."""
    cams = list(cameras)
    if n <= 0 or not cams:
        return np.zeros((0, 3)), np.zeros((0, 3))
    P = torch.as_tensor(np.asarray(points, np.float64))
    per = np.full(len(cams), n // len(cams))
    per[: n % len(cams)] += 1
    xyz, rgb = [], []
    for cam, m in zip(cams, per):
        if m == 0:
            continue
        uv, z = project(P, cam.K.double().cpu(), cam.viewmat.double().cpu())
        uv, z = uv.numpy(), z.numpy()
        seen = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width)
        seen &= (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        if seen.sum() < 2:
            continue
        lo, hi = np.percentile(z[seen], [2, 98])
        ix = rng.integers(0, cam.width, m)
        iy = rng.integers(0, cam.height, m)
        d = rng.uniform(lo, far * hi, m)
        rays = pixel_rays(cam).numpy()[iy, ix]
        xyz.append(cam.center.double().cpu().numpy() + d[:, None] * rays)
        img = images(cam)
        img = img.detach().cpu().numpy() if hasattr(img, "detach") else np.asarray(img)
        rgb.append(img[iy, ix, :3])
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(xyz), np.concatenate(rgb).astype(np.float64)
