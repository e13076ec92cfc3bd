"""A run folder without training, for the viewer tests: a tiny synthetic DTU-like scene, its
config.json, Gaussians on the scene's sparse points (point_cloud.ply), a sphere mesh painted one
distinctive colour (mesh.ply) and optionally a crop.json. About a second to make."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

MAGENTA = (230, 20, 200)


def colored_sphere(center, radius: float, color=MAGENTA, resolution: int = 40):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=float(radius), resolution=resolution)
    m.translate(np.asarray(center, np.float64))
    m.compute_vertex_normals()
    m.paint_uniform_color(np.asarray(color, np.float64) / 255.0)
    return m


def make_tiny_run(root, *, color=MAGENTA, crop: bool = True, n_views: int = 8) -> Path:
    """``root/scene`` (the scene) and ``root/run`` (the run folder); returns the run folder."""
    import open3d as o3d

    from triags.data import load_scene
    from triags.data.synthetic import make_scene
    from triags.model.gaussians import GaussianModel
    from triags.train.config import build_config

    root = Path(root)
    scene_dir = make_scene(
        root / "scene",
        layout="dtu",
        seed=0,
        width=64,
        height=48,
        n_views=n_views,
        n_gt_points=2000,
        n_sparse_points=500,
    )
    scene = load_scene(scene_dir)
    run = root / "run"
    run.mkdir(parents=True, exist_ok=True)
    cfg = build_config("3dgs", "none", device="cpu")
    cfg.scene_path, cfg.scene_format = str(Path(scene_dir).resolve()), scene.format
    cfg.save(run / "config.json")
    GaussianModel.from_points(scene.points, scene.point_colors, sh_degree=0).save_ply(
        run / "point_cloud.ply"
    )
    c, r = np.asarray(scene.center), float(scene.radius)
    o3d.io.write_triangle_mesh(str(run / "mesh.ply"), colored_sphere(c, 0.6 * r, color))
    if crop:
        (run / "crop.json").write_text(
            json.dumps({"min": (c - r).tolist(), "max": (c + r).tolist(), "source": "auto"})
        )
    return run
