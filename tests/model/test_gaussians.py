"""Gaussian model: initialisation, activations, the 3D filter, state and PLY round trips."""

import math

import numpy as np
import torch

from triags.cameras import Camera, look_at
from triags.model.gaussians import SH_C0, GaussianModel


def _grid(h=0.1, n=6):
    g = np.arange(n) * h
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def test_init_from_points_knn_scale_colour_opacity():
    pts = _grid(0.1)
    cols = np.tile([[1.0, 0.5, 0.0]], (len(pts), 1))
    m = GaussianModel.from_points(pts, cols, sh_degree=3, init_opacity=0.1)
    assert m.num == len(pts)
    # on a cubic grid the 3 nearest neighbours are all at distance h: scale = h, isotropic
    inner = np.all((pts > 0.05) & (pts < 0.45), axis=1)
    assert torch.allclose(m.scales[torch.from_numpy(inner)], torch.tensor(0.1), atol=1e-6)
    assert torch.allclose(m.opacities, torch.tensor(0.1))
    assert m.params["sh_rest"].shape == (len(pts), 15, 3)
    rgb = m.params["sh_dc"][:, 0] * SH_C0 + 0.5
    assert torch.allclose(rgb, torch.tensor([1.0, 0.5, 0.0]).expand_as(rgb), atol=1e-6)
    assert torch.allclose(m.quats, torch.tensor([1.0, 0, 0, 0]).expand(m.num, 4))


def test_render_inputs_pass_the_stored_sh_and_the_active_degree():
    m = GaussianModel.from_points(_grid(), sh_degree=3)
    dc, rest = m.render_inputs()["colors"]
    assert dc is m.params["sh_dc"] and rest is m.params["sh_rest"]
    assert m.render_inputs()["sh_degree"] == 0
    m.oneup_sh_degree()
    m.oneup_sh_degree()
    assert m.render_inputs()["sh_degree"] == 2
    for _ in range(3):
        m.oneup_sh_degree()
    assert m.active_sh_degree == 3 and m.render_inputs()["sh_degree"] == 3


def test_geometry_only_render_has_the_same_geometry_and_gradients():
    from triags.render import render_camera

    m = GaussianModel.from_points(_grid(0.05, 8) - 0.175, sh_degree=3, init_opacity=0.6)
    m.active_sh_degree = 3
    with torch.no_grad():
        m.params["sh_rest"].normal_(0, 0.2, generator=torch.Generator().manual_seed(0))
    K = torch.tensor([[60.0, 0, 32.5], [0, 60.0, 23.0], [0, 0, 1]])
    cam = Camera(K=K, viewmat=look_at([0.3, -0.2, -1.2], [0, 0, 0]), width=64, height=48)
    outs = []
    for geo in (False, True):
        inputs = m.render_inputs(geometry_only=geo)
        r = render_camera(inputs, cam, None if geo else [0.1, 0.2, 0.3])
        loss = (r.median_depth * 2 + r.depth).sum() + r.normal.sum() + r.alpha.sum()
        g = torch.autograd.grad(loss, [m.params["means"], m.params["log_scales"]])
        outs.append((r, g))
    (r0, g0), (r1, g1) = outs
    assert inputs["colors"].shape == (m.num, 1) and inputs["sh_degree"] is None
    assert r0.alpha.max() > 0.5
    for name in ("alpha", "depth", "median_depth", "normal"):
        assert torch.equal(getattr(r0, name), getattr(r1, name)), name
    assert torch.count_nonzero(r1.color) == 0
    for a, b in zip(g0, g1):
        assert a.abs().max() > 0
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6 * a.abs().max().item())


def test_filter_3d_uses_nearest_seeing_camera_and_max_focal():
    pts = np.array([[0.0, 0, 0], [0.0, 0, 1.0], [100.0, 0, 0]])  # the last is seen by nobody
    cams = [
        Camera(
            [[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]], look_at([0, 0, -2.0], [0, 0, 0]), 64, 48
        ),
        Camera(
            [[200.0, 0, 32], [0, 200.0, 24], [0, 0, 1]], look_at([0, 0, -4.0], [0, 0, 0]), 64, 48
        ),
    ]
    m = GaussianModel.from_points(pts)
    m.compute_filter_3d(cams)
    k = math.sqrt(0.2) / 200.0  # the max focal over all cameras
    f = m.filter_3d
    assert abs(f[0] - 2.0 * k) < 1e-6  # nearest camera at z = 2
    assert abs(f[1] - 3.0 * k) < 1e-6  # z = 3 from the first camera
    assert abs(f[2] - f[:2].max()) < 1e-7  # unseen: the largest seen distance
    # the filter lowers opacity by sqrt(prod s^2 / prod (s^2 + f^2)) and widens the scales
    coef = m.filter_coefficient()
    s2 = m.scales**2
    assert torch.allclose(coef, torch.sqrt(torch.prod(s2 / (s2 + f[:, None] ** 2), 1)))
    with torch.no_grad():
        m.params["log_scales"][:] = math.log(0.001)  # comparable to the filter (~0.003-0.005)
    assert torch.allclose(m.filtered_scales(), torch.sqrt(1e-6 + f[:, None] ** 2))
    assert torch.all(m.filtered_opacities() < 0.35 * m.opacities)


def test_state_and_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    m = GaussianModel.from_points(rng.normal(size=(50, 3)), rng.uniform(size=(50, 3)))
    with torch.no_grad():
        for p in m.params.values():
            p.add_(torch.randn_like(p) * 0.1)
    m.filter_3d = torch.rand(50)
    m.active_sh_degree = 2
    back = GaussianModel.from_state_dict(m.state_dict())
    assert back.active_sh_degree == 2 and torch.equal(back.filter_3d, m.filter_3d)
    for k in m.params:
        assert torch.equal(back.params[k], m.params[k])
    m.save_ply(tmp_path / "g.ply")
    ply = GaussianModel.load_ply(tmp_path / "g.ply")
    for k in m.params:
        assert torch.allclose(ply.params[k], m.params[k], atol=1e-6), k
    assert torch.allclose(ply.filter_3d, m.filter_3d)
    assert ply.max_sh_degree == 3
