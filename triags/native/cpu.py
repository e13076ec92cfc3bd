"""Tensor-level wrappers of every CPU kernel: the only code that talks to the compiled module.

Each function takes tensors, checks their shape, dtype (float32, int32 where named) and device
(CPU), allocates the outputs, passes data addresses to the raw binding (``csrc/bindings.cpp``)
and returns the outputs. Contiguous copies are held here for the length of the call, so no
address can dangle. Threads: ``torch.get_num_threads()``. Autograd lives with the callers:
``triags.render.cpu`` (rasterizer), ``triags.losses`` (SSIM, depth-normal, TGGC).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import build
from ._checks import tensor

F32, I32 = torch.float32, torch.int32

# Set STATS to a dict to have the next composites add their work counters to it: "lanes" (pixel
# lanes of the Gaussian rows that blended at least one pixel: 16 a row, 8 a half row),
# "evaluated" (every lane whose alpha was computed), "composited" (Gaussian-pixel pairs blended),
# "pixels". Lane utilisation is composited / evaluated.
STATS: dict | None = None


def _lib():
    return build.load()


def _nt() -> int:
    return torch.get_num_threads()


def _n(kernel, name, t) -> int:
    """Leading size of ``t``, after checking it is a tensor (the size the others must match)."""
    if not isinstance(t, torch.Tensor) or t.dim() == 0:
        raise ValueError(
            f"{kernel}: {name} must be a tensor with a leading dimension, got {type(t).__name__}"
        )
    return t.shape[0]


def _f(kernel, name, t, *shape):
    return tensor(kernel, name, t, shape, F32, "cpu")


def _i(kernel, name, t, *shape):
    return tensor(kernel, name, t, shape, I32, "cpu")


def _strided(kernel, name, t, *shape):
    """:func:`_f` without the contiguous copy: for a kernel that reads ``t`` through its strides
    (an expanded view is read as it is)."""
    return tensor(kernel, name, t, shape, F32, "cpu", contiguous=False)


# -- rasterizer: projection --------------------------------------------------------------------
def preprocess(
    means,
    quats,
    scales,
    opac,
    viewmat,
    K,
    Kinv,
    width: int,
    height: int,
    near: float,
    far: float,
    kernel: float,
    tile_mask: torch.Tensor | None = None,
):
    """Project N Gaussians. Returns ``means2d (N, 2), conic (N, 3), opacity (N,), plane (N, 3),
    bounds (N, 2), normal (N, 3), depths (N,)`` float32 and ``radii (N,), rect (N, 4)`` int32.

    ``tile_mask`` ((tiles_y, tiles_x) bool, or None): a Gaussian whose tile rectangle holds no
    kept tile gets radius 0 and an empty rect (its other outputs are the full projection's).
    Binning with the same mask leaves it out either way, so the images are the same; the
    backward then skips it.
    """
    k = "native.cpu.preprocess"
    n = _n(k, "means", means)
    mask = _tile_mask(k, tile_mask, int(width), int(height))
    means, quats, scales = (
        _f(k, "means", means, n, 3),
        _f(k, "quats", quats, n, 4),
        _f(k, "scales", scales, n, 3),
    )
    opac = _f(k, "opacities", opac, n)
    viewmat, K, Kinv = (
        _f(k, "viewmat", viewmat, 4, 4),
        _f(k, "K", K, 3, 3),
        _f(k, "Kinv", Kinv, 3, 3),
    )
    means2d, bounds = torch.empty(n, 2), torch.empty(n, 2)
    conic, plane, normal = (torch.empty(n, 3) for _ in range(3))
    opac_out, depths = torch.empty(n), torch.empty(n)
    radii = torch.empty(n, dtype=I32)
    rect = torch.empty(n, 4, dtype=I32)
    _lib().preprocess(
        n,
        means.data_ptr(),
        quats.data_ptr(),
        scales.data_ptr(),
        opac.data_ptr(),
        viewmat.data_ptr(),
        K.data_ptr(),
        Kinv.data_ptr(),
        int(width),
        int(height),
        float(near),
        float(far),
        float(kernel),
        means2d.data_ptr(),
        conic.data_ptr(),
        opac_out.data_ptr(),
        plane.data_ptr(),
        bounds.data_ptr(),
        normal.data_ptr(),
        depths.data_ptr(),
        radii.data_ptr(),
        rect.data_ptr(),
        0 if mask is None else mask.data_ptr(),
    )
    return means2d, conic, opac_out, plane, bounds, normal, depths, radii, rect


def _tile_mask(k: str, tile_mask, width: int, height: int) -> torch.Tensor | None:
    """A (tiles_y, tiles_x) bool tile mask as the uint8 array the kernels read, or None."""
    if tile_mask is None:
        return None
    tile = _lib().TILE
    gx, gy = (width + tile - 1) // tile, (height + tile - 1) // tile
    if tuple(tile_mask.shape) != (gy, gx) or tile_mask.dtype != torch.bool:
        raise ValueError(
            f"{k}: tile_mask must be a ({gy}, {gx}) bool tensor for a {width}x{height} image "
            f"with {tile}-pixel tiles, got {tuple(tile_mask.shape)} {tile_mask.dtype}"
        )
    return tile_mask.detach().cpu().to(torch.uint8).contiguous()


def preprocess_backward(
    means,
    quats,
    scales,
    opac,
    radii,
    viewmat,
    K,
    Kinv,
    width: int,
    height: int,
    near: float,
    far: float,
    kernel: float,
    g_means2d=None,
    g_conic=None,
    g_opac=None,
    g_plane=None,
    g_normal=None,
):
    """Gradients of the projection from those of its outputs: ``g_means2d (N, 2), g_conic (N,
    3), g_opac (N,), g_plane (N, 3), g_normal (N, 3)``, each None where no gradient reached it
    (read where they lie, never joined). Returns ``g_means (N, 3), g_quats (N, 4), g_scales
    (N, 3), g_opac (N,), g_viewmat (4, 4)``."""
    k = "native.cpu.preprocess_backward"
    n = _n(k, "means", means)
    means, quats, scales = (
        _f(k, "means", means, n, 3),
        _f(k, "quats", quats, n, 4),
        _f(k, "scales", scales, n, 3),
    )
    opac, radii = _f(k, "opacities", opac, n), _i(k, "radii", radii, n)
    viewmat, K, Kinv = (
        _f(k, "viewmat", viewmat, 4, 4),
        _f(k, "K", K, 3, 3),
        _f(k, "Kinv", Kinv, 3, 3),
    )
    parts = [
        None if g is None else _strided(k, name, g, n, *shape)
        for g, name, shape in (
            (g_means2d, "g_means2d", (2,)),
            (g_conic, "g_conic", (3,)),
            (g_opac, "g_opac", ()),
            (g_plane, "g_plane", (3,)),
            (g_normal, "g_normal", (3,)),
        )
    ]
    ptr = [0 if g is None else g.data_ptr() for g in parts]
    row = [0 if g is None else g.stride(0) for g in parts]
    col = [0 if g is None or g.dim() == 1 else g.stride(1) for g in parts]
    g_means, g_scales = torch.empty(n, 3), torch.empty(n, 3)
    g_quats, g_op = torch.empty(n, 4), torch.empty(n)
    g_vm = torch.empty(4, 4)
    _lib().preprocess_backward(
        n,
        means.data_ptr(),
        quats.data_ptr(),
        scales.data_ptr(),
        opac.data_ptr(),
        radii.data_ptr(),
        viewmat.data_ptr(),
        K.data_ptr(),
        Kinv.data_ptr(),
        int(width),
        int(height),
        float(near),
        float(far),
        float(kernel),
        ptr,
        row,
        col,
        g_means.data_ptr(),
        g_quats.data_ptr(),
        g_scales.data_ptr(),
        g_op.data_ptr(),
        g_vm.data_ptr(),
        _nt(),
    )
    return g_means, g_quats, g_scales, g_op, g_vm


def _sh_args(k, n, coeffs, rest, degree):
    """Checked coefficient tensors and the (K, C, dc, sd, rest, sr) arguments of the SH
    kernels: one ``coeffs (N, K, C)`` tensor, or (``rest`` given) the model's DC ``coeffs
    (N, 1, C)`` and ``rest (N, K - 1, C)``, read where they lie."""
    if rest is None:
        coeffs = _f(k, "coeffs", coeffs, n, None, None)
        _, K, C = coeffs.shape
        row = K * C
        dims = (K, C, coeffs.data_ptr(), row, coeffs.data_ptr() + 4 * C, row)
    else:
        coeffs = _f(k, "dc", coeffs, n, 1, None)
        C = coeffs.shape[2]
        rest = _f(k, "rest", rest, n, None, C)
        K = 1 + rest.shape[1]
        dims = (K, C, coeffs.data_ptr(), C, rest.data_ptr(), rest.shape[1] * C)
    if not 0 <= degree <= 3 or K < (degree + 1) ** 2:
        raise ValueError(
            f"{k}: degree {degree} needs (degree + 1)^2 <= {K} coefficients and degree <= 3"
        )
    return coeffs, rest, dims


def sh_forward(means, coeffs, campos, degree: int, rest=None):
    """View-dependent colours ``(N, C)`` of SH ``coeffs (N, K, C)`` seen from ``campos (3,)``;
    with ``rest``, ``coeffs`` is the DC part ``(N, 1, C)`` and ``rest`` the others ``(N, K-1, C)``
    (never joined: the model stores them apart)."""
    k = "native.cpu.sh_forward"
    n = _n(k, "means", means)
    means = _f(k, "means", means, n, 3)
    degree = int(degree)
    coeffs, rest, (K, C, dc, sd, rs, sr) = _sh_args(k, n, coeffs, rest, degree)
    campos = _f(k, "campos", campos, 3)
    out = torch.empty(n, C)
    _lib().sh_forward(
        n, K, C, degree, means.data_ptr(), dc, sd, rs, sr, campos.data_ptr(), out.data_ptr(), _nt()
    )
    return out


def sh_backward(means, coeffs, campos, degree: int, g_out, rest=None):
    """``(g_coeffs (N, K, C), g_means (N, 3))`` of :func:`sh_forward` for ``g_out (N, C)``; with
    ``rest``, ``(g_dc (N, 1, C), g_rest (N, K-1, C), g_means)``."""
    k = "native.cpu.sh_backward"
    n = _n(k, "means", means)
    means = _f(k, "means", means, n, 3)
    degree = int(degree)
    coeffs, rest, (K, C, dc, sd, rs, sr) = _sh_args(k, n, coeffs, rest, degree)
    campos = _f(k, "campos", campos, 3)
    g_out = _strided(k, "g_out", g_out, n, C)
    if g_out.stride(1) != 1:  # rows may be apart (a record's columns), channels adjacent
        g_out = g_out.contiguous()
    g_means = torch.empty(n, 3)
    if rest is None:
        g_coeffs = torch.empty(n, K, C)
        g_dc, g_rs, outs = g_coeffs.data_ptr(), g_coeffs.data_ptr() + 4 * C, (g_coeffs,)
    else:
        g_dc_t, g_rest_t = torch.empty(n, 1, C), torch.empty(n, K - 1, C)
        g_dc, g_rs, outs = g_dc_t.data_ptr(), g_rest_t.data_ptr(), (g_dc_t, g_rest_t)
    _lib().sh_backward(
        n,
        K,
        C,
        degree,
        means.data_ptr(),
        dc,
        sd,
        rs,
        sr,
        campos.data_ptr(),
        g_out.data_ptr(),
        g_out.stride(0),
        g_dc,
        g_rs,
        g_means.data_ptr(),
        _nt(),
    )
    return (*outs, g_means)


# -- rasterizer: binning and compositing -------------------------------------------------------
@dataclass
class TileBins:
    """Packed splat records and the 16x16 tile lists of one view (what the backward re-reads)."""

    splats: torch.Tensor  # uint8 buffer holding the 64-byte aligned records
    offset: int  # byte offset of the first aligned record in ``splats``
    n: int  # Gaussians
    m: int  # visible Gaussians
    ids: torch.Tensor  # (n,) int32, visible ones sorted by depth first
    offsets: torch.Tensor  # (ntiles + 1,) int32
    lst: torch.Tensor  # (pairs + 1,) int32, the last a spare slot
    ent: torch.Tensor  # (pairs + 1,) int32, the last a spare slot
    gstart: torch.Tensor  # (m + 1,) int32
    width: int
    height: int

    @property
    def address(self) -> int:
        return self.splats.data_ptr() + self.offset


def bin_splats(
    means2d,
    conic,
    opac,
    plane,
    bounds,
    normal,
    depths,
    radii,
    rect,
    width: int,
    height: int,
    tile: int,
    tile_mask: torch.Tensor | None = None,
) -> TileBins:
    """Pack the projected Gaussians into splat records and sort them into tile lists.

    ``tile_mask`` ((tiles_y, tiles_x) bool, or None for all) leaves the lists of the tiles it
    clears empty: the composite renders them as background and sends no gradient through them.
    """
    k = "native.cpu.bin_splats"
    lib = _lib()
    n = _n(k, "means2d", means2d)
    means2d, bounds = _f(k, "means2d", means2d, n, 2), _f(k, "bounds", bounds, n, 2)
    conic, plane = _f(k, "conic", conic, n, 3), _f(k, "plane", plane, n, 3)
    normal = _f(k, "normal", normal, n, 3)
    opac, depths = _f(k, "opacity", opac, n), _f(k, "depths", depths, n)
    radii, rect = _i(k, "radii", radii, n), _i(k, "rect", rect, n, 4)
    gx, gy = (width + tile - 1) // tile, (height + tile - 1) // tile
    if tile != lib.TILE:
        raise ValueError(f"{k}: the kernels bin into {lib.TILE}-pixel tiles, got tile={tile}")
    tile_mask = _tile_mask(k, tile_mask, width, height)
    mask_addr = 0 if tile_mask is None else tile_mask.data_ptr()
    splats = torch.empty(n * lib.SPLAT_BYTES + 64, dtype=torch.uint8)
    offset = (splats.data_ptr() + 63) // 64 * 64 - splats.data_ptr()  # 64-byte aligned records
    ids = torch.empty(n, dtype=I32)
    offsets = torch.empty(gx * gy + 1, dtype=I32)
    m = lib.sort_and_count(
        n,
        depths.data_ptr(),
        radii.data_ptr(),
        rect.data_ptr(),
        width,
        height,
        mask_addr,
        ids.data_ptr(),
        offsets.data_ptr(),
    )
    # only the binned Gaussians get a record: no kernel reads another
    lib.pack(
        n,
        m,
        ids.data_ptr(),
        means2d.data_ptr(),
        conic.data_ptr(),
        opac.data_ptr(),
        plane.data_ptr(),
        bounds.data_ptr(),
        normal.data_ptr(),
        splats.data_ptr() + offset,
    )
    npairs = int(offsets[-1])
    lst = torch.empty(npairs + 1, dtype=I32)  # + the fill's spare slot
    ent = torch.empty(npairs + 1, dtype=I32)
    gstart = torch.empty(m + 1, dtype=I32)
    lib.fill_tiles(
        m,
        ids.data_ptr(),
        rect.data_ptr(),
        width,
        height,
        mask_addr,
        offsets.data_ptr(),
        lst.data_ptr(),
        ent.data_ptr(),
        gstart.data_ptr(),
    )
    return TileBins(splats, offset, n, m, ids, offsets, lst, ent, gstart, width, height)


def forward_buffers(width: int, height: int, C: int):
    """The composite's outputs, allocated: colour (H, W, C); alpha, depth, median (H, W, 1);
    normal (H, W, 3); and what the backward reads per pixel: t_final, nnorm (H*W) float32,
    last, medpos (H*W) int32."""
    color = torch.empty(height, width, C)
    alpha, depth, median = (torch.empty(height, width, 1) for _ in range(3))
    nimg = torch.empty(height, width, 3)
    t_final, nnorm = torch.empty(height * width), torch.empty(height * width)
    last = torch.empty(height * width, dtype=I32)
    medpos = torch.empty(height * width, dtype=I32)
    return color, alpha, depth, median, nimg, t_final, nnorm, last, medpos


def composite_forward(bins: TileBins, colors, bg, median_only: bool = False, pixel_mask=None):
    """Front-to-back compositing. Returns ``color, alpha, depth, median, normal`` images and the
    per-pixel ``t_final, nnorm, last, medpos`` the backward needs (see :func:`forward_buffers`).
    ``median_only``: each pixel stops once its median is settled; only ``median`` and ``medpos``
    are the full pass's, ``color``, ``alpha``, ``depth``, ``normal`` and ``nnorm`` are None; the
    backward is :func:`composite_backward_median`. ``pixel_mask`` ((H, W) bool, or None for all): the
    pixels it clears composite nothing and come out empty."""
    k = "native.cpu.composite_forward"
    colors = _f(k, "colors", colors, bins.n, None)
    C = colors.shape[1]
    bg = _f(k, "background", bg, C)
    W, H = bins.width, bins.height
    pm_addr = 0
    if pixel_mask is not None:
        pixel_mask = tensor(k, "pixel_mask", pixel_mask, (H, W), torch.bool, "cpu")
        pixel_mask = pixel_mask.to(torch.uint8).contiguous()
        pm_addr = pixel_mask.data_ptr()
    out = forward_buffers(W, H, C)
    color, alpha, depth, median, nimg, t_final, nnorm, last, medpos = out
    stats = torch.zeros(3, dtype=torch.int64) if STATS is not None else None
    _lib().forward(
        bins.address,
        colors.data_ptr(),
        C,
        bg.data_ptr(),
        bins.offsets.data_ptr(),
        bins.lst.data_ptr(),
        W,
        H,
        _nt(),
        color.data_ptr(),
        alpha.data_ptr(),
        depth.data_ptr(),
        median.data_ptr(),
        nimg.data_ptr(),
        t_final.data_ptr(),
        nnorm.data_ptr(),
        last.data_ptr(),
        medpos.data_ptr(),
        stats.data_ptr() if stats is not None else 0,
        bool(median_only),
        pm_addr,
    )
    if stats is not None:
        STATS["lanes"] = STATS.get("lanes", 0) + int(stats[0])
        STATS["composited"] = STATS.get("composited", 0) + int(stats[1])
        STATS["evaluated"] = STATS.get("evaluated", 0) + int(stats[2])
        STATS["pixels"] = STATS.get("pixels", 0) + W * H
    if median_only:  # the kernel wrote no colour, alpha, depth, normal or normal norm
        return None, None, None, median, None, t_final, None, last, medpos
    return out


def grad_fixed() -> int:
    """Width of the fixed part of the per-Gaussian gradient record (before the colours)."""
    return int(_lib().GRAD_FIXED)


def composite_backward(
    bins: TileBins,
    colors,
    bg,
    alpha,
    depth,
    normal,
    t_final,
    nnorm,
    last,
    medpos,
    g_color,
    g_alpha,
    g_depth,
    g_median,
    g_normal,
):
    """Back-to-front backward of :func:`composite_forward`. Returns the ``(N, GRAD_FIXED + C)``
    per-Gaussian record: mx, my, abs, A, B, C, o, pa, pb, pc, nx, ny, nz, colours."""
    k = "native.cpu.composite_backward"
    lib = _lib()
    W, H, n = bins.width, bins.height, bins.n
    colors = _f(k, "colors", colors, n, None)
    C = colors.shape[1]
    bg = _f(k, "background", bg, C)
    alpha, depth = _f(k, "alpha", alpha, H, W, 1), _f(k, "depth", depth, H, W, 1)
    normal = _f(k, "normal", normal, H, W, 3)
    t_final, nnorm = _f(k, "t_final", t_final, H * W), _f(k, "nnorm", nnorm, H * W)
    last, medpos = _i(k, "last", last, H * W), _i(k, "medpos", medpos, H * W)
    g_color = _f(k, "g_color", g_color, H, W, C)
    g_alpha, g_depth, g_median = (
        _f(k, nm, g, H, W, 1)
        for nm, g in (("g_alpha", g_alpha), ("g_depth", g_depth), ("g_median", g_median))
    )
    g_normal = _f(k, "g_normal", g_normal, H, W, 3)
    grads = torch.empty(n, lib.GRAD_FIXED + C)
    lib.backward(
        n,
        bins.address,
        colors.data_ptr(),
        C,
        bg.data_ptr(),
        bins.offsets.data_ptr(),
        bins.lst.data_ptr(),
        bins.ids.data_ptr(),
        bins.ent.data_ptr(),
        bins.gstart.data_ptr(),
        bins.m,
        W,
        H,
        _nt(),
        alpha.data_ptr(),
        depth.data_ptr(),
        normal.data_ptr(),
        t_final.data_ptr(),
        nnorm.data_ptr(),
        last.data_ptr(),
        medpos.data_ptr(),
        g_color.data_ptr(),
        g_alpha.data_ptr(),
        g_depth.data_ptr(),
        g_median.data_ptr(),
        g_normal.data_ptr(),
        grads.data_ptr(),
    )
    return grads


# -- losses: SSIM --------------------------------------------------------------------------------
def ssim_target_stats(y, g):
    """Planar statistics ``(2C, H, W)`` = [mu_y; E[y^2]] of the target ``y (H, W, C)`` under the
    separable Gaussian window ``g (win,)``."""
    k = "native.cpu.ssim_target_stats"
    y = _f(k, "target", y, None, None, None)
    g = _f(k, "window", g, None)
    H, W, C = y.shape
    ystats = torch.empty(2 * C, H, W)
    _lib().ssim_target_stats(
        H, W, C, y.data_ptr(), g.data_ptr(), g.numel(), ystats.data_ptr(), _nt()
    )
    return ystats


def _ssim_args(k, x, y, ystats, g):
    x = _f(k, "image", x, None, None, None)
    H, W, C = x.shape
    return (
        x,
        _f(k, "target", y, H, W, C),
        _f(k, "ystats", ystats, 2 * C, H, W),
        _f(k, "window", g, None),
    )


def ssim_forward(x, y, ystats, g):
    """``(sum of the SSIM map, xstats (3C, H, W))`` of ``x`` against ``y`` (both (H, W, C))."""
    x, y, ystats, g = _ssim_args("native.cpu.ssim_forward", x, y, ystats, g)
    H, W, C = x.shape
    xstats = torch.empty(3 * C, H, W)
    total = _lib().ssim_forward(
        H,
        W,
        C,
        x.data_ptr(),
        y.data_ptr(),
        ystats.data_ptr(),
        g.data_ptr(),
        g.numel(),
        xstats.data_ptr(),
        _nt(),
    )
    return total, xstats


def ssim_backward(x, y, ystats, xstats, g, grad: float):
    """``grad * d(sum of the SSIM map)/dx``, shaped like ``x``."""
    k = "native.cpu.ssim_backward"
    x, y, ystats, g = _ssim_args(k, x, y, ystats, g)
    H, W, C = x.shape
    xstats = _f(k, "xstats", xstats, 3 * C, H, W)
    gx = torch.empty_like(x)
    _lib().ssim_backward(
        H,
        W,
        C,
        x.data_ptr(),
        y.data_ptr(),
        ystats.data_ptr(),
        xstats.data_ptr(),
        g.data_ptr(),
        g.numel(),
        float(grad),
        gx.data_ptr(),
        _nt(),
    )
    return gx


# -- losses: depth-normal consistency ------------------------------------------------------------
def _depth_normal_args(k, normal, depths, rays):
    depths = _f(k, "depths", depths, None, None, None)
    _, H, W = depths.shape
    return _f(k, "normal", normal, H, W, 3), depths, _f(k, "rays", rays, H, W, 3)


def depth_normal_forward(normal, depths, rays):
    """Errors ``(M, H, W)`` = 1 - <normal, n_d(depths[m] * rays)>; ``normal, rays (H, W, 3)``."""
    k = "native.cpu.depth_normal_forward"
    normal, depths, rays = _depth_normal_args(k, normal, depths, rays)
    nm, H, W = depths.shape
    err = torch.empty(nm, H, W)
    _lib().depth_normal_forward(
        H, W, nm, normal.data_ptr(), depths.data_ptr(), rays.data_ptr(), err.data_ptr(), _nt()
    )
    return err


def depth_normal_backward(normal, depths, rays, g_err):
    """``(g_normal (H, W, 3), g_depths (M, H, W))`` of :func:`depth_normal_forward`."""
    k = "native.cpu.depth_normal_backward"
    normal, depths, rays = _depth_normal_args(k, normal, depths, rays)
    nm, H, W = depths.shape
    g_err = _f(k, "g_err", g_err, nm, H, W)
    g_normal, g_depths = torch.empty_like(normal), torch.empty_like(depths)
    _lib().depth_normal_backward(
        H,
        W,
        nm,
        normal.data_ptr(),
        depths.data_ptr(),
        rays.data_ptr(),
        g_err.data_ptr(),
        g_normal.data_ptr(),
        g_depths.data_ptr(),
        _nt(),
    )
    return g_normal, g_depths


# -- losses: TGGC ----------------------------------------------------------------------------------
def _consensus_args(k, O, P, w, X0, s):
    O = _f(k, "observations", O, None, None, 2)
    Pn, V = O.shape[:2]
    return (
        O,
        _f(k, "cameras", P, V, 3, 4),
        _f(k, "weights", w, Pn, V),
        _f(k, "X0", X0, Pn, 3),
        _f(k, "scale", s, Pn),
    )


def consensus_solve(O, P, w, X0, s):
    """The conditioned normal-equation DLT of observations ``O (Pn, V, 2)`` in cameras
    ``P (V, 3, 4)`` with view weights ``w (Pn, V)`` and conditioning ``X0 (Pn, 3), s (Pn,)``.
    Returns ``x (Pn, 3)`` (X* = X0 - s x) and ``ok (Pn,)`` uint8."""
    O, P, w, X0, s = _consensus_args("native.cpu.consensus_solve", O, P, w, X0, s)
    Pn, V = O.shape[:2]
    x = torch.empty(Pn, 3)
    ok = torch.empty(Pn, dtype=torch.uint8)
    _lib().consensus_solve(
        Pn,
        V,
        P.data_ptr(),
        O.data_ptr(),
        w.data_ptr(),
        X0.data_ptr(),
        s.data_ptr(),
        x.data_ptr(),
        ok.data_ptr(),
        _nt(),
    )
    return x, ok


def consensus_irls(O, P, w, X0, s, Y, scale: float, iters: int):
    """:func:`consensus_solve` re-weighted ``iters`` times: views ``v >= 1`` by
    ``w / (1 + (|X* - Y_v| / scale)^2)`` with ``Y (Pn, V - 1, 3)`` their points on the reference
    ray. Returns the last solve's ``x (Pn, 3)``, ``ok (Pn,)`` uint8 and weights ``(Pn, V)``."""
    k = "native.cpu.consensus_irls"
    O, P, w, X0, s = _consensus_args(k, O, P, w, X0, s)
    Pn, V = O.shape[:2]
    Y = _f(k, "Y", Y, Pn, V - 1, 3)
    if iters < 0 or (iters > 0 and not scale > 0):
        raise ValueError(f"{k}: iters must be >= 0 and scale positive, got {iters}, {scale}")
    x, ok, w_out = torch.empty(Pn, 3), torch.empty(Pn, dtype=torch.uint8), torch.empty(Pn, V)
    _lib().consensus_irls(
        Pn,
        V,
        P.data_ptr(),
        O.data_ptr(),
        w.data_ptr(),
        X0.data_ptr(),
        s.data_ptr(),
        Y.data_ptr(),
        float(scale),
        int(iters),
        x.data_ptr(),
        ok.data_ptr(),
        w_out.data_ptr(),
        _nt(),
    )
    return x, ok, w_out


def consensus_solve_backward(O, P, w, X0, s, g_x):
    """``g_O (Pn, V, 2)`` of :func:`consensus_solve` for ``g_x (Pn, 3)``."""
    k = "native.cpu.consensus_solve_backward"
    O, P, w, X0, s = _consensus_args(k, O, P, w, X0, s)
    Pn, V = O.shape[:2]
    g_x = _f(k, "g_x", g_x, Pn, 3)
    g_O = torch.empty_like(O)
    _lib().consensus_solve_backward(
        Pn,
        V,
        P.data_ptr(),
        O.data_ptr(),
        w.data_ptr(),
        X0.data_ptr(),
        s.data_ptr(),
        g_x.data_ptr(),
        g_O.data_ptr(),
        _nt(),
    )
    return g_O


@dataclass
class ObservationInputs:
    """Checked inputs of the TGGC observation kernels (the backward reuses them as they are)."""

    Xr: torch.Tensor  # (Pn, 3) reference surface points
    ray: torch.Tensor  # (Pn, 3) their unit rays
    uv: torch.Tensor  # (Pn, 2) their pixels
    K: torch.Tensor  # (3, 3) reference intrinsics
    V: torch.Tensor  # (4, 4) reference world-to-camera
    Ks: torch.Tensor  # (k, 3, 3) neighbour intrinsics
    Vs: torch.Tensor  # (k, 4, 4) neighbour world-to-camera
    maps: tuple  # k depth maps (H_j, W_j)
    ptrs: torch.Tensor  # (k,) int64 addresses of ``maps``
    sizes: torch.Tensor  # (k, 2) int32 (W_j, H_j)
    rel: float
    occ: float


def _depth_maps(kn, maps):
    """The checked maps, their addresses (k,) int64 and sizes (k, 2) int32 ``(W_j, H_j)``: how
    the TGGC kernels take k maps of possibly different sizes."""
    ms = tuple(_f(kn, f"maps[{j}]", m, None, None) for j, m in enumerate(maps))
    ptrs = torch.tensor([m.data_ptr() for m in ms], dtype=torch.int64)
    sizes = torch.tensor([[m.shape[1], m.shape[0]] for m in ms], dtype=I32).reshape(len(ms), 2)
    return ms, ptrs, sizes


def observation_inputs(Xr, ray, uv, K, V, Ks, Vs, maps, rel: float, occ_px: float):
    """Check and hold the inputs of :func:`tggc_observations` (see :class:`ObservationInputs`)."""
    kn = "native.cpu.tggc_observations"
    Xr = _f(kn, "X_r", Xr, None, 3)
    Pn, k = Xr.shape[0], len(maps)
    ms, ptrs, sizes = _depth_maps(kn, maps)
    return ObservationInputs(
        Xr,
        _f(kn, "ray", ray, Pn, 3),
        _f(kn, "uv", uv, Pn, 2),
        _f(kn, "K", K, 3, 3),
        _f(kn, "viewmat", V, 4, 4),
        _f(kn, "Ks", Ks, k, 3, 3),
        _f(kn, "Vs", Vs, k, 4, 4),
        ms,
        ptrs,
        sizes,
        float(rel),
        float(occ_px),
    )


def _obs_args(a: ObservationInputs):
    return (
        a.Xr.shape[0],
        len(a.maps),
        a.Xr.data_ptr(),
        a.ray.data_ptr(),
        a.uv.data_ptr(),
        a.K.data_ptr(),
        a.V.data_ptr(),
        a.Ks.data_ptr(),
        a.Vs.data_ptr(),
        a.ptrs.data_ptr(),
        a.sizes.data_ptr(),
        a.rel,
        a.occ,
    )


def tggc_observations(a: ObservationInputs):
    """Each neighbour's observation of each reference point: ``o (Pn, k, 2)``, the nearest
    points of the reference ray ``Y (Pn, k, 3)`` and the gate ``ok (Pn, k)`` uint8."""
    Pn, k = a.Xr.shape[0], len(a.maps)
    o, Y = torch.empty(Pn, k, 2), torch.empty(Pn, k, 3)
    ok = torch.empty(Pn, k, dtype=torch.uint8)
    _lib().tggc_observations(*_obs_args(a), o.data_ptr(), Y.data_ptr(), ok.data_ptr(), _nt())
    return o, Y, ok


def tggc_observations_backward(a: ObservationInputs, g_o):
    """For ``g_o (Pn, k, 2)``: ``g_X (Pn, 3)``, and per pair the gradient of the four bilinear
    taps ``g_taps (Pn, k, 4)`` at flat indices ``base + {0, 1, W, W + 1}`` (``base (Pn, k)``)."""
    Pn, k = a.Xr.shape[0], len(a.maps)
    g_o = _f("native.cpu.tggc_observations_backward", "g_o", g_o, Pn, k, 2)
    g_X, g_taps = torch.empty(Pn, 3), torch.empty(Pn, k, 4)
    base = torch.empty(Pn, k, dtype=torch.int64)
    _lib().tggc_observations_backward(
        *_obs_args(a), g_o.data_ptr(), g_X.data_ptr(), g_taps.data_ptr(), base.data_ptr(), _nt()
    )
    return g_X, g_taps, base


@dataclass
class TGGCLossOutputs:
    """What :func:`tggc_loss_fused` writes, per sampled pixel (see its doc)."""

    rho: torch.Tensor  # (Pn,) robust cost (0 where not valid)
    valid: torch.Tensor  # (Pn,) bool
    residual: torch.Tensor  # (Pn,) |X_r - X*| (0 where dropped before the solve)
    X_star: torch.Tensor  # (Pn, 3) the consensus (0 where dropped)
    n_views: torch.Tensor  # (Pn,) int64 valid neighbours
    view_valid: torch.Tensor  # (Pn, k) bool
    g_d: torch.Tensor  # (Pn,) d rho / d depth (0 where not valid)
    g_taps: torch.Tensor  # (Pn, k, 4) d rho / d the four taps of each neighbour map
    base: torch.Tensor  # (Pn, k) int64 flat index of the first tap (taps base + {0, 1, W, W + 1})
    rho_sum: float = 0.0  # sum of rho over the valid pixels (in double)
    n_valid: int = 0
    views_mean: float = 0.0  # mean of n_views over all the pixels
    g_D: torch.Tensor | None = None  # (H, W) sum over pixels of d rho / d depth
    g_maps: dict | None = None  # map index -> (H_j, W_j) sum of d rho / d that map
    g_V: torch.Tensor | None = None  # (k + 1, 3, 4) float64 sum over valid pixels, d rho / d [R|t]


def _mats(kn, name, ts, *shape):
    """The float32 CPU contiguous tensors ``ts`` of ``shape`` (``None`` entries match any size),
    checked: the common case in one cheap test, the message from :func:`tensor` otherwise.
    Returns them contiguous (the list the caller keeps alive while C++ reads them)."""
    fixed = None not in shape
    out = list(ts)
    for j, t in enumerate(out):
        ok = isinstance(t, torch.Tensor) and t.dtype is F32
        ok = ok and (t.shape == shape if fixed else t.dim() == len(shape))
        if not (ok and t.device.type == "cpu" and t.is_contiguous()):
            out[j] = tensor(kn, f"{name}[{j}]", t, shape, F32, "cpu")
    return out


def tggc_loss_fused(
    D,
    pixels,
    Ks,
    Vs,
    maps,
    *,
    rel: float,
    occ_px: float,
    min_views: int,
    irls_scale: float,
    irls_iters: int,
    sigma: float,
    robust: str,
    max_r2: float,
    through_consensus: bool,
    cam_grad: bool = False,
    grad_depth: bool = False,
    grad_maps=(),
) -> TGGCLossOutputs:
    """The TGGC ``consensus`` loss in one pass (``csrc/losses/tggc_loss.cpp``): reference depth
    ``D (H, W)`` at ``pixels (Pn, 2)`` int64 ``(col, row)``; ``Ks`` and ``Vs``, each view's
    ``K (3, 3)`` and ``[R | t] (4, 4)`` float32 (reference first, then the k neighbours), and
    the neighbours' depth maps ``maps`` (k float32 tensors (H_j, W_j)). The gradients are those
    of each pixel's ``rho`` (``robust`` ``gm`` or ``l2``), also summed into ``g_D`` with
    ``grad_depth`` and into ``g_maps[j]`` for each ``j`` of ``grad_maps``; with ``cam_grad``
    also ``g_V``, summed over the valid pixels: with respect to each view's ``[R | t]``, the
    intrinsics held fixed."""
    kn = "native.cpu.tggc_loss_fused"
    D = _f(kn, "depth", D, None, None)
    H, W = D.shape
    pixels = tensor(kn, "pixels", pixels, (None, 2), torch.int64, "cpu")
    Pn, k = pixels.shape[0], len(maps)
    if robust not in ("gm", "l2") or irls_iters < 0 or min_views < 0:
        raise ValueError(
            f"{kn}: robust must be gm or l2, irls_iters and min_views >= 0; got {robust!r}, "
            f"{irls_iters}, {min_views}"
        )
    if irls_iters > 0 and not irls_scale > 0 or not sigma > 0:
        raise ValueError(f"{kn}: irls_scale and sigma must be positive, got {irls_scale}, {sigma}")
    if len(Ks) != k + 1 or len(Vs) != k + 1:
        raise ValueError(
            f"{kn}: need k + 1 = {k + 1} intrinsics and poses, got {len(Ks)}, {len(Vs)}"
        )
    Ks, Vs = _mats(kn, "Ks", Ks, 3, 3), _mats(kn, "Vs", Vs, 4, 4)
    views = [a for K, V in zip(Ks, Vs) for a in (K.data_ptr(), V.data_ptr())]
    ms = _mats(kn, "maps", maps, None, None)
    mp = [a for m in ms for a in (m.data_ptr(), m.shape[1], m.shape[0])]
    out = TGGCLossOutputs(
        rho=torch.empty(Pn),
        valid=torch.empty(Pn, dtype=torch.bool),
        residual=torch.empty(Pn),
        X_star=torch.empty(Pn, 3),
        n_views=torch.empty(Pn, dtype=torch.int64),
        view_valid=torch.empty(Pn, k, dtype=torch.bool),
        g_d=torch.empty(Pn),
        g_taps=torch.empty(Pn, k, 4),
        base=torch.empty(Pn, k, dtype=torch.int64),
    )
    stats = torch.empty(3, dtype=torch.float64)
    if cam_grad:
        out.g_V = torch.empty(k + 1, 3, 4, dtype=torch.float64)
    if grad_depth:
        out.g_D = torch.empty(H, W)
    out.g_maps = {int(j): torch.empty(ms[j].shape) for j in grad_maps}
    gm = [a for j, g in out.g_maps.items() for a in (j, g.data_ptr())]
    rc = _lib().tggc_loss_fused(
        Pn,
        k,
        D.data_ptr(),
        W,
        H,
        pixels.data_ptr(),
        views,
        mp,
        float(rel),
        float(occ_px),
        int(min_views),
        float(irls_scale),
        int(irls_iters),
        float(sigma),
        1 if robust == "gm" else 0,
        float(max_r2),
        1 if through_consensus else 0,
        out.rho.data_ptr(),
        out.valid.data_ptr(),
        out.residual.data_ptr(),
        out.X_star.data_ptr(),
        out.n_views.data_ptr(),
        out.view_valid.data_ptr(),
        out.g_d.data_ptr(),
        out.g_taps.data_ptr(),
        out.base.data_ptr(),
        out.g_V.data_ptr() if cam_grad else 0,
        stats.data_ptr(),
        out.g_D.data_ptr() if grad_depth else 0,
        gm,
        _nt(),
    )
    if rc != 0:
        raise ValueError(f"{kn}: pixels must lie inside the ({H}, {W}) depth map")
    rho_sum, n_valid, views_sum = stats.tolist()
    out.rho_sum, out.n_valid = rho_sum, int(n_valid)
    out.views_mean = views_sum / Pn if Pn else 0.0
    del ms, Ks, Vs
    return out


# -- losses: PGSR's NCC patches ------------------------------------------------------------------
MAX_NCC_RADIUS = 7  # csrc/losses/ncc.cpp holds patches up to 15 x 15


def _ncc_args(k, H, uv, ref_gray, nb_gray, s_r, s_n, radius):
    """The checked tensors (kept alive by the caller while C++ reads them) and the argument
    list the two NCC kernels share."""
    H = _f(k, "homographies", H, None, 3, 3)
    P = H.shape[0]
    if not 0 <= int(radius) <= MAX_NCC_RADIUS:
        raise ValueError(f"{k}: patch radius must be in 0..{MAX_NCC_RADIUS}, got {radius}")
    uv = _f(k, "uv", uv, P, 2)
    ref_gray = _f(k, "ref_gray", ref_gray, None, None)
    nb_gray = _f(k, "nb_gray", nb_gray, None, None)
    args = (
        P,
        H.data_ptr(),
        uv.data_ptr(),
        ref_gray.data_ptr(),
        ref_gray.shape[1],
        ref_gray.shape[0],
        nb_gray.data_ptr(),
        nb_gray.shape[1],
        nb_gray.shape[0],
        float(s_r),
        float(s_n),
        int(radius),
    )
    return (H, uv, ref_gray, nb_gray), args


def ncc_forward(
    H, uv, ref_gray, nb_gray, s_r: float, s_n: float, radius: int, keep_taps: bool = False
):
    """PGSR's patch scores ``clamp(1 - cc^2, 0, 2)`` (P,): patches of side ``2 radius + 1``
    centred on ``uv (P, 2)`` (render pixels) of the reference grey image, warped into the
    neighbour's by ``H (P, 3, 3)`` (render pixels to render pixels); the grey images are
    ``s_r`` / ``s_n`` times the render size. ``keep_taps``: also return the neighbour samples
    and their image derivatives ``(P, 3, S)``, which spare :func:`ncc_backward` sampling the
    neighbour again."""
    k = "native.cpu.ncc_forward"
    alive, args = _ncc_args(k, H, uv, ref_gray, nb_gray, s_r, s_n, radius)
    score = torch.empty(args[0])
    side = 2 * int(radius) + 1
    taps = torch.empty(args[0], 3, side * side) if keep_taps else None
    _lib().ncc_forward(*args, score.data_ptr(), 0 if taps is None else taps.data_ptr(), _nt())
    del alive
    return (score, taps) if keep_taps else score


def ncc_backward(H, uv, ref_gray, nb_gray, s_r: float, s_n: float, radius: int, g_score, taps=None):
    """dL/dH (P, 3, 3) of :func:`ncc_forward` from dL/d(score) (P,); ``taps``: what the forward
    kept with ``keep_taps`` (else the neighbour is sampled again)."""
    k = "native.cpu.ncc_backward"
    alive, args = _ncc_args(k, H, uv, ref_gray, nb_gray, s_r, s_n, radius)
    g_score = _f(k, "g_score", g_score, args[0])
    side = 2 * int(radius) + 1
    if taps is not None:
        taps = _f(k, "taps", taps, args[0], 3, side * side)
    g_H = torch.empty_like(alive[0])
    _lib().ncc_backward(
        *args, g_score.data_ptr(), 0 if taps is None else taps.data_ptr(), g_H.data_ptr(), _nt()
    )
    del alive, taps
    return g_H


def composite_backward_median(bins: TileBins, medpos, g_median):
    """Backward of a ``median_only`` :func:`composite_forward`: the gradient ``(N, 3)`` of the
    depth planes (pa, pb, pc), the only quantity the median's gradient reaches (each pixel's
    median Gaussian's); what :func:`composite_backward` gives in those columns, every other
    column of its record being zero."""
    k = "native.cpu.composite_backward_median"
    lib = _lib()
    W, H, n = bins.width, bins.height, bins.n
    medpos = _i(k, "medpos", medpos, H * W)
    g_median = _f(k, "g_median", g_median, H, W, 1)
    g_plane = torch.empty(n, 3)
    lib.backward_median(
        n,
        bins.address,
        bins.lst.data_ptr(),
        W,
        H,
        medpos.data_ptr(),
        g_median.data_ptr(),
        g_plane.data_ptr(),
    )
    return g_plane


# -- losses: the multi-view terms' neighbour footprint ------------------------------------------
def footprint_tiles(
    pixels, depth, K, viewmat, nb_K, nb_viewmat, nb_width: int, nb_height: int, with_pixels=False
):
    """The (ceil(Hn/16), ceil(Wn/16)) bool mask of the neighbour tiles holding the bilinear taps
    of where the reference ``pixels`` ((P, 2) int64 (col, row)) land through the reference
    ``depth`` ((H, W) float32); what ``neighbor_footprint`` + ``sample_tiles`` give, or a
    superset at tile edges (csrc/losses/footprint.cpp). ``with_pixels``: also the (Hn, Wn) bool
    mask of the taps themselves (``sample_pixels``' definition, or a superset), as ``(tiles,
    pixels)``."""
    k = "native.cpu.footprint_tiles"
    pixels = tensor(k, "pixels", pixels, (None, 2), torch.int64, "cpu")
    depth = _f(k, "depth", depth, None, None)
    K, nb_K = _f(k, "K", K, 3, 3), _f(k, "nb_K", nb_K, 3, 3)
    viewmat, nb_viewmat = _f(k, "viewmat", viewmat, 4, 4), _f(k, "nb_viewmat", nb_viewmat, 4, 4)
    gy, gx = (nb_height + 15) // 16, (nb_width + 15) // 16
    mask = torch.empty(gy, gx, dtype=torch.uint8)
    pmask = torch.empty(nb_height, nb_width, dtype=torch.uint8) if with_pixels else None
    H, W = depth.shape
    _lib().footprint_tiles(
        pixels.shape[0],
        pixels.data_ptr(),
        depth.data_ptr(),
        W,
        H,
        K.data_ptr(),
        viewmat.data_ptr(),
        nb_K.data_ptr(),
        nb_viewmat.data_ptr(),
        int(nb_width),
        int(nb_height),
        mask.data_ptr(),
        pmask.data_ptr() if with_pixels else 0,
    )
    return (mask.bool(), pmask.bool()) if with_pixels else mask.bool()


def depth_blocks(depth, block: int) -> torch.Tensor:
    """The row-major ids ((B,) int64) of the ``block`` x ``block`` pixel blocks of ``depth``
    ((H, W) float32) that hold a positive depth (csrc/losses/region.cpp)."""
    k = "native.cpu.depth_blocks"
    depth = _f(k, "depth", depth, None, None)
    H, W = depth.shape
    out = torch.empty(-(-H // block) * -(-W // block), dtype=torch.int64)
    n = _lib().depth_blocks(depth.data_ptr(), W, H, int(block), out.data_ptr())
    return out[:n]


def block_pixels(depth, block: int, chosen) -> torch.Tensor:
    """The positive-depth pixels ((P, 2) int64 (col, row), row-major) of ``depth`` ((H, W)
    float32) inside the ``block`` x ``block`` blocks marked in ``chosen`` ((ceil(H/block),
    ceil(W/block)) bool) (csrc/losses/region.cpp)."""
    k = "native.cpu.block_pixels"
    depth = _f(k, "depth", depth, None, None)
    H, W = depth.shape
    chosen = tensor(k, "chosen", chosen, (-(-H // block), -(-W // block)), torch.bool, "cpu")
    out = torch.empty(H * W, 2, dtype=torch.int64)
    n = _lib().block_pixels(depth.data_ptr(), W, H, int(block), chosen.data_ptr(), out.data_ptr())
    return out[:n]


def kept_pixels(err, valid, threshold: float) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """PGSR's geometric term's pixels and weights: of ``err (P)`` float32 and ``valid (P)``
    bool, the weights ``exp(-err)`` where ``valid & (err < threshold)``, 0 elsewhere ((P,)
    float32), the kept indices ((n,) int64, ascending, as ``keep.nonzero()`` lists them), and
    whether every ``err`` is finite (csrc/losses/region.cpp). ``threshold`` is compared in
    float32, as PyTorch compares a float32 tensor with a Python number."""
    k = "native.cpu.kept_pixels"
    n = _n(k, "err", err)
    err = _f(k, "err", err, n)
    valid = tensor(k, "valid", valid, (n,), torch.bool, "cpu")
    weight = torch.empty(n)
    idx = torch.empty(n, dtype=torch.int64)
    finite = torch.empty(1, dtype=torch.uint8)
    m = _lib().kept_pixels(
        n,
        err.data_ptr(),
        valid.data_ptr(),
        float(threshold),
        weight.data_ptr(),
        idx.data_ptr(),
        finite.data_ptr(),
    )
    return weight, idx[:m], bool(finite[0])


def below_weights(x, threshold: float, w) -> tuple[torch.Tensor, int, bool]:
    """PGSR's valid NCC patches and their weights: of ``x (P)`` and ``w (P)`` float32, ``w``
    where ``x < threshold`` (compared in float32), 0 elsewhere ((P,) float32), how many, and
    whether every ``x`` is finite (csrc/losses/region.cpp)."""
    k = "native.cpu.below_weights"
    n = _n(k, "x", x)
    x, w = _f(k, "x", x, n), _f(k, "w", w, n)
    out = torch.empty(n)
    finite = torch.empty(1, dtype=torch.uint8)
    m = _lib().below_weights(
        n, x.data_ptr(), float(threshold), w.data_ptr(), out.data_ptr(), finite.data_ptr()
    )
    return out, int(m), bool(finite[0])


# -- losses: PGSR's forward-backward reprojection ----------------------------------------------
def _geo_args(k, uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth):
    P = _n(k, "uv", uv)
    uv, d = _f(k, "uv", uv, P, 2), _f(k, "d", d, P)
    K, nb_K = _f(k, "K", K, 3, 3), _f(k, "nb_K", nb_K, 3, 3)
    viewmat, nb_viewmat = _f(k, "viewmat", viewmat, 4, 4), _f(k, "nb_viewmat", nb_viewmat, 4, 4)
    nb_depth = _f(k, "nb_depth", nb_depth, None, None)
    Hn, Wn = nb_depth.shape
    keep = (uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth)
    args = (P,) + tuple(t.data_ptr() for t in keep) + (Wn, Hn)
    return keep, args


def geo_forward(uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth, min_depth: float):
    """PGSR's forward-backward reprojection error (csrc/losses/geo.cpp): ``err (P)`` pixels and
    ``valid (P)`` bool of the reference pixels ``uv (P, 2)`` (continuous, centres at +0.5) with
    depths ``d (P)`` against the neighbour's depth map ``nb_depth (Hn, Wn)``."""
    keep, args = _geo_args("native.cpu.geo_forward", uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth)
    err = torch.empty(args[0])
    valid = torch.empty(args[0], dtype=torch.uint8)
    _lib().geo_forward(*args, float(min_depth), err.data_ptr(), valid.data_ptr(), _nt())
    del keep
    return err, valid.bool()


def geo_backward(
    uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth, min_depth: float, g_err, pose: bool = False
):
    """For ``g_err (P)``: ``g_d (P)`` and ``g_nb_depth (Hn, Wn)``, and with ``pose`` the
    gradient ``(12,)`` float64 to the relative pose (``M = Rn R^T`` row-major, then
    ``b = tn - M t``), else None."""
    k = "native.cpu.geo_backward"
    keep, args = _geo_args(k, uv, d, K, viewmat, nb_K, nb_viewmat, nb_depth)
    g_err = _f(k, "g_err", g_err, args[0])
    g_d = torch.empty(args[0])
    g_nb = torch.empty(keep[-1].shape)
    g_rel = torch.empty(12, dtype=torch.float64) if pose else None
    _lib().geo_backward(
        *args,
        float(min_depth),
        g_err.data_ptr(),
        g_d.data_ptr(),
        g_nb.data_ptr(),
        g_rel.data_ptr() if pose else 0,
        _nt(),
    )
    del keep
    return g_d, g_nb, g_rel


# -- losses: PGSR's plane-induced homographies -------------------------------------------------
def _homography_args(k, uv, d, normal, K, viewmat, nb_K, nb_viewmat):
    P = _n(k, "uv", uv)
    keep = (
        _f(k, "uv", uv, P, 2),
        _f(k, "d", d, P),
        _f(k, "normal", normal, P, 3),
        _f(k, "K", K, 3, 3),
        _f(k, "viewmat", viewmat, 4, 4),
        _f(k, "nb_K", nb_K, 3, 3),
        _f(k, "nb_viewmat", nb_viewmat, 4, 4),
    )
    return keep, (P,) + tuple(t.data_ptr() for t in keep)


def plane_homographies(uv, d, normal, K, viewmat, nb_K, nb_viewmat):
    """PGSR's homographies ``H (P, 3, 3)`` (reference render pixels to the neighbour's) of the
    planes through reference pixels ``uv (P, 2)`` at depths ``d (P)`` with camera-space normals
    ``normal (P, 3)`` (csrc/losses/homography.cpp)."""
    keep, args = _homography_args(
        "native.cpu.plane_homographies", uv, d, normal, K, viewmat, nb_K, nb_viewmat
    )
    H = torch.empty(args[0], 3, 3)
    _lib().plane_homographies(*args, H.data_ptr())
    del keep
    return H


def plane_homographies_backward(
    uv, d, normal, K, viewmat, nb_K, nb_viewmat, g_H, pose: bool = False
):
    """For ``g_H (P, 3, 3)``: ``g_d (P)`` and ``g_normal (P, 3)``, and with ``pose`` the
    relative pose's gradient as :func:`geo_backward`'s, else None."""
    k = "native.cpu.plane_homographies_backward"
    keep, args = _homography_args(k, uv, d, normal, K, viewmat, nb_K, nb_viewmat)
    g_H = _f(k, "g_H", g_H, args[0], 3, 3)
    g_d, g_n = torch.empty(args[0]), torch.empty(args[0], 3)
    g_rel = torch.empty(12, dtype=torch.float64) if pose else None
    _lib().plane_homographies_backward(
        *args, g_H.data_ptr(), g_d.data_ptr(), g_n.data_ptr(), g_rel.data_ptr() if pose else 0
    )
    del keep
    return g_d, g_n, g_rel
