"""PGSR's multi-view terms: forward-backward reprojection (geometric) and NCC through the
plane-induced homography (photometric).

Differences from PGSR, on purpose: every pixel coordinate follows the +0.5 pixel-centre convention of
:mod:`triags.cameras` (PGSR mixes integer pixels with a half-pixel-offset rasterizer), and the
principal point is honoured. Maps are sampled with ``grid_sample(align_corners=False)``, which is
exactly the +0.5 convention (pixel ``i`` sits at continuous ``i + 0.5``).

The returned losses already carry their weights (``geo_weight``, ``ncc_weight``); the raw means are
in ``info``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F

from triags.cameras import backproject_depth, pixel_centers, project

__all__ = [
    "MultiViewConfig",
    "multiview_losses",
    "forward_backward",
    "sample_map",
    "sample_depth",
    "get_map",
    "to_gray",
]


@dataclass
class MultiViewConfig:
    """PGSR's multi-view terms and the neighbour selection shared with TGGC (``multi_view`` in
    a run's config)."""

    enabled: bool = False
    """Run the terms (the ``pgsr`` and ``triags`` presets switch them on)."""
    geo_weight: float = 0.03
    """Weight of the forward-backward reprojection error (PGSR's)."""
    ncc_weight: float = 0.15
    """Weight of the NCC patch term (PGSR's)."""
    patch_size: int = 7
    """Side of the NCC patches in pixels, odd (PGSR's multi_view_patch_size 3 gives 7x7)."""
    pixel_noise_th: float = 1.0
    """Forward-backward error (px) under which a pixel counts."""
    sample_num: int = 102400
    """NCC patches per step (PGSR's)."""
    cpu_sample_num: int = 8192
    """NCC patches per step when training on the CPU."""
    ncc_scale: float = 1.0
    """PGSR's grey-image scale; the trainer uses the training resolution."""
    ncc_valid_th: float = 0.9
    """Patches with ``1 - ncc^2`` at or above this are dropped."""
    num_neighbors: int = 12
    """Neighbour views kept per view."""
    max_angle_deg: float = 30.0
    """Largest angle between two views' axes for them to be neighbours."""
    min_dist_rel: float = 0.004
    """Smallest distance between neighbour camera centres, relative to the scene extent."""
    max_dist_rel: float = 0.6
    """Largest distance between neighbour camera centres, relative to the scene extent."""

    @classmethod
    def from_dict(cls, d: dict | None) -> "MultiViewConfig":
        """From the trainer config's ``multi_view`` dict; unknown keys are a ConfigError."""
        return _from_dict(cls, d or {}, "multi_view")


def _from_dict(cls, d: dict, where: str):
    from triags.errors import ConfigError

    names = {f.name for f in fields(cls)}
    bad = sorted(set(d) - names)
    if bad:
        raise ConfigError(
            f"unknown {where} key(s): {', '.join(bad)}; valid: {', '.join(sorted(names))}"
        )
    return cls(**d)


def get_map(maps, name: str) -> torch.Tensor:
    """``maps.name`` or ``maps[name]`` as an (H, W) or (H, W, C) tensor (RenderResult or dict)."""
    t = maps[name] if isinstance(maps, dict) else getattr(maps, name)
    return t


def _hw(t: torch.Tensor) -> torch.Tensor:
    return t[..., 0] if t.dim() == 3 and t.shape[-1] == 1 else t


def to_gray(img: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) RGB -> (H, W) luma with PGSR's weights."""
    w = torch.tensor([0.299, 0.587, 0.114], dtype=img.dtype, device=img.device)
    return img @ w


def sample_map(img: torch.Tensor, uv: torch.Tensor, padding: str = "zeros") -> torch.Tensor:
    """Bilinear samples of an (H, W) or (H, W, C) map at continuous pixel coords ``uv (..., 2)``.

    Returns ``(...)`` or ``(..., C)``. Differentiable in both the map and ``uv``.
    """
    squeeze = img.dim() == 2
    x = img[None, None] if squeeze else img.permute(2, 0, 1)[None]
    H, W = x.shape[-2:]
    shp = uv.shape[:-1]
    g = uv.reshape(1, 1, -1, 2).to(x.dtype)
    g = torch.stack([2.0 * g[..., 0] / W - 1.0, 2.0 * g[..., 1] / H - 1.0], dim=-1)
    out = F.grid_sample(x, g, mode="bilinear", padding_mode=padding, align_corners=False)
    out = out[0, :, 0].T  # (N, C)
    return out[:, 0].reshape(shp) if squeeze else out.reshape(shp + (out.shape[-1],))


