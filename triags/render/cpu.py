"""The C++ CPU compositing stage as an autograd Function.

Per-Gaussian preprocessing (projection, EWA, planes, normals, SH) is the shared PyTorch code of
:mod:`triags.render.projection`; this module bins, composites and back-propagates in C++
(:mod:`triags.render._ext`), float32, threads = ``torch.get_num_threads()``.
"""

from __future__ import annotations

import torch

from . import _ext
from .projection import Projected

KGRAD = 13  # fixed part of the per-Gaussian gradient record (see csrc/cpu/raster_cpu.h)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, tap_abs, conic, opac, plane, normal, colors, bg, bounds, depths,
                radii, rect, width, height, ext_load=None):
        ctx.ext_load = ext_load or _ext.load  # the CUDA backend passes its own loader
        ext = ctx.ext_load()
        nt = torch.get_num_threads()
        c = lambda t: t.detach().contiguous()  # noqa: E731
        (color, alpha, depth, median, nimg, t_final, nnorm, last, medpos, splats, offsets,
         lst) = ext.forward(c(means2d), c(conic), c(opac), c(plane), c(bounds), c(normal),
                            c(colors), c(bg), c(depths), c(radii), c(rect), width, height, nt)
        ctx.save_for_backward(colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos,
                              splats, offsets, lst)
        ctx.dims = (width, height)
        return color, alpha, depth, median, nimg

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth, g_median, g_normal):
        (colors, bg, alpha, depth, nimg, t_final, nnorm, last, medpos, splats, offsets,
         lst) = ctx.saved_tensors
        width, height = ctx.dims
        ext = ctx.ext_load()

        def z(g, like):
            return torch.zeros_like(like) if g is None else g.contiguous()

        g_color = z(g_color, t_final.new_empty(height, width, colors.shape[1]))
        g_alpha, g_depth, g_median = (z(g, alpha) for g in (g_alpha, g_depth, g_median))
        g_normal = z(g_normal, nimg)
        grads = ext.backward(splats, colors.detach().contiguous(), bg.detach().contiguous(),
                             offsets, lst, width, height, torch.get_num_threads(), alpha,
                             depth, nimg, t_final, nnorm, last, medpos, g_color, g_alpha,
                             g_depth, g_median, g_normal)
        g_bg = None
        if ctx.needs_input_grad[7]:
            g_bg = (t_final.view(height, width, 1) * g_color).sum((0, 1))
        return (grads[:, 0:2], grads[:, 2], grads[:, 3:6], grads[:, 6], grads[:, 7:10],
                grads[:, 10:13], grads[:, KGRAD:], g_bg, None, None, None, None, None, None, None)


def composite(p: Projected, width: int, height: int, background: torch.Tensor,
              grad_tap: torch.Tensor | None, ext_load=None):
    """Same contract as :func:`triags.render.reference.composite`, in C++.

    ``ext_load`` returns the extension module (default: the CPU one, :func:`_ext.load`); the CUDA
    backend passes :func:`triags.render._cuda_build.load`, whose forward/backward take the same
    arguments.
    """
    means2d = p.means2d
    tap_abs = means2d.new_zeros(means2d.shape[0])
    if grad_tap is not None:
        means2d = means2d + grad_tap[:, :2]
        tap_abs = grad_tap[:, 2]
    return _Composite.apply(means2d, tap_abs, p.conic, p.opacity, p.plane, p.normal, p.colors,
                            background, p.invz_bounds, p.depths, p.radii,
                            p.rect.to(torch.int32), width, height, ext_load)
