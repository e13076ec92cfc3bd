"""Procedural objects, textures and a CPU ray caster for the ground-truth synthetic scenes.

The world is z-up, the object of interest lies inside the unit sphere. Every part is a separate
Open3D geometry so a ray hit knows which part it struck (texture, object/ground mask). Shading is
view-independent (albedo x a fixed directional light on the face normal), so a 3DGS model with
degree-0 colour can fit it exactly and depth is the only thing views disagree on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])


@dataclass
class Part:
    """One textured mesh: (V, 3) float64 vertices, (F, 3) int32 faces, colour and texture seeds."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    base_color: np.ndarray
    tex_dirs: np.ndarray  # (3, T) random frequency vectors for the sinusoid noise
    tex_phase: np.ndarray  # (T,)
    tex_amp: np.ndarray  # (T,)
    checker: float  # checker cell size (scene units)
    is_object: bool = True
    texture: float = 1.0  # strength of the colour noise and checker: 0 plain, 1 full


def _o3d_arrays(m: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices, np.float64).copy(), np.asarray(m.triangles, np.int32).copy()


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _texture(rng: np.random.Generator, freqs=(5.0, 11.0, 23.0, 47.0), per=3):
    """Random sinusoid bank: ``per`` random directions at each frequency (rad / scene unit),
    amplitudes falling as 1/f^0.5 so fine detail survives at 200x150."""
    dirs, amps = [], []
    for f in freqs:
        d = rng.normal(size=(3, per))
        d /= np.linalg.norm(d, axis=0, keepdims=True)
        dirs.append(d * f * rng.uniform(0.8, 1.25, size=per))
        amps.append(np.full(per, f**-0.5))
    dirs = np.concatenate(dirs, axis=1)
    amps = np.concatenate(amps)
    return dirs, rng.uniform(0, 2 * np.pi, size=dirs.shape[1]), amps / amps.sum()


def _hsv_color(rng: np.random.Generator) -> np.ndarray:
    import colorsys

    return np.array(
        colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.35, 0.75), rng.uniform(0.7, 0.95))
    )


def _part(rng, name, m, checker, is_object=True) -> Part:
    v, f = _o3d_arrays(m) if isinstance(m, o3d.geometry.TriangleMesh) else m
    dirs, phase, amp = _texture(rng)
    return Part(name, v, f, _hsv_color(rng), dirs, phase, amp, checker, is_object)


def displaced_blob(rng, radius: float, subdiv: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Icosphere whose radius is modulated by a few random sinusoids of the direction."""
    m = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_loop(subdiv - 1)
    v, f = _o3d_arrays(m)
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    bump = np.zeros(len(d))
    for freq, amp in ((3.0, 0.10), (7.0, 0.05), (13.0, 0.025)):
        w = rng.normal(size=(3, 2))
        w = w / np.linalg.norm(w, axis=0) * freq
        bump += amp * np.sin(d @ w + rng.uniform(0, 2 * np.pi, 2)).sum(1) / 2
    return d * (radius * (1.0 + bump))[:, None], f


OBJECT_FAMILIES = ("tabletop", "statue", "blocks")


def make_object(
    rng: np.random.Generator, ground_z: float = -0.5, family: str = "tabletop"
) -> list[Part]:
    """The object of interest, standing on the plane z = ground_z inside the unit sphere.

    ``tabletop``: a displaced blob, an upright torus, a sharp box, a thin plate and a thin rod;
    ``statue``: one tall smooth figure on a square plinth (one large connected surface, like
    DTU's figurines); ``blocks``: a cluster of boxes and cylinders, some stacked (flat faces and
    sharp edges, like DTU's building-block scans)."""
    if family == "statue":
        return _statue(rng, ground_z)
    if family == "blocks":
        return _blocks(rng, ground_z)
    if family != "tabletop":
        raise ValueError(f"unknown object family {family!r} (choose from {OBJECT_FAMILIES})")
    sink = 0.004  # a hair below the ground so no light leaks along the contact line
    parts = []
    r_blob = 0.27 * rng.uniform(0.9, 1.1)
    v, f = displaced_blob(rng, r_blob)
    v[:, 2] += ground_z - v[:, 2].min() - sink
    parts.append(_part(rng, "blob", (v, f), 0.09))
    a0 = rng.uniform(0, 2 * np.pi)
    ring = 0.52
    # satellites at roughly even angles around the blob, each jittered
    angles = a0 + np.arange(4) * (np.pi / 2) + rng.uniform(-0.3, 0.3, 4)
    # torus standing upright (its hole is a through-feature seen from most views)
    R, r = 0.16 * rng.uniform(0.9, 1.1), 0.045 * rng.uniform(0.85, 1.15)
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_torus(R, r, 64, 24))
    v = v @ _rot_x(np.pi / 2).T @ _rot_z(angles[0] + np.pi / 2).T
    parts.append(_part(rng, "torus", (_place(v, angles[0], ring, ground_z, sink), f), 0.06))
    # box with sharp edges, rotated about z
    dims = np.array([0.22, 0.16, 0.24]) * rng.uniform(0.85, 1.15, 3)
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*dims))
    v = (v - dims / 2) @ _rot_z(rng.uniform(0, np.pi)).T
    parts.append(_part(rng, "box", (_place(v, angles[1], ring, ground_z, sink), f), 0.07))
    # thin plate: 1.2 cm thick in a ~1.6-unit scene, i.e. about a pixel or two at 200x150
    dims = np.array([0.30, 0.012, 0.20]) * np.array(
        [rng.uniform(0.9, 1.1), 1.0, rng.uniform(0.9, 1.1)]
    )
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*dims))
    v = (v - dims / 2) @ _rot_z(angles[2] + np.pi / 2 + rng.uniform(-0.4, 0.4)).T
    parts.append(_part(rng, "plate", (_place(v, angles[2], ring, ground_z, sink), f), 0.05))
    # thin rod
    h = 0.42 * rng.uniform(0.9, 1.1)
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_cylinder(0.014, h, 16, 4))
    parts.append(_part(rng, "rod", (_place(v, angles[3], ring * 0.9, ground_z, sink), f), 0.05))
    return parts


