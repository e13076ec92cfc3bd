"""A run's mesh and Gaussians as files other programs open: OBJ (+ MTL + PNG), GLB, coloured
PLY and antimatter15's ``.splat``.

The pieces, each usable on its own:

* :func:`decimate` -- Open3D quadric decimation to a face budget, vertex colours kept.
* :func:`uv_atlas` -- an xatlas parametrisation (charts packed into one square atlas).
* :func:`rasterize_uv` -- the texture-space rasterisation: which triangle covers each texel, and
  where (barycentrics), vectorised over triangles.
* :func:`bake_texture` -- a texture baked from posed photographs: per texel the surface point,
  the views that see it (depth test against the mesh's own depth map in each view), weights
  ``cos^2`` of the angle between the surface normal and the view ray, the best few views
  blended, the charts dilated into the gutter; texels no view sees take the vertex colour.
  :func:`triags.mesh.texture.fit_texture` then refines it by least squares against the photos.
* writers: :func:`write_obj`, :func:`write_glb`, :func:`write_ply` (trimesh), :func:`write_splat`
  (numpy), each output written atomically (:mod:`triags.outputs`).

Axes and units. Every file holds the scene's own world coordinates, unchanged: the frame of the
camera poses the run was trained on (for COLMAP input, COLMAP's world frame; triags' cameras
follow OpenCV's axes, see :mod:`triags.cameras`), in the reconstruction's units (metres only if
the capture was scaled to metres). Nothing is rotated to a Y-up or Z-up convention, because the
scene's up direction is not known. glTF declares +Y up and metres; a GLB from here says in its
``extras`` that its coordinates are the scene's instead (:data:`AXES_NOTE`); OBJ and PLY say so
in a comment line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetError
from ..outputs import atomic_write

__all__ = [
    "FORMATS",
    "AXES_NOTE",
    "SPLAT_DTYPE",
    "load_mesh",
    "vertex_colors",
    "vertex_normals",
    "colored_mesh",
    "decimate",
    "uv_atlas",
    "rasterize_uv",
    "mesh_depth",
    "bake_texture",
    "BakedTexture",
    "textured_mesh",
    "write_obj",
    "write_glb",
    "write_ply",
    "splat_records",
    "write_splat",
    "read_splat",
]

log = logging.getLogger("triags.mesh")

FORMATS = ("obj", "glb", "ply", "splat")

AXES_NOTE = (
    "coordinates are the scene's own world frame, unchanged: the axes of the camera poses the "
    "run was trained on (COLMAP's world frame for COLMAP input; cameras in OpenCV axes), not "
    "rotated to Y-up or Z-up; units are the reconstruction's (metres only if the capture was "
    "scaled to metres)"
)


# -- meshes ------------------------------------------------------------------------------------
def load_mesh(path):
    """A triangle mesh file as a ``trimesh.Trimesh`` (vertex order kept, vertex colours if any).

    Raises DatasetError naming the file when it is missing, unreadable or has no triangles."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as e:
        raise DatasetError(f"{path}: not a readable mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DatasetError(f"{path}: the mesh has no triangles")
    return mesh


def vertex_colors(mesh) -> np.ndarray | None:
    """(N, 3) float RGB in [0, 1] of a trimesh's vertex colours, None when it has none."""
    vis = mesh.visual
    if getattr(vis, "kind", None) != "vertex":
        return None
    return np.asarray(vis.vertex_colors, np.float64)[:, :3] / 255.0


def colored_mesh(vertices, faces, colors=None, normals=None):
    """A ``trimesh.Trimesh`` (vertex order kept) with optional (N, 3) colours in [0, 1] and
    vertex normals."""
    import trimesh

    m = trimesh.Trimesh(
        np.asarray(vertices, np.float64),
        np.asarray(faces, np.int64),
        vertex_colors=None if colors is None else _u8(colors),
        process=False,
    )
    if normals is not None:
        m.vertex_normals = np.asarray(normals, np.float64)
    return m


def _u8(colors) -> np.ndarray:
    return np.round(np.clip(np.asarray(colors, np.float64), 0, 1) * 255).astype(np.uint8)


def decimate(mesh, faces: int):
    """``mesh`` (a ``trimesh.Trimesh``) reduced to about ``faces`` triangles by Open3D's quadric
    error decimation, vertex colours kept (interpolated by the collapses); degenerate triangles
    and unreferenced vertices removed. A mesh already at or under ``faces`` comes back as is.
    """
    import open3d as o3d

    faces = int(faces)
    if faces <= 0:
        raise ConfigError(f"the face budget must be a positive number of triangles, got {faces}")
    if faces >= len(mesh.faces):
        return mesh
    om = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    cols = vertex_colors(mesh)
    if cols is not None:
        om.vertex_colors = o3d.utility.Vector3dVector(cols)
    out = om.simplify_quadric_decimation(target_number_of_triangles=faces)
    out.remove_degenerate_triangles()
    out.remove_unreferenced_vertices()
    return colored_mesh(
        np.asarray(out.vertices),
        np.asarray(out.triangles),
        np.asarray(out.vertex_colors) if cols is not None and out.has_vertex_colors() else None,
    )


def uv_atlas(vertices, faces, *, size: int | None = None, padding: int = 4):
    """An xatlas parametrisation of the mesh: charts cut, flattened and packed into one atlas.

    Vertices on chart seams are duplicated, so the result has its own vertex list.

    Args:
        vertices: (N, 3); faces: (M, 3).
        size: the texture size the atlas is meant for (sets xatlas' texel density); None lets
            xatlas pick (about 1024).
        padding: texels of gutter xatlas leaves around each chart (at its own resolution).
    Returns:
        ``(vertices (N', 3), faces (M, 3), uvs (N', 2) in [0, 1], vmapping (N',))`` where
        ``vmapping[i]`` is the input vertex that new vertex ``i`` copies. Face ``j`` of the
        output is face ``j`` of the input.
    """
    import xatlas

    V = np.ascontiguousarray(vertices, np.float32)
    F = np.ascontiguousarray(faces, np.uint32)
    atlas = xatlas.Atlas()
    atlas.add_mesh(V, F)
    pack = xatlas.PackOptions()
    if size:
        pack.resolution = int(size)
    pack.padding = int(padding)
    pack.bilinear = True
    atlas.generate(pack_options=pack)
    if atlas.atlas_count != 1:
        raise ConfigError(
            f"the UV atlas came out as {atlas.atlas_count} pages, not one; use fewer faces "
            f"(--faces) or a larger texture"
        )
    vmapping, idx, uvs = atlas[0]
    vmapping = vmapping.astype(np.int64)
    return (
        np.asarray(vertices, np.float64)[vmapping],
        idx.astype(np.int64),
        uvs.astype(np.float64),
        vmapping,
    )


def rasterize_uv(uvs, faces, size: int, chunk: int = 1 << 20):
    """Which triangle covers each texel of a ``size x size`` texture, and where.

    Texture convention (OBJ's and, through trimesh, glTF's): ``u`` runs left to right, ``v``
    bottom to top, image row 0 is the top; texel ``(row j, column i)`` has its centre at
    ``u = (i + 0.5) / size``, ``v = 1 - (j + 0.5) / size``. A texel belongs to a triangle when
    its centre lies inside the triangle (edges included; on a shared edge either one).

    Returns ``tri`` (size, size) int32 (-1: no triangle) and ``bary`` (size, size, 3) float32,
    the centre's barycentric coordinates in that triangle (weights of its three corners).
    """
    S = int(size)
    uv = np.asarray(uvs, np.float64)
    F = np.asarray(faces, np.int64)
    xy = np.stack([uv[:, 0] * S, (1.0 - uv[:, 1]) * S], axis=-1)[F]  # (M, 3, 2) texel coords
    lo = np.clip(np.ceil(xy.min(1) - 0.5), 0, S - 1).astype(np.int64)
    hi = np.clip(np.floor(xy.max(1) - 0.5), 0, S - 1).astype(np.int64)
    ext = np.maximum(hi - lo + 1, 0)
    x0, y0 = xy[:, 0, 0], xy[:, 0, 1]
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    n = ext[:, 0] * ext[:, 1]
    n[np.abs(area) < 1e-12] = 0  # zero-area charts (degenerate triangles) cover nothing
    tri = np.full((S, S), -1, np.int32)
    bary = np.zeros((S, S, 3), np.float32)
    todo = np.flatnonzero(n)
    csum = np.cumsum(n[todo])
    start = 0
    while start < len(todo):
        # triangles whose candidate texels fit the chunk (at least one triangle)
        base = csum[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(csum, base + chunk, side="right")))
        t = todo[start:stop]
        cnt = n[t]
        rep = np.repeat(np.arange(len(t)), cnt)
        off = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = ext[t, 0][rep]
        ix = lo[t, 0][rep] + off % w
        iy = lo[t, 1][rep] + off // w
        tt = t[rep]
        px = ix + 0.5 - x0[tt]
        py = iy + 0.5 - y0[tt]
        a = area[tt]
        b1 = (px * e2[tt, 1] - py * e2[tt, 0]) / a
        b2 = (e1[tt, 0] * py - e1[tt, 1] * px) / a
        b0 = 1.0 - b1 - b2
        ok = (b0 >= -1e-7) & (b1 >= -1e-7) & (b2 >= -1e-7)
        tri[iy[ok], ix[ok]] = tt[ok]
        bary[iy[ok], ix[ok]] = np.stack([b0[ok], b1[ok], b2[ok]], -1)
        start = stop
    return tri, bary


