"""Initial points beyond what SfM gave: samples along the training rays, so that background SfM
could not match (a textured floor, a wall) starts with Gaussians of its own instead of being
filled by densification from the nearest seeded surface, which leaves them floating in front of
it.

For each training view, pixels are drawn at random, preferring those no SfM point projects near
(what SfM left unseeded). Each gets a point on its ray, coloured with the pixel, at a depth
chosen one of two ways:

* ``"sweep"`` (the default): a small plane sweep. The pixel's patch, as a fronto-parallel plane
  at each of ``n_depths`` depths between the view's nearest SfM depth and ``far`` times its
  farthest, is projected into the ``k`` nearest views and compared there by normalised cross
  correlation; the score of a depth is the mean of its two best views' NCC (one occluding view
  does not veto it). A pixel keeps a point only where the best depth is distinct: a textured
  patch (grey std above ``min_std``), a best score above ``min_ncc``, a peak ``min_margin``
  above the median score over all depths, and not at either end of the range. Patches that
  agree at every depth (the sky, a plain wall, the smooth gradient of an overcast sky) get no
  point: placing one at a random depth there is what put a capture's sky in front of its
  facade.
* ``"uniform"``: a depth drawn uniformly over the same range; multi-view training keeps the
  ones the other views agree with and prunes the rest (low opacity, as 3DGS's random
  initialisation relies on).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..cameras import backproject_depth, pixel_rays, project

__all__ = ["ray_points", "seen_points", "sweep_depths", "distinct_peaks", "MIN_STD"]

PLACEMENTS = ("sweep", "uniform")
# Grey-level std (images in [0, 1]) a swept patch needs. 0.02 left a weakly textured ground
# (texture at 0.3 of the generator's) 95% unseeded; 0.01 seeds 63% of it at a median depth
# error of 0.4% and still places no point in an open sky (docs/method.md).
MIN_STD = 0.01


def _image(images, cam) -> np.ndarray:
    img = images(cam)
    img = img.detach().cpu().numpy() if hasattr(img, "detach") else np.asarray(img)
    return img[..., :3].astype(np.float64)


def _neighbours(cams, i: int, k: int) -> list[int]:
    """The ``k`` views nearest to view ``i`` by centre among those facing its way."""
    c = torch.stack([cm.center.double().cpu() for cm in cams])
    f = torch.stack([cm.forward.double().cpu() for cm in cams])
    d = (c - c[i]).norm(dim=1)
    facing = (f @ f[i]) > 0.5  # within 60 degrees: their images can hold the same surface
    d[~facing] = float("inf")
    d[i] = float("inf")
    order = [int(j) for j in torch.argsort(d) if torch.isfinite(d[j])]
    return order[:k]


def sweep_depths(
    ref,
    neighbours,
    grey,
    ix: np.ndarray,
    iy: np.ndarray,
    lo: float,
    hi: float,
    n_depths: int = 64,
    radius: int = 3,
    chunk: int = 256,
):
    """Plane-sweep scores of pixels ``(ix, iy)`` of camera ``ref``.

    ``neighbours``: cameras to compare in; ``grey``: callable camera -> (H, W) float32 tensor.
    Returns ``(depths (D,), scores (M, D), std (M,))``: the hypotheses (uniform in inverse
    depth over ``[lo, hi]``), the mean of the two best neighbours' NCC per pixel and depth (NaN
    where fewer than two neighbours see the whole patch at that depth), and the reference
    patches' grey std. Pixels go through in chunks of ``chunk`` (memory ~ chunk x D x patch).
    """
    m = len(ix)
    inv = torch.linspace(1.0 / lo, 1.0 / hi, n_depths, dtype=torch.float64)
    depths = 1.0 / inv
    if m == 0 or len(neighbours) < 2:
        return depths, torch.full((m, n_depths), float("nan"), dtype=torch.float64), torch.zeros(m)
    r = torch.arange(-radius, radius + 1)
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    K = ref.K.double().cpu()
    V = ref.viewmat.double().cpu()
    C = ref.center.double().cpu()
    g0 = grey(ref)
    scores, stds = [], []
    for s in range(0, m, chunk):
        # the patch's pixels, clamped at the border (rare: such a patch still compares)
        px = (torch.as_tensor(ix[s : s + chunk])[:, None] + ox.reshape(1, -1)).clamp(
            0, ref.width - 1
        )
        py = (torch.as_tensor(iy[s : s + chunk])[:, None] + oy.reshape(1, -1)).clamp(
            0, ref.height - 1
        )
        n = px.shape[0]
        a = g0[py, px].double()  # (n, P)
        std = a.std(dim=1, unbiased=False)
        # world rays through the patch's pixel centres, scaled to unit camera z
        uv = torch.stack([px.double() + 0.5, py.double() + 0.5], -1)
        rays = backproject_depth(uv.new_ones(uv.shape[:-1]), K, V, uv) - C
        # float32 from here: hypotheses a pixel apart in depth move ~1e-4 px at this precision
        X = (C + depths[None, :, None, None] * rays[:, None]).float()  # (n, D, P, 3)
        an = ((a - a.mean(dim=1, keepdim=True)) / (std[:, None] + 1e-6)).float()
        ncc = []
        for nb in neighbours:
            uv, z = project(X, nb.K.float().cpu(), nb.viewmat.float().cpu())
            inside = (z > 0) & (uv[..., 0] >= 0.5) & (uv[..., 0] <= nb.width - 0.5)
            inside &= (uv[..., 1] >= 0.5) & (uv[..., 1] <= nb.height - 0.5)
            grid = torch.stack(
                [2.0 * uv[..., 0] / nb.width - 1.0, 2.0 * uv[..., 1] / nb.height - 1.0], -1
            )
            b = F.grid_sample(
                grey(nb)[None, None],
                grid.reshape(1, n * n_depths, -1, 2),
                mode="bilinear",
                align_corners=False,
                padding_mode="border",
            )
            b = b.reshape(n, n_depths, -1)
            bn = b - b.mean(dim=2, keepdim=True)
            c = (an[:, None] * bn).mean(dim=2) / (b.std(dim=2, unbiased=False) + 1e-6)
            ncc.append(torch.where(inside.all(dim=2), c, torch.full_like(c, -float("inf"))))
        top = torch.stack(ncc, -1).topk(2, dim=-1).values  # (n, D, 2)
        sc = top.mean(dim=-1).double()
        scores.append(torch.where(torch.isfinite(sc), sc, torch.full_like(sc, float("nan"))))
        stds.append(std)
    return depths, torch.cat(scores), torch.cat(stds)


def distinct_peaks(
    score: torch.Tensor,
    std: torch.Tensor,
    min_std: float,
    min_ncc: float,
    min_margin: float,
    min_valid: int = 8,
):
    """``(keep (M,) bool, best (M,) index)``: the pixels whose sweep has one distinct depth
    (module doc): textured, a peak above ``min_ncc`` standing ``min_margin`` above the median
    of the depths the views could score (at least ``min_valid`` of them), not at a range end
    or next to a depth no two views could score."""
    valid = torch.isfinite(score)
    filled = torch.where(valid, score, torch.full_like(score, -float("inf")))
    best = filled.argmax(dim=1)
    peak = filled.gather(1, best[:, None])[:, 0]
    med = torch.nanmedian(score, dim=1).values
    D = score.shape[1]
    inner = (best > 0) & (best < D - 1)
    lo = valid.gather(1, (best - 1).clamp(min=0)[:, None])[:, 0]
    hi = valid.gather(1, (best + 1).clamp(max=D - 1)[:, None])[:, 0]
    keep = (std > min_std) & (valid.sum(dim=1) >= min_valid) & inner & lo & hi
    keep &= (peak > min_ncc) & (peak - med > min_margin)
    return keep, best


def ray_points(
    cameras,
    points,
    images,
    n: int,
    rng: np.random.Generator,
    far: float = 1.5,
    placement: str = "sweep",
    k: int = 4,
    n_depths: int = 64,
    min_std: float = MIN_STD,
    min_ncc: float = 0.6,
    min_margin: float = 0.3,
):
    """``(n', 3)`` points and ``(n', 3)`` colours along the rays of ``cameras`` (module doc).

    ``points``: (P, 3) SfM points (their depths bound the samples per view); ``images``: a
    callable ``images(camera)`` -> (H, W, 3) in [0, 1]. ``n`` points are asked for, split
    evenly over the views; ``"uniform"`` returns all of them, ``"sweep"`` those whose depth the
    views agree on (``n' <= n``)."""
    if placement not in PLACEMENTS:
        raise ValueError(f"ray point placement must be one of {PLACEMENTS}, got {placement!r}")
    cams = list(cameras)
    if n <= 0 or not cams:
        return np.zeros((0, 3)), np.zeros((0, 3))
    P = torch.as_tensor(np.asarray(points, np.float64))
    per = np.full(len(cams), n // len(cams))
    per[: n % len(cams)] += 1
    greys: dict[int, torch.Tensor] = {}

    def grey(cam):
        key = id(cam)
        if key not in greys:
            greys[key] = torch.from_numpy(_image(images, cam).mean(axis=-1).astype(np.float32))
        return greys[key]

    xyz, rgb = [], []
    for i, (cam, m) in enumerate(zip(cams, per)):
        if m == 0:
            continue
        seen = seen_points(cam, P)
        if seen is None:
            continue
        uv_seen, lo, hi = seen
        if placement == "uniform":
            ix = rng.integers(0, cam.width, m)
            iy = rng.integers(0, cam.height, m)
            d = rng.uniform(lo, far * hi, m)
        else:
            ix, iy = _unseeded_pixels(cam, uv_seen, 4 * m, rng)
            nbs = [cams[j] for j in _neighbours(cams, i, k)]
            depths, score, std = sweep_depths(cam, nbs, grey, ix, iy, lo, far * hi, n_depths)
            ok, best = distinct_peaks(score, std, min_std, min_ncc, min_margin)
            keep = torch.nonzero(ok)[:m, 0].numpy()
            ix, iy = ix[keep], iy[keep]
            d = _refine(depths, score[keep], best[keep])
        rays = pixel_rays(cam).numpy()[iy, ix]
        xyz.append(cam.center.double().cpu().numpy() + d[:, None] * rays)
        rgb.append(_image(images, cam)[iy, ix])
    if not xyz:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(xyz), np.concatenate(rgb).astype(np.float64)


def seen_points(cam, P: torch.Tensor):
    """``(uv (S, 2), lo, hi)``: the pixels of the SfM points ``P`` (float64) inside ``cam`` and
    the 2nd / 98th percentile of their depths (the range a view's ray points are swept over);
    None when fewer than two project into it."""
    uv, z = project(P, cam.K.double().cpu(), cam.viewmat.double().cpu())
    uv, z = uv.numpy(), z.numpy()
    seen = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width)
    seen &= (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    if seen.sum() < 2:
        return None
    lo, hi = np.percentile(z[seen], [2, 98])
    return uv[seen], lo, hi


def _unseeded_pixels(cam, uv_sfm: np.ndarray, m: int, rng: np.random.Generator):
    """``m`` random pixels, drawn from those no SfM point projects within a few pixels of
    (all pixels where SfM covers the whole view)."""
    from scipy.ndimage import binary_dilation

    r = max(2, round(cam.width / 50))
    covered = np.zeros((cam.height, cam.width), bool)
    px = np.clip(np.floor(uv_sfm).astype(int), 0, [cam.width - 1, cam.height - 1])
    covered[px[:, 1], px[:, 0]] = True
    covered = binary_dilation(covered, np.ones((2 * r + 1, 2 * r + 1), bool))
    iy, ix = np.nonzero(~covered)
    if len(ix) == 0:
        iy, ix = np.nonzero(covered)
    pick = rng.choice(len(ix), m, replace=m > len(ix))
    return ix[pick], iy[pick]


def _refine(depths: torch.Tensor, score: torch.Tensor, best: torch.Tensor) -> np.ndarray:
    """Depths at the parabola through each score peak and its two neighbours (in inverse
    depth, where the hypotheses are evenly spaced)."""
    if len(best) == 0:
        return np.zeros(0)
    inv = 1.0 / depths
    s0 = score.gather(1, (best - 1)[:, None])[:, 0]
    s1 = score.gather(1, best[:, None])[:, 0]
    s2 = score.gather(1, (best + 1)[:, None])[:, 0]
    den = s0 - 2 * s1 + s2
    off = torch.where(den < -1e-9, 0.5 * (s0 - s2) / den, torch.zeros_like(den)).clamp(-0.5, 0.5)
    step = inv[1] - inv[0]
    return (1.0 / (inv[best] + off * step)).numpy()