def _statue(rng: np.random.Generator, ground_z: float) -> list[Part]:
    sink = 0.004
    side, tall = 0.5 * rng.uniform(0.9, 1.1), 0.12 * rng.uniform(0.9, 1.1)
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(side, side, tall))
    v = (v - np.array([side / 2, side / 2, 0.0])) @ _rot_z(rng.uniform(0, np.pi / 2)).T
    v[:, 2] += ground_z - sink
    parts = [_part(rng, "plinth", (v, f), 0.06)]
    v, f = displaced_blob(rng, 0.24 * rng.uniform(0.9, 1.1))
    v[:, 2] *= 1.9  # a standing figure, not a ball
    v[:, :2] += rng.uniform(-0.04, 0.04, 2)
    v[:, 2] += ground_z + tall - v[:, 2].min() - sink
    parts.append(_part(rng, "figure", (v, f), 0.08))
    return parts


def _blocks(rng: np.random.Generator, ground_z: float) -> list[Part]:
    sink = 0.004
    parts, tops = [], []
    n = int(rng.integers(5, 8))
    angles = rng.uniform(0, 2 * np.pi) + np.arange(n) * (2 * np.pi / n) + rng.uniform(-0.2, 0.2, n)
    for i, a in enumerate(angles):
        ring = 0.45 * rng.uniform(0.5, 1.0) if i else 0.0
        if rng.uniform() < 0.6:
            dims = rng.uniform(0.12, 0.3, 3)
            v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*dims))
            v = (v - dims / 2) @ _rot_z(rng.uniform(0, np.pi)).T
            name = f"block{i}"
        else:
            r, h = rng.uniform(0.05, 0.11), rng.uniform(0.12, 0.35)
            v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_cylinder(r, h, 32, 2))
            name = f"cylinder{i}"
        v = _place(v, a, ring, ground_z, sink)
        parts.append(_part(rng, name, (v, f), 0.05))
        tops.append(v)
    # one block stacked on the first: a contact edge seen from above
    base = tops[0]
    dims = np.array([0.14, 0.1, 0.1]) * rng.uniform(0.9, 1.1, 3)
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_box(*dims))
    v = (v - dims / 2) @ _rot_z(rng.uniform(0, np.pi)).T
    v = v - np.array([0.0, 0.0, v[:, 2].min()])
    v += np.array([*base[:, :2].mean(0), base[:, 2].max() - sink])
    parts.append(_part(rng, "stacked", (v, f), 0.04))
    return parts


def make_back_wall(
    rng: np.random.Generator, ground_z: float, y: float = 1.6, half: float = 4.0, top: float = 3.0
) -> Part:
    """A vertical textured wall at ``y`` (behind the objects as the dtu layout's cameras, on
    the -y side, see them), from the ground up to ``top``: background at a second depth."""
    v = np.array([[-half, y, ground_z], [half, y, ground_z], [half, y, top], [-half, y, top]])
    f = np.array([[0, 2, 1], [0, 3, 2]], np.int32)
    p = _part(rng, "wall", (v, f), 0.15, is_object=False)
    p.base_color = np.array([0.62, 0.66, 0.72])
    return p


