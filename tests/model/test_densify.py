"""Densification: optimiser surgery, clone/split/prune selection, opacity reset, the cap."""

import numpy as np
import torch

from triags.model.densify import DensifyConfig, DensifyStrategy, extend_params, keep_params
from triags.model.gaussians import GaussianModel, inverse_sigmoid


def _model_and_adam(n=10, seed=0):
    rng = np.random.default_rng(seed)
    m = GaussianModel.from_points(rng.normal(size=(n, 3)))
    opt = torch.optim.Adam(
        [{"params": [p], "lr": 1e-3, "name": k} for k, p in m.params.items()], eps=1e-15
    )
    # one step so Adam has moments, then mark the moments with the row index
    sum(p.sum() for p in m.params.values()).backward()
    opt.step()
    for g in opt.param_groups:
        st = opt.state[g["params"][0]]
        rows = torch.arange(n, dtype=torch.float32).reshape((n,) + (1,) * (st["exp_avg"].dim() - 1))
        st["exp_avg"].copy_(rows.expand_as(st["exp_avg"]))
    return m, opt


def test_optimizer_surgery_keeps_moments_aligned():
    m, opt = _model_and_adam()
    keep = torch.tensor([i % 3 != 0 for i in range(10)])
    keep_params(m, opt, keep)
    assert m.num == 6
    for g in opt.param_groups:
        p = g["params"][0]
        assert p is m.params[g["name"]]
        ea = opt.state[p]["exp_avg"]
        assert torch.equal(ea.reshape(6, -1)[:, 0], torch.tensor([1.0, 2, 4, 5, 7, 8]))
    new = {k: torch.zeros((2,) + v.shape[1:]) for k, v in m.params.items()}
    extend_params(m, opt, new)
    for g in opt.param_groups:
        ea = opt.state[g["params"][0]]["exp_avg"].reshape(8, -1)[:, 0]
        assert torch.equal(ea, torch.tensor([1.0, 2, 4, 5, 7, 8, 0, 0]))
    # a step still works on the new parameters
    sum(p.sum() for p in m.params.values()).backward()
    opt.step()


def _strategy(**kw):
    cfg = DensifyConfig(grad_threshold=2e-4, percent_dense=0.01, filter_3d=False, **kw)
    return DensifyStrategy(cfg, extent=1.0, generator=torch.Generator().manual_seed(0))


def test_clone_small_split_large_prune_transparent():
    m, opt = _model_and_adam(n=6)
    with torch.no_grad():
        m.params["log_scales"][:3] = np.log(0.001)  # small: <= percent_dense * extent
        m.params["log_scales"][3:] = np.log(0.1)  # large
        m.params["opacity_logits"][:] = inverse_sigmoid(torch.tensor(0.5))
        m.params["opacity_logits"][5] = inverse_sigmoid(torch.tensor(0.01))  # to prune
    s = _strategy()
    s.reset_stats(6, "cpu")
    s.denom[:] = 1
    s.accum[:] = torch.tensor([1e-3, 0.0, 0.0, 1e-3, 0.0, 0.0])  # rows 0 (small), 3 (large)
    means0 = m.means.detach().clone()
    ev = s.densify_and_prune(m, opt, max_screen=None)
    assert (ev["cloned"], ev["split"], ev["pruned"]) == (1, 1, 1)
    # 6 + 1 clone + 2 children - 1 split original - 1 pruned
    assert m.num == 7 == ev["after"]
    # survivors first (rows 0, 1, 2, 4), then the clone of row 0, then row 3's two children
    assert torch.equal(m.means[:4].detach(), means0[[0, 1, 2, 4]])
    assert torch.allclose(m.scales[4], torch.tensor(0.001))  # the clone keeps its scale
    assert torch.allclose(m.scales[5:], torch.tensor(0.1 / 1.6))  # children shrink by 1.6
    assert (m.means[5:] - means0[3]).norm(dim=1).max() < 0.6  # sampled around the parent
    assert s.accum.shape[0] == 7 and s.accum.sum() == 0  # stats reset


