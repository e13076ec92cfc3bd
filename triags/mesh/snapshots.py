"""Shaded pictures of a mesh for the report, with Open3D's CPU ray caster (no display needed)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from ..cameras import look_at

__all__ = ["snapshot", "snapshots"]


def snapshot(
    mesh: o3d.geometry.TriangleMesh,
    eye,
    target,
    up=(0.0, 0.0, 1.0),
    width: int = 320,
    height: int = 240,
    fov_deg: float = 40.0,
) -> np.ndarray:
    """(H, W, 3) uint8: headlight Lambert shading (vertex colours when the mesh has them)."""
    img = np.full((height, width, 3), 255, np.uint8)
    if len(mesh.triangles) == 0:
        return img
    scene = o3d.t.geometry.RaycastingScene()
    tmesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
    scene.add_triangles(tmesh)
    V = look_at(eye, target, up).numpy()
    f = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d_cam = np.stack([(u - width / 2) / f, (v - height / 2) / f, np.ones_like(u)], -1)
    d_world = d_cam @ V[:3, :3]
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    origin = np.broadcast_to(np.asarray(eye, np.float64), d_world.shape)
    rays = np.concatenate([origin, d_world], -1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    hit = np.isfinite(ans["t_hit"].numpy())
    n = ans["primitive_normals"].numpy()
    shade = np.abs((n * d_world).sum(-1))  # two-sided: TSDF meshes can be open
    base = np.full((height, width, 3), 0.8)
    if mesh.has_vertex_colors():
        tri = ans["primitive_ids"].numpy()
        uvw = ans["primitive_uvs"].numpy()
        faces = np.asarray(mesh.triangles)
        cols = np.asarray(mesh.vertex_colors)
        t = np.where(hit, tri, 0)
        a, b = uvw[..., 0:1], uvw[..., 1:2]
        fc = faces[t]
        base = cols[fc[..., 0]] * (1 - a - b) + cols[fc[..., 1]] * a + cols[fc[..., 2]] * b
    col = base * (0.25 + 0.75 * shade[..., None])
    img[hit] = np.clip(col[hit] * 255, 0, 255).astype(np.uint8)
    return img


def snapshots(
    mesh,
    center,
    radius: float,
    n: int = 4,
    elevation_deg: float = 30.0,
    up=(0.0, 0.0, 1.0),
    width: int = 320,
    height: int = 240,
) -> list[np.ndarray]:
    """``n`` views on a ring around ``center`` at 2.8 ``radius``, looking at it."""
    c = np.asarray(center, np.float64).reshape(3)
    up = np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    # an orthonormal frame around `up`
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = np.radians(elevation_deg)
    out = []
    for k in range(n):
        az = 2 * np.pi * k / n + 0.3
        d = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up
        out.append(snapshot(mesh, c + 2.8 * radius * d, c, tuple(up), width, height))
    return out


def up_from_cameras(cameras) -> tuple[float, float, float]:
    """The average camera 'up' (world direction of image -y), for snapshots that look upright."""
    ups = [-c.viewmat[1, :3].double().cpu() for c in cameras]
    u = torch.stack(ups).mean(0).numpy()
    nrm = np.linalg.norm(u)
    return tuple((u / nrm).tolist()) if nrm > 1e-6 else (0.0, 0.0, 1.0)
