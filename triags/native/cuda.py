"""Tensor-level wrappers of the CUDA compositing kernels (``csrc/cuda/bindings.cpp``).

The same checks as :mod:`triags.native.cpu` (shape, dtype, device: CUDA here) before the call;
the binding itself checks dtype and contiguity again. ``ext`` is the loaded extension:
:func:`triags.native.cuda_build.load` on a GPU, or the CPU emulation of the same kernels in
tests (:func:`triags.native.cuda_build.load_emulator`, which takes CPU tensors).
"""

from __future__ import annotations

import torch

from ._checks import tensor

F32, I32 = torch.float32, torch.int32


def composite_forward(
    ext,
    device: str,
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
    width: int,
    height: int,
):
    """Bin and composite. Returns the extension's 12 tensors: ``color, alpha, depth, median,
    normal`` images, then ``t_final, nnorm, last, medpos, splats, ranges, list`` for the
    backward."""
    k = "native.cuda.composite_forward"
    if not isinstance(means2d, torch.Tensor) or not isinstance(colors, torch.Tensor):
        raise ValueError(f"{k}: means2d and colors must be tensors")
    n = means2d.shape[0]

    def f(name, t, *shape):
        return tensor(k, name, t.detach(), shape, F32, device)

    C = colors.shape[1]
    args = (
        f("means2d", means2d, n, 2),
        f("conic", conic, n, 3),
        f("opacity", opac, n),
        f("plane", plane, n, 3),
        f("bounds", bounds, n, 2),
        f("normal", normal, n, 3),
        f("colors", colors, n, C),
        f("background", bg, C),
        f("depths", depths, n),
        tensor(k, "radii", radii.to(I32), (n,), I32, device),
        tensor(k, "rect", rect.to(I32), (n, 4), I32, device),
    )
    return ext.forward(*args, int(width), int(height), torch.get_num_threads())


def composite_backward(
    ext,
    device: str,
    saved,
    colors,
    bg,
    width: int,
    height: int,
    g_color,
    g_alpha,
    g_depth,
    g_median,
    g_normal,
):
    """The ``(N, 13 + C)`` per-Gaussian gradient record; ``saved`` is what the forward returned
    after the five images (``t_final, nnorm, last, medpos, splats, ranges, list``) plus the
    ``alpha, depth, normal`` images, in the order the binding takes them."""
    k = "native.cuda.composite_backward"
    n, C = colors.shape
    H, W = int(height), int(width)
    alpha, depth, nimg, t_final, nnorm, last, medpos, splats, ranges, lst = saved
    colors = tensor(k, "colors", colors.detach(), (n, C), F32, device)
    bg = tensor(k, "background", bg.detach(), (C,), F32, device)
    grads = [
        tensor(k, name, g.to(F32), shape, F32, device)
        for name, g, shape in (
            ("g_color", g_color, (H, W, C)),
            ("g_alpha", g_alpha, (H, W, 1)),
            ("g_depth", g_depth, (H, W, 1)),
            ("g_median", g_median, (H, W, 1)),
            ("g_normal", g_normal, (H, W, 3)),
        )
    ]
    return ext.backward(
        splats,
        colors,
        bg,
        ranges,
        lst,
        W,
        H,
        torch.get_num_threads(),
        alpha,
        depth,
        nimg,
        t_final,
        nnorm,
        last,
        medpos,
        *grads,
    )