def _small_opaque(**kw):
    """Ten small (clone-sized) opaque Gaussians and a strategy that saw each of them once: which
    rows densify is then up to the gradients a test sets."""
    m, opt = _model_and_adam(n=10)
    with torch.no_grad():
        m.params["log_scales"][:] = np.log(0.001)
        m.params["opacity_logits"][:] = 2.0
    s = _strategy(**kw)
    s.reset_stats(10, "cpu")
    s.denom[:] = 1
    return m, opt, s


def test_abs_gradient_quantile_adds_the_same_fraction():
    m, opt, s = _small_opaque()
    s.accum[0] = 1e-3  # 10% over the threshold
    s.accum_abs[:] = torch.arange(10.0)  # row 9 has the largest abs gradient
    ev = s.densify_and_prune(m, opt, max_screen=None)
    assert ev["cloned"] == 2  # row 0 by the plain rule, row 9 by the abs quantile


def test_cap_keeps_the_strongest():
    m, opt, s = _small_opaque(max_gaussians=12)
    s.accum[:] = torch.linspace(1e-3, 2e-3, 10)
    ev = s.densify_and_prune(m, opt, max_screen=None)
    assert ev["cloned"] == 2 and m.num == 12


def test_opacity_reset_caps_filtered_opacity_and_zeroes_moments():
    m, opt = _model_and_adam(n=8)
    m.filter_3d = torch.full((8,), 0.05)
    with torch.no_grad():
        m.params["opacity_logits"][:4] = 3.0
        m.params["opacity_logits"][4:] = -6.0  # already below 0.01 after the filter
    before = m.filtered_opacities().clone()
    _strategy().reset_opacity(m, opt)
    after = m.filtered_opacities()
    assert torch.allclose(after[:4], torch.tensor(0.01), atol=1e-5)
    assert torch.allclose(after[4:], before[4:], atol=1e-6)
    g = next(g for g in opt.param_groups if g["name"] == "opacity_logits")
    assert opt.state[g["params"][0]]["exp_avg"].abs().sum() == 0


def test_schedule_densifies_then_refreshes_filter():
    m, opt = _model_and_adam(n=5)
    cfg = DensifyConfig(
        densify_from_iter=10,
        densify_until_iter=50,
        densification_interval=20,
        opacity_reset_interval=30,
        filter_3d_interval=10,
        iterations=100,
        filter_3d=False,
    )
    s = DensifyStrategy(cfg, extent=1.0)
    s.reset_stats(5, "cpu")
    events = [k for k in range(1, 101) if s.step_post_backward(k, m, opt, []) is not None]
    assert events == [20, 40]


def test_update_stats_converts_pixel_gradients_to_ndc_and_counts_visible():
    from types import SimpleNamespace

    m, _ = _model_and_adam(n=3)
    tap = torch.zeros(3, 3, requires_grad=True)
    tap.grad = torch.tensor([[1e-4, 0.0, 0.5], [0.0, 2e-4, -0.25], [0.0, 0.0, 0.0]])
    r = SimpleNamespace(grad_tap=tap, radii=torch.tensor([4, 7, 0], dtype=torch.int32))
    s = _strategy()
    s.update_stats(m, r, width=200, height=100)
    s.update_stats(m, r, width=200, height=100)
    # d/d(ndc) = d/d(pixel) * (W/2, H/2)
    assert torch.allclose(s.accum, torch.tensor([2 * 1e-4 * 100, 2 * 2e-4 * 50, 0.0]))
    assert torch.allclose(s.accum_abs, torch.tensor([1.0, 0.5, 0.0]))
    assert torch.equal(s.denom, torch.tensor([2.0, 2.0, 0.0]))
    assert torch.equal(s.max_radii, torch.tensor([4.0, 7.0, 0.0]))
