"""The C++ CPU backend as autograd Functions.

``_Preprocess`` projects every Gaussian (``gaussian_math.h``: EWA, 2D filter, conic, exact
depth plane, normal) and back-propagates by hand into means, quaternions, scales, opacities and
the camera pose (the intrinsics, when asked, through the PyTorch projection); ``_ShColors`` evaluates the view-dependent SH colours; ``_Composite`` bins into
16x16 tiles, composites and back-propagates. The 3D filter is a PyTorch op before them. float32,
with ``torch.get_num_threads()`` threads; the kernels are called through
:mod:`triags.native.cpu`, which checks and allocates. No buffer is per pixel per Gaussian:
memory is linear in Gaussians + (tile, Gaussian) pairs + pixels.
"""

from __future__ import annotations

import torch

from ..cameras import intrinsics_inverse
from ..native import cpu as kernels
from ..native._checks import kernel_input
from .projection import TILE, Projected, apply_filter_3d, join_sh, view_colors

_c = kernel_input


class _Preprocess(torch.autograd.Function):
    """C++ projection of every Gaussian (gaussian_math.h), with its hand-written backward."""

    @staticmethod
    def forward(
        ctx, means, quats, scales, opac, viewmat, K, width, height, near, far, kernel, tile_mask
    ):
        means, quats, scales, opac, viewmat, K = map(_c, (means, quats, scales, opac, viewmat, K))
        Kinv = _c(intrinsics_inverse(K))
        cam = (viewmat, K, Kinv, width, height, near, far, kernel)
        (means2d, conic, opac_out, plane, bounds, normal, depths, radii, rect) = kernels.preprocess(
            means, quats, scales, opac, *cam, tile_mask
        )
        ctx.save_for_backward(means, quats, scales, opac, radii, viewmat, K, Kinv)
        ctx.cam = (width, height, float(near), float(far), float(kernel))
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None, not zeros
        ctx.mark_non_differentiable(bounds, depths, radii, rect)
        return means2d, conic, opac_out, plane, normal, bounds, depths, radii, rect

    @staticmethod
    def backward(ctx, g_means2d, g_conic, g_opac, g_plane, g_normal, *_):
        means, quats, scales, opac, radii, viewmat, K, Kinv = ctx.saved_tensors
        parts = (g_means2d, g_conic, g_opac, g_plane, g_normal)
        g_means, g_quats, g_scales, g_op, g_vm = kernels.preprocess_backward(
            means, quats, scales, opac, radii, viewmat, K, Kinv, *ctx.cam, *parts
        )
        g_K = None
        if ctx.needs_input_grad[5]:
            gin = torch.cat(  # (N, 12): only this rare path (focal refinement) joins them
                [
                    torch.zeros(means.shape[0], w) if g is None else g.float().reshape(-1, w)
                    for g, w in zip(parts, (2, 3, 1, 3, 3))
                ],
                1,
            )
            g_K = _intrinsics_grad(means, quats, scales, opac, radii, viewmat, K, ctx.cam, gin)
        return g_means, g_quats, g_scales, g_op, g_vm, g_K, None, None, None, None, None, None


def _intrinsics_grad(means, quats, scales, opac, radii, viewmat, K, cam, gin):
    """dL/dK of the projection (asked only when the focal length is refined): the PyTorch
    definition (``projection.preprocess``) re-run on the Gaussians a gradient reached, and its
    vector-Jacobian product with the incoming gradients, in float64."""
    from .projection import preprocess as reference_preprocess

    width, height, near, far, kernel = cam
    rows = (radii > 0) & (gin != 0).any(1)
    if not rows.any():
        return torch.zeros_like(K)
    d = lambda t: t[rows].double()  # noqa: E731
    Kd = K.double().requires_grad_(True)
    with torch.enable_grad():
        p = reference_preprocess(
            d(means),
            d(quats) / d(quats).norm(dim=-1, keepdim=True),
            d(scales),
            d(opac),
            torch.zeros(int(rows.sum()), 3, dtype=torch.float64),
            viewmat.double(),
            Kd,
            width,
            height,
            near_plane=near,
            far_plane=far,
            kernel_size=kernel,
        )
        g = gin[rows].double()
        outs = (p.means2d, p.conic, p.opacity, p.plane, p.normal)
        grads = (g[:, 0:2], g[:, 2:5], g[:, 5], g[:, 6:9], g[:, 9:12])
        pairs = [(o, g) for o, g in zip(outs, grads) if o.requires_grad]  # the normal: no K
        (g_K,) = torch.autograd.grad([o for o, _ in pairs], Kd, [g for _, g in pairs])
    return g_K.to(K.dtype)