def vertex_normals(vertices, faces) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero where a vertex has no area around it)."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length = 2 * area
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-20)


# -- baking ------------------------------------------------------------------------------------
@dataclass
class BakedTexture:
    """The result of :func:`bake_texture`.

    Attributes:
        texture: (size, size, 3) float32 RGB in [0, 1], row 0 the top (as written to PNG).
        covered: (size, size) bool, texels inside a chart.
        seen: (size, size) bool, chart texels at least one photograph saw (the rest of
            ``covered`` holds the vertex colour).
    """

    texture: np.ndarray
    covered: np.ndarray
    seen: np.ndarray

    @property
    def seen_fraction(self) -> float:
        """The share of chart texels coloured from the photographs."""
        return float(self.seen.sum() / max(int(self.covered.sum()), 1))


def _raycaster(vertices, faces):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)),
    )
    return rc


def _camera_rays(cam) -> np.ndarray:
    """(H, W, 6) float32 rays through the pixel centres (+0.5): origin, direction with unit
    camera z (so the hit distance is the z-depth)."""
    from ..cameras import pixel_rays

    d = pixel_rays(cam).numpy()
    o = np.broadcast_to(cam.center.double().cpu().numpy(), d.shape)
    return np.concatenate([o, d], -1).astype(np.float32)


