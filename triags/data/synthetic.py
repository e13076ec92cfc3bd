"""Ground-truth synthetic scenes, written in the real dataset formats.

Two layouts (``make_scene(layout=...)``):

* ``"dtu"``: ~49 views on a frontal spherical cap over a textured ground plane, written as a
  2DGS-style DTU folder: COLMAP text model in ``sparse/0/`` (sparse points sampled from visible
  surfaces, with real 2D tracks), ``images/``, ``mask/`` (object only) and an IDR ``cameras.npz``
  (``world_mat_i`` = K [R|t] in "millimetres", ``scale_mat_i`` mapping the normalised unit-sphere
  frame to them). Readable by both the COLMAP and the DTU reader.
* ``"blender"``: a full 360 capture of the object alone on a transparent background, written as
  a NeRF-Synthetic folder (``transforms_{train,val,test}.json``, RGBA PNGs).

Both also write ``gt_mesh.ply`` (the object), ``gt_scene_mesh.ply`` (object + ground, dtu only),
``gt_points.ply`` (dense points on the object's *visible* surface: ray hits from every view, so
hidden faces such as the parts' undersides are not in it), per-view z-depth ``depth/<view>.npy``
(0 = no surface) and ``normal/<view>.npy`` (world unit normals, float16), and ``meta.json`` (true
and written poses, scoring box, object sphere, ground plane, scale_mat, options).

Poses written to the dataset files can be perturbed (``pose_noise_deg``, ``pose_noise_trans``) to
emulate SfM error; images, depth and points always come from the true poses.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from PIL import Image

from ..cameras import look_at
from ..errors import ConfigError
from .colmap import write_colmap_text
from .common import write_points_ply
from .synthetic_geometry import OBJECT_FAMILIES, Caster, make_back_wall, make_ground, make_object

log = logging.getLogger("triags.data")

LAYOUTS = ("dtu", "blender")
GROUND_Z = -0.5
# normalised frame -> "millimetres" (DTU-like sizes: the unit sphere becomes ~300 mm)
SCALE_MAT = np.array(
    [[300.0, 0, 0, 12.5], [0, 300.0, 0, -31.0], [0, 0, 300.0, 612.0], [0, 0, 0, 1]]
)


# -- view layouts -----------------------------------------------------------------------------
def dtu_poses(
    n_views: int, rng, distance: float = 2.7, target=(0.0, 0.0, -0.2)
) -> list[np.ndarray]:
    """World-to-camera poses on a frontal cap: rows of elevation 18..62 deg, azimuth +-65 deg
    around -y, with a little seeded jitter (DTU's 49 views are a similar 7-row fan)."""
    rows = max(1, int(round(np.sqrt(n_views))))
    per = np.full(rows, n_views // rows)
    per[: n_views - per.sum()] += 1
    poses = []
    for r, n in enumerate(per):
        elev = np.deg2rad(18 + 44 * (r + 0.5) / rows)
        for k in range(n):
            az = np.deg2rad(-65 + 130 * (k + 0.5) / n) + rng.uniform(-0.03, 0.03)
            e = elev + rng.uniform(-0.02, 0.02)
            eye = np.array(target) + distance * np.array(
                [np.sin(az) * np.cos(e), -np.cos(az) * np.cos(e), np.sin(e)]
            )
            poses.append(look_at(eye, target).numpy())
    return poses


def sphere_poses(
    n: int, rng, radius: float, elev_range=(-25.0, 75.0), offset=0.0
) -> list[np.ndarray]:
    """Fibonacci-spiral poses over an elevation band, all looking at the origin."""
    i = np.arange(n) + 0.5
    lo, hi = np.sin(np.deg2rad(elev_range[0])), np.sin(np.deg2rad(elev_range[1]))
    s = lo + (hi - lo) * i / n
    az = i * np.pi * (3 - np.sqrt(5)) + offset + rng.uniform(0, 2 * np.pi)
    c = np.sqrt(1 - s**2)
    eyes = radius * np.stack([c * np.cos(az), c * np.sin(az), s], axis=1)
    return [look_at(e, np.zeros(3)).numpy() for e in eyes]


def ring_poses(n: int, radius: float, elev_deg: float, az0: float = 0.0) -> list[np.ndarray]:
    az = az0 + 2 * np.pi * np.arange(n) / n
    e = np.deg2rad(elev_deg)
    eyes = radius * np.stack(
        [np.cos(az) * np.cos(e), np.sin(az) * np.cos(e), np.full(n, np.sin(e))], axis=1
    )
    return [look_at(x, np.zeros(3)).numpy() for x in eyes]


def perturb(V: np.ndarray, rng, deg: float, trans: float) -> np.ndarray:
    """Rotate the camera by a random axis-angle (angle ~ N(0, deg)) about its centre and move the
    centre by N(0, trans) per axis."""
    if deg <= 0 and trans <= 0:
        return V.copy()
    R, t = V[:3, :3], V[:3, 3]
    C = -R.T @ t + rng.normal(0, trans, 3) * (trans > 0)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.normal(0, deg)) if deg > 0 else 0.0
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rn = np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx
    out = np.eye(4)
    out[:3, :3] = Rn @ R
    out[:3, 3] = -out[:3, :3] @ C
    return out


# -- rendering --------------------------------------------------------------------------------
def render_view(caster: Caster, K: np.ndarray, V: np.ndarray, W: int, H: int, ss: int, bg):
    """Ray-cast one view.

    Colour is shaded at the pixel centre; pixels next to a part boundary or a depth jump
    (``_edge_pixels``) are re-cast and shaded at ss x ss subsamples and box-filtered, which
    anti-aliases silhouettes at a fraction of the cost of supersampling everything (the
    texture's finest period is ~10 px at the default framing, so it needs no supersampling).

    Returns dict: rgb (H, W, 3) (misses show ``bg``), rgb_fg (H, W, 3) the mean colour of the
    object samples only (straight alpha), coverage (H, W) object fraction, depth (H, W) z-depth at
    the pixel centre (0 = miss), normal (H, W, 3) world normal at the centre, and the centre hits:
    hit_points (P, 3), hit_ids (P,), hit_normals (P, 3).
    """
    R = V[:3, :3]
    C = -R.T @ V[:3, 3]
    Kinv = np.linalg.inv(K)

    def rays(u, v):
        d_cam = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T  # z = 1, so t_hit is z-depth
        return np.broadcast_to(C, d_cam.shape).reshape(-1, 3), (d_cam @ R).reshape(-1, 3)

    uc, vc = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    o, d = rays(uc, vc)
    t, gid, n = caster.cast(o, d)
    hit = gid >= 0
    pts = o + np.where(hit, t, 0)[:, None] * d
    col_c = caster.color(pts, gid, n, bg)  # (HW, 3)
    is_obj = caster.is_object
    obj_c = hit & is_obj[np.maximum(gid, 0)]
    rgb = col_c.copy()
    fg = np.where(obj_c[:, None], col_c, 0.0)
    cov = obj_c.astype(np.float64)
    if ss > 1:
        edge = _edge_pixels(gid.reshape(H, W), np.where(hit, t, np.inf).reshape(H, W))
        if len(edge):
            off = (np.arange(ss) + 0.5) / ss
            ey, ex = np.divmod(edge, W)
            su = (ex[:, None, None] + off[None, None, :]).repeat(ss, 1)  # (E, ss, ss)
            sv = (ey[:, None, None] + off[None, :, None]).repeat(ss, 2)
            o2, d2 = rays(su.reshape(-1), sv.reshape(-1))
            t2, g2, n2 = caster.cast(o2, d2)
            p2 = o2 + np.where(g2 >= 0, t2, 0)[:, None] * d2
            ce = caster.color(p2, g2, n2, bg).reshape(len(edge), ss * ss, 3)
            g2 = g2.reshape(len(edge), ss * ss)
            obj2 = ((g2 >= 0) & is_obj[np.maximum(g2, 0)])[..., None]
            rgb[edge] = ce.mean(1)
            fg[edge] = (ce * obj2).sum(1) / np.maximum(obj2.sum(1), 1)
            cov[edge] = obj2[..., 0].mean(1)
    depth = np.where(hit, t, 0.0).reshape(H, W)
    normal = np.where(hit[:, None], n, 0.0).reshape(H, W, 3)
    return dict(
        rgb=rgb.reshape(H, W, 3),
        rgb_fg=fg.reshape(H, W, 3),
        coverage=cov.reshape(H, W),
        depth=depth,
        normal=normal,
        hit_points=pts[hit],
        hit_ids=gid[hit],
        hit_normals=n[hit],
    )


def _edge_pixels(gid: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Flat indices of pixels whose 8-neighbourhood holds another part or a depth jump > 2%:
    the only pixels supersampling changes (silhouettes, part boundaries, self-occlusions)."""
    H, W = gid.shape
    g = np.pad(gid, 1, mode="edge")
    d = np.pad(depth, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            gn, dn = g[dy : dy + H, dx : dx + W], d[dy : dy + H, dx : dx + W]
            with np.errstate(invalid="ignore"):
                jump = np.abs(dn - depth) > 0.02 * np.minimum(dn, depth)
            edge |= (gn != gid) | jump
    return np.flatnonzero(edge)


def _bounding_sphere(parts) -> tuple[np.ndarray, float]:
    v = np.concatenate([p.vertices for p in parts if p.is_object])
    c = 0.5 * (v.min(0) + v.max(0))
    return c, float(np.linalg.norm(v - c, axis=1).max())


def _save_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(np.round(arr * 255), 0, 255).astype(np.uint8)).save(
        path, compress_level=1
    )


def _visible_tracks(pts: np.ndarray, Ks, Vs, depths, W, H, min_views=2, rtol=0.01):
    """Per point, the views that see it (projects inside, agrees with that view's depth)."""
    tracks = [[] for _ in range(len(pts))]
    for vi, (K, V, D) in enumerate(zip(Ks, Vs, depths)):
        Xc = pts @ V[:3, :3].T + V[:3, 3]
        z = Xc[:, 2]
        uv = (Xc @ K.T)[:, :2] / np.maximum(z, 1e-9)[:, None]
        ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 1e-6) & (ix >= 0) & (iy >= 0) & (ix < W) & (iy < H)
        dz = np.full(len(pts), np.inf)
        dz[ok] = D[iy[ok], ix[ok]]
        ok &= np.abs(dz - z) < rtol * z
        for i in np.nonzero(ok)[0]:
            tracks[i].append((vi, uv[i]))
    keep = [i for i, t in enumerate(tracks) if len(t) >= min_views]
    return keep, [tracks[i] for i in keep]


def _atomic_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def make_scene(
    out_dir,
    layout: str = "dtu",
    seed: int = 0,
    width: int = 200,
    height: int = 150,
    n_views: int | None = None,
    n_test: int | None = None,
    supersample: int = 2,
    n_sparse_points: int = 4000,
    n_gt_points: int = 200_000,
    principal_offset=(1.5, -1.0),
    pose_noise_deg: float = 0.0,
    pose_noise_trans: float = 0.0,
    write_normals: bool = True,
    sparse_on: str = "near",
    objects: str = "tabletop",
    ground_texture: float = 1.0,
    back_wall: bool = False,
) -> Path:
    """Write a synthetic scene with exact ground truth to ``out_dir``; returns its Path.

    Args:
        layout: "dtu" (49 frontal views over a ground plane, COLMAP + DTU files) or "blender"
            (360 capture, transparent background, transforms_{train,val,test}.json).
        seed: drives the object's shapes, textures and the camera jitter.
        width, height: image size in pixels.
        n_views: number of (training) views: default 49 (dtu) or 100 (blender).
        n_test: Blender test views on a ring (default max(8, n_views // 4)); val = min(8, n_test).
        supersample: ss x ss rays per pixel for anti-aliased colour and soft alpha.
        principal_offset: (dx, dy) pixels added to the image centre for cx, cy (dtu/COLMAP
            only: the Blender format cannot express an off-centre principal point).
        pose_noise_deg / pose_noise_trans: std of the rotation (degrees) and camera-centre
            (scene units) noise put on the *written* poses.
        sparse_on: where the SfM-like points lie: "near" (the objects and the ground near
            them) or "object" (the objects only, as SfM gives on an object-focused capture
            whose ground has too little texture to match).
        objects: the object family (``synthetic_geometry.OBJECT_FAMILIES``): "tabletop" (five
            small parts), "statue" (one tall figure on a plinth) or "blocks" (boxes and
            cylinders, one stacked).
        ground_texture: strength of the ground's (and the wall's) texture, 0 (plain colour) to
            1 (the full pattern): how much a view's pixels there can be matched (dtu only).
        back_wall: a textured wall behind the objects (dtu only): background at a second depth.
    """
    if layout not in LAYOUTS:
        raise ConfigError(f"unknown synthetic layout {layout!r} (choose {' or '.join(LAYOUTS)})")
    if sparse_on not in ("near", "object"):
        raise ConfigError(f"sparse_on must be 'near' or 'object', got {sparse_on!r}")
    if objects not in OBJECT_FAMILIES:
        raise ConfigError(
            f"unknown object family {objects!r} (choose {', '.join(OBJECT_FAMILIES)})"
        )
    if not 0.0 <= float(ground_texture) <= 1.0:
        raise ConfigError(f"ground_texture must be in [0, 1], got {ground_texture}")
    if width < 8 or height < 8 or supersample < 1:
        raise ConfigError(f"synthetic image size must be at least 8x8, got {width}x{height}")
    if n_views is not None and int(n_views) < 1:
        raise ConfigError(f"n_views must be >= 1, got {n_views}")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    parts = make_object(rng, GROUND_Z, objects)
    if layout == "dtu":
        parts.append(make_ground(rng, GROUND_Z))
        if back_wall:
            # its own stream: the cameras and the ground stay those of the wall-less scene
            parts.append(make_back_wall(np.random.default_rng(seed + 104729), GROUND_Z))
        for p in parts:
            if not p.is_object:
                p.texture = float(ground_texture)
        n_views = 49 if n_views is None else int(n_views)
        c_obj, r_obj = _bounding_sphere(parts)
        dist = 2.4
        poses = {"train": dtu_poses(n_views, rng, dist, target=c_obj)}
        # the object's bounding sphere just fills the image height (it is a loose bound)
        f = 0.5 * height / np.tan(np.arcsin(min(r_obj / dist, 0.9)))
        bg = np.zeros(3)
    else:
        scale = 1.6  # NeRF-Synthetic objects fill about [-1.5, 1.5]^3
        for p in parts:
            p.vertices = (p.vertices - np.array([0, 0, GROUND_Z / 2])) * scale
        n_views = 100 if n_views is None else int(n_views)
        n_test = max(8, n_views // 4) if n_test is None else int(n_test)
        radius = 4.03
        poses = {
            "train": sphere_poses(n_views, rng, radius),
            "val": ring_poses(min(8, n_test), radius, 15.0, az0=0.3),
            "test": ring_poses(n_test, radius, 30.0),
        }
        f = 0.5 * width / np.tan(0.5 * 0.6911112070083618)
        bg = np.zeros(3)
    caster = Caster(parts)
    cx, cy = width / 2, height / 2
    if layout == "dtu":
        cx, cy = cx + principal_offset[0], cy + principal_offset[1]
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    noise_rng = np.random.default_rng(seed + 7919)
    n_total = sum(len(v) for v in poses.values())
    # per-view sample budgets keep memory bounded for big captures (nothing full-size is kept
    # beyond the current view except the dtu depth maps the sparse tracks need)
    gt_per_view = int(np.ceil(2 * n_gt_points / n_total))
    sp_per_view = int(np.ceil(4 * n_sparse_points / n_total))
    meta_views, views = [], []
    gt_pts, gt_nrm, sp = [], [], []
    for split, plist in poses.items():
        for i, V in enumerate(plist):
            name = f"{i:06d}.png" if layout == "dtu" else f"{split}/r_{i}"
            r = render_view(caster, K, V, width, height, supersample, bg)
            written = perturb(V, noise_rng, pose_noise_deg, pose_noise_trans)
            views.append(
                {
                    "name": name,
                    "split": split,
                    "true": V,
                    "written": written,
                    "depth": r["depth"].astype(np.float32) if layout == "dtu" else None,
                }
            )
            if layout == "dtu":
                _save_png(out / "images" / name, r["rgb"])
                _save_png(out / "mask" / name, (r["coverage"] > 0.5).astype(np.float32))
            else:
                cov = r["coverage"][..., None]
                _save_png(out / f"{name}.png", np.concatenate([r["rgb_fg"] * (cov > 0), cov], -1))
            objsel = np.flatnonzero(caster.is_object[r["hit_ids"]])
            objsel = rng.choice(objsel, min(len(objsel), gt_per_view), replace=False)
            gt_pts.append(r["hit_points"][objsel])
            gt_nrm.append(r["hit_normals"][objsel])
            # sparse-point candidates: visible object and nearby-ground samples
            if sparse_on == "object":
                near = np.flatnonzero(caster.is_object[r["hit_ids"]])
            else:
                near = np.flatnonzero(np.linalg.norm(r["hit_points"][:, :2], axis=1) < 1.2)
            near = rng.choice(near, min(len(near), sp_per_view), replace=False)
            sp.append((r["hit_points"][near], r["hit_ids"][near], r["hit_normals"][near]))
            stem = Path(name).with_suffix("").as_posix()
            (out / "depth" / stem).parent.mkdir(parents=True, exist_ok=True)
            np.save(out / "depth" / f"{stem}.npy", r["depth"].astype(np.float32))
            if write_normals:
                (out / "normal" / stem).parent.mkdir(parents=True, exist_ok=True)
                np.save(out / "normal" / f"{stem}.npy", r["normal"].astype(np.float16))
            meta_views.append(
                {
                    "name": name,
                    "split": split,
                    "viewmat_true": V.tolist(),
                    "viewmat_written": written.tolist(),
                    "depth": f"depth/{stem}.npy",
                    "normal": f"normal/{stem}.npy" if write_normals else None,
                }
            )
    # -- ground truth geometry
    obj_mesh = caster.object_mesh()
    o3d.io.write_triangle_mesh(str(out / "gt_mesh.ply"), obj_mesh)
    if layout == "dtu":
        o3d.io.write_triangle_mesh(str(out / "gt_scene_mesh.ply"), caster.full_mesh())
    vis = np.concatenate(gt_pts)
    vis_n = np.concatenate(gt_nrm)
    if len(vis) > n_gt_points:
        sel = rng.choice(len(vis), n_gt_points, replace=False)
        vis, vis_n = vis[sel], vis_n[sel]
    write_points_ply(out / "gt_points.ply", vis, normals=vis_n)
    verts = np.asarray(obj_mesh.vertices)
    lo, hi = verts.min(0), verts.max(0)
    pad = 0.05 * (hi - lo).max()
    box = (lo - pad, hi + pad)
    if layout == "dtu":
        # start the box just above the ground so the table is not scored (GT points are the
        # object only); this drops the parts' lowest centimetre, which the ground hides anyway
        box[0][2] = GROUND_Z + 0.01
    sphere_c, sphere_r = _bounding_sphere(parts)
    meta = {
        "generator": "triags.data.synthetic",
        "layout": layout,
        "seed": seed,
        "width": width,
        "height": height,
        "K": K.tolist(),
        "supersample": supersample,
        "pose_noise_deg": pose_noise_deg,
        "sparse_on": sparse_on,
        "objects": objects,
        "ground_texture": float(ground_texture),
        "back_wall": bool(back_wall),
        "pose_noise_trans": pose_noise_trans,
        "scoring_box": [box[0].tolist(), box[1].tolist()],
        "object_bbox": [lo.tolist(), hi.tolist()],
        "object_sphere": {"center": sphere_c.tolist(), "radius": sphere_r},
        "parts": [p.name for p in parts],
        "ground_plane": [0.0, 0.0, 1.0, -GROUND_Z] if layout == "dtu" else None,
        "background": bg.tolist(),
        "views": meta_views,
        "files": {"gt_mesh": "gt_mesh.ply", "gt_points": "gt_points.ply", "depth_dir": "depth"},
    }
    if layout == "dtu":
        _write_dtu(out, caster, views, sp, K, width, height, rng, n_sparse_points, meta)
    else:
        _write_blender(out, views, K, width)
    meta["seconds"] = round(time.perf_counter() - t0, 3)
    _atomic_json(out / "meta.json", meta)
    log.info(
        "synthetic %s scene (seed %d, %d views, %dx%d) written to %s in %.1f s",
        layout,
        seed,
        len(views),
        width,
        height,
        out,
        meta["seconds"],
    )
    return out


def exact_depth_paths(scene_dir) -> dict[str, Path]:
    """The exact z-depth map (``.npy``, 0 = no surface) of every view of a scene ``make_scene``
    wrote, by view name. Raises a DatasetError naming the folder when it holds none."""
    from ..errors import DatasetError

    scene_dir = Path(scene_dir)
    meta = scene_dir / "meta.json"
    try:
        views = json.loads(meta.read_text())["views"]
    except (OSError, ValueError, KeyError) as e:
        raise DatasetError(f"{meta}: not a synthetic scene's meta.json ({e})") from None
    out = {v["name"]: scene_dir / v["depth"] for v in views if v.get("depth")}
    if not out:
        raise DatasetError(f"{scene_dir}: this synthetic scene has no exact depth maps")
    return out


def _write_dtu(
    out: Path, caster: Caster, views: list, sp: list, K, W, H, rng, n_sparse, meta
) -> None:
    """COLMAP text model with SfM-like sparse points (surface samples seen by >= 2 views, with
    their true 2D observations), IDR cameras.npz, and the DTU entries of the metadata."""
    names = [v["name"] for v in views]
    allp = np.concatenate([c[0] for c in sp])
    alli = np.concatenate([c[1] for c in sp])
    alln = np.concatenate([c[2] for c in sp])
    cand = rng.choice(len(allp), min(len(allp), 2 * n_sparse), replace=False)
    keep, tracks = _visible_tracks(
        allp[cand], [K] * len(names), [v["true"] for v in views], [v["depth"] for v in views], W, H
    )
    keep, tracks = keep[:n_sparse], tracks[:n_sparse]
    pts = allp[cand][keep]
    cols = caster.color(pts, alli[cand][keep], alln[cand][keep], np.zeros(3))
    written = [(v["name"], v["written"]) for v in views]
    write_colmap_text(
        out / "sparse" / "0",
        ("PINHOLE", W, H, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
        written,
        pts,
        cols,
        tracks,
        errors=np.full(len(pts), 0.3),
    )
    # IDR cameras.npz: world_mat maps "mm" world points to pixels; P_norm = world_mat @ scale_mat
    K4 = np.eye(4)
    K4[:3, :3] = K
    S = SCALE_MAT
    npz = {}
    for i, (_, Vw) in enumerate(written):
        npz[f"world_mat_{i}"] = K4 @ Vw @ np.linalg.inv(S)
        npz[f"scale_mat_{i}"] = S.copy()
    np.savez(out / "cameras.npz", **npz)
    lo, hi = np.array(meta["scoring_box"][0]), np.array(meta["scoring_box"][1])
    meta["scale_mat"] = S.tolist()
    meta["scoring_box_mm"] = [
        (lo * S[0, 0] + S[:3, 3]).tolist(),
        (hi * S[0, 0] + S[:3, 3]).tolist(),
    ]
    meta["files"].update(
        {
            "gt_scene_mesh": "gt_scene_mesh.ply",
            "cameras_npz": "cameras.npz",
            "colmap": "sparse/0",
            "images": "images",
            "masks": "mask",
        }
    )
    meta["n_sparse_points"] = int(len(pts))


def _write_blender(out: Path, views: list, K, W) -> None:
    angle_x = float(2 * np.arctan(W / (2 * K[0, 0])))
    frames = {"train": [], "val": [], "test": []}
    for v in views:
        c2w = np.linalg.inv(v["written"])
        c2w[:3, 1:3] *= -1  # OpenCV -> OpenGL/Blender camera axes
        frames[v["split"]].append(
            {"file_path": f"./{v['name']}", "rotation": 0.0, "transform_matrix": c2w.tolist()}
        )
    for split, fr in frames.items():
        _atomic_json(out / f"transforms_{split}.json", {"camera_angle_x": angle_x, "frames": fr})
