"""The CUDA backend's compositing as an autograd Function (projection and SH colours run in
PyTorch on the GPU, :mod:`triags.render.projection`). The kernels are called through
:mod:`triags.native.cuda`; the gradient record has the CPU backend's layout."""

from __future__ import annotations

import torch

from ..native import cuda as kernels
from .cpu import background_grad, image_grads, split_grads, tap_inputs
from .projection import Projected


class _CudaComposite(torch.autograd.Function):
    """Tensors in, images out, on the extension's device (``ext``: the CUDA build, or its CPU
    emulation in tests)."""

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
        ext,
    ):
        dev = means2d.device.type
        outs = kernels.composite_forward(
            ext,
            dev,
            means2d,
            conic,
            opac,
            plane,
            bounds,
            normal,
            colors,
            bg,
            depths,
            radii,
            rect,
            width,
            height,
        )
        color, alpha, depth, median, nimg = outs[:5]
        ctx.save_for_backward(colors, bg, alpha, depth, nimg, *outs[5:])
        ctx.meta = (width, height, ext, dev)
        return color, alpha, depth, median, nimg

    @staticmethod
    def backward(ctx, g_color, g_alpha, g_depth, g_median, g_normal):
        colors, bg, *saved = ctx.saved_tensors
        width, height, ext, dev = ctx.meta
        g_color, g_alpha, g_depth, g_median, g_normal = image_grads(
            (g_color, g_alpha, g_depth, g_median, g_normal), height, width, colors
        )
        g_bg = background_grad(ctx, saved[3], g_color)  # saved[3]: t_final
        grads = kernels.composite_backward(
            ext,
            dev,
            saved,
            colors,
            bg,
            width,
            height,
            g_color,
            g_alpha,
            g_depth,
            g_median,
            g_normal,
        )
        return split_grads(grads, g_bg) + (None,)


def composite(
    p: Projected,
    width: int,
    height: int,
    background: torch.Tensor,
    grad_tap: torch.Tensor | None,
    ext=None,
):
    """Same contract as :func:`triags.render.reference.composite`, on the GPU (``ext``
    defaults to the CUDA build)."""
    if ext is None:
        from ..native import cuda_build

        ext = cuda_build.load()
    means2d, tap_abs = tap_inputs(p, grad_tap)
    return _CudaComposite.apply(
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
        ext,
    )
