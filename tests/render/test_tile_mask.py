"""Sparse rendering (``rasterize(tile_mask=...)``): on the tiles it keeps, the images and every
gradient equal the full render's; elsewhere the empty-tile values; the reference backend's
fallback (render all, clear the rest) agrees with the CPU kernels that skip the tiles."""

import pytest
import torch

from triags.render import rasterize, sample_tiles

OUTS = ("color", "alpha", "depth", "median_depth", "normal")


def _mask(W, H, seed=0):
    gy, gx = (H + 15) // 16, (W + 15) // 16
    m = torch.rand(gy, gx, generator=torch.Generator().manual_seed(seed)) < 0.5
    m[0, 0], m[-1, -1] = True, False  # both kinds present, the ragged corner tile cleared
    return m


def _pixels(m, W, H):
    return m.repeat_interleave(16, 0).repeat_interleave(16, 1)[:H, :W]


def _run(backend, args, keep, tile_mask, seed=3):
    args = [a.clone().requires_grad_() if i < 6 else a for i, a in enumerate(args)]
    r = rasterize(*args, backend=backend, tile_mask=tile_mask)
    g = torch.Generator().manual_seed(seed)
    loss = sum(
        (torch.randn(getattr(r, o).shape, generator=g) * getattr(r, o) * keep[..., None]).sum()
        for o in OUTS
    )
    return r, torch.autograd.grad(loss, args[:6])


@pytest.fixture
def view(scene, camera):
    W, H = 70, 45  # neither side a multiple of 16
    means, quats, scales, opac, colors = scene(400, seed=2)
    vm, K = camera(1, W, H, cx_off=4.0, cy_off=-3.0)
    return [means, quats, scales, opac, colors, vm, K, W, H]


def test_sparse_cpu_render_equals_full_render_on_kept_tiles(view):
    W, H = view[-2], view[-1]
    m = _mask(W, H)
    keep = _pixels(m, W, H)
    full, g_full = _run("cpu", view, keep, None)
    sparse, g_sparse = _run("cpu", view, keep, m)
    assert full.alpha[keep].max() > 0.5 and full.alpha[~keep].max() > 0.5
    for o in OUTS:
        a, b = getattr(full, o), getattr(sparse, o)
        assert torch.equal(a[keep], b[keep]), o
        if o != "color":
            assert torch.count_nonzero(b[~keep]) == 0, o
    assert torch.count_nonzero(sparse.color[~keep]) == 0  # black background
    for name, a, b in zip(
        ("means", "quats", "scales", "opac", "colors", "viewmat"), g_full, g_sparse
    ):
        assert a.abs().max() > 0, name
        rel = ((a - b).abs().max() / a.abs().max()).item()
        assert rel < 1e-6, (name, rel)


def test_reference_fallback_matches_cpu_sparse_render(scene, camera):
    W, H = 40, 34
    means, quats, scales, opac, colors = scene(150, seed=4)
    vm, K = camera(2, W, H)
    bg = torch.tensor([0.3, 0.1, 0.6])
    args = [means, quats, scales, opac, colors, vm, K, W, H]
    m = _mask(W, H, seed=1)
    keep = torch.ones(H, W, dtype=torch.bool)
    outs = {}
    for backend in ("reference", "cpu"):
        a = [t.clone().requires_grad_() if i < 6 else t for i, t in enumerate(args)]
        r = rasterize(*a, background=bg, backend=backend, tile_mask=m)
        g = torch.Generator().manual_seed(5)
        loss = sum(
            (torch.randn(getattr(r, o).shape, generator=g) * getattr(r, o)).sum() for o in OUTS
        )
        outs[backend] = (r, torch.autograd.grad(loss, a[:6]))
    (r0, g0), (r1, g1) = outs["reference"], outs["cpu"]
    assert r0.alpha.max() > 0.5
    out_px = ~_pixels(m, W, H)
    assert torch.allclose(r1.color[out_px], bg.expand(int(out_px.sum()), 3))
    for o in OUTS:
        assert (getattr(r0, o) - getattr(r1, o)).abs().max() < 1e-5, o
    for a, b in zip(g0, g1):
        assert ((a - b).abs().max() / a.abs().max()) < 1e-4
    del keep


def test_sample_tiles_marks_every_bilinear_tap():
    W, H = 40, 20  # 3 x 2 tiles
    uv = torch.tensor(
        [
            [16.2, 5.0],  # taps at columns 15 and 16: tiles (0, 0) and (0, 1)
            [35.0, 17.0],  # tile (1, 2) only
            [-3.0, 5.0],  # outside: nothing
            [float("nan"), 1.0],  # not finite: nothing
        ]
    )
    m = sample_tiles(uv, W, H)
    expect = torch.tensor([[True, True, False], [False, False, True]])
    assert torch.equal(m, expect)
    assert not sample_tiles(torch.zeros(0, 2), W, H).any()


