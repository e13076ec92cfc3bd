"""Per-Gaussian preprocessing in PyTorch: the definition used by the reference (and, for now,
the CUDA) backend. The cpu backend runs the same math in C++ (``csrc/gaussian_math.h``, with a
hand-written backward); ``apply_filter_3d`` and ``view_colors`` are shared by all of them.

Turns 3D Gaussians and one pinhole camera into the screen-space quantities the compositing stage
needs (everything the inner per-pixel loop reads), all differentiable by autograd:

* ``means2d`` (N, 2): projected centres ``u = (fx x + s y)/z + cx``, ``v = fy y / z + cy``
  (continuous pixel coordinates; pixel (i, j) is evaluated at (i + 0.5, j + 0.5)).
* ``conic`` (N, 3): (A, B, C) of the inverse 2D covariance; the falloff is
  ``power = -0.5 (A dx^2 + C dy^2) - B dx dy`` with ``d = pixel - mean2d``.
* ``opacity`` (N,): opacity after the 3D filter and the 2D-filter compensation factor.
* ``plane`` (N, 3): ``(a, b, c)`` such that the exact inverse z-depth of the ray through image
  point (u, v) at the Gaussian's maximum-density plane is ``a u + b v + c``.
* ``invz_bounds`` (N, 2): ``[1/(z+3 s_max), 1/max(z-3 s_max, near)]`` (detached): the inverse plane
  depth is clamped to it, which only bites for rays that meet the plane outside the Gaussian's
  3-sigma ellipsoid (grazing incidence), where the exact intersection runs off to infinity.
* ``normal`` (N, 3): unit plane normal in camera space, facing the camera (n . mu_c < 0).
* ``colors`` (N, C): features, or SH evaluated at the view direction (+0.5, clamped at 0).
* ``depths`` (N,): camera z of the centres; ``radii`` (N,) int32; ``rect`` (N, 4) int64
  ``[tx0, ty0, tx1, ty1)`` tile rectangle (16x16 tiles) a Gaussian may touch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

TILE = 16
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (
    1.0925484305920792,
    -1.0925484305920792,
    0.31539156525252005,
    -1.0925484305920792,
    0.5462742152960396,
)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


@dataclass
class Projected:
    means2d: torch.Tensor
    conic: torch.Tensor
    opacity: torch.Tensor
    plane: torch.Tensor
    invz_bounds: torch.Tensor
    normal: torch.Tensor
    colors: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    rect: torch.Tensor


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz (normalised here) -> (N, 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """Real SH of 3DGS. sh (N, K, C), dirs (N, 3) unit -> (N, C)."""
    res = SH_C0 * sh[:, 0]
    if degree < 1:
        return res
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    res = res - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree < 2:
        return res
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    res = (
        res
        + SH_C2[0] * xy * sh[:, 4]
        + SH_C2[1] * yz * sh[:, 5]
        + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
        + SH_C2[3] * xz * sh[:, 7]
        + SH_C2[4] * (xx - yy) * sh[:, 8]
    )
    if degree < 3:
        return res
    return (
        res
        + SH_C3[0] * y * (3 * xx - yy) * sh[:, 9]
        + SH_C3[1] * xy * z * sh[:, 10]
        + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
        + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
        + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13]
        + SH_C3[5] * z * (xx - yy) * sh[:, 14]
        + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15]
    )


def apply_filter_3d(scales, opacities, filter_3d):
    """Mip-Splatting 3D filter: dilate the scales, scale opacity so the integral is kept."""
    if filter_3d is None:
        return scales, opacities
    s2 = scales * scales
    f2 = (filter_3d * filter_3d)[:, None]
    return torch.sqrt(s2 + f2), opacities * torch.sqrt((s2 / (s2 + f2)).prod(-1))


def join_sh(colors, sh_degree=None):
    """SH coefficients as one (N, K, C) tensor: ``colors`` itself, or the pair (DC (N, 1, C),
    rest (N, K-1, C)) that a model stores, joined; with ``sh_degree`` d the pair's rest is cut
    to the (d+1)^2 - 1 rows that degree reads (none at degree 0: the rest then gets no gradient
    at all, which the optimiser sees)."""
    if not isinstance(colors, (tuple, list)):
        return colors
    dc, rest = colors
    if sh_degree is not None:
        k = (int(sh_degree) + 1) ** 2
        if k == 1:
            return dc
        rest = rest[:, : k - 1]
    return torch.cat([dc, rest], dim=1)


def view_colors(means, colors, viewmat, sh_degree):
    """(N, C) colours: features as given, or SH at the view direction + 0.5, clamped at 0."""
    if sh_degree is None:
        return colors
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    campos = -(Rw.T @ tw)
    dirs = means - campos
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    return torch.clamp_min(eval_sh(colors, dirs, sh_degree) + 0.5, 0.0)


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
) -> Projected:
    """Project every Gaussian (inputs validated by the caller; all in one dtype)."""
    scales, opacities = apply_filter_3d(scales, opacities, filter_3d)

    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    mc = means @ Rw.T + tw  # (N, 3) camera-space centres
    x, y, z = mc.unbind(-1)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    zs = torch.where(z > near_plane, z, torch.ones_like(z))  # keeps culled rows finite
    u = (fx * x + skew * y) / zs + cx
    v = fy * y / zs + cy

    # EWA Jacobian at the centre, with the per-side screen clamp (gsplat style, principal
    # point honoured): stops Gaussians far off-screen from getting huge footprints.
    lxp = (width - cx) / fx + 0.3 * width / (2 * fx)
    lxn = cx / fx + 0.3 * width / (2 * fx)
    lyp = (height - cy) / fy + 0.3 * height / (2 * fy)
    lyn = cy / fy + 0.3 * height / (2 * fy)
    txz = torch.minimum(torch.maximum(x / zs, -lxn), lxp)
    tyz = torch.minimum(torch.maximum(y / zs, -lyn), lyp)
    zero = torch.zeros_like(zs)
    J = torch.stack(
        [
            fx / zs,
            skew / zs,
            -(fx * txz + skew * tyz) / zs,
            zero,
            fy / zs,
            -fy * tyz / zs,
        ],
        dim=-1,
    ).reshape(-1, 2, 3)

    Rq = quat_to_rotmat(quats)
    M = Rw @ Rq  # (N, 3, 3): camera-from-Gaussian-local rotation
    cov_c = (M * (scales * scales)[:, None, :]) @ M.transpose(1, 2)
    cov2 = J @ cov_c @ J.transpose(1, 2)
    a0, b0, c0 = cov2[:, 0, 0], cov2[:, 0, 1], cov2[:, 1, 1]
    det0 = a0 * c0 - b0 * b0
    a1, c1 = a0 + kernel_size, c0 + kernel_size
    det1 = a1 * c1 - b0 * b0
    # 2D low-pass opacity compensation, exactly as RaDe-GS (also for k = 0).
    d0c, d1c = det0.clamp_min(1e-6), det1.clamp_min(1e-6)
    coef = torch.sqrt(d0c / (d1c + 1e-6) + 1e-6)
    coef_ok = (det0 > 1e-6) & (det1 > 1e-6)
    coef = torch.where(coef_ok, coef, torch.zeros_like(coef))
    det1s = torch.where(det1 > 0, det1, torch.ones_like(det1))
    conic = torch.stack([c1 / det1s, -b0 / det1s, a1 / det1s], dim=-1)
    opac = opacities * coef

    # Max-density plane: normal along Sigma_c^-1 mu_c; scaling the inverse covariance by
    # min(s)^2 keeps it in float32 range for very flat Gaussians (it cancels below).
    smin2 = (scales * scales).min(-1, keepdim=True).values
    inv_s2 = smin2 / (scales * scales)
    Mt_mc = (M.transpose(1, 2) @ mc[:, :, None])[..., 0]
    m = (M @ (inv_s2 * Mt_mc)[:, :, None])[..., 0]  # (N, 3) ∝ Sigma_c^-1 mu_c
    mm = (m * mc).sum(-1)  # > 0 for any positive-definite Sigma
    Kinv = torch.linalg.inv(K)
    # 1/z(u, v) = (m . Kinv (u, v, 1)) / (m . mu_c)
    plane = (m @ Kinv) / mm[:, None]
    normal = -m / m.norm(dim=-1, keepdim=True)

    with torch.no_grad():
        smax = scales.max(-1).values
        hi = 1.0 / torch.clamp(z - 3 * smax, min=near_plane)
        lo = 1.0 / (z + 3 * smax).clamp_min(near_plane)
        invz_bounds = torch.stack([lo, hi], dim=-1)
        mid = 0.5 * (a1 + c1)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det1, min=0.1))
        radius = torch.ceil(3.0 * torch.sqrt(lam.clamp_min(0)))
        gx = (width + TILE - 1) // TILE
        gy = (height + TILE - 1) // TILE
        px, py = u - 0.5, v - 0.5  # pixel-index coordinates, as the kernels bin
        rect = torch.stack(
            [
                torch.floor((px - radius) / TILE).clamp(0, gx),
                torch.floor((py - radius) / TILE).clamp(0, gy),
                torch.floor((px + radius + TILE - 1) / TILE).clamp(0, gx),
                torch.floor((py + radius + TILE - 1) / TILE).clamp(0, gy),
            ],
            dim=-1,
        )
        rect = torch.nan_to_num(rect, nan=0.0).long()
        area = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
        visible = (z > near_plane) & (z <= far_plane) & (det1 > 0) & coef_ok & (area > 0)
        radii = torch.where(visible, radius, torch.zeros_like(radius)).to(torch.int32)
        rect = torch.where(visible[:, None], rect, torch.zeros_like(rect))

    rgb = view_colors(means, colors, viewmat, sh_degree)
    return Projected(
        torch.stack([u, v], -1), conic, opac, plane, invz_bounds, normal, rgb, z, radii, rect
    )
