"""The dense PyTorch rasterizer: the executable definition of the ``rasterize`` contract.

Every pixel is composited against every Gaussian whose tile rectangle covers the pixel's 16x16
tile (that restriction is part of the definition, as in RaDe-GS: a Gaussian only reaches pixels of
the tiles it was binned to). Gaussians are ordered by the camera z of their centres (stable, so
ties go by index), alpha follows the RaDe-GS rules: alpha = min(0.99, o exp(power)),
skipped when power > 0 or alpha < 1/255, and the pixel stops *before* the Gaussian that would take
T (1 - alpha) below 1e-4. Autograd gives every gradient, float32 and float64 alike.

Work is split in chunks of one tile row (only Gaussians whose rectangle spans that row take part),
and each chunk is checkpointed when gradients are needed, so memory stays bounded; the arithmetic
is still every pixel of the chunk against every candidate Gaussian. Slow: tests, tiny scenes.
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from .projection import TILE, Projected

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_STOP = 1e-4


class _AbsTap(torch.autograd.Function):
    """Identity on the pixel offsets (dx, dy); its backward also returns, for the extra input
    ``tap`` (G,), sum over pixels of |dL/ddx| + |dL/ddy| (the GOF/AbsGS absolute gradient)."""

    @staticmethod
    def forward(ctx, dx, dy, tap):
        return dx.view_as(dx), dy.view_as(dy)

    @staticmethod
    def backward(ctx, gdx, gdy):
        return gdx, gdy, (gdx.abs() + gdy.abs()).sum(0)


def _composite_chunk(uv, tile_ok, means2d, tap_abs, conic, opac, plane, bounds, normal, colors, bg):
    """Composite pixels ``uv`` (P, 2) against G depth-sorted Gaussians; tile_ok (P, G) bool.

    Returns per pixel: color (P, C), alpha (P,), depth_sum (P,), normal_sum (P, 3),
    median depth (P,).
    """
    dx = uv[:, 0:1] - means2d[None, :, 0]
    dy = uv[:, 1:2] - means2d[None, :, 1]
    dx, dy = _AbsTap.apply(dx, dy, tap_abs)
    power = -0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) - conic[:, 1] * dx * dy
    alpha = torch.clamp_max(opac * torch.exp(power), ALPHA_MAX)
    with torch.no_grad():
        ok = tile_ok & (power <= 0) & (alpha >= ALPHA_MIN)
        a_ok = torch.where(ok, alpha, torch.zeros_like(alpha))
        t_after = torch.cumprod(1 - a_ok, dim=1)
        ok &= t_after >= T_STOP  # T is monotone: this is exactly "before the early stop"
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1 - alpha, dim=1)
    t_before = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    w = alpha * t_before

    invz = uv[:, 0:1] * plane[:, 0] + uv[:, 1:2] * plane[:, 1] + plane[:, 2]
    invz = torch.clamp(invz, bounds[:, 0], bounds[:, 1])
    zpl = 1.0 / invz

    color = w @ colors + t_incl[:, -1:] * bg
    acc = w.sum(1)
    depth_sum = (w * zpl).sum(1)
    normal_sum = w @ normal
    with torch.no_grad():
        G = alpha.shape[1]
        cand = ok & (t_before > 0.5)
        rank = torch.where(cand, torch.arange(1, G + 1, device=uv.device), 0).max(1).values
        has = rank > 0
        idx = (rank - 1).clamp_min(0)
    med = torch.gather(zpl, 1, idx[:, None])[:, 0] * has
    return color, acc, depth_sum, normal_sum, med


def composite(
    p: Projected, width: int, height: int, background: torch.Tensor, grad_tap: torch.Tensor | None
):
    """Dense compositing of projected Gaussians into (H, W, .) images.

    Returns color (H, W, C), alpha (H, W, 1), depth (H, W, 1), median_depth (H, W, 1),
    normal (H, W, 3).
    """
    dt, dev = p.means2d.dtype, p.means2d.device
    C = p.colors.shape[1]
    vis = torch.nonzero(p.radii > 0)[:, 0]
    order = vis[torch.sort(p.depths[vis], stable=True).indices]
    means2d = p.means2d[order]
    tap_abs = torch.zeros(len(order), dtype=dt, device=dev)
    if grad_tap is not None:
        means2d = means2d + grad_tap[order, :2]
        tap_abs = grad_tap[order, 2]
    args = [
        means2d,
        tap_abs,
        p.conic[order],
        p.opacity[order],
        p.plane[order],
        p.invz_bounds[order],
        p.normal[order],
        p.colors[order],
    ]
    rect = p.rect[order]
    need_grad = torch.is_grad_enabled() and any(a.requires_grad for a in args)

    ys = torch.arange(height, dtype=dt, device=dev) + 0.5
    xs = torch.arange(width, dtype=dt, device=dev) + 0.5
    rows = []
    for y0 in range(0, height, TILE):
        ty = y0 // TILE
        y1 = min(y0 + TILE, height)
        sel = torch.nonzero((rect[:, 1] <= ty) & (rect[:, 3] > ty))[:, 0]
        vv, uu = torch.meshgrid(ys[y0:y1], xs, indexing="ij")
        uv = torch.stack([uu.reshape(-1), vv.reshape(-1)], -1)
        npx = uv.shape[0]
        if len(sel) == 0:
            rows.append(
                (
                    background.expand(npx, C).clone(),
                    uv.new_zeros(npx),
                    uv.new_zeros(npx),
                    uv.new_zeros(npx, 3),
                    uv.new_zeros(npx),
                )
            )
            continue
        tx = (torch.arange(width, device=dev) // TILE).repeat(y1 - y0)
        tile_ok = (rect[sel, 0][None] <= tx[:, None]) & (rect[sel, 2][None] > tx[:, None])
        sub = [a[sel] for a in args]
        if need_grad:
            out = checkpoint(_composite_chunk, uv, tile_ok, *sub, background, use_reentrant=False)
        else:
            out = _composite_chunk(uv, tile_ok, *sub, background)
        rows.append(out)
    color = torch.cat([r[0] for r in rows]).reshape(height, width, C)
    acc = torch.cat([r[1] for r in rows]).reshape(height, width, 1)
    dsum = torch.cat([r[2] for r in rows]).reshape(height, width, 1)
    nsum = torch.cat([r[3] for r in rows]).reshape(height, width, 3)
    med = torch.cat([r[4] for r in rows]).reshape(height, width, 1)
    depth = torch.where(
        acc > 0, dsum / torch.where(acc > 0, acc, torch.ones_like(acc)), torch.zeros_like(acc)
    )
    nn = torch.sqrt(torch.clamp_min((nsum * nsum).sum(-1, keepdim=True), 1e-24))
    normal = nsum / nn
    return color, acc, depth, med, normal