class _ShColors(torch.autograd.Function):
    """``projection.view_colors`` for SH features in C++: one pass per Gaussian each way. The
    coefficients come as one (N, K, 3) tensor, or as the model's DC and rest tensors (``rest``),
    which are read and given gradients in place: joining them would copy every coefficient
    forward and split the gradient into copies backward."""

    @staticmethod
    def forward(ctx, means, coeffs, campos, degree, rest=None):
        means, coeffs, campos = map(_c, (means, coeffs, campos))
        rest = None if rest is None else _c(rest)
        out = kernels.sh_forward(means, coeffs, campos, degree, rest=rest)
        ctx.save_for_backward(means, coeffs, campos, rest)
        ctx.degree = degree
        return out

    @staticmethod
    def backward(ctx, g_out):
        means, coeffs, campos, rest = ctx.saved_tensors
        *g_sh, g_means = kernels.sh_backward(means, coeffs, campos, ctx.degree, g_out, rest=rest)
        # at degree 0 the rest is not read: no gradient (None, as a slice it was never cut
        # from would get), so the optimiser leaves its moments alone until the degree rises
        g_rest = g_sh[1] if rest is not None and ctx.degree > 0 else None
        # the camera centre moves every direction at once: its gradient is minus their sum
        return g_means, g_sh[0], -g_means.sum(0), None, g_rest


def sh_colors(means, colors, viewmat, sh_degree):
    """:func:`triags.render.projection.view_colors` with the SH evaluation in C++; ``colors``
    may be the pair (DC (N, 1, 3), rest (N, K-1, 3))."""
    split = isinstance(colors, (tuple, list))
    K = colors[0].shape[1] + colors[1].shape[1] if split else colors.shape[1]
    if (
        sh_degree is None
        or (not split and colors.dim() != 3)
        or K < (sh_degree + 1) ** 2
        or sh_degree > 3
    ):
        return view_colors(means, join_sh(colors, sh_degree), viewmat, sh_degree)
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    campos = -(Rw.T @ tw)  # autograd carries its gradient on to the pose
    if split:
        return _ShColors.apply(means, colors[0], campos, int(sh_degree), colors[1])
    return _ShColors.apply(means, colors, campos, int(sh_degree))


def preprocess(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmat,
    K,
    width,
    height,
    *,
    sh_degree=None,
    near_plane=0.01,
    far_plane=1e10,
    filter_3d=None,
    kernel_size=0.0,
    tile_mask=None,
) -> Projected:
    """:func:`triags.render.projection.preprocess` with the projection in C++ (float32).
    ``tile_mask`` ((tiles_y, tiles_x) bool, or None): the Gaussians whose tile rectangle holds
    no kept tile get radius 0, for a render that bins with the same mask."""
    scales, opacities = apply_filter_3d(scales, opacities, filter_3d)
    (means2d, conic, opac, plane, normal, bounds, depths, radii, rect) = _Preprocess.apply(
        means,
        quats,
        scales,
        opacities,
        viewmat,
        K,
        width,
        height,
        near_plane,
        far_plane,
        kernel_size,
        tile_mask,
    )
    rgb = sh_colors(means, colors, viewmat, sh_degree)
    return Projected(means2d, conic, opac, plane, bounds, normal, rgb, depths, radii, rect)


