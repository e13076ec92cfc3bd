"""Initial points along the training rays: each lies on a pixel's ray, between the view's
nearest SfM depth and 1.5x its farthest, coloured with that pixel."""

from pathlib import Path

import numpy as np
import torch

from tests.helpers.cameras import sphere_cameras
from triags.cameras import project
from triags.model.init import ray_points


def test_ray_points_lie_on_pixel_rays_within_the_sfm_depth_range():
    cams = sphere_cameras(np.random.default_rng(0), 4, 3.0, 32, 24, 30.0, offset=(1.0, 0.5))
    rng = np.random.default_rng(1)
    sfm = rng.normal(scale=0.3, size=(200, 3))
    images = {c.uid: rng.random((24, 32, 3)) for c in cams}
    pts, cols = ray_points(
        cams, sfm, lambda c: images[c.uid], 42, np.random.default_rng(2), placement="uniform"
    )
    assert pts.shape == (42, 3) and cols.shape == (42, 3)
    # 42 over 4 views: 11, 11, 10, 10, in camera order
    start = 0
    for cam, m in zip(cams, (11, 11, 10, 10)):
        p = torch.from_numpy(pts[start : start + m])
        uv, z = project(p, cam.K.double(), cam.viewmat.double())
        # on a pixel centre's ray, so it projects back to a pixel centre
        frac = uv.numpy() - np.floor(uv.numpy())
        np.testing.assert_allclose(frac, 0.5, atol=1e-6)
        _, zs = project(torch.from_numpy(sfm), cam.K.double(), cam.viewmat.double())
        lo, hi = np.percentile(zs.numpy(), [2, 98])
        assert (z.numpy() >= lo - 1e-9).all() and (z.numpy() <= 1.5 * hi + 1e-9).all()
        ix, iy = np.floor(uv.numpy()).astype(int).T
        np.testing.assert_allclose(cols[start : start + m], images[cam.uid][iy, ix])
        start += m
    empty, _ = ray_points(cams, sfm, lambda c: images[c.uid], 0, rng)
    assert empty.shape == (0, 3)


def _ground_scene(tmp_path, **kw):
    from triags.data import load_scene
    from triags.data.synthetic import make_scene

    d = make_scene(
        tmp_path / "scene",
        seed=1,
        width=80,
        height=60,
        n_views=12,
        n_gt_points=2000,
        n_sparse_points=1500,
        sparse_on="object",
        **kw,
    )
    return d, load_scene(d)


def _depth_errors(d, cams, pts):
    """Relative depth error against the truth of each point in the view whose ray it is on."""
    rel = []
    for cam in cams:
        uv, z = project(torch.from_numpy(pts), cam.K.double(), cam.viewmat.double())
        uv, z = uv.numpy(), z.numpy()
        mine = np.all(np.abs(uv - np.floor(uv) - 0.5) < 1e-6, axis=1) & (z > 0)
        ix, iy = np.floor(uv[mine]).astype(int).T
        ok = (ix >= 0) & (ix < cam.width) & (iy >= 0) & (iy < cam.height)
        g = np.load(d / "depth" / f"{Path(cam.name).stem}.npy")[iy[ok], ix[ok]]
        hit = np.isfinite(g) & (g > 0)
        rel.append(np.abs(z[mine][ok][hit] - g[hit]) / g[hit])
    return np.concatenate(rel)


def test_the_texture_gate_seeds_a_weakly_textured_ground(tmp_path):
    """On a ground at 0.2 of the generator's texture the old gate (0.02) seeds little of it;
    the default (MIN_STD) seeds several times more, at the same small depth error."""
    from triags.model.init import MIN_STD

    d, scene = _ground_scene(tmp_path, ground_texture=0.2)
    cams = scene.train_cameras
    found = {}
    for std in (0.02, MIN_STD):
        pts, _ = ray_points(
            cams, scene.points, scene.image, 240, np.random.default_rng(0), min_std=std
        )
        found[std] = (len(pts), _depth_errors(d, cams, pts))
    n_old, n_new = found[0.02][0], found[MIN_STD][0]
    rel = found[MIN_STD][1]
    # measured (2026-12-23, 80x60): 33 points at 0.02, 237 at 0.01 (of 240 asked), median
    # error 0.7%, 90th percentile 3.5%
    assert n_new > 3 * max(n_old, 1), (n_old, n_new)
    assert np.median(rel) < 0.015 and np.percentile(rel, 90) < 0.08