def sample_depth(depth: torch.Tensor, uv: torch.Tensor):
    """Z-depth of an (H, W) map at continuous pixels ``uv (..., 2)``, interpolated in inverse depth.

    On a plane 1/z is affine in the image, so bilinear interpolation of 1/z is exact where bilinear
    interpolation of z is not (its error was the largest term of the consistency residuals with
    exact depth maps). Returns ``(z, ok)``; ``ok`` is False where a tap has no depth (background,
    silhouette edges) or ``uv`` is outside the pixel-centre hull.
    """
    pos = depth > 0
    inv = torch.where(
        pos, 1.0 / torch.where(pos, depth, torch.ones_like(depth)), torch.zeros_like(depth)
    )
    s_inv = sample_map(inv, uv, padding="border")
    full = sample_map(pos.to(depth.dtype), uv, padding="zeros")
    ok = (full > 1.0 - 1e-6) & (s_inv > 0)
    z = torch.where(
        ok, 1.0 / torch.where(ok, s_inv, torch.ones_like(s_inv)), torch.zeros_like(s_inv)
    )
    return z, ok


def _cam_tensors(cam, like: torch.Tensor):
    return cam.K.to(like.device, like.dtype), cam.viewmat.to(like.device, like.dtype)


def _in_image(uv: torch.Tensor, width: int, height: int, margin: float = 0.5) -> torch.Tensor:
    """Inside the image by ``margin`` px: 0.5 keeps bilinear samples between pixel centres."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= margin) & (u <= width - margin) & (v >= margin) & (v <= height - margin)


def forward_backward(ref_cam, ref_depth, nb_cam, nb_depth, min_depth: float = 1e-6):
    """Forward-backward reprojection of every reference pixel through a neighbour's depth.

    Returns:
        err: (H, W) pixel error between a reference pixel and the round trip
            ref -> neighbour surface -> ref (differentiable in both depths).
        valid: (H, W) bool: positive reference depth, projection inside the neighbour image in
            front of it, positive neighbour depth there.
    """
    D = _hw(ref_depth)
    Dn = _hw(nb_depth)
    K, V = _cam_tensors(ref_cam, D)
    Kn, Vn = _cam_tensors(nb_cam, D)
    H, W = D.shape
    uv = pixel_centers(W, H, dtype=D.dtype, device=D.device)
    X = backproject_depth(D, K, V, uv)  # (H, W, 3) world
    uv_n, z = project(X, Kn, Vn)
    zn, ok = sample_depth(Dn, uv_n)
    valid = (
        (D > min_depth)
        & (z > min_depth)
        & _in_image(uv_n, nb_cam.width, nb_cam.height)
        & ok
        & (zn > min_depth)
    )
    Xn = backproject_depth(zn, Kn, Vn, uv_n)  # the neighbour's surface point on the same ray
    uv_back, _ = project(Xn, K, V)
    err = (uv_back - uv).norm(dim=-1)
    err = torch.where(valid, err, torch.zeros_like(err))
    return err, valid


def _lncc_sq(ref: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
    """PGSR's patch score ``clamp(1 - cc^2, 0, 2)`` over the last dim (patch pixels)."""
    n = ref.shape[-1]
    sr, sn = ref.sum(-1), nb.sum(-1)
    cross = (ref * nb).sum(-1) - sn / n * sr
    var_r = (ref * ref).sum(-1) - sr / n * sr
    var_n = (nb * nb).sum(-1) - sn / n * sn
    cc = cross * cross / (var_r * var_n + 1e-8)
    return (1.0 - cc).clamp(0.0, 2.0)