class _Composite(torch.autograd.Function):
    """Projected Gaussians in, images out: tile binning, front-to-back compositing, and the
    back-to-front backward into every projected quantity and the colours."""

    @staticmethod
    def forward(
        ctx,
        means2d,
        tap_abs,
        conic,
        opac,
        plane,
        normal,
        colors,
        bg,
        bounds,
        depths,
        radii,
        rect,
        width,
        height,
        tile_mask,
        median_only=False,
        pixel_mask=None,
    ):
        colors, bg = _c(colors), _c(bg)
        bins = kernels.bin_splats(
            _c(means2d),
            _c(conic),
            _c(opac),
            _c(plane),
            _c(bounds),
            _c(normal),
            _c(depths),
            _c(radii, torch.int32),
            _c(rect, torch.int32),
            width,
            height,
            TILE,
            tile_mask,
        )
        (color, alpha, depth, median, nimg, t_final, nnorm, last, medpos) = (
            kernels.composite_forward(bins, colors, bg, median_only, pixel_mask)
        )
        ctx.save_for_backward(colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos)
        ctx.bins = bins
        ctx.median_only = median_only
        ctx.set_materialize_grads(False)  # image_grads fills in what is None
        # median_only: color, alpha, depth and nimg are None (nothing was composited into them)
        return color, alpha, depth, median, nimg

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth, g_median, g_normal):
        colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos = ctx.saved_tensors
        bins = ctx.bins
        if ctx.median_only:
            if g_median is None:
                g_median = torch.zeros(bins.height, bins.width, 1)
            g_plane = kernels.composite_backward_median(bins, medpos, _c(g_median))
            # nothing else gets a gradient: the preprocess backward then reads the planes alone
            return (None,) * 4 + (g_plane,) + (None,) * 12
        g_color, g_alpha, g_depth, g_median, g_normal = image_grads(
            (g_color, g_alpha, g_depth, g_median, g_normal), bins.height, bins.width, colors
        )
        g_bg = background_grad(ctx, t_final, g_color)
        grads = kernels.composite_backward(
            bins,
            colors,
            bg,
            alpha,
            depth,
            nimg,
            t_final,
            nnorm,
            last,
            medpos,
            g_color,
            g_alpha,
            g_depth,
            g_median,
            g_normal,
        )
        return split_grads(grads, g_bg) + (None, None, None)


KGRAD = 13  # fixed part of the per-Gaussian gradient record (csrc/cpu/raster_cpu.h)


def image_grads(grads, height: int, width: int, colors):
    """The five output images' gradients (colour, alpha, depth, median, normal) as float32
    tensors, zeros for the outputs autograd left out."""
    shapes = ((colors.shape[1],), (1,), (1,), (1,), (3,))
    return tuple(
        torch.zeros(height, width, *c, device=colors.device) if g is None else _c(g)
        for g, c in zip(grads, shapes)
    )


def background_grad(ctx, t_final, g_color):
    """dL/d(background) = sum over pixels of T_final * dL/d(colour), when it is asked for
    (the background is input 7 of both composite Functions)."""
    if not ctx.needs_input_grad[7]:
        return None
    H, W = g_color.shape[:2]
    return (t_final.view(H, W, 1) * g_color).sum((0, 1))


def split_grads(grads, g_bg):
    """The per-Gaussian gradient record as the composite Functions' input gradients."""
    return (
        grads[:, 0:2],
        grads[:, 2],
        grads[:, 3:6],
        grads[:, 6],
        grads[:, 7:10],
        grads[:, 10:13],
        grads[:, KGRAD:],
        g_bg,
        None,
        None,
        None,
        None,
        None,
        None,
    )


def composite(
    p: Projected,
    width: int,
    height: int,
    background: torch.Tensor,
    grad_tap: torch.Tensor | None,
    tile_mask: torch.Tensor | None = None,
    median_only: bool = False,
    pixel_mask: torch.Tensor | None = None,
):
    """Same contract as :func:`triags.render.reference.composite`, in C++; ``tile_mask``
    ((tiles_y, tiles_x) bool) renders only the tiles it sets (the others come out empty: the
    background colour, zero alpha, depth and normal) and costs only theirs. ``median_only``:
    only the median depth is computed (the other four outputs are None), each pixel stopping
    once its median is settled. ``pixel_mask`` ((H, W) bool): only those pixels
    composite (the others come out empty, like a cleared tile's)."""
    means2d, tap_abs = tap_inputs(p, grad_tap)
    return _Composite.apply(
        means2d,
        tap_abs,
        p.conic,
        p.opacity,
        p.plane,
        p.normal,
        p.colors,
        background,
        p.invz_bounds,
        p.depths,
        p.radii,
        p.rect,
        width,
        height,
        tile_mask,
        median_only,
        pixel_mask,
    )


def tap_inputs(p: Projected, grad_tap: torch.Tensor | None):
    """The projected centres with the densification taps added, and the |grad| tap."""
    means2d = p.means2d
    tap_abs = means2d.new_zeros(means2d.shape[0])
    if grad_tap is not None:
        means2d = means2d + grad_tap[:, :2]
        tap_abs = grad_tap[:, 2]
    return means2d, tap_abs