def test_bad_tile_mask_is_a_clear_error(view):
    with pytest.raises(ValueError, match="tile_mask must be a \\(3, 5\\) bool tensor"):
        rasterize(*view, backend="cpu", tile_mask=torch.ones(2, 5, dtype=torch.bool))


def test_pixel_mask_renders_those_pixels_exactly(view, scene, camera):
    from triags.render import sample_pixels

    W, H = view[-2], view[-1]
    g = torch.Generator().manual_seed(7)
    uv = torch.rand(60, 2, generator=g) * torch.tensor([W, H])
    pm = sample_pixels(uv, W, H)
    assert 60 < int(pm.sum()) <= 240
    full, g_full = _run("cpu", view, pm, None)
    gy, gx = -(-H // 16), -(-W // 16)
    every_tile = torch.ones(gy, gx, dtype=torch.bool)  # binned as given: the same images
    for kw in (
        {"pixel_mask": pm},
        {"pixel_mask": pm, "median_only": True},
        {"pixel_mask": pm, "tile_mask": every_tile},
    ):
        a = [t.clone().requires_grad_() if i < 6 else t for i, t in enumerate(view)]
        r = rasterize(*a, backend="cpu", **kw)
        outs = ("median_depth",) if kw.get("median_only") else OUTS
        for o in outs:
            x, y = getattr(full, o), getattr(r, o)
            assert torch.equal(x[pm], y[pm]), o
            if o != "color":
                assert torch.count_nonzero(y[~pm]) == 0, o
        gen = torch.Generator().manual_seed(3)
        loss = sum(
            (torch.randn(getattr(r, o).shape, generator=gen) * getattr(r, o) * pm[..., None]).sum()
            for o in OUTS
            if getattr(r, o) is not None
        )
        if not kw.get("median_only"):
            grads = torch.autograd.grad(loss, a[:6])
            for name, x, y in zip(
                ("means", "quats", "scales", "opac", "colors", "vm"), g_full, grads
            ):
                assert x.abs().max() > 0, name
                assert ((x - y).abs().max() / x.abs().max()) < 1e-6, name
    # the reference backend clears the same pixels after a full render
    ref = rasterize(*view, backend="reference", pixel_mask=pm)
    assert torch.count_nonzero(ref.alpha[~pm]) == 0
    assert (ref.alpha[pm] - full.alpha[pm]).abs().max() < 1e-5


def test_pixel_and_tile_masks_together_render_the_pixels_inside_both(view):
    """A tile mask given with a pixel mask is binned as it is; the pixels of the pixel mask in
    the tiles it leaves out come out empty, the others as with the pixel mask alone."""
    from triags.render import pixel_tiles, sample_pixels

    W, H = view[-2], view[-1]
    g = torch.Generator().manual_seed(11)
    uv = torch.rand(80, 2, generator=g) * torch.tensor([W, H])
    pm = sample_pixels(uv, W, H)
    tiles = pixel_tiles(pm)
    cut = tiles.clone()
    cut[tiles.nonzero()[0, 0], tiles.nonzero()[0, 1]] = False  # one tile with pixels dropped
    keep = cut.repeat_interleave(16, 0).repeat_interleave(16, 1)[:H, :W] & pm
    assert 0 < int(keep.sum()) < int(pm.sum())
    alone = rasterize(*view, backend="cpu", pixel_mask=pm)
    both = rasterize(*view, backend="cpu", pixel_mask=pm, tile_mask=cut)
    for o in OUTS:
        x, y = getattr(alone, o), getattr(both, o)
        assert torch.equal(x[keep], y[keep]), o
        if o != "color":
            assert torch.count_nonzero(y[~keep]) == 0, o


def test_sample_pixels_marks_every_bilinear_tap():
    from triags.render import sample_pixels

    m = sample_pixels(torch.tensor([[3.2, 2.0], [-5.0, 1.0]]), 8, 6)
    want = torch.zeros(6, 8, dtype=torch.bool)
    want[1:3, 2:4] = True  # taps at columns 2, 3 and rows 1, 2
    assert torch.equal(m, want)


def test_without_the_densify_tap_the_gradients_are_the_same(view):
    """``densify_tap=False`` (the neighbour render) leaves the tap out and changes no
    gradient."""
    full = torch.ones(view[-1], view[-2], dtype=torch.bool)
    r, g = _run("cpu", view, full, None)
    assert r.grad_tap is not None
    args = [a.clone().requires_grad_() if i < 6 else a for i, a in enumerate(view)]
    r2 = rasterize(*args, backend="cpu", densify_tap=False)
    assert r2.grad_tap is None
    gen = torch.Generator().manual_seed(3)
    loss = sum(
        (torch.randn(getattr(r2, o).shape, generator=gen) * getattr(r2, o)).sum() for o in OUTS
    )
    for a, b in zip(g, torch.autograd.grad(loss, args[:6])):
        assert torch.equal(a, b)
