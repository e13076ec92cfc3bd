"""From a trained model to ``mesh.ply``: render the median depth of every training view, fuse it.

Depth is kept where alpha > ``alpha_threshold`` (0.5) and, when the scene has masks, inside the
mask (as 2DGS / RaDe-GS fuse); with ``spread_max_rel`` only where the median and expected depths
agree (one layer on the ray). Colour comes from the same render. Bounded by the cameras' focus
sphere unless ``MeshConfig.unbounded``. With masks, vertices outside the masks' visual hull are
then carved away (``carve.py``, ``MeshConfig.carve``): a zero depth does not carve in a TSDF.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
import torch

from ..outputs import atomic_write
from ..render import render_camera
from .tsdf import TSDFParams, clean_mesh, crop_to_sphere, fuse, fuse_contracted, mesh_bounds

__all__ = ["extract_mesh", "params_for_scene"]

log = logging.getLogger("triags.mesh")


def params_for_scene(scene, mesh_cfg, crop=None) -> TSDFParams:
    """TSDF settings from a ``MeshConfig`` and the scene's scale (focus point, object radius);
    with a ``CropBox`` the box's centre and enclosing sphere take the place of the scene's, and
    depth is truncated at the box's farthest corner from any camera."""
    depth_trunc = mesh_cfg.depth_trunc
    if crop is not None and depth_trunc is None:
        corners = np.array(
            [[(crop.lo, crop.hi)[(i >> k) & 1][k] for k in range(3)] for i in range(8)]
        )
        from ..cameras import camera_center

        cams = camera_center(torch.stack([c.viewmat.double().cpu() for c in scene.train_cameras]))
        depth_trunc = float(np.linalg.norm(cams.numpy()[:, None] - corners[None], axis=-1).max())
    return mesh_bounds(
        scene.train_cameras,
        center=scene.center if crop is None else crop.center,
        object_radius=scene.radius if crop is None else crop.radius,
        voxel_size=mesh_cfg.voxel_size,
        sdf_trunc=mesh_cfg.sdf_trunc,
        depth_trunc=depth_trunc,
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
    masks: bool | None = None,
    crop=None,
):
    """Fuse the model's median depth over ``scene.train_cameras`` (or ``cameras``: the same
    views with refined poses). ``masks``: use the scene's masks, when it has any, to bound the
    fusion and carve (True or None); False: never (``mask_mode`` off).

    Returns ``(mesh, info)``: a legacy Open3D ``TriangleMesh`` and a dict with the fusion
    parameters, vertex/triangle counts and the number of views used. Writes ``out_path`` if given.
    ``crop``: a ``CropBox``: depth whose point falls outside it is not fused, and the mesh is
    cut to it (instead of the focus sphere).
    """
    from tqdm import tqdm

    if crop is not None and mesh_cfg.unbounded:
        log.info("crop box given: fusing the box, not the contracted unbounded scene")
        mesh_cfg = replace(mesh_cfg, unbounded=False)
    params = params_for_scene(scene, mesh_cfg, crop)
    cams = list(scene.train_cameras if cameras is None else cameras)
    bg = scene.background
    use_masks = scene.has_masks() if hasattr(scene, "has_masks") and masks is not False else False

    spread = float(getattr(mesh_cfg, "spread_max_rel", 0.0) or 0.0)
    layered = [0, 0]  # pixels the single-layer gate dropped, of those it was asked about

    def rendered():
        for cam in tqdm(
            cams,
            desc="mesh: render depth" if checked else "mesh: fuse depth",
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
            if spread > 0:
                expected = r.depth[..., 0].cpu().numpy()
                one = np.abs(expected - depth) <= spread * np.maximum(depth, 1e-12)
                layered[0] += int((keep & ~one).sum())
                layered[1] += int(keep.sum())
                keep &= one
            if use_masks:
                m = scene.mask(cam)
                if m is not None:
                    keep &= m.cpu().numpy().astype(bool)
            if crop is not None:
                keep &= _inside_box(cam, depth, crop)
            depth[~keep] = 0.0
            rgb = r.color.clamp(0, 1).cpu().numpy() if mesh_cfg.color else None
            yield cam, depth, rgb

    checked = int(getattr(mesh_cfg, "consistency_views", 0) or 0) > 0
    dropped = 0

    def frames():
        nonlocal dropped
        if not checked:
            yield from rendered()
            return
        # every view's depth first: a pixel is fused only where its neighbours confirm it
        from ..losses.neighbors import select_neighbors
        from .consistency import consistent_masks

        views = list(rendered())
        nbrs = select_neighbors(cams, scene.extent, k=mesh_cfg.consistency_k)
        masks = consistent_masks(
            cams,
            [d for _, d, _ in views],
            nbrs,
            rel_tol=mesh_cfg.consistency_tol,
            min_views=mesh_cfg.consistency_views,
        )
        for (cam, depth, rgb), ok in zip(views, masks):
            dropped += int(((depth > 0) & ~ok).sum())
            yield cam, np.where(ok, depth, 0.0).astype(depth.dtype), rgb

    if params.unbounded:
        # 360 scenes: dense TSDF over the contracted cube (no colour, no sphere crop)
        mesh = fuse_contracted(
            frames(), params.center, params.radius, resolution=min(mesh_cfg.resolution, 192)
        )
    else:
        mesh = fuse(frames(), params, color=mesh_cfg.color)
    n_raw = len(mesh.triangles)
    if crop is not None:
        mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(crop.lo, crop.hi))
    elif params.center is not None and not params.unbounded:
        crop_to_sphere(mesh, params.center, params.radius)
    carved = 0
    if use_masks and getattr(mesh_cfg, "carve", True):
        from .carve import carve_mesh

        margin = getattr(mesh_cfg, "carve_margin", 2.0)
        carved = carve_mesh(mesh, cams, [scene.mask(c) for c in cams], margin=margin)
    mesh = clean_mesh(
        mesh, num_cluster=mesh_cfg.num_cluster, min_triangles=mesh_cfg.min_cluster_triangles
    )
    info = {
        "tsdf": params.to_dict(),
        "views": len(cams),
        "masks": bool(use_masks),
        "crop": None if crop is None else crop.to_dict(),
        "carved_vertices": carved,
        "inconsistent_pixels": dropped,
        "layered_pixels": layered[0],
        "triangles_raw": int(n_raw),
        "triangles": int(len(mesh.triangles)),
        "vertices": int(len(mesh.vertices)),
    }
    if spread > 0 and layered[0] > 0.5 * max(layered[1], 1):
        log.warning(
            "mesh.spread_max_rel %g left out %.0f%% of the rendered pixels (their median and "
            "expected depths part): this model's surfaces are not single-layer at that "
            "tolerance; raise it or turn it off",
            spread,
            100.0 * layered[0] / layered[1],
        )
    if len(mesh.triangles) == 0:
        log.warning(
            "TSDF fusion produced an empty mesh (no depth above alpha %.2f inside the bounds)",
            mesh_cfg.alpha_threshold,
        )
    if out_path is not None:
        atomic_write(out_path, lambda p: o3d.io.write_triangle_mesh(str(p), mesh), "mesh")
    return mesh, info


def _inside_box(cam, depth: np.ndarray, crop) -> np.ndarray:
    """(H, W) bool: the pixel's depth point lies in the crop box."""
    from ..cameras import backproject_depth

    d = torch.from_numpy(depth).double()
    pts = backproject_depth(d, cam.K.double().cpu(), cam.viewmat.double().cpu())
    return crop.contains(pts.reshape(-1, 3).numpy()).reshape(depth.shape)


def mesh_extent(mesh) -> tuple[np.ndarray, float]:
    v = np.asarray(mesh.vertices)
    if len(v) == 0:
        return np.zeros(3), 1.0
    lo, hi = v.min(0), v.max(0)
    return (lo + hi) / 2, float(np.linalg.norm(hi - lo) / 2)