def mesh_depth(raycaster, cam) -> np.ndarray:
    """(H, W) float32 z-depth of the mesh in ``cam`` (inf where no triangle is hit)."""
    import open3d as o3d

    hit = raycaster.cast_rays(o3d.core.Tensor(_camera_rays(cam)))
    return hit["t_hit"].numpy()


def _view_samples(P, Pt, N, cam, depth, image, depth_tol):
    """One view's samples of the texel points ``P`` (T, 3) with unit normals ``N``: the indices
    of the texels it sees, their weights and their photo colours."""
    import torch

    from ..cameras import project

    H, W = depth.shape
    uvt, zt = project(Pt, cam.K.double().cpu(), cam.viewmat.double().cpu())
    uv, z = uvt.numpy(), zt.numpy()
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W) & (uv[:, 1] >= 0) & (uv[:, 1] <= H)
    idx = np.flatnonzero(inside)
    if not len(idx):
        return idx, np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
    ray = cam.center.double().cpu().numpy() - P[idx]
    cos = np.einsum("ij,ij->i", N[idx], ray) / np.linalg.norm(ray, axis=1)
    front = cos > 1e-3
    idx, cos, uv, z = idx[front], cos[front], uv[idx[front]], z[idx[front]]
    # bilinear lookup, pixel centres at +0.5; a tap counts only where the mesh's own depth
    # there is this point's depth (relative tolerance, widened by the depth change of a surface
    # at this slant across the 1.5 px the taps reach, so slanted surfaces do not occlude
    # themselves): no colour comes from an occluder in front or from past a silhouette
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    f = float(np.sqrt(cam.fx * cam.fy))
    tan = np.minimum(np.sqrt(np.maximum(1 - cos**2, 0)) / cos, 10.0)
    tol = z * (depth_tol + 1.5 * tan / f)
    img = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    img = img[..., :3].astype(np.float32, copy=False)
    wsum = np.zeros(len(idx))
    col = np.zeros((len(idx), 3))
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            inb = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
            xi, yi = np.clip(xi, 0, W - 1), np.clip(yi, 0, H - 1)
            ok = inb & (np.abs(depth[yi, xi] - z) <= tol)
            wt = np.where(ok, (fx if dx else 1 - fx) * (fy if dy else 1 - fy), 0.0)
            wsum += wt
            col += wt[:, None] * img[yi, xi]
    # seen when the taps that see it carry at least the nearest tap's share (1/4); partly
    # seen samples weigh less, so views fade in and out at occlusion edges
    vis = wsum >= 0.25 - 1e-9
    idx, cos, wsum, col = idx[vis], cos[vis], wsum[vis], col[vis]
    w = cos**2 * wsum
    return idx, w.astype(np.float32), (col / wsum[:, None]).astype(np.float32)


