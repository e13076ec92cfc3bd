"""Exact images of planes for the loss tests: z-depth, normals and a world-fixed texture, so
that a loss can be checked against the analytic answer (cameras: ``tests.helpers.cameras``)."""

from __future__ import annotations

import torch

from triags.cameras import pixel_rays


def rays(cam, dtype=torch.float64):
    """(H, W, 3) world ray directions with unit camera-z (so the ray parameter is z-depth)."""
    return pixel_rays(cam, dtype)


def plane_depth(cam, normal, offset, dtype=torch.float64):
    """Exact z-depth of the plane ``normal . X = offset`` (0 where missed or behind)."""
    n = torch.as_tensor(normal, dtype=dtype)
    d = rays(cam, dtype)
    C = cam.center.to(dtype)
    t = (offset - n @ C) / (d @ n)
    return torch.where(t > 0, t, torch.zeros_like(t))


def rect_occluder_depth(cam, depth, center, half, normal):
    """``depth`` with an axis-aligned square patch of plane through ``center`` in front of it."""
    n = torch.as_tensor(normal, dtype=depth.dtype)
    c = torch.as_tensor(center, dtype=depth.dtype)
    t = plane_depth(cam, n, float(n @ c), depth.dtype)
    X = cam.center.to(depth.dtype) + t[..., None] * rays(cam, depth.dtype)
    inside = ((X - c).abs() <= half).all(-1) & (t > 0) & ((t < depth) | (depth <= 0))
    return torch.where(inside, t, depth)


def plane_texture(cam, normal, offset, dtype=torch.float64):
    """Grey image of a smoothly textured plane seen by ``cam`` (texture fixed in world space)."""
    t = plane_depth(cam, normal, offset, dtype)
    X = cam.center.to(dtype) + t[..., None] * rays(cam, dtype)
    g = (
        0.5
        + 0.25 * torch.sin(7.0 * X[..., 0] + 1.0) * torch.cos(5.0 * X[..., 1])
        + 0.2 * torch.sin(11.0 * X[..., 1] + 3.0 * X[..., 0])
    )
    return torch.where(t > 0, g, torch.zeros_like(g))


def camera_normal(cam, normal, dtype=torch.float64):
    """(H, W, 3) camera-space plane normal, oriented toward the camera."""
    n = cam.R.to(dtype) @ torch.as_tensor(normal, dtype=dtype)
    n = n / n.norm()
    if n[2] > 0:  # face the camera (negative z); fine for planes seen from one side
        n = -n
    return n.expand(cam.height, cam.width, 3).clone()
