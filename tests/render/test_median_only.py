"""Median-only rendering (``rasterize(median_only=True)``, the multi-view terms' neighbour
views): the median depth and its gradient are the full render's, the other images are not
returned, on its own and together with a tile mask."""

import pytest
import torch

from triags.render import rasterize

NAMES = ("means", "quats", "scales", "opac", "colors", "viewmat")


def _grads(backend, args, seed, **kw):
    a = [t.clone().requires_grad_() if i < 6 else t for i, t in enumerate(args)]
    r = rasterize(*a, backend=backend, **kw)
    g = torch.randn(r.median_depth.shape, generator=torch.Generator().manual_seed(seed))
    grads = torch.autograd.grad((g * r.median_depth).sum(), a[:6], allow_unused=True)
    return r, [torch.zeros_like(t) if gr is None else gr for t, gr in zip(a, grads)]


@pytest.fixture
def view(scene, camera):
    W, H = 70, 45  # neither side a multiple of 16
    means, quats, scales, opac, colors = scene(400, seed=2)
    vm, K = camera(1, W, H, cx_off=4.0, cy_off=-3.0)
    return [means, quats, scales, opac, colors, vm, K, W, H]


@pytest.mark.parametrize("masked", [False, True])
def test_median_only_equals_full_render(view, masked):
    W, H = view[-2], view[-1]
    kw = {}
    if masked:
        m = torch.rand((H + 15) // 16, (W + 15) // 16, generator=torch.Generator().manual_seed(0))
        kw["tile_mask"] = m < 0.6
    full, g_full = _grads("cpu", view, 1, **kw)
    med, g_med = _grads("cpu", view, 1, median_only=True, **kw)
    assert (full.median_depth > 0).float().mean() > 0.3
    assert torch.equal(full.median_depth, med.median_depth)  # same pixels stop the same way
    assert med.color is None and med.alpha is None and med.depth is None and med.normal is None
    assert torch.equal(full.radii, med.radii)
    for name, a, b in zip(NAMES, g_full, g_med):
        if name == "colors":  # the median never reads a colour
            assert a.abs().max() == 0 and b.abs().max() == 0
            continue
        if name == "opac":  # nor an opacity (the median's gradient is its plane's)
            assert a.abs().max() == 0 and b.abs().max() == 0
            continue
        assert a.abs().max() > 0, name
        rel = ((a - b).abs().max() / a.abs().max()).item()
        assert rel < 1e-5, (name, rel)


def test_median_only_on_the_reference_backend_drops_the_rest(scene, camera):
    W, H = 40, 34
    means, quats, scales, opac, colors = scene(150, seed=4)
    vm, K = camera(2, W, H)
    args = [means, quats, scales, opac, colors, vm, K, W, H]
    ref, g_ref = _grads("reference", args, 3, median_only=True)
    cpu, g_cpu = _grads("cpu", args, 3, median_only=True)
    assert ref.color is None and ref.normal is None
    assert (ref.median_depth > 0).any()
    assert (ref.median_depth - cpu.median_depth).abs().max() < 1e-5
    for name, a, b in zip(NAMES, g_ref, g_cpu):
        scale = a.abs().max()
        if scale == 0:
            assert b.abs().max() == 0, name
            continue
        assert ((a - b).abs().max() / scale) < 1e-4, name