def _dilate(tex: np.ndarray, filled: np.ndarray, steps: int) -> np.ndarray:
    """Grow the filled texels ``steps`` rings outward: each empty texel next to filled ones (8
    neighbours) takes their mean. Returns the new filled mask (``tex`` is changed in place)."""
    S0, S1 = filled.shape
    shifts = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    for _ in range(int(steps)):
        f = filled.astype(np.float32)
        fp = np.pad(f, 1)
        tp = np.pad(tex * f[..., None], ((1, 1), (1, 1), (0, 0)))
        cnt = np.zeros((S0, S1), np.float32)
        acc = np.zeros_like(tex)
        for dy, dx in shifts:
            cnt += fp[1 + dy : 1 + dy + S0, 1 + dx : 1 + dx + S1]
            acc += tp[1 + dy : 1 + dy + S0, 1 + dx : 1 + dx + S1]
        grow = (~filled) & (cnt > 0)
        if not grow.any():
            break
        tex[grow] = acc[grow] / cnt[grow][:, None]
        filled = filled | grow
    return filled


def bake_texture(
    vertices,
    faces,
    uvs,
    cameras,
    images,
    size: int,
    *,
    normals=None,
    vertex_colors=None,
    views: int = 3,
    depth_tol: float = 0.01,
    gutter: int = 8,
    progress: bool = False,
) -> BakedTexture:
    """Bake a ``size x size`` colour texture for a UV-mapped mesh from posed photographs.

    For every texel inside a chart (:func:`rasterize_uv`): its surface point and normal
    (barycentric interpolation); in every view, whether the view sees it (the point's z-depth
    against the mesh's own depth map from that view, Open3D ray casting, tolerance relative to
    the depth and widened for slanted surfaces), its colour (a bilinear lookup in the photo over
    only the taps whose pixels see this surface, renormalised, so colour never bleeds across an
    occluding edge or a silhouette) and its weight ``cos^2`` (cosine between the normal and the
    ray to the camera) times the share of the lookup that sees it. The ``views`` best views are blended with weights
    ``w_i - w_(views+1)``: a view fades out as it drops out of the best few, so the seams where
    the choice of views changes are soft. Texels no view sees get the interpolated vertex
    colour (mid grey without one); then charts are dilated ``gutter`` texels into the empty
    space around them and what is left takes the mean colour, so mip-mapping does not bleed
    black into the charts.

    Args:
        vertices (N, 3), faces (M, 3), uvs (N, 2): the UV-mapped mesh (e.g. from
            :func:`uv_atlas`), in the cameras' world frame.
        cameras: ``triags.cameras.Camera`` list (OpenCV axes, world-to-camera, +0.5 centres).
        images: per camera an (H, W, 3) image in [0, 1] (array or tensor), as a sequence
            parallel to ``cameras`` or a callable ``images(camera)``.
        size: texture width and height in texels.
        normals: (N, 3) vertex normals for the weights (default: area-weighted, from this
            mesh; pass the unsplit mesh's normals mapped through ``vmapping`` to avoid
            different normals on the two sides of a seam).
        vertex_colors: (N, 3) in [0, 1] for texels no view sees.
        views: how many views are blended per texel.
        depth_tol: visibility tolerance as a fraction of the depth.
        gutter: texels of dilation around the charts.
        progress: a tqdm bar over the views.
    """
    import torch

    S = int(size)
    if S < 1:
        raise ConfigError(f"the texture size must be positive, got {S}")
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    cams = list(cameras)
    if not callable(images) and len(images) != len(cams):
        raise ValueError(f"bake_texture: {len(images)} images for {len(cams)} cameras")
    k = max(int(views), 1)
    tri, bary = rasterize_uv(uvs, F, S)
    flat = np.flatnonzero(tri.reshape(-1) >= 0)
    t = tri.reshape(-1)[flat]
    b = bary.reshape(-1, 3)[flat].astype(np.float64)
    P = np.einsum("tk,tkd->td", b, V[F[t]])
    Nv = vertex_normals(V, F) if normals is None else np.asarray(normals, np.float64)
    N = np.einsum("tk,tkd->td", b, Nv[F[t]])
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-20)
    Pt = torch.from_numpy(P)
    rc = _raycaster(V, F)
    T = len(flat)
    top_w = np.zeros((T, k + 1), np.float32)
    top_c = np.zeros((T, k + 1, 3), np.float32)
    it = range(len(cams))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="baking texture", unit="view", leave=False)
    for i in it:
        cam = cams[i]
        depth = mesh_depth(rc, cam)
        img = images(cam) if callable(images) else images[i]
        shape = tuple(np.shape(img))
        if shape[:2] != (cam.height, cam.width):
            raise ValueError(
                f"bake_texture: image of view {cam.name!r} is {shape[:2]}, the camera "
                f"{(cam.height, cam.width)}"
            )
        idx, w, col = _view_samples(P, Pt, N, cam, depth, img, depth_tol)
        better = w > top_w[idx, k]
        idx, w, col = idx[better], w[better], col[better]
        if not len(idx):
            continue
        W_ = np.concatenate([top_w[idx], w[:, None]], 1)
        C_ = np.concatenate([top_c[idx], col[:, None]], 1)
        order = np.argsort(-W_, axis=1, kind="stable")[:, : k + 1]
        top_w[idx] = np.take_along_axis(W_, order, 1)
        top_c[idx] = np.take_along_axis(C_, order[..., None], 1)
    seen = top_w[:, 0] > 0
    soft = np.maximum(top_w[:, :k] - top_w[:, k : k + 1], 0)
    ssum = soft.sum(1)
    wts = np.where((ssum > 1e-8)[:, None], soft, top_w[:, :k])
    colour = np.einsum("tk,tkc->tc", wts, top_c[:, :k]) / np.maximum(wts.sum(1), 1e-20)[:, None]
    if vertex_colors is not None:
        fallback = np.einsum("tk,tkc->tc", b, np.asarray(vertex_colors, np.float64)[F[t]])
    else:
        fallback = np.full((T, 3), 0.5)
    colour = np.where(seen[:, None], colour, fallback).astype(np.float32)
    tex = np.zeros((S * S, 3), np.float32)
    tex[flat] = np.clip(colour, 0, 1)
    tex = tex.reshape(S, S, 3)
    covered = tri >= 0
    seen_img = np.zeros(S * S, bool)
    seen_img[flat] = seen
    filled = _dilate(tex, covered.copy(), gutter)
    if covered.any():
        tex[~filled] = tex[covered].mean(0)
    log.info(
        "baked a %dx%d texture from %d views: %.1f%% of the chart texels seen",
        S,
        S,
        len(cams),
        100 * seen.mean() if T else 0.0,
    )
    return BakedTexture(texture=tex, covered=covered, seen=seen_img.reshape(S, S))