def test_swept_ray_points_land_on_the_unseeded_ground(tmp_path):
    """SfM-like points on the objects only: the sweep's points lie on the background pixels
    (mostly ground) at their true depth, almost none on pixels that see no surface, where uniform depths
    mostly miss the surface."""
    import imageio.v2 as imageio

    d, scene = _ground_scene(tmp_path)
    cams = scene.train_cameras
    err, on_bg, on_sky = {}, {}, {}  # on_sky: points on pixels that see no surface
    for placement in ("sweep", "uniform"):
        pts, cols = ray_points(
            cams, scene.points, scene.image, 240, np.random.default_rng(0), placement=placement
        )
        assert pts.shape == cols.shape and len(pts) > 0
        rel, bg, sky = [], [], []
        # a point projects to a pixel centre in the view whose ray it was put on
        for cam in cams:
            uv, z = project(torch.from_numpy(pts), cam.K.double(), cam.viewmat.double())
            uv, z = uv.numpy(), z.numpy()
            frac = uv - np.floor(uv)
            mine = np.all(np.abs(frac - 0.5) < 1e-6, axis=1) & (z > 0)
            ix, iy = np.floor(uv[mine]).astype(int).T
            gt = np.load(d / "depth" / f"{Path(cam.name).stem}.npy")
            ok = (ix >= 0) & (ix < cam.width) & (iy >= 0) & (iy < cam.height)
            ix, iy, zm = ix[ok], iy[ok], z[mine][ok]
            g = gt[iy, ix]
            hit = np.isfinite(g) & (g > 0)
            sky.append(~hit)
            m = imageio.imread(d / "mask" / f"{Path(cam.name).stem}.png") > 127
            m = m[..., 0] if m.ndim == 3 else m
            rel.append(np.abs(zm[hit] - g[hit]) / g[hit])
            bg.append(~m[iy[hit], ix[hit]])
        rel = np.concatenate(rel)
        err[placement] = (float(np.median(rel)), float(np.percentile(rel, 90)))
        on_bg[placement] = float(np.mean(np.concatenate(bg)))
        on_sky[placement] = float(np.mean(np.concatenate(sky)))
    # measured (2026-12-21): swept median 0.6%, 90th percentile 2.9%, 0.4% of the points on
    # pixels without a surface (patches across the ground's far edge); uniform: median 29%,
    # 71% at the 90th, 3.3% without a surface
    assert err["sweep"][0] < 0.015 and err["sweep"][1] < 0.06, err
    assert err["uniform"][0] > 10 * err["sweep"][0], err
    assert on_bg["sweep"] > 0.9, on_bg
    assert on_sky["sweep"] < 0.01 < on_sky["uniform"], on_sky


