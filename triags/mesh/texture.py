"""A baked texture refined so that the textured mesh, rendered from the photographs' cameras,
reproduces the photographs: a sparse linear least-squares fit of the texels.

Baking (:func:`triags.mesh.export.bake_texture`) gives each texel a blend of the photos' colours
at its surface point. Rendering then resamples that texture at other points (each pixel centre
of each view maps to some position between texel centres), so fine detail is blurred twice and
small geometric offsets between views average into soft edges. With the geometry fixed, a
renderer's pixel is a linear function of the texels (bilinear filtering: four texels, weights
from the pixel's UV), so the texels that best reproduce every photo at once are the solution of
one sparse least-squares problem:

    min_t  sum over views and pixels (A t - photo)^2  +  damp^2 |t - t_baked|^2

``A`` holds, per pixel the mesh covers, the bilinear weights of its four texels; the damping
keeps texels few pixels see near the baked colour (and leaves the unseen ones alone). Pixels on
a silhouette or a depth edge are left out: their photo colour mixes two surfaces, which no
texture can reproduce. Solved with SciPy's LSQR, one colour channel at a time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ["TextureFit", "texel_taps", "fit_texture"]

log = logging.getLogger("triags.mesh")


@dataclass
class TextureFit:
    """The result of :func:`fit_texture`.

    Attributes:
        texture: (S, S, 3) float32 in [0, 1], row 0 the top.
        pixels: photo pixels the fit used (all views).
        texels: texels those pixels reach.
        rms_before / rms_after: RMS colour error over those pixels with the baked texture and
            with the fitted one.
    """

    texture: np.ndarray
    pixels: int
    texels: int
    rms_before: float
    rms_after: float


def texel_taps(uv: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear filtering of a ``size x size`` texture at ``uv`` (N, 2): the flat indices
    (N, 4) of the four texels and their weights (N, 4).

    The convention of :func:`triags.mesh.export.rasterize_uv` (row 0 the top, texel centres at
    +0.5) with clamp-to-edge, as OpenGL / glTF viewers sample a texture without mipmaps."""
    S = int(size)
    x = np.asarray(uv[:, 0], np.float64) * S - 0.5
    y = (1.0 - np.asarray(uv[:, 1], np.float64)) * S - 0.5
    x0 = np.clip(np.floor(x), 0, S - 2).astype(np.int64)
    y0 = np.clip(np.floor(y), 0, S - 2).astype(np.int64)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    idx = np.stack([y0 * S + x0, y0 * S + x0 + 1, (y0 + 1) * S + x0, (y0 + 1) * S + x0 + 1], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, w


def _interior(t_hit: np.ndarray, edge_tol: float) -> np.ndarray:
    """Pixels whose ray and its 8 neighbours' all hit the mesh at depths within ``edge_tol``
    (relative) of each other: neither a silhouette nor a depth edge."""
    ok = np.isfinite(t_hit)
    z = np.where(ok, t_hit, 0.0)
    zp = np.pad(z, 1)
    okp = np.pad(ok, 1)
    H, W = z.shape
    keep = ok.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                n = zp[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
                nok = okp[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
                keep &= nok & (np.abs(n - z) <= edge_tol * z)
    return keep


def fit_texture(
    vertices,
    faces,
    uvs,
    cameras,
    images,
    texture,
    *,
    damp: float = 0.4,
    iterations: int = 100,
    edge_tol: float = 0.05,
    progress: bool = False,
) -> TextureFit:
    """Fit the texels of ``texture`` so the textured mesh renders the photographs (see the
    module docstring).

    Args:
        vertices (N, 3), faces (M, 3), uvs (N, 2): the UV-mapped mesh, in the cameras' frame.
        cameras: ``triags.cameras.Camera`` list; ``images``: per camera an (H, W, 3) image in
            [0, 1] (a sequence parallel to ``cameras`` or a callable ``images(camera)``).
        texture: (S, S, 3) the starting texture (the baked one), row 0 the top.
        damp: weight of staying at the starting texel colour (LSQR's damping; a pixel's
            bilinear weights have a norm between 0.5 and 1). Less damping fits the given
            views closer and new views worse: on a 49-view synthetic scene with a 1024
            texture, 0.1 gave +12 dB on the photos and -2 dB on held-out views, 0.4 +8 dB and
            -0.2 dB (bench/export.py).
        iterations: LSQR iterations per colour channel.
        edge_tol: relative depth step between neighbouring pixels that marks a depth edge.
        progress: a tqdm bar over the views.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import lsqr

    from .export import _camera_rays, _raycaster

    T0 = np.asarray(texture, np.float32)
    if T0.ndim != 3 or T0.shape[0] != T0.shape[1] or T0.shape[2] != 3:
        raise ConfigError(f"fit_texture: the texture must be (S, S, 3), got {T0.shape}")
    if damp < 0 or iterations < 1:
        raise ConfigError(f"fit_texture: damp >= 0 and iterations >= 1, got {damp}, {iterations}")
    S = T0.shape[0]
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    UV = np.asarray(uvs, np.float64)
    cams = list(cameras)
    if not callable(images) and len(images) != len(cams):
        raise ValueError(f"fit_texture: {len(images)} images for {len(cams)} cameras")
    import open3d as o3d

    rc = _raycaster(V, F)
    cols, wts, targets = [], [], []
    it = range(len(cams))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="fitting texture", unit="view", leave=False)
    for i in it:
        cam = cams[i]
        hit = rc.cast_rays(o3d.core.Tensor(_camera_rays(cam)))
        t_hit = hit["t_hit"].numpy()
        keep = _interior(t_hit, edge_tol)
        if not keep.any():
            continue
        prim = hit["primitive_ids"].numpy()[keep].astype(np.int64)
        b = hit["primitive_uvs"].numpy()[keep].astype(np.float64)
        f = F[prim]
        # Open3D's barycentrics: P = (1 - b1 - b2) v0 + b1 v1 + b2 v2
        uv = (
            (1 - b[:, :1] - b[:, 1:]) * UV[f[:, 0]]
            + b[:, :1] * UV[f[:, 1]]
            + b[:, 1:] * UV[f[:, 2]]
        )
        idx, w = texel_taps(uv, S)
        img = images(cam) if callable(images) else images[i]
        img = img.detach().cpu().numpy() if hasattr(img, "detach") else np.asarray(img)
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(
                f"fit_texture: image of view {cam.name!r} is {img.shape[:2]}, the camera "
                f"{(cam.height, cam.width)}"
            )
        cols.append(idx)
        wts.append(w)
        targets.append(img[..., :3][keep].astype(np.float64))
    if not cols:
        return TextureFit(T0.copy(), 0, 0, 0.0, 0.0)
    idx = np.concatenate(cols)
    w = np.concatenate(wts)
    target = np.concatenate(targets)
    used, local = np.unique(idx.reshape(-1), return_inverse=True)
    n = len(idx)
    A = sp.csr_matrix((w.reshape(-1), (np.repeat(np.arange(n), 4), local)), shape=(n, len(used)))
    flat = T0.reshape(-1, 3).astype(np.float64)
    start = flat[used]
    resid = target - A @ start
    out = flat.copy()
    for c in range(3):
        delta = lsqr(A, resid[:, c], damp=damp, iter_lim=iterations)[0]
        out[used, c] = start[:, c] + delta
    out = np.clip(out, 0.0, 1.0)
    after = target - A @ out[used]
    fit = TextureFit(
        texture=out.reshape(S, S, 3).astype(np.float32),
        pixels=n,
        texels=len(used),
        rms_before=float(np.sqrt(np.mean(resid**2))),
        rms_after=float(np.sqrt(np.mean(after**2))),
    )
    log.info(
        "texture fit to %d photo pixels over %d texels: RMS %.4f -> %.4f",
        n,
        len(used),
        fit.rms_before,
        fit.rms_after,
    )
    return fit