# -- writers -----------------------------------------------------------------------------------
def textured_mesh(vertices, faces, uvs, texture, normals=None, name: str = "triags"):
    """A ``trimesh.Trimesh`` carrying ``texture`` ((S, S, 3) float in [0, 1] or uint8) through
    ``uvs`` with a non-metallic, fully rough PBR material (photographs already hold the
    lighting); OBJ export turns it into a diffuse (``Kd`` white, ``map_Kd``) material."""
    import trimesh
    from PIL import Image

    tex = np.asarray(texture)
    img = Image.fromarray(tex if tex.dtype == np.uint8 else _u8(tex), "RGB")
    mat = trimesh.visual.material.PBRMaterial(
        name=name,
        baseColorTexture=img,
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
    )
    m = trimesh.Trimesh(
        np.asarray(vertices, np.float64),
        np.asarray(faces, np.int64),
        visual=trimesh.visual.TextureVisuals(uv=np.asarray(uvs, np.float64), material=mat),
        process=False,
    )
    if normals is not None:
        m.vertex_normals = np.asarray(normals, np.float64)
    return m


def _textured(mesh) -> bool:
    return getattr(mesh.visual, "kind", None) == "texture"


def write_obj(path, mesh, *, comment: str = AXES_NOTE) -> list[Path]:
    """Wavefront OBJ of ``mesh`` (a ``trimesh.Trimesh``), a comment header stating the axes
    and units. A textured mesh also gets ``<stem>.mtl`` and ``<stem>.png`` beside it (a diffuse
    material: ``Kd`` white, ``map_Kd``); an untextured one keeps its vertex colours on the
    ``v`` lines (``v x y z r g b``). Each file is written atomically, the OBJ last, so the OBJ
    never names a material or image that is not complete. Returns the paths written."""
    import trimesh
    from trimesh.exchange.obj import export_obj

    path = Path(path)
    stem = path.stem
    out = mesh
    if _textured(mesh):
        mat = mesh.visual.material
        img = mat.baseColorTexture if hasattr(mat, "baseColorTexture") else mat.image
        simple = trimesh.visual.material.SimpleMaterial(
            image=img,
            diffuse=(255, 255, 255, 255),
            ambient=(255, 255, 255, 255),
            specular=(0, 0, 0, 255),
            glossiness=1.0,
            name=stem,
        )
        out = mesh.copy()
        out.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, material=simple)
        if "vertex_normals" in mesh._cache.cache:
            out.vertex_normals = mesh.vertex_normals
    text, files = export_obj(
        out,
        include_normals="vertex_normals" in out._cache.cache,
        include_color=True,
        include_texture=True,
        return_texture=True,
        write_texture=False,
        mtl_name=f"{stem}.mtl",
        header=None,
    )
    head = (
        f"# triags mesh export: {len(mesh.vertices)} vertices, {len(mesh.faces)} triangles\n"
        f"# {comment}\n"
    )
    written = []
    for name, data in files.items():  # the image(s) and the MTL first
        p = path.with_name(name)
        if name.lower().endswith(".mtl"):
            data = f"# triags material for {path.name}\n".encode() + data + b"\n"
        written.append(atomic_write(p, lambda q, d=data: q.write_bytes(d), f"OBJ {name}"))
    written.append(atomic_write(path, lambda q: q.write_text(head + text), "OBJ mesh"))
    return written