def _place(v: np.ndarray, angle: float, ring: float, ground_z: float, sink: float) -> np.ndarray:
    v = v - np.array([v[:, 0].mean(), v[:, 1].mean(), v[:, 2].min()])
    return v + np.array([ring * np.cos(angle), ring * np.sin(angle), ground_z - sink])


def make_ground(rng: np.random.Generator, z: float, half: float = 4.0) -> Part:
    """A large square at height z (two triangles), textured like a patterned table."""
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    p = _part(rng, "ground", (v, f), 0.12, is_object=False)
    p.base_color = np.array([0.75, 0.72, 0.66])
    return p


def albedo(part: Part, pts: np.ndarray) -> np.ndarray:
    """(N, 3) albedo in [0, 1] at surface points (N, 3): colour noise times a soft checker.

    float32 throughout: the sinusoid bank dominates scene generation time.
    """
    p = np.asarray(pts, dtype=np.float32)
    s = np.sin(p @ part.tex_dirs.astype(np.float32) + part.tex_phase.astype(np.float32))  # (N, T)
    # three differently weighted mixes of the same bank give chroma variation, not just shade
    a = part.tex_amp
    w = np.stack([a, np.roll(a, 1), np.roll(a, 2)], axis=1)
    w = (w / np.abs(w).sum(0) * 1.6).astype(np.float32)
    n = np.clip(0.5 + 0.5 * (s @ w), 0.0, 1.0)
    cell = np.floor(p / np.float32(part.checker)).astype(np.int64).sum(1) & 1
    chk = np.float32(0.78) + np.float32(0.22) * cell[:, None].astype(np.float32)
    base = part.base_color.astype(np.float32)
    tex = (np.float32(0.35) + np.float32(0.65) * n) * chk
    if part.texture != 1.0:  # fade towards the mean of the full pattern (0.5 noise, half cells)
        t = np.float32(part.texture)
        tex = t * tex + (np.float32(1.0) - t) * np.float32((0.35 + 0.65 * 0.5) * 0.89)
    return np.clip(base * tex, 0.0, 1.0)


def shade(alb: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """View-independent Lambert + ambient under the fixed light."""
    lam = np.clip(normals.astype(np.float32) @ LIGHT_DIR.astype(np.float32), 0.0, 1.0)
    return np.clip(alb * (0.4 + 0.6 * lam[:, None]), 0.0, 1.0)


class Caster:
    """Open3D ``RaycastingScene`` over the parts (geometry id = part index)."""

    def __init__(self, parts: list[Part]):
        self.parts = parts
        self.scene = o3d.t.geometry.RaycastingScene()
        for p in parts:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(p.vertices.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(p.faces.astype(np.int32))
            self.scene.add_triangles(mesh)
        self.is_object = np.array([p.is_object for p in parts])

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        """Rays (N, 3) + (N, 3) -> t (N,) (inf on a miss), part id (N,) (-1), unit normals (N, 3)
        facing the ray origin."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        miss = ~np.isfinite(t)
        gid[miss] = -1
        flip = np.sum(n * dirs, axis=1) > 0
        n[flip] *= -1
        return t, gid, n

    def color(self, pts: np.ndarray, gid: np.ndarray, normals: np.ndarray, bg) -> np.ndarray:
        """(N, 3) shaded colour of hits; ``bg`` where gid == -1."""
        out = np.empty((len(pts), 3), np.float32)
        out[:] = bg
        for i, p in enumerate(self.parts):
            sel = gid == i
            if sel.any():
                out[sel] = shade(albedo(p, pts[sel]), normals[sel])
        return out

    def object_mesh(self) -> o3d.geometry.TriangleMesh:
        return self._merge([p for p in self.parts if p.is_object])

    def full_mesh(self) -> o3d.geometry.TriangleMesh:
        return self._merge(self.parts)

    @staticmethod
    def _merge(parts: list[Part]) -> o3d.geometry.TriangleMesh:
        vs, fs, off = [], [], 0
        for p in parts:
            vs.append(p.vertices)
            fs.append(p.faces + off)
            off += len(p.vertices)
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.concatenate(vs)),
            o3d.utility.Vector3iVector(np.concatenate(fs)),
        )
        m.compute_vertex_normals()
        return m