def ncc_homography_loss(
    ref_cam, ref_depth, ref_normal, nb_cam, ref_gray, nb_gray, pix, weights, cfg
):
    """NCC of 7x7 patches warped by the plane-induced homography (PGSR).

    Args:
        pix: (P, 2) long (col, row) reference pixels to use; weights: (P,) detached weights.
        ref_gray, nb_gray: (H', W') grey images at any integer multiple of the render size
            (PGSR's ncc_scale); patch offsets are in grey-image pixels.
    Returns: (raw loss scalar, number of valid patches).
    """
    D = _hw(ref_depth)
    K, V = _cam_tensors(ref_cam, D)
    Kn, Vn = _cam_tensors(nb_cam, D)
    s_r = ref_gray.shape[1] / ref_cam.width
    s_n = nb_gray.shape[1] / nb_cam.width
    cols, rows = pix[:, 0], pix[:, 1]
    uv = torch.stack([cols, rows], -1).to(D.dtype) + 0.5
    d = D[rows, cols]
    n = ref_normal[rows, cols].to(D.dtype)  # (P, 3) camera space, facing the camera
    Kinv = torch.linalg.inv(K)
    ray = torch.cat([uv, torch.ones_like(uv[:, :1])], -1) @ Kinv.T  # z = 1
    # Plane n.X = -dist in the reference camera; the scale of n cancels in n / dist.
    dist = (d * (n * ray).sum(-1).abs()).clamp_min(1e-8)
    R_rel = Vn[:3, :3] @ V[:3, :3].T
    t_rel = Vn[:3, 3] - R_rel @ V[:3, 3]
    Hm = (
        Kn @ (R_rel[None] - t_rel[None, :, None] * (n / dist[:, None])[:, None, :]) @ Kinv
    )  # (P,3,3)
    r = cfg.patch_size // 2
    o = torch.arange(-r, r + 1, dtype=D.dtype, device=D.device)
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    off = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # (S, 2) grey-image pixels
    g_ref = uv[:, None] * s_r + off[None]  # (P, S, 2) in the reference grey image
    p_ref = g_ref / s_r  # the same points in render pixels
    ph = torch.cat([p_ref, torch.ones_like(p_ref[..., :1])], -1)
    q = ph @ Hm.transpose(1, 2)
    p_nb = q[..., :2] / (q[..., 2:] + 1e-10)
    ref_patch = sample_map(ref_gray.detach().to(D.dtype), g_ref)
    nb_patch = sample_map(nb_gray.detach().to(D.dtype), p_nb * s_n)
    ncc = _lncc_sq(ref_patch, nb_patch)
    ok = ncc < cfg.ncc_valid_th
    if not ok.any():
        return D.sum() * 0.0, 0
    return (ncc * weights)[ok].mean(), int(ok.sum())


def multiview_losses(
    ref_cam,
    ref_maps,
    nb_cam,
    nb_maps,
    ref_gray: torch.Tensor | None = None,
    nb_gray: torch.Tensor | None = None,
    cfg: MultiViewConfig | None = None,
    generator: torch.Generator | None = None,
):
    """PGSR's geometric and NCC losses between the reference view and one rendered neighbour.

    Args:
        ref_maps, nb_maps: RenderResult (or dict) with ``median_depth`` (H, W, 1); ``ref_maps`` also
            needs ``normal`` (H, W, 3, camera space) for NCC.
        ref_gray, nb_gray: (H', W') grey GT images (see :func:`to_gray`); NCC is skipped when None.
    Returns:
        ``(geo, ncc, info)``: weighted scalar losses (zero tensors when nothing is valid) and a dict
        with ``geo_raw``, ``ncc_raw``, ``mask`` (H, W) bool, ``error`` (H, W) px (detached),
        ``n_geo``, ``n_ncc``.
    """
    cfg = cfg or MultiViewConfig()
    D = _hw(get_map(ref_maps, "median_depth"))
    Dn = _hw(get_map(nb_maps, "median_depth"))
    err, valid = forward_backward(ref_cam, D, nb_cam, Dn)
    mask = valid & (err < cfg.pixel_noise_th)
    w = torch.exp(-err).detach() * mask
    zero = D.sum() * 0.0
    info = {"mask": mask.detach(), "error": err.detach(), "n_geo": int(mask.sum()), "n_ncc": 0}
    if info["n_geo"] == 0:
        info.update(geo_raw=0.0, ncc_raw=0.0)
        return zero, zero, info
    geo_raw = (w * err)[mask].mean()
    ncc_raw = zero
    if ref_gray is not None and nb_gray is not None and cfg.ncc_weight > 0:
        rows, cols = torch.nonzero(mask, as_tuple=True)
        if rows.numel() > cfg.sample_num:
            sel = torch.randperm(rows.numel(), generator=generator, device="cpu")[
                : cfg.sample_num
            ].to(rows.device)
            rows, cols = rows[sel], cols[sel]
        pix = torch.stack([cols, rows], -1)
        normal = get_map(ref_maps, "normal")
        ncc_raw, n_ncc = ncc_homography_loss(
            ref_cam, D, normal, nb_cam, ref_gray, nb_gray, pix, w[rows, cols], cfg
        )
        info["n_ncc"] = n_ncc
    info.update(geo_raw=float(geo_raw.detach()), ncc_raw=float(ncc_raw.detach()))
    return cfg.geo_weight * geo_raw, cfg.ncc_weight * ncc_raw, info