def write_glb(path, mesh, *, extras: dict | None = None) -> Path:
    """Binary glTF (one ``.glb``, texture embedded) of ``mesh``.

    glTF's own convention is +Y up, metres. triags does not rotate or rescale: the file holds
    the scene's world coordinates (:data:`AXES_NOTE`), which the scene's ``extras`` and the
    mesh's ``extras`` say under ``triags`` (``axes``, ``units``, ``up``), together with
    whatever ``extras`` adds."""
    import trimesh

    info = {
        "axes": AXES_NOTE,
        "units": "scene units (the reconstruction's scale), not necessarily metres",
        "up": "not fixed: the scene's world frame, not glTF's +Y up",
        **(extras or {}),
    }
    m = mesh.copy()
    if "vertex_normals" in mesh._cache.cache:
        m.vertex_normals = mesh.vertex_normals
    m.metadata = {"triags": info}
    scene = trimesh.Scene()
    scene.add_geometry(m, geom_name="triags_mesh", node_name="triags_mesh")
    scene.metadata = {"triags": info}
    data = scene.export(
        file_type="glb", include_normals="vertex_normals" in mesh._cache.cache or None
    )
    return atomic_write(path, lambda q: q.write_bytes(data), "GLB mesh")


def write_ply(path, mesh, *, comment: str = AXES_NOTE) -> Path:
    """Binary PLY of ``mesh`` with its vertex colours (if any) and a ``comment`` header line
    stating the axes and units."""
    from trimesh.exchange.ply import export_ply

    data = export_ply(mesh, encoding="binary", vertex_normal=False)
    line = data.index(b"\n", data.index(b"format")) + 1
    note = f"comment triags: {comment}\n".encode("ascii", "replace")
    data = data[:line] + note + data[line:]
    return atomic_write(path, lambda q: q.write_bytes(data), "PLY mesh")


