"""The C++ CPU backend as two autograd Functions.

``_Preprocess`` projects every Gaussian (``csrc/gaussian_math.h``: EWA, 2D filter, conic, exact
depth plane, normal) and back-propagates by hand into means, quaternions, scales, opacities and
the camera pose; ``_Composite`` bins into 16x16 tiles, composites and back-propagates
(``csrc/cpu``); ``_ShColors`` evaluates the view-dependent SH colours (``csrc/cpu/sh.cpp``).
The 3D filter is a PyTorch op before them. float32, with
``torch.get_num_threads()`` threads. Buffers are allocated here (torch) and handed to C++ by
address, after being made contiguous float32/int32 CPU tensors. No buffer is per pixel per
Gaussian: memory is linear in Gaussians + (tile, Gaussian) pairs + pixels.
"""

from __future__ import annotations

import torch

from . import _ext
from .projection import TILE, Projected, apply_filter_3d, view_colors


# Set STATS to a dict to have the next CPU renders add their work counters to it:
# "rows" (16-pixel rows evaluated per Gaussian), "composited" (Gaussian-pixel pairs blended).
STATS: dict | None = None


def _c(t: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


class _Preprocess(torch.autograd.Function):
    """C++ projection of every Gaussian (gaussian_math.h), with its hand-written backward."""

    @staticmethod
    def forward(ctx, means, quats, scales, opac, viewmat, K, width, height, near, far, kernel):
        ext = _ext.load()
        n = means.shape[0]
        means, quats, scales, opac, viewmat, K = map(_c, (means, quats, scales, opac, viewmat, K))
        Kinv = _c(torch.linalg.inv(K))
        f = dict(dtype=torch.float32)
        means2d, bounds = torch.empty(n, 2, **f), torch.empty(n, 2, **f)
        conic, plane, normal = (torch.empty(n, 3, **f) for _ in range(3))
        opac_out, depths = torch.empty(n, **f), torch.empty(n, **f)
        radii = torch.empty(n, dtype=torch.int32)
        rect = torch.empty(n, 4, dtype=torch.int32)
        cam = (viewmat.data_ptr(), K.data_ptr(), Kinv.data_ptr(), width, height, float(near),
               float(far), float(kernel))
        ext.preprocess(n, means.data_ptr(), quats.data_ptr(), scales.data_ptr(), opac.data_ptr(),
                       *cam, means2d.data_ptr(), conic.data_ptr(), opac_out.data_ptr(),
                       plane.data_ptr(), bounds.data_ptr(), normal.data_ptr(), depths.data_ptr(),
                       radii.data_ptr(), rect.data_ptr())
        ctx.save_for_backward(means, quats, scales, opac, radii, viewmat, K, Kinv)
        ctx.cam = (width, height, float(near), float(far), float(kernel))
        ctx.mark_non_differentiable(bounds, depths, radii, rect)
        return means2d, conic, opac_out, plane, normal, bounds, depths, radii, rect

    @staticmethod
    def backward(ctx, g_means2d, g_conic, g_opac, g_plane, g_normal, *_):
        ext = _ext.load()
        means, quats, scales, opac, radii, viewmat, K, Kinv = ctx.saved_tensors
        n = means.shape[0]
        parts = [g_means2d, g_conic, g_opac[:, None] if g_opac is not None else None, g_plane,
                 g_normal]
        widths = (2, 3, 1, 3, 3)
        gin = torch.cat([torch.zeros(n, w) if g is None else g.float() for g, w in
                         zip(parts, widths)], 1).contiguous()
        g_means, g_scales = torch.empty(n, 3), torch.empty(n, 3)
        g_quats, g_op = torch.empty(n, 4), torch.empty(n)
        g_vm = torch.empty(4, 4)
        width, height, near, far, kernel = ctx.cam
        ext.preprocess_backward(n, means.data_ptr(), quats.data_ptr(), scales.data_ptr(),
                                opac.data_ptr(), radii.data_ptr(), viewmat.data_ptr(),
                                K.data_ptr(), Kinv.data_ptr(), width, height, near, far, kernel,
                                gin.data_ptr(), g_means.data_ptr(), g_quats.data_ptr(),
                                g_scales.data_ptr(), g_op.data_ptr(), g_vm.data_ptr(),
                                torch.get_num_threads())
        return g_means, g_quats, g_scales, g_op, g_vm, None, None, None, None, None, None


class _ShColors(torch.autograd.Function):
    """``projection.view_colors`` for SH features in C++: one pass per Gaussian each way."""

    @staticmethod
    def forward(ctx, means, coeffs, campos, degree):
        ext = _ext.load()
        means, coeffs, campos = map(_c, (means, coeffs, campos))
        n, K, C = coeffs.shape
        out = torch.empty(n, C)
        ext.sh_forward(n, K, C, degree, means.data_ptr(), coeffs.data_ptr(), campos.data_ptr(),
                       out.data_ptr(), torch.get_num_threads())
        ctx.save_for_backward(means, coeffs, campos)
        ctx.degree = degree
        return out

    @staticmethod
    def backward(ctx, g_out):
        ext = _ext.load()
        means, coeffs, campos = ctx.saved_tensors
        n, K, C = coeffs.shape
        g_coeffs, g_means = torch.empty(n, K, C), torch.empty(n, 3)
        g_out = _c(g_out)  # held here: a temporary's address would dangle during the call
        ext.sh_backward(n, K, C, ctx.degree, means.data_ptr(), coeffs.data_ptr(),
                        campos.data_ptr(), g_out.data_ptr(), g_coeffs.data_ptr(),
                        g_means.data_ptr(), torch.get_num_threads())
        # the camera centre moves every direction at once: its gradient is minus their sum
        return g_means, g_coeffs, -g_means.sum(0), None


def sh_colors(means, colors, viewmat, sh_degree):
    """:func:`triags.render.projection.view_colors` with the SH evaluation in C++."""
    if sh_degree is None or colors.dim() != 3 or colors.shape[1] < (sh_degree + 1) ** 2 \
            or sh_degree > 3:
        return view_colors(means, colors, viewmat, sh_degree)
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    campos = -(Rw.T @ tw)  # autograd carries its gradient on to the pose
    return _ShColors.apply(means, colors, campos, int(sh_degree))


def preprocess(means, quats, scales, opacities, colors, viewmat, K, width, height, *,
               sh_degree=None, near_plane=0.01, far_plane=1e10, filter_3d=None,
               kernel_size=0.0) -> Projected:
    """:func:`triags.render.projection.preprocess` with the projection in C++ (float32)."""
    scales, opacities = apply_filter_3d(scales, opacities, filter_3d)
    (means2d, conic, opac, plane, normal, bounds, depths, radii,
     rect) = _Preprocess.apply(means, quats, scales, opacities, viewmat, K, width, height,
                               near_plane, far_plane, kernel_size)
    rgb = sh_colors(means, colors, viewmat, sh_degree)
    return Projected(means2d, conic, opac, plane, bounds, normal, rgb, depths, radii, rect)


def forward_buffers(width: int, height: int, C: int):
    """The raw-address forward's outputs, allocated: colour (H, W, C); alpha, depth, median
    (H, W, 1); normal (H, W, 3); and what the backward reads per pixel: t_final, nnorm (H*W)
    float32, last, medpos (H*W) int32."""
    f = dict(dtype=torch.float32)
    color = torch.empty(height, width, C, **f)
    alpha, depth, median = (torch.empty(height, width, 1, **f) for _ in range(3))
    nimg = torch.empty(height, width, 3, **f)
    t_final, nnorm = torch.empty(height * width, **f), torch.empty(height * width, **f)
    last = torch.empty(height * width, dtype=torch.int32)
    medpos = torch.empty(height * width, dtype=torch.int32)
    return color, alpha, depth, median, nimg, t_final, nnorm, last, medpos


class _Composite(torch.autograd.Function):
    """Tensors in, images out. ``ext_load`` returns either the CPU extension (raw-address
    protocol: ``pack``/``sort_and_count``/``fill_tiles``/``forward``/``backward``) or an
    extension with the tensor protocol (``forward`` returning the 12 tensors below and
    ``backward`` returning the (N, 13 + C) gradient record), as the CUDA backend provides."""

    @staticmethod
    def forward(ctx, means2d, tap_abs, conic, opac, plane, normal, colors, bg, bounds, depths,
                radii, rect, width, height, ext_load):
        ext = ext_load()
        ctx.ext_load = ext_load
        nt = torch.get_num_threads()
        if not hasattr(ext, "pack"):
            c = lambda t: t.detach().contiguous()  # noqa: E731
            outs = ext.forward(c(means2d), c(conic), c(opac), c(plane), c(bounds), c(normal),
                               c(colors), c(bg), c(depths), _c(radii, torch.int32),
                               _c(rect, torch.int32), width, height, nt)
            color, alpha, depth, median, nimg = outs[:5]
            ctx.save_for_backward(colors, bg, *outs[1:3], *outs[4:])
            ctx.meta = (width, height, None, 0)
            return color, alpha, depth, median, nimg
        n, C = means2d.shape[0], colors.shape[1]
        gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
        means2d, conic, opac, plane, bounds, normal, colors, bg, depths = map(
            _c, (means2d, conic, opac, plane, bounds, normal, colors, bg, depths))
        radii, rect = _c(radii, torch.int32), _c(rect, torch.int32)
        splats = torch.empty(n * ext.SPLAT_BYTES + 64, dtype=torch.uint8)
        sp_addr = (splats.data_ptr() + 63) // 64 * 64  # the records are 64-byte aligned
        ext.pack(n, means2d.data_ptr(), conic.data_ptr(), opac.data_ptr(), plane.data_ptr(),
                 bounds.data_ptr(), normal.data_ptr(), sp_addr)
        ids = torch.empty(n, dtype=torch.int32)
        offsets = torch.empty(gx * gy + 1, dtype=torch.int32)
        m = ext.sort_and_count(n, depths.data_ptr(), radii.data_ptr(), rect.data_ptr(), width,
                               height, ids.data_ptr(), offsets.data_ptr())
        npairs = int(offsets[-1])
        lst = torch.empty(max(npairs, 1), dtype=torch.int32)
        ent = torch.empty(max(npairs, 1), dtype=torch.int32)
        gstart = torch.empty(m + 1, dtype=torch.int32)
        ext.fill_tiles(m, ids.data_ptr(), rect.data_ptr(), width, height, offsets.data_ptr(),
                       lst.data_ptr(), ent.data_ptr(), gstart.data_ptr())

        color, alpha, depth, median, nimg, t_final, nnorm, last, medpos = forward_buffers(
            width, height, C)
        stats = torch.zeros(2, dtype=torch.int64) if STATS is not None else None
        ext.forward(sp_addr, colors.data_ptr(), C, bg.data_ptr(), offsets.data_ptr(),
                    lst.data_ptr(), width, height, nt, color.data_ptr(),
                    alpha.data_ptr(), depth.data_ptr(), median.data_ptr(), nimg.data_ptr(),
                    t_final.data_ptr(), nnorm.data_ptr(), last.data_ptr(), medpos.data_ptr(),
                    stats.data_ptr() if stats is not None else 0)
        if stats is not None:
            STATS["rows"] = STATS.get("rows", 0) + int(stats[0])
            STATS["composited"] = STATS.get("composited", 0) + int(stats[1])
            STATS["pixels"] = STATS.get("pixels", 0) + width * height
        ctx.save_for_backward(colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos,
                              splats, offsets, lst, ids, ent, gstart)
        ctx.meta = (width, height, sp_addr - splats.data_ptr(), m)
        return color, alpha, depth, median, nimg

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth, g_median, g_normal):
        (colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos, splats, offsets,
         lst, *bins) = ctx.saved_tensors
        width, height, sp_off = ctx.meta[:3]
        ext = ctx.ext_load()
        n, C = colors.shape
        dev = colors.device

        def z(g, shape):
            return torch.zeros(shape, device=dev) if g is None else _c(g)

        g_color = z(g_color, (height, width, C))
        g_alpha, g_depth, g_median = (z(g, (height, width, 1))
                                      for g in (g_alpha, g_depth, g_median))
        g_normal = z(g_normal, (height, width, 3))
        g_bg = None
        if ctx.needs_input_grad[7]:
            g_bg = (t_final.view(height, width, 1) * g_color).sum((0, 1))
        if sp_off is None:  # tensor protocol
            grads = ext.backward(splats, colors.detach().contiguous(), bg.detach().contiguous(),
                                 offsets, lst, width, height, torch.get_num_threads(), alpha,
                                 depth, nimg, t_final, nnorm, last, medpos, g_color, g_alpha,
                                 g_depth, g_median, g_normal)
            return _split(grads, g_bg)
        grads = torch.empty(n, ext.GRAD_FIXED + C, dtype=torch.float32)
        ids, ent, gstart = bins
        ext.backward(n, splats.data_ptr() + sp_off, colors.data_ptr(), C, bg.data_ptr(),
                     offsets.data_ptr(), lst.data_ptr(), ids.data_ptr(), ent.data_ptr(),
                     gstart.data_ptr(), ctx.meta[3], width, height,
                     torch.get_num_threads(), alpha.data_ptr(), depth.data_ptr(),
                     nimg.data_ptr(), t_final.data_ptr(), nnorm.data_ptr(), last.data_ptr(),
                     medpos.data_ptr(), g_color.data_ptr(), g_alpha.data_ptr(),
                     g_depth.data_ptr(), g_median.data_ptr(), g_normal.data_ptr(),
                     grads.data_ptr())
        return _split(grads, g_bg)


KGRAD = 13  # fixed part of the per-Gaussian gradient record (csrc/cpu/raster_cpu.h)


def _split(grads, g_bg):
    return (grads[:, 0:2], grads[:, 2], grads[:, 3:6], grads[:, 6], grads[:, 7:10],
            grads[:, 10:13], grads[:, KGRAD:], g_bg, None, None, None, None, None, None, None)


def composite(p: Projected, width: int, height: int, background: torch.Tensor,
              grad_tap: torch.Tensor | None, ext_load=None):
    """Same contract as :func:`triags.render.reference.composite`, in C++ (or, with
    ``ext_load`` returning a tensor-protocol extension, on its device)."""
    means2d = p.means2d
    tap_abs = means2d.new_zeros(means2d.shape[0])
    if grad_tap is not None:
        means2d = means2d + grad_tap[:, :2]
        tap_abs = grad_tap[:, 2]
    return _Composite.apply(means2d, tap_abs, p.conic, p.opacity, p.plane, p.normal, p.colors,
                            background, p.invz_bounds, p.depths, p.radii, p.rect, width, height,
                            ext_load or _ext.load)
