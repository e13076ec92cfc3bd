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

from triags.cameras import backproject_depth, camera_tensors, pixel_centers, project
from triags.native._checks import kernel_input

__all__ = [
    "MultiViewConfig",
    "multiview_losses",
    "forward_backward",
    "neighbor_footprint",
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
    region: float = 1.0
    """Share of the reference image the multi-view terms (PGSR's and TGGC) use each step, as
    random blocks of ``region_block`` x ``region_block`` 16-pixel tiles; the neighbour view is
    rasterized only on the tiles those pixels reach through the reference depth. 1 uses every
    pixel and renders the whole neighbour, as PGSR."""
    cpu_region: float = 0.25
    """``region`` when training on the CPU, where the neighbour's raster costs as much as the
    main view's (on CUDA the neighbour render is not the step's cost)."""
    region_block: int = 2
    """Side of the region's blocks in tiles (bigger blocks: less neighbour border per pixel)."""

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
    # a view whose backward is a view too (indexing [..., 0] would materialise a full-size
    # gradient in its backward)
    return t.squeeze(-1) if t.dim() == 3 and t.shape[-1] == 1 else t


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
    return camera_tensors(cam, like.device, like.dtype)


def _flat(pixels: torch.Tensor, width: int) -> torch.Tensor:
    """Row-major flat indices (P,) of ``pixels`` ((P, 2) long (col, row))."""
    return pixels[:, 1] * width + pixels[:, 0]


def at_pixels(img: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
    """An (H, W) or (H, W, C) map read at flat pixel indices ``flat (P,)``: (P,) or (P, C).
    One ``index_select`` (its backward one ``index_add``), not 2D advanced indexing, whose
    backward costs twice as much."""
    rows = img.reshape(img.shape[0] * img.shape[1], -1).index_select(0, flat)
    return rows.squeeze(1) if img.dim() == 2 else rows


def _pixel_uv(pixels: torch.Tensor, dtype) -> torch.Tensor:
    """The centres (+0.5) of ``pixels`` ((P, 2) long (col, row)) as (P, 2) coordinates."""
    return pixels.to(dtype) + 0.5


def _in_image(uv: torch.Tensor, width: int, height: int, margin: float = 0.5) -> torch.Tensor:
    """Inside the image by ``margin`` px: 0.5 keeps bilinear samples between pixel centres."""
    u, v = uv[..., 0], uv[..., 1]
    return (u >= margin) & (u <= width - margin) & (v >= margin) & (v <= height - margin)


def _relative_pose_vjp(V: torch.Tensor, Vn: torch.Tensor, g_rel: torch.Tensor | None):
    """The gradients ``(4, 4)`` of the two world-to-camera poses from that of the relative pose
    ``M = Rn R^T``, ``b = tn - M t`` (``g_rel (12,)``: g_M row-major, g_b), as the kernels give it;
    ``(None, None)`` without one."""
    if g_rel is None:
        return None, None
    V, Vn = V.detach().double(), Vn.detach().double()
    R, t, Rn = V[:3, :3], V[:3, 3], Vn[:3, :3]
    M = Rn @ R.T
    g_b = g_rel[9:]
    g_M = g_rel[:9].view(3, 3) - torch.outer(g_b, t)
    g_V, g_Vn = torch.zeros(4, 4, dtype=torch.float64), torch.zeros(4, 4, dtype=torch.float64)
    g_V[:3, :3], g_V[:3, 3] = g_M.T @ Rn, -M.T @ g_b
    g_Vn[:3, :3], g_Vn[:3, 3] = g_M @ R, g_b
    return g_V, g_Vn


class _FusedGeo(torch.autograd.Function):
    """:func:`forward_backward` in C++ (``native/csrc/losses/geo.cpp``), differentiable in the
    reference depths, the neighbour's depth map and the two poses (the intrinsics are
    constants)."""

    @staticmethod
    def forward(ctx, d, nb_depth, uv, K, V, Kn, Vn, min_depth):
        from ..native import cpu as kernels

        t = tuple(kernel_input(x) for x in (uv, d, K, V, Kn, Vn, nb_depth))
        err, valid = kernels.geo_forward(*t, min_depth)
        ctx.save_for_backward(*t)
        ctx.min_depth = min_depth
        ctx.pose_dtypes = (V.dtype, Vn.dtype)
        ctx.mark_non_differentiable(valid)
        return err, valid

    @staticmethod
    def backward(ctx, g_err, _g_valid):
        from ..native import cpu as kernels

        pose = ctx.needs_input_grad[4] or ctx.needs_input_grad[6]
        g_d, g_nb, g_rel = kernels.geo_backward(
            *ctx.saved_tensors, ctx.min_depth, g_err.to(torch.float32).contiguous(), pose=pose
        )
        _uv, _d, _K, V, _Kn, Vn, _Dn = ctx.saved_tensors
        g_V, g_Vn = _pose_grads(ctx, 4, 6, V, Vn, g_rel)
        return g_d, g_nb, None, None, g_V, None, g_Vn, None


def _pose_grads(ctx, iv: int, ivn: int, V, Vn, g_rel):
    """The poses' gradients of a fused term's backward, in their input dtypes, where asked."""
    g_V, g_Vn = _relative_pose_vjp(V, Vn, g_rel)
    dt = ctx.pose_dtypes
    g_V = g_V.to(dt[0]) if g_V is not None and ctx.needs_input_grad[iv] else None
    g_Vn = g_Vn.to(dt[1]) if g_Vn is not None and ctx.needs_input_grad[ivn] else None
    return g_V, g_Vn


def _geo_fused(D, K, V, Kn, Vn) -> bool:
    """The C++ forward-backward applies: float32 CPU maps, the extension, intrinsics without
    gradient (the kernels differentiate the poses, not ``K``)."""
    from .. import native

    return (
        D.device.type == "cpu"
        and D.dtype == torch.float32
        and not (K.requires_grad or Kn.requires_grad)
        and native.available()
    )


def forward_backward(
    ref_cam,
    ref_depth,
    nb_cam,
    nb_depth,
    min_depth: float = 1e-6,
    pixels=None,
    fused=None,
    depths=None,
):
    """Forward-backward reprojection of reference pixels through a neighbour's depth.

    ``pixels`` ((P, 2) long (col, row)) restricts it to those pixels; None takes every one.
    ``depths`` (P,): the reference depth already read at ``pixels`` (a caller that reads it
    once for several terms).
    ``fused`` (default: float32 CPU maps with the extension and intrinsics without gradient)
    runs the C++ kernel, else this PyTorch definition.

    Returns:
        err: (H, W) (or (P,)) pixel error between a reference pixel and the round trip
            ref -> neighbour surface -> ref (differentiable in both depths).
        valid: (H, W) (or (P,)) bool: positive reference depth, projection inside the neighbour
            image in front of it, positive neighbour depth there.
    """
    D = _hw(ref_depth)
    Dn = _hw(nb_depth)
    K, V = _cam_tensors(ref_cam, D)
    Kn, Vn = _cam_tensors(nb_cam, D)
    H, W = D.shape
    if pixels is None:
        uv = pixel_centers(W, H, dtype=D.dtype, device=D.device)
        d = D
    else:
        uv = _pixel_uv(pixels, D.dtype)
        d = at_pixels(D, _flat(pixels, W)) if depths is None else depths
    if fused is None:
        fused = _geo_fused(D, K, V, Kn, Vn)
    if fused:
        err, valid = _FusedGeo.apply(
            d.reshape(-1), Dn, uv.reshape(-1, 2), K, V, Kn, Vn, float(min_depth)
        )
        return err.reshape(d.shape), valid.reshape(d.shape)
    X = backproject_depth(d, K, V, uv)  # world points
    uv_n, z = project(X, Kn, Vn)
    zn, ok = sample_depth(Dn, uv_n)
    valid = (
        (d > min_depth)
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


def neighbor_footprint(ref_cam, ref_depth, nb_cam, pixels) -> torch.Tensor:
    """Where the reference ``pixels`` ((P, 2) long (col, row)) land in the neighbour image,
    through the reference depth (detached): (P', 2) continuous pixel coordinates of the ones in
    front of the neighbour. What the neighbour must render for the terms at these pixels."""
    D = _hw(ref_depth).detach()
    K, V = _cam_tensors(ref_cam, D)
    Kn, Vn = _cam_tensors(nb_cam, D)
    d = at_pixels(D, _flat(pixels, D.shape[1]))
    keep = d > 0
    uv = _pixel_uv(pixels[keep], D.dtype)
    uv_n, z = project(backproject_depth(d[keep], K, V, uv), Kn, Vn)
    return uv_n[z > 0]


def _lncc_sq(ref: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
    """PGSR's patch score ``clamp(1 - cc^2, 0, 2)`` over the last dim (patch pixels)."""
    n = ref.shape[-1]
    sr, sn = ref.sum(-1), nb.sum(-1)
    cross = (ref * nb).sum(-1) - sn / n * sr
    var_r = (ref * ref).sum(-1) - sr / n * sr
    var_n = (nb * nb).sum(-1) - sn / n * sn
    cc = cross * cross / (var_r * var_n + 1e-8)
    return (1.0 - cc).clamp(0.0, 2.0)


class _FusedNCC(torch.autograd.Function):
    """:func:`ncc_scores` in C++ (``native/csrc/losses/ncc.cpp``), differentiable in the
    homographies only (the grey images are photos)."""

    @staticmethod
    def forward(ctx, Hm, uv, ref_gray, nb_gray, s_r, s_n, radius):
        from ..native import cpu as kernels

        Hm, uv, ref_gray, nb_gray = (kernel_input(t) for t in (Hm, uv, ref_gray, nb_gray))
        # the neighbour's samples are kept for the backward (12 bytes a patch pixel), which
        # then does not sample the neighbour again
        score, taps = kernels.ncc_forward(
            Hm, uv, ref_gray, nb_gray, s_r, s_n, radius, keep_taps=True
        )
        ctx.save_for_backward(Hm, uv, ref_gray, nb_gray, taps)
        ctx.consts = (s_r, s_n, radius)
        return score

    @staticmethod
    def backward(ctx, g):
        from ..native import cpu as kernels

        Hm, uv, ref_gray, nb_gray, taps = ctx.saved_tensors
        g_H = kernels.ncc_backward(
            Hm, uv, ref_gray, nb_gray, *ctx.consts, g.to(torch.float32).contiguous(), taps
        )
        return g_H, None, None, None, None, None, None


def ncc_scores(Hm, uv, ref_gray, nb_gray, s_r: float, s_n: float, radius: int, fused=None):
    """PGSR's patch scores ``clamp(1 - cc^2, 0, 2)`` (P,) of the ``2 radius + 1`` square patches
    around the reference render pixels ``uv (P, 2)``, read from the grey images (``s_r`` /
    ``s_n`` times the render size) directly and through the homographies ``Hm (P, 3, 3)``
    (reference render pixels to neighbour render pixels). ``fused`` (default: float32 CPU with
    the extension) runs the C++ kernel, else this PyTorch definition."""
    if fused is None:
        from .. import native

        fused = (
            Hm.device.type == "cpu"
            and Hm.dtype == torch.float32
            and radius <= 7
            and native.available()
        )
    if fused:
        return _FusedNCC.apply(Hm, uv, ref_gray, nb_gray, float(s_r), float(s_n), int(radius))
    o = torch.arange(-radius, radius + 1, dtype=Hm.dtype, device=Hm.device)
    oy, ox = torch.meshgrid(o, o, indexing="ij")
    off = torch.stack([ox.reshape(-1), oy.reshape(-1)], -1)  # (S, 2) grey-image pixels
    g_ref = uv[:, None] * s_r + off[None]  # (P, S, 2) in the reference grey image
    p_ref = g_ref / s_r  # the same points in render pixels
    ph = torch.cat([p_ref, torch.ones_like(p_ref[..., :1])], -1)
    q = ph @ Hm.transpose(1, 2)
    p_nb = q[..., :2] / (q[..., 2:] + 1e-10)
    ref_patch = sample_map(ref_gray.detach().to(Hm.dtype), g_ref)
    nb_patch = sample_map(nb_gray.detach().to(Hm.dtype), p_nb * s_n)
    return _lncc_sq(ref_patch, nb_patch)


class _FusedHomography(torch.autograd.Function):
    """:func:`plane_homographies` in C++ (``native/csrc/losses/homography.cpp``), differentiable
    in the depths, the normals and the two poses (the intrinsics are constants)."""

    @staticmethod
    def forward(ctx, uv, d, n, K, V, Kn, Vn):
        from ..native import cpu as kernels

        t = tuple(kernel_input(x) for x in (uv, d, n, K, V, Kn, Vn))
        ctx.save_for_backward(*t)
        ctx.pose_dtypes = (V.dtype, Vn.dtype)
        return kernels.plane_homographies(*t)

    @staticmethod
    def backward(ctx, g_H):
        from ..native import cpu as kernels

        pose = ctx.needs_input_grad[4] or ctx.needs_input_grad[6]
        g_d, g_n, g_rel = kernels.plane_homographies_backward(
            *ctx.saved_tensors, g_H.to(torch.float32).contiguous(), pose=pose
        )
        _uv, _d, _n, _K, V, _Kn, Vn = ctx.saved_tensors
        g_V, g_Vn = _pose_grads(ctx, 4, 6, V, Vn, g_rel)
        return None, g_d, g_n, None, g_V, None, g_Vn


def plane_homographies(uv, d, n, K, V, Kn, Vn, fused=None) -> torch.Tensor:
    """PGSR's plane-induced homographies ``(P, 3, 3)``: reference render pixels to neighbour
    render pixels through the plane of each reference pixel ``uv (P, 2)`` at depth ``d (P)``
    with camera-space normal ``n (P, 3)``. ``fused`` (default: float32 CPU, the extension,
    intrinsics without gradient) runs the C++ kernel, else this PyTorch definition."""
    if fused is None:
        fused = _geo_fused(d, K, V, Kn, Vn) and n.dtype == torch.float32
    if fused:
        return _FusedHomography.apply(uv, d, n, K, V, Kn, Vn)
    Kinv = torch.linalg.inv(K)
    ray = torch.cat([uv, torch.ones_like(uv[:, :1])], -1) @ Kinv.T  # z = 1
    # Plane n.X = -dist in the reference camera; the scale of n cancels in n / dist.
    dist = (d * (n * ray).sum(-1).abs()).clamp_min(1e-8)
    R_rel = Vn[:3, :3] @ V[:3, :3].T
    t_rel = Vn[:3, 3] - R_rel @ V[:3, 3]
    return Kn @ (R_rel[None] - t_rel[None, :, None] * (n / dist[:, None])[:, None, :]) @ Kinv


def ncc_homography_loss(
    ref_cam,
    ref_depth,
    ref_normal,
    nb_cam,
    ref_gray,
    nb_gray,
    pix,
    weights,
    cfg,
    fused=None,
    depths=None,
):
    """NCC of 7x7 patches warped by the plane-induced homography (PGSR).

    Args:
        pix: (P, 2) long (col, row) reference pixels to use; weights: (P,) detached weights.
        ref_gray, nb_gray: (H', W') grey images at any integer multiple of the render size
            (PGSR's ncc_scale); patch offsets are in grey-image pixels.
        fused: see :func:`ncc_scores` and :func:`plane_homographies`.
        depths: (P,) the reference depth at ``pix`` when the caller has read it already.
    Returns: (raw loss scalar, number of valid patches).
    """
    D = _hw(ref_depth)
    K, V = _cam_tensors(ref_cam, D)
    Kn, Vn = _cam_tensors(nb_cam, D)
    s_r = ref_gray.shape[1] / ref_cam.width
    s_n = nb_gray.shape[1] / nb_cam.width
    uv = _pixel_uv(pix, D.dtype)
    flat = _flat(pix, D.shape[1])
    d = at_pixels(D, flat) if depths is None else depths
    n = at_pixels(ref_normal, flat).to(D.dtype)  # (P, 3) camera space, facing the camera
    Hm = plane_homographies(uv, d, n, K, V, Kn, Vn, fused)
    ncc = ncc_scores(Hm, uv, ref_gray, nb_gray, s_r, s_n, cfg.patch_size // 2, fused)
    # the weighted mean over the valid patches
    if _kept_fused(ncc) and weights.dtype == torch.float32 and weights.device.type == "cpu":
        from ..native import cpu as native_cpu

        w_ok, n_ok, finite = native_cpu.below_weights(ncc.detach(), cfg.ncc_valid_th, weights)
    else:
        ok = ncc < cfg.ncc_valid_th
        w_ok, n_ok, finite = torch.where(ok, weights, 0.0), int(ok.sum()), False
    if n_ok == 0:
        return D.new_zeros(()), 0
    return _weighted_sum(w_ok, ncc, finite) / n_ok, n_ok


def _weighted_sum(w: torch.Tensor, x: torch.Tensor, finite: bool) -> torch.Tensor:
    """``sum(w * x)`` over the entries ``w`` keeps (``w`` is 0 elsewhere, where ``x`` may not be
    finite): one dot product when every ``x`` is finite, else a masked sum. Neither gathers, so
    the backward scatters nothing."""
    return torch.dot(w, x) if finite else torch.where(w > 0, w * x, 0.0).sum()


def _kept_fused(err: torch.Tensor) -> bool:
    from .. import native

    return err.device.type == "cpu" and err.dtype == torch.float32 and native.available()


def multiview_losses(
    ref_cam,
    ref_maps,
    nb_cam,
    nb_maps,
    ref_gray: torch.Tensor | None = None,
    nb_gray: torch.Tensor | None = None,
    cfg: MultiViewConfig | None = None,
    generator: torch.Generator | None = None,
    pixels: torch.Tensor | None = None,
    maps: bool = True,
    sample_num: int | None = None,
):
    """PGSR's geometric and NCC losses between the reference view and one rendered neighbour.

    Args:
        ref_maps, nb_maps: RenderResult (or dict) with ``median_depth`` (H, W, 1); ``ref_maps`` also
            needs ``normal`` (H, W, 3, camera space) for NCC.
        ref_gray, nb_gray: (H', W') grey GT images (see :func:`to_gray`); NCC is skipped when None.
        pixels: (P, 2) long (col, row): the reference pixels the terms use (NCC patches are
            drawn from them); None uses every pixel, as PGSR.
        maps: build ``info``'s ``mask`` and ``error`` images (a training step does not read
            them).
        sample_num: the most NCC patches drawn; None: ``cfg.sample_num``.
    Returns:
        ``(geo, ncc, info)``: weighted scalar losses (zero tensors when nothing is valid) and a dict
        with ``geo_raw``, ``ncc_raw``, ``mask`` (H, W) bool, ``error`` (H, W) px (detached; zero
        outside ``pixels``; both only with ``maps``), ``n_geo``, ``n_ncc``.
    """
    cfg = cfg or MultiViewConfig()
    D = _hw(get_map(ref_maps, "median_depth"))
    Dn = _hw(get_map(nb_maps, "median_depth"))
    W = D.shape[1]
    # the reference depth read once at the pixels, for both terms (one gradient scatter)
    d_all = D.reshape(-1) if pixels is None else at_pixels(D, _flat(pixels, W))
    err, valid = forward_backward(
        ref_cam, D, nb_cam, Dn, pixels=pixels, depths=None if pixels is None else d_all
    )
    err, valid = err.reshape(-1), valid.reshape(-1)
    if _kept_fused(err):  # one C++ pass for the comparison, the weights and the index list
        from ..native import cpu as native_cpu

        w_all, idx, finite = native_cpu.kept_pixels(err.detach(), valid, cfg.pixel_noise_th)
    else:
        keep = valid & (err < cfg.pixel_noise_th)
        idx = keep.nonzero()[:, 0]  # the kept pixels by index: NCC runs on them alone
        w_all, finite = torch.where(keep, torch.exp(-err.detach()), 0.0), False
    if pixels is None:
        pix = torch.stack([idx % W, idx // W], -1)
    else:
        pix = pixels.index_select(0, idx)
    info = {"n_geo": int(idx.numel()), "n_ncc": 0}
    if maps:
        mask = torch.zeros_like(D, dtype=torch.bool)
        mask[pix[:, 1], pix[:, 0]] = True
        if pixels is None:
            err_map = err.detach().clone().view_as(D)
        else:
            err_map = torch.zeros_like(D)
            err_map[pixels[:, 1], pixels[:, 0]] = err.detach()
        info.update(mask=mask, error=err_map)
    zero = D.new_zeros(())
    if info["n_geo"] == 0:
        info.update(geo_raw=0.0, ncc_raw=0.0)
        return zero, zero, info
    geo_raw = _weighted_sum(w_all, err, finite) / info["n_geo"]  # over the kept pixels
    ncc_raw = zero
    if ref_gray is not None and nb_gray is not None and cfg.ncc_weight > 0:
        at = idx
        cap = cfg.sample_num if sample_num is None else int(sample_num)
        if len(pix) > cap:
            sel = torch.randperm(len(pix), generator=generator, device="cpu")[:cap]
            sel = sel.to(pix.device)
            pix, at = pix.index_select(0, sel), idx.index_select(0, sel)
        w_sel = w_all.index_select(0, at)
        d_sel = d_all.index_select(0, at)
        normal = get_map(ref_maps, "normal")
        ncc_raw, n_ncc = ncc_homography_loss(
            ref_cam, D, normal, nb_cam, ref_gray, nb_gray, pix, w_sel, cfg, depths=d_sel
        )
        info["n_ncc"] = n_ncc
    info.update(geo_raw=float(geo_raw.detach()), ncc_raw=float(ncc_raw.detach()))
    return cfg.geo_weight * geo_raw, cfg.ncc_weight * ncc_raw, info