# -- .splat ------------------------------------------------------------------------------------
SPLAT_DTYPE = np.dtype(
    [("position", "<f4", (3,)), ("scale", "<f4", (3,)), ("rgba", "u1", (4,)), ("rot", "u1", (4,))]
)
"""antimatter15's web ``.splat`` record: 32 bytes per Gaussian."""


def splat_records(g: dict, *, bake_filter: bool = True) -> np.ndarray:
    """Gaussians as ``.splat`` records (:data:`SPLAT_DTYPE`), largest first.

    ``g`` is :func:`triags.model.ply.read_gaussian_ply`'s dict. Per Gaussian: position; linear
    scales ``exp(log_scale)``; RGBA with RGB the SH DC colour ``0.5 + C0 * dc`` and A the opacity
    ``sigmoid(logit)``, both clipped to [0, 1] and rounded to bytes; the (w, x, y, z) quaternion
    normalised and stored as ``round(q * 128 + 128)`` clipped to 0..255. Sorted by descending
    ``prod(scales) * opacity`` (the viewer draws the most visible first while it streams). With
    ``bake_filter`` a ``filter_3D`` extra (Mip-Splatting's 3D filter) is folded into the scales
    and opacities, as the viewer PLY does, since the web viewer renders plain Gaussians.
    """
    from ..model.gaussians import SH_C0
    from ..model.ply import bake_filter_3d

    means = np.asarray(g["means"], np.float32)
    ls = np.asarray(g["log_scales"], np.float64)
    op = np.asarray(g["opacity_logits"], np.float64).reshape(-1)
    filt = (g.get("extras") or {}).get("filter_3D")
    if bake_filter and filt is not None:
        ls, op = bake_filter_3d(ls, op, filt)
        ls, op = ls.astype(np.float64), op.astype(np.float64)
    scales = np.exp(ls)
    alpha = 1.0 / (1.0 + np.exp(-op))
    rgb = 0.5 + SH_C0 * np.asarray(g["sh"], np.float64)[:, 0, :]
    q = np.asarray(g["quats"], np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-20)
    order = np.argsort(-(scales.prod(1) * alpha), kind="stable")
    rec = np.empty(len(means), SPLAT_DTYPE)
    rec["position"] = means[order]
    rec["scale"] = scales[order].astype(np.float32)
    rec["rgba"] = _u8(np.concatenate([rgb, alpha[:, None]], 1)[order])
    rec["rot"] = np.clip(np.round(q[order] * 128 + 128), 0, 255).astype(np.uint8)
    return rec


def write_splat(path, g: dict, *, bake_filter: bool = True) -> Path:
    """Write :func:`splat_records` of the Gaussians ``g`` to ``path`` (32 bytes each)."""
    rec = splat_records(g, bake_filter=bake_filter)
    return atomic_write(path, lambda q: q.write_bytes(rec.tobytes()), ".splat file")


def read_splat(path) -> dict:
    """A ``.splat`` file back as float arrays: ``means`` (N, 3), ``scales`` (N, 3), ``rgba``
    (N, 4) in [0, 1] and unit-ish ``quats`` (N, 4) (w, x, y, z), decoded as the viewer does."""
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) % SPLAT_DTYPE.itemsize:
        raise DatasetError(f"{path}: {len(raw)} bytes is not a whole number of 32-byte splats")
    rec = np.frombuffer(raw, SPLAT_DTYPE)
    return {
        "means": rec["position"].astype(np.float32),
        "scales": rec["scale"].astype(np.float32),
        "rgba": rec["rgba"].astype(np.float32) / 255.0,
        "quats": (rec["rot"].astype(np.float32) - 128.0) / 128.0,
    }
