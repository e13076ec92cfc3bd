"""The RaDe-GS rasterizer: colour, alpha, expected/median z-depth and normals of 3D Gaussians.

One public function, :func:`rasterize`, several backends:

* ``"reference"``: dense PyTorch (:mod:`triags.render.reference`), float32/float64, autograd. The
  executable definition of the contract; slow, for tests and tiny scenes.
* ``"cpu"``: C++ kernels (:mod:`triags.render.cpu`; sources in ``triags/native/csrc/cpu``),
  float32: per-Gaussian projection with a hand-written backward (camera-pose gradients
  included), SH colours, 16x16 tile binning, SIMD front-to-back compositing, back-to-front
  backward recovering T. Threads = ``torch.get_num_threads()``; results (gradients too) are
  bit-identical for any thread count. The 3D filter stays in PyTorch (cheap, elementwise).
* ``"cuda"``: the same compositing stage in CUDA (:mod:`triags.render.cuda`; sources in
  ``triags/native/csrc/cuda``, built by :mod:`triags.native.cuda_build` when nvcc is found),
  float32, CUDA tensors; a clear :class:`~triags.errors.BackendError` without a GPU or nvcc.
* ``"auto"``: CUDA tensors -> ``"cuda"``, otherwise ``"cpu"`` (an error that says how to get the
  extension if it does not build; never a silent fall-back to the slow reference).

Conventions and decisions (``docs/method.md`` says where they depart from RaDe-GS):

1. Cameras as :mod:`triags.cameras`: ``viewmat`` world-to-camera (OpenCV axes), ``K`` pixel
   intrinsics with the principal point honoured, skew ``K[0, 1]`` honoured; pixel (i, j) is
   evaluated at (i + 0.5, j + 0.5). The screen clamp of the EWA Jacobian uses per-side limits
   from cx, cy (``(W - cx)/fx + 0.15 W/fx`` etc., as gsplat) instead of RaDe-GS's centred
   1.3 tan(fov/2).
2. Culling: z <= near_plane or z > far_plane -> radius 0, no contribution; also a 2D covariance
   with det <= 1e-6 before or after the low-pass (RaDe-GS gives those zero opacity; we also
   report radius 0) and Gaussians whose tile rectangle is empty. Radius = ceil(3 sqrt(l_max)),
   l = mid + sqrt(max(0.1, mid^2 - det)). A Gaussian reaches only pixels of the 16x16 tiles of
   its rectangle. Alpha = min(0.99, o exp(power)); skipped if power > 0 or alpha < 1/255; the
   pixel stops *before* compositing a Gaussian that would take T (1 - alpha) below 1e-4.
   Order: camera z of the centre, ties by index.
3. Depth of Gaussian i at a pixel: the exact intersection of the pixel's ray with the plane of
   maximum density (normal ∝ Sigma_c^-1 mu_c through mu_c), stored as an inverse depth affine in
   (u, v): 1/z = a u + b v + c. At grazing incidence the exact intersection runs away, so the
   inverse depth is clamped to [1/(z_c + 3 s_max), 1/max(z_c - 3 s_max, near)] (bounds are
   constants for the gradient). Inside the 3-sigma ellipsoid the clamp never acts. RaDe-GS uses
   the first-order Taylor expansion of the ray distance instead (on the benchmark scene the two
   differ by 2e-5 relative at the median, 2e-4 at the 99th percentile: bench/results/).
4. ``median_depth``: plane depth of the last contributor composited while T_before > 0.5 (the
   one taking T across 0.5, or the last contributor if T stays above); 0 if none. Its gradient
   reaches only that Gaussian's plane (no opacity gradient), as in RaDe-GS.
5. ``normal`` = normalise(sum_i w_i n_i), the norm floored at 1e-12; n_i = -m/|m| faces the
   camera. ``depth`` = sum_i w_i z_i / sum_i w_i (0 where nothing contributes). ``alpha`` =
   sum_i w_i; ``color`` = sum_i w_i c_i + T_final * background.
6. SH colours: ``max(SH(dir) + 0.5, 0)`` with dir = (mean - camera centre)/|.|, degrees <= 3.
7. Where a C++ backend needs it, inputs are cast to float32 (outputs are float32).
8. Densification taps: ``grad_tap`` (N, 3) is a zero leaf added to the projected centres; after
   ``backward()``, ``grad_tap.grad[:, :2]`` is dL/d(centre in pixels) and ``grad_tap.grad[:, 2]``
   the GOF/AbsGS sum over pixels of |dL_pix/du| + |dL_pix/dv|, from the falloff term only (in
   this parameterisation the depth planes do not depend on the projected centre).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch

from ..cameras import camera_tensors
from ..errors import BackendError
from . import reference
from .projection import TILE, join_sh, preprocess

__all__ = [
    "rasterize",
    "render_camera",
    "sample_tiles",
    "sample_pixels",
    "pixel_tiles",
    "RenderResult",
    "BackendError",
    "available_backends",
]

BACKENDS = ("auto", "reference", "cpu", "cuda")


@dataclass
class RenderResult:
    """Images are (H, W, .) in the input dtype (float32 for the C++ backends)."""

    color: torch.Tensor | None  # (H, W, C); None for a median_only render (so the next three)
    alpha: torch.Tensor | None  # (H, W, 1)
    depth: torch.Tensor | None  # (H, W, 1) alpha-normalised expected z-depth
    median_depth: torch.Tensor  # (H, W, 1)
    normal: torch.Tensor | None  # (H, W, 3) camera space, facing the camera, unit (0 if none)
    radii: torch.Tensor  # (N,) int32, 0 = culled
    means2d: torch.Tensor  # (N, 2) projected centres in pixels (detached)
    depths: torch.Tensor  # (N,) camera z of the centres (detached)
    grad_tap: torch.Tensor | None = None  # (N, 3) zero leaf; .grad = (du, dv, abs) after backward
    backend: str = ""


def _tensors(colors) -> tuple:
    return tuple(colors) if isinstance(colors, (tuple, list)) else (colors,)


def _check(name, t, shape, finite=True):
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"rasterize: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"rasterize: {name} must have shape {want}, got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ValueError(f"rasterize: {name} must be a floating-point tensor, got {t.dtype}")
    # one reduction instead of an elementwise test (this runs every training step): the sum is
    # finite whenever every element is, and only then is the exact test needed to be sure; a
    # camera matrix is read as Python floats (one call, not a reduction and a test)
    if not finite:
        return
    if t.numel() <= 16:
        if not all(math.isfinite(v) for v in t.detach().reshape(-1).tolist()):
            raise ValueError(f"rasterize: {name} contains NaN or infinite values")
    elif not torch.isfinite(t.detach().sum()) and not torch.isfinite(t).all():
        raise ValueError(f"rasterize: {name} contains NaN or infinite values")


def _validate(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmat,
    K,
    width,
    height,
    sh_degree,
    background,
    filter_3d,
    near_plane,
    far_plane,
    kernel_size,
    check_finite=True,
):
    f = check_finite
    _check("means", means, (None, 3), f)
    N = means.shape[0]
    _check("quats", quats, (N, 4), f)
    _check("scales", scales, (N, 3), f)
    if opacities.dim() == 2 and opacities.shape[1:] == (1,):
        opacities = opacities[:, 0]
    _check("opacities", opacities, (N,), f)
    if sh_degree is None:
        _check("colors", colors, (N, None), f)
        C = colors.shape[1]
    else:
        if isinstance(colors, (tuple, list)):
            if len(colors) != 2:
                raise ValueError(
                    "rasterize: SH colors must be one (N, K, 3) tensor or the pair "
                    f"(DC (N, 1, 3), rest (N, K-1, 3)), got {len(colors)} tensors"
                )
            _check("colors[0] (SH DC)", colors[0], (N, 1, 3), f)
            _check("colors[1] (SH rest)", colors[1], (N, None, 3), f)
            K_sh = 1 + colors[1].shape[1]
        else:
            _check("colors", colors, (N, None, 3), f)
            K_sh = colors.shape[1]
        if not 0 <= int(sh_degree) <= 3 or (int(sh_degree) + 1) ** 2 > K_sh:
            raise ValueError(
                f"rasterize: sh_degree={sh_degree} needs (d+1)^2 <= "
                f"{K_sh} SH coefficients and d in 0..3"
            )
        C = 3
    _check("viewmat", viewmat, (4, 4))
    _check("K", K, (3, 3), finite=False)
    k = K.detach().reshape(-1).tolist()  # read once, for both tests
    if not all(math.isfinite(v) for v in k):
        raise ValueError("rasterize: K contains NaN or infinite values")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"rasterize: image size must be positive, got {width}x{height}")
    if not (k[0] > 0 and k[4] > 0):
        raise ValueError("rasterize: K must have positive focal lengths")
    if background is not None:
        _check("background", background, (C,))
    if filter_3d is not None:
        if filter_3d.dim() == 2 and filter_3d.shape[1:] == (1,):
            filter_3d = filter_3d[:, 0]
        _check("filter_3d", filter_3d, (N,), f)
    if f and (scales <= 0).any():
        raise ValueError("rasterize: scales must be positive (linear, not log)")
    for name, val in (
        ("near_plane", near_plane),
        ("far_plane", far_plane),
        ("kernel_size", kernel_size),
    ):
        if not math.isfinite(float(val)):
            raise ValueError(f"rasterize: {name} must be finite, got {val}")
    if not 0 < near_plane < far_plane:
        raise ValueError(
            f"rasterize: need 0 < near_plane < far_plane, got {near_plane}, {far_plane}"
        )
    return opacities, filter_3d, C


def available_backends() -> list[str]:
    """Backends that work in this process (``"reference"`` always)."""
    from .. import native

    out = ["reference"] + (["cpu"] if native.available() else [])
    if torch.cuda.is_available():
        try:
            from ..native import cuda_build

            cuda_build.load()
            out.append("cuda")
        except BackendError:
            pass
    return out


def _pick_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise BackendError(f"rasterize: unknown backend {backend!r}; choose one of {BACKENDS}")
    if backend == "auto":
        backend = "cuda" if device.type == "cuda" else "cpu"
    if backend == "cuda":
        if device.type != "cuda":
            why = (
                ""
                if torch.cuda.is_available()
                else " (and torch sees no GPU here: torch.cuda.is_available() is False)"
            )
            raise BackendError(
                f"rasterize: backend 'cuda' needs CUDA tensors, got {device}"
                f"{why}; use backend='cpu' for CPU tensors"
            )
        from ..native import cuda_build

        cuda_build.load()  # builds once; BackendError naming what is missing
    if backend == "cpu" and device.type != "cpu":
        raise BackendError(f"rasterize: backend 'cpu' needs CPU tensors, got {device}")
    return backend


def rasterize(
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
    background=None,
    near_plane=0.01,
    far_plane=1e10,
    filter_3d=None,
    kernel_size=0.0,
    backend="auto",
    tile_mask=None,
    median_only=False,
    pixel_mask=None,
    check_finite=True,
    densify_tap=True,
) -> RenderResult:
    """Render N Gaussians into one pinhole view.

    Args:
        means (N, 3), quats (N, 4) wxyz (normalised inside), scales (N, 3) linear, opacities
        (N,) in [0, 1]; colors (N, C) features, or (N, K, 3) SH with ``sh_degree`` d
        ((d+1)^2 <= K), or the SH as the pair (DC (N, 1, 3), rest (N, K-1, 3)) that a model
        stores (the CPU backend reads them apart; the others join them); viewmat (4, 4)
        world-to-camera; K (3, 3); width, height in pixels.
        background (C,) (default zeros), near/far planes on camera z, filter_3d (N,) the
        Mip-Splatting 3D filter size, kernel_size the 2D low-pass, backend (see module doc).
        tile_mask: optional (ceil(H/16), ceil(W/16)) bool: render only these 16x16 tiles (the
            rest come out empty: background colour, zero alpha, depth, median and normal, no
            gradient). On the CPU backend the skipped tiles cost nothing; the others render the
            full view and clear the rest (the same images). :func:`sample_tiles` builds one.
        median_only: compute ``median_depth`` alone (and its gradient); the result's colour,
            alpha, depth and normal are None. On the CPU backend each pixel stops as soon as
            its median is settled and the backward touches only the median Gaussians' depth
            planes (a neighbour view whose median depth is all a loss reads); the other
            backends render everything and drop the rest (the same median).
        pixel_mask: optional (H, W) bool: render only these pixels, the rest come out as an
            empty tile's (and send no gradient); implies the tiles holding them, unless a
            ``tile_mask`` is given too: then only its pixels inside those tiles render, and its
            tiles are the ones binned. On the CPU backend the left-out pixels cost nothing.
            :func:`sample_pixels` builds one.
        check_finite: False skips the NaN/inf and positive-scale scans of the N-sized inputs
            (their shapes and dtypes are still checked): for a second render, in the same
            step, of inputs that a first render has scanned (the multi-view terms' neighbour
            view; the scans are ~1% of a training step).
        densify_tap: False leaves out the densification tap (``grad_tap`` None): for a render
            whose screen-space gradients nothing reads (the multi-view terms' neighbour).
    Returns:
        :class:`RenderResult`.
    Raises:
        ValueError for NaN/inf or badly shaped inputs (naming the argument); BackendError.
    """
    width, height = int(width), int(height)
    opacities, filter_3d, C = _validate(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmat,
        K,
        width,
        height,
        sh_degree,
        background,
        filter_3d,
        near_plane,
        far_plane,
        kernel_size,
        check_finite,
    )
    backend = _pick_backend(backend, means.device)
    if tile_mask is not None:
        shape = ((height + TILE - 1) // TILE, (width + TILE - 1) // TILE)
        if not isinstance(tile_mask, torch.Tensor) or tuple(tile_mask.shape) != shape:
            raise ValueError(
                f"rasterize: tile_mask must be a {shape} bool tensor for a {width}x{height} "
                f"image, got {getattr(tile_mask, 'shape', type(tile_mask))}"
            )
        tile_mask = tile_mask.to(torch.bool)
    if pixel_mask is not None:
        if not isinstance(pixel_mask, torch.Tensor) or tuple(pixel_mask.shape) != (height, width):
            raise ValueError(
                f"rasterize: pixel_mask must be a ({height}, {width}) bool tensor for a "
                f"{width}x{height} image, got {getattr(pixel_mask, 'shape', type(pixel_mask))}"
            )
        pixel_mask = pixel_mask.to(torch.bool)
        if tile_mask is None:
            # the tiles of a given tile_mask are binned as they are: its tiles without a pixel
            # of the mask come out empty all the same, and a caller that has the pixels' tiles
            # (the multi-view footprint) spares the scan
            tile_mask = pixel_tiles(pixel_mask)
    dt = means.dtype if backend == "reference" else torch.float32
    cast = lambda t: t if t is None or t.dtype is dt else t.to(dt)  # noqa: E731
    if isinstance(colors, (tuple, list)):
        # the CPU backend reads the model's DC and rest tensors apart; the others take one
        colors = tuple(map(cast, colors)) if backend == "cpu" else join_sh(colors, sh_degree)
    means, quats, scales, opacities, viewmat, K, filter_3d = map(
        cast, (means, quats, scales, opacities, viewmat, K, filter_3d)
    )
    if not isinstance(colors, tuple):
        colors = cast(colors)
    bg = torch.zeros(C, dtype=dt, device=means.device) if background is None else cast(background)

    inputs = (means, quats, scales, opacities, *_tensors(colors), viewmat, K, filter_3d, bg)
    wants_grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in inputs)
    grad_tap = None
    if wants_grad and densify_tap:
        grad_tap = torch.zeros(means.shape[0], 3, dtype=dt, device=means.device, requires_grad=True)

    project = preprocess
    if backend == "cpu":
        from . import cpu

        # the Gaussians that miss every binned tile need no projection
        project = functools.partial(cpu.preprocess, tile_mask=tile_mask)
    p = project(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmat,
        K,
        width,
        height,
        sh_degree=sh_degree,
        near_plane=near_plane,
        far_plane=far_plane,
        filter_3d=filter_3d,
        kernel_size=kernel_size,
    )
    if backend == "reference":
        out = reference.composite(p, width, height, bg, grad_tap)
    elif backend == "cuda":
        from . import cuda

        out = cuda.composite(p, width, height, bg, grad_tap)
    else:
        from . import cpu

        pm = None if pixel_mask is None else pixel_mask.cpu()
        out = cpu.composite(p, width, height, bg, grad_tap, tile_mask, bool(median_only), pm)
        tile_mask = pixel_mask = None  # skipped inside
    if tile_mask is not None or pixel_mask is not None:
        keep = None
        if tile_mask is not None:
            keep = tile_mask.to(means.device).repeat_interleave(TILE, 0)
            keep = keep.repeat_interleave(TILE, 1)[:height, :width]
        if pixel_mask is not None:
            pm = pixel_mask.to(means.device)
            keep = pm if keep is None else keep & pm
        out = _clear_pixels(out, keep, bg)
    color, alpha, depth, med, normal = out
    if median_only:
        color = alpha = depth = normal = None
    return RenderResult(
        color,
        alpha,
        depth,
        med,
        normal,
        p.radii,
        p.means2d.detach(),
        p.depths.detach(),
        grad_tap,
        backend,
    )


def _clear_pixels(out, keep, bg):
    """The composite's images outside ``keep`` ((H, W) bool) set to what an empty tile
    renders."""
    keep = keep[..., None]
    color, *rest = out
    color = torch.where(keep, color, bg.to(color.dtype).expand_as(color))
    return (color, *(torch.where(keep, t, torch.zeros_like(t)) for t in rest))


def pixel_tiles(pixel_mask: torch.Tensor) -> torch.Tensor:
    """The (ceil(H/16), ceil(W/16)) tiles holding any pixel of an (H, W) bool mask."""
    H, W = pixel_mask.shape
    gy, gx = (H + TILE - 1) // TILE, (W + TILE - 1) // TILE
    pad = torch.zeros(gy * TILE, gx * TILE, dtype=torch.bool, device=pixel_mask.device)
    pad[:H, :W] = pixel_mask
    return pad.reshape(gy, TILE, gx, TILE).any(3).any(1)


def sample_pixels(uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """The (H, W) bool mask of the pixels a bilinear sampler reads at the continuous pixel
    coordinates ``uv (..., 2)`` (pixel centres at +0.5; its four taps); points outside the image
    mark nothing. What :func:`rasterize`'s ``pixel_mask`` needs so that every tap read at
    ``uv`` is rendered."""
    uv = uv.detach().reshape(-1, 2)
    uv = uv[torch.isfinite(uv).all(-1)].clamp(-2.0, 2.0 * max(width, height) + 2.0)
    x0 = torch.floor(uv[:, 0] - 0.5).long()
    y0 = torch.floor(uv[:, 1] - 0.5).long()
    x = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)
    y = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    ok = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    idx = torch.where(ok, y * width + x, height * width)  # outside: a spare slot
    mask = torch.zeros(height * width + 1, dtype=torch.bool, device=uv.device)
    mask[idx.reshape(-1)] = True
    return mask[:-1].reshape(height, width)


def sample_tiles(uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """The (ceil(H/16), ceil(W/16)) bool mask of the tiles holding the bilinear taps of the
    continuous pixel coordinates ``uv (..., 2)`` (pixel centres at +0.5); points outside the
    image mark nothing. What :func:`rasterize`'s ``tile_mask`` needs so that every tap a
    sampler reads at ``uv`` is rendered."""
    gy, gx = (height + TILE - 1) // TILE, (width + TILE - 1) // TILE
    uv = uv.detach().reshape(-1, 2)
    uv = uv[torch.isfinite(uv).all(-1)].clamp(-2.0, 2.0 * max(width, height) + 2.0)
    x0 = torch.floor(uv[:, 0] - 0.5).long()
    y0 = torch.floor(uv[:, 1] - 0.5).long()
    x = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)  # the four taps
    y = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    ok = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    idx = torch.where(ok, (y // TILE) * gx + x // TILE, gy * gx)  # outside: a spare slot
    mask = torch.zeros(gy * gx + 1, dtype=torch.bool, device=uv.device)
    mask[idx.reshape(-1)] = True
    return mask[:-1].reshape(gy, gx)


def render_camera(
    inputs: dict,
    cam,
    background=None,
    *,
    backend: str = "auto",
    kernel_size: float = 0.0,
    tile_mask=None,
    median_only=False,
    pixel_mask=None,
    check_finite=True,
    densify_tap=True,
) -> RenderResult:
    """Render Gaussians (``inputs``: :func:`rasterize`'s keyword arguments for them, as
    ``GaussianModel.render_inputs()`` gives) into a :class:`triags.cameras.Camera`, on the
    Gaussians' device. ``background`` (3,) or None; ``tile_mask``, ``median_only``,
    ``pixel_mask``, ``check_finite``, ``densify_tap`` as :func:`rasterize`."""
    dev = inputs["means"].device
    bg = (
        None
        if background is None
        else torch.as_tensor(background, dtype=torch.float32, device=dev).reshape(3)
    )
    K, viewmat = camera_tensors(cam, dev, torch.float32)
    return rasterize(
        **inputs,
        viewmat=viewmat,
        K=K,
        width=cam.width,
        height=cam.height,
        background=bg,
        kernel_size=kernel_size,
        backend=backend,
        tile_mask=tile_mask,
        median_only=median_only,
        pixel_mask=pixel_mask,
        check_finite=check_finite,
        densify_tap=densify_tap,
    )