def test_the_sweep_finds_a_textured_plane_at_its_depth():
    """Three views of a fronto-parallel textured plane at z = 3: every distinct peak is within
    a depth step of 3 after the parabola refinement."""
    from triags.cameras import Camera, look_at
    from triags.model.init import distinct_peaks, sweep_depths

    W, H, f = 64, 48, 60.0
    K = torch.tensor([[f, 0, W / 2 + 0.7], [0, f, H / 2 - 0.4], [0, 0, 1.0]])
    cams = [
        Camera(K=K, viewmat=look_at((x, 0.0, 0.0), (x, 0.0, 3.0), up=(0, -1, 0)), width=W, height=H)
        for x in (0.0, -0.25, 0.25)
    ]
    rng = np.random.default_rng(0)
    tex = rng.random((41, 41))  # ~3 px cells on the plane

    def plane_grey(cam):
        # the texture lives on the plane z = 3: a bilinear lookup at each pixel's hit point
        ys, xs = np.mgrid[0:H, 0:W] + 0.5
        Xc = np.stack([(xs - K[0, 2].item()) / f, (ys - K[1, 2].item()) / f], -1) * 3.0
        Xw = Xc + np.array([cam.center[0].item(), cam.center[1].item()])
        q = (Xw + 1.8) / 3.6 * 40
        i0 = np.clip(np.floor(q).astype(int), 0, 39)
        t = np.clip(q - i0, 0, 1)
        a = (
            tex[i0[..., 1], i0[..., 0]] * (1 - t[..., 0])
            + tex[i0[..., 1], i0[..., 0] + 1] * t[..., 0]
        )
        b = (
            tex[i0[..., 1] + 1, i0[..., 0]] * (1 - t[..., 0])
            + tex[i0[..., 1] + 1, i0[..., 0] + 1] * t[..., 0]
        )
        return torch.from_numpy((a * (1 - t[..., 1]) + b * t[..., 1]).astype(np.float32))

    ix = rng.integers(12, W - 12, 40)
    iy = rng.integers(10, H - 10, 40)
    depths, score, std = sweep_depths(cams[0], cams[1:], plane_grey, ix, iy, 2.0, 5.0, 48)
    keep, best = distinct_peaks(score, std, 0.02, 0.6, 0.3)
    assert keep.sum() >= 20, int(keep.sum())
    from triags.model.init import _refine

    d = _refine(depths, score[keep], best[keep])
    step = float((depths[1:] - depths[:-1]).abs().max())
    np.testing.assert_allclose(d, 3.0, atol=0.5 * step)


def test_refine_puts_the_depth_at_the_parabola_vertex():
    from triags.model.init import _refine

    depths = 1.0 / torch.linspace(1.0, 0.2, 9, dtype=torch.float64)
    inv = 1.0 / depths
    true_inv = inv[4] + 0.3 * (inv[5] - inv[4])
    score = (1.0 - 50.0 * (inv - true_inv) ** 2)[None]
    d = _refine(depths, score, torch.tensor([4]))
    np.testing.assert_allclose(1.0 / d, true_inv.item(), rtol=1e-9)


def test_sweep_places_no_point_where_every_depth_agrees():
    """Uniform grey photographs, and a smooth gradient (an overcast sky): every depth is
    photo-consistent, so the sweep finds no distinct depth and adds nothing (the sky rule);
    uniform placement still adds its points."""
    cams = sphere_cameras(np.random.default_rng(0), 6, 3.0, 32, 24, 30.0)
    sfm = np.random.default_rng(1).normal(scale=0.3, size=(200, 3))
    flat = np.full((24, 32, 3), 0.6)
    pts, _ = ray_points(cams, sfm, lambda c: flat, 60, np.random.default_rng(2))
    assert pts.shape == (0, 3)
    ramp = np.broadcast_to(np.linspace(0.2, 0.9, 24)[:, None, None], (24, 32, 3))
    pts, _ = ray_points(cams, sfm, lambda c: ramp, 60, np.random.default_rng(2))
    assert pts.shape == (0, 3)
    pts, _ = ray_points(
        cams, sfm, lambda c: flat, 60, np.random.default_rng(2), placement="uniform"
    )
    assert pts.shape == (60, 3)


def test_unknown_placement_is_refused():
    import pytest

    cams = sphere_cameras(np.random.default_rng(0), 2, 3.0, 32, 24, 30.0)
    with pytest.raises(ValueError, match="placement"):
        ray_points(
            cams, np.zeros((4, 3)), lambda c: None, 4, np.random.default_rng(0), placement="nearest"
        )
