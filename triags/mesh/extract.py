"""From a trained model to ``mesh.ply``: render the median depth of every training view, fuse it.

Depth is kept where alpha > ``alpha_threshold`` (0.5) and, when the scene has masks, inside the
mask (as 2DGS / RaDe-GS fuse); colour comes from the same render. Bounded by the cameras' focus sphere unless
``MeshConfig.unbounded``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from ..outputs import atomic_write
from ..render import render_camera
from .tsdf import TSDFParams, clean_mesh, crop_to_sphere, fuse, fuse_contracted, mesh_bounds

__all__ = ["extract_mesh", "params_for_scene"]

log = logging.getLogger("triags.mesh")


def params_for_scene(scene, mesh_cfg) -> TSDFParams:
    """TSDF settings from a ``MeshConfig`` and the scene's scale (focus point, object radius)."""
    return mesh_bounds(
        scene.train_cameras,
        center=scene.center,
        object_radius=scene.radius,
        voxel_size=mesh_cfg.voxel_size,
        sdf_trunc=mesh_cfg.sdf_trunc,
        depth_trunc=mesh_cfg.depth_trunc,
        resolution=mesh_cfg.resolution,
        unbounded=mesh_cfg.unbounded,
        extent=scene.extent,
    )


def extract_mesh(
    model,
    scene,
    mesh_cfg,
    *,
    backend: str = "auto",
    kernel_size: float = 0.0,
    use_filter_3d: bool = True,
    progress: bool = False,
    out_path: str | Path | None = None,
    cameras=None,
):
    """Fuse the model's median depth over ``scene.train_cameras`` (or ``cameras``: the same
    views with refined poses).

    Returns ``(mesh, info)``: a legacy Open3D ``TriangleMesh`` and a dict with the fusion
    parameters, vertex/triangle counts and the number of views used. Writes ``out_path`` if given.
    """
    from tqdm import tqdm

    params = params_for_scene(scene, mesh_cfg)
    cams = list(scene.train_cameras if cameras is None else cameras)
    bg = scene.background
    use_masks = scene.has_masks() if hasattr(scene, "has_masks") else False

    def frames():
        for cam in tqdm(
            cams,
            desc="mesh: fuse depth",
            disable=not progress,
            unit="view",
            dynamic_ncols=True,
        ):
            with torch.no_grad():
                r = render_camera(
                    model.render_inputs(use_filter_3d=use_filter_3d),
                    cam,
                    bg,
                    backend=backend,
                    kernel_size=kernel_size,
                )
            depth = r.median_depth[..., 0].cpu().numpy().copy()
            keep = r.alpha[..., 0].cpu().numpy() > mesh_cfg.alpha_threshold
            if use_masks:
                m = scene.mask(cam)
                if m is not None:
                    keep &= m.cpu().numpy().astype(bool)
            depth[~keep] = 0.0
            rgb = r.color.clamp(0, 1).cpu().numpy() if mesh_cfg.color else None
            yield cam, depth, rgb

    if params.unbounded:
        # 360 scenes: dense TSDF over the contracted cube (no colour, no sphere crop)
        mesh = fuse_contracted(
            frames(), params.center, params.radius, resolution=min(mesh_cfg.resolution, 192)
        )
    else:
        mesh = fuse(frames(), params, color=mesh_cfg.color)
    n_raw = len(mesh.triangles)
    if params.center is not None and not params.unbounded:
        crop_to_sphere(mesh, params.center, params.radius)
    mesh = clean_mesh(
        mesh, num_cluster=mesh_cfg.num_cluster, min_triangles=mesh_cfg.min_cluster_triangles
    )
    info = {
        "tsdf": params.to_dict(),
        "views": len(cams),
        "masks": bool(use_masks),
        "triangles_raw": int(n_raw),
        "triangles": int(len(mesh.triangles)),
        "vertices": int(len(mesh.vertices)),
    }
    if len(mesh.triangles) == 0:
        log.warning(
            "TSDF fusion produced an empty mesh (no depth above alpha %.2f inside the bounds)",
            mesh_cfg.alpha_threshold,
        )
    if out_path is not None:
        atomic_write(out_path, lambda p: o3d.io.write_triangle_mesh(str(p), mesh), "mesh")
    return mesh, info


def mesh_extent(mesh) -> tuple[np.ndarray, float]:
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return np.zeros(3), 1.0
    lo, hi = v.min(0), v.max(0)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
