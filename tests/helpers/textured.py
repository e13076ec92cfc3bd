"""A textured synthetic scene for the export tests: a sphere resting over a square of ground,
each with its own procedural colour fixed in world space, seen by a ring of cameras whose
photographs are made by ray casting (one ray per pixel centre, Open3D), and a renderer of a
UV-textured mesh (ray cast for the triangle and its barycentrics, interpolate the UVs, sample
the texture bilinearly) to score a baked texture against the photographs."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import rays as pixel_rays

SPHERE_R = 0.5
GROUND_Z = -0.5


def scene_mesh(subdivisions: int = 4, ground_cells: int = 8):
    """(vertices, faces, part) of the sphere (part 0) and the ground square (part 1)."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=SPHERE_R)
    g = np.linspace(-1.5, 1.5, ground_cells + 1)
    gx, gy = np.meshgrid(g, g)
    gv = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, GROUND_Z)], 1)
    n = ground_cells + 1
    i, j = np.meshgrid(np.arange(ground_cells), np.arange(ground_cells))
    a = (j * n + i).ravel()
    gf = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    V = np.concatenate([s.vertices, gv])
    F = np.concatenate([s.faces, gf + len(s.vertices)])
    part = np.concatenate([np.zeros(len(s.faces), int), np.ones(len(gf), int)])
    return V, F, part


def colour_at(P: np.ndarray, part: np.ndarray) -> np.ndarray:
    """(N, 3) procedural colour of world points on the sphere (part 0) or the ground (1)."""
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    sphere = np.stack(
        [
            0.5 + 0.35 * np.sin(6.0 * x + 2.0 * z),
            0.5 + 0.35 * np.sin(5.0 * y - 3.0 * z + 1.0),
            0.5 + 0.3 * np.cos(4.0 * (x + y) + 4.0 * z),
        ],
        1,
    )
    ground = np.stack(
        [
            0.45 + 0.3 * np.sin(4.0 * x) * np.cos(3.0 * y),
            0.35 + 0.25 * np.cos(5.0 * x + 2.0 * y),
            0.55 + 0.3 * np.sin(3.5 * y - 1.0),
        ],
        1,
    )
    return np.where((part == 0)[:, None], sphere, ground)


def cameras(n: int = 6, width: int = 128, height: int = 96, f: float = 110.0):
    """A ring of ``n`` cameras 2.6 units out and 1.6 up, all round the sphere."""
    return ring_cameras(
        n, radius=2.6, elev=1.6, spread_deg=360, width=width, height=height, f=f, name="v{}"
    )


def _cast(V, F, cam):
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32))
    )
    d = pixel_rays(cam).numpy()
    rays = np.concatenate([np.broadcast_to(cam.center.numpy(), d.shape), d], -1)
    rays = rays.astype(np.float32)
    hit = rc.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    P = rays[..., :3] + rays[..., 3:] * np.where(ok, t, 0)[..., None]
    return ok, P, hit["primitive_ids"].numpy(), hit["primitive_uvs"].numpy()


def photo(V, F, part, cam):
    """(H, W, 3) float32 photograph of the scene (black where no surface), and its hit mask."""
    ok, P, prim, _ = _cast(V, F, cam)
    img = np.zeros((cam.height, cam.width, 3), np.float32)
    img[ok] = colour_at(P[ok].astype(np.float64), part[prim[ok]])
    return img, ok


def render_textured(V, F, uv, texture, cam):
    """(H, W, 3) render of a UV-textured mesh (texture (S, S, 3) in [0, 1], row 0 the top, v up)
    and its hit mask: per pixel the triangle and barycentrics by ray casting, the UV there,
    the texture sampled bilinearly (texel centres at +0.5)."""
    ok, _, prim, bc = _cast(V, F, cam)
    out = np.zeros((cam.height, cam.width, 3), np.float32)
    f = F[prim[ok]]
    b1, b2 = bc[ok, 0:1], bc[ok, 1:2]  # Open3D: P = (1 - b1 - b2) v0 + b1 v1 + b2 v2
    t = (1 - b1 - b2) * uv[f[:, 0]] + b1 * uv[f[:, 1]] + b2 * uv[f[:, 2]]
    S0, S1 = texture.shape[:2]
    x = t[:, 0] * S1 - 0.5
    y = (1 - t[:, 1]) * S0 - 0.5
    x0 = np.clip(np.floor(x), 0, S1 - 2).astype(int)
    y0 = np.clip(np.floor(y), 0, S0 - 2).astype(int)
    fx, fy = np.clip(x - x0, 0, 1)[:, None], np.clip(y - y0, 0, 1)[:, None]
    tex = np.asarray(texture, np.float32)
    out[ok] = (
        tex[y0, x0] * (1 - fx) * (1 - fy)
        + tex[y0, x0 + 1] * fx * (1 - fy)
        + tex[y0 + 1, x0] * (1 - fx) * fy
        + tex[y0 + 1, x0 + 1] * fx * fy
    )
    return out, ok


def psnr(a, b, mask) -> float:
    mse = float(np.mean((np.asarray(a)[mask] - np.asarray(b)[mask]) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-12))
