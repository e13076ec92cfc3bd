import json
from types import SimpleNamespace

import pytest
import torch

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import camera_normal, plane_depth, plane_texture
from triags.losses.multiview import MultiViewConfig
from triags.losses.terms import MultiViewTerms
from triags.losses.triangulation import TGGCConfig

NW = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
NW = NW / NW.norm()


def render(cam, scale=1.0):
    """The analytic plane (depth scaled by ``scale``), as a render with gradient."""
    d = (plane_depth(cam, NW, 0.05) * scale).float()[..., None].requires_grad_(True)
    return SimpleNamespace(median_depth=d, depth=d, normal=camera_normal(cam, NW).float())


def image(cam):
    return plane_texture(cam, NW, 0.05).float()[..., None].expand(-1, -1, 3)


def step(terms, state, s, cams, i, r, gen):
    """One trainer step of the terms: ``(loss, log, neighbour rendered or None)``."""
    terms.observe(state, s, i, r)
    j = terms.pick_neighbor(state, s, i, gen)
    if j is None:
        return None, {}, None
    loss, log = terms(state, s, cams, i, r, j, render(cams[j]), image(cams[i]), image(cams[j]), gen)
    return loss, log, j


def test_terms_run_pgsr_and_tggc_against_one_rendered_neighbour(tmp_path):
    cams = ring_cameras(n=6, spread_deg=25.0, width=48, height=36, f=48.0)
    gen = torch.Generator().manual_seed(0)
    terms = MultiViewTerms(
        MultiViewConfig(enabled=True),
        TGGCConfig(enabled=True, k=4, n_pixels=512, dump_dir=str(tmp_path / "res"), dump_every=1),
        extent=3.0,
        iterations=20,
        start_step=10,
    )
    state = terms.initialize_state(cams, out_dir=tmp_path)
    assert (tmp_path / "multi_view.json").is_file()
    assert all(len(nb) > 0 for nb in state.neighbors)
    # warm-up: no loss and no neighbour, but every rendered view lands in the depth cache
    for s, c in enumerate(cams, start=1):
        loss, log, j = step(terms, state, s, cams, s - 1, render(c), gen)
        assert loss is None and log == {} and j is None
    assert len(state.cache) == len(cams)
    # after the warm-up, with a 2% depth error on the reference view
    ref = render(cams[2], scale=1.02)
    loss, log, j = step(terms, state, 11, cams, 2, ref, gen)
    assert j in state.neighbors[2]
    assert {"mv_geo", "mv_ncc", "tggc", "tggc_views", "tggc_sigma"} <= set(log)
    assert log["tggc_valid"] > 100 and log["tggc_views"] > 1.5
    loss.backward()
    assert ref.median_depth.grad.abs().sum() > 0
    meta = [json.loads(x) for x in (tmp_path / "res" / "index.jsonl").read_text().splitlines()]
    assert meta[-1]["median_residual"] > 0.01  # ~2% of a ~3-unit depth
    assert len(list((tmp_path / "res").glob("*.png"))) == 1


def test_disabled_terms_do_nothing():
    cams = ring_cameras(n=3, width=16, height=12, f=16.0)
    terms = MultiViewTerms(MultiViewConfig(), TGGCConfig(), extent=3.0, iterations=10, start_step=0)
    state = terms.initialize_state(cams)
    gen = torch.Generator().manual_seed(0)
    assert not terms.enabled and state.neighbors == [[], [], []]
    assert step(terms, state, 5, cams, 0, render(cams[0]), gen) == (None, {}, None)
    assert len(state.cache) == 0


def test_tggc_waits_for_its_own_start_fraction():
    """``tggc.start_frac`` delays TGGC alone: PGSR's terms run after ``start_step``, TGGC only
    after ``start_frac * iterations`` (its sigma schedule starts there too)."""
    cams = ring_cameras(n=6, spread_deg=25.0, width=48, height=36, f=48.0)
    gen = torch.Generator().manual_seed(0)
    terms = MultiViewTerms(
        MultiViewConfig(enabled=True),
        TGGCConfig(enabled=True, k=4, n_pixels=256, start_frac=0.8),
        extent=3.0,
        iterations=20,
        start_step=10,
    )
    state = terms.initialize_state(cams)
    for s, c in enumerate(cams, start=1):
        step(terms, state, s, cams, s - 1, render(c), gen)
    assert terms.mv_active(11) and not terms.tggc_active(16) and terms.tggc_active(17)
    _, log, j = step(terms, state, 12, cams, 2, render(cams[2], scale=1.02), gen)
    assert j is not None and "mv_geo" in log and "tggc" not in log
    _, log, _ = step(terms, state, 17, cams, 2, render(cams[2], scale=1.02), gen)
    assert "mv_geo" in log and "tggc" in log
    # its sigma decays from the TGGC start (step 16): a quarter of the way at step 17
    assert log["tggc_sigma"] == pytest.approx(3.0 * 0.03 * 0.1**0.25, rel=1e-9)
    # TGGC alone with a late start: no neighbour is rendered before it
    late = MultiViewTerms(
        MultiViewConfig(),
        TGGCConfig(enabled=True, k=4, start_frac=0.8),
        extent=3.0,
        iterations=20,
        start_step=10,
    )
    st = late.initialize_state(cams)
    assert late.pick_neighbor(st, 12, 2, gen) is None
    assert late.pick_neighbor(st, 17, 2, gen) is not None


def test_config_dicts_reject_unknown_keys():
    from triags.errors import ConfigError

    assert MultiViewConfig.from_dict(
        {"enabled": True, "num_neighbors": 12, "ncc_scale": 0.5}
    ).enabled
    assert TGGCConfig.from_dict({"enabled": True, "k": 4}).k == 4
    with pytest.raises(ConfigError, match="multi_view"):
        MultiViewConfig.from_dict({"enabeld": True})
    with pytest.raises(ConfigError, match="tggc"):
        TGGCConfig.from_dict({"kk": 4})
    with pytest.raises(ConfigError):
        TGGCConfig.from_dict({"robust": "huber"})


def _region_run(region, clear):
    """One step of the terms on the plane with ``multi_view.region``; ``clear`` empties the
    neighbour's depth outside the tiles the region reaches (what the sparse render gives)."""
    cams = ring_cameras(n=6, spread_deg=25.0, width=64, height=48, f=56.0)
    terms = MultiViewTerms(
        MultiViewConfig(enabled=True, region=region, region_block=1),
        TGGCConfig(enabled=True, k=3, n_pixels=256),
        extent=3.0,
        iterations=20,
        start_step=0,
        cpu=False,
    )
    state = terms.initialize_state(cams)
    gen = torch.Generator().manual_seed(0)
    for s, c in enumerate(cams, start=1):  # fill the depth cache
        terms.observe(state, s, s - 1, render(c))
    ref = render(cams[2], scale=1.02)
    terms.observe(state, 7, 2, ref)
    j = terms.pick_neighbor(state, 7, 2, gen)
    pix = terms.region_pixels(state, ref, gen)
    nb = render(cams[j])
    tiles = terms.neighbor_pixels(cams[2], ref, cams[j], pix)
    if clear:
        keep = tiles[..., None]
        d = (nb.median_depth.detach() * keep).requires_grad_(True)
        nb = SimpleNamespace(median_depth=d, depth=d, normal=nb.normal)
    loss, log = terms(
        state, 7, cams, 2, ref, j, nb, image(cams[2]), image(cams[j]), gen, pixels=pix
    )
    loss.backward()
    return pix, tiles, loss.detach(), log, ref.median_depth.grad, nb.median_depth.grad


def test_region_terms_read_only_the_pixels_the_neighbour_renders():
    pix, tiles, l_full, log_full, g_full, gn_full = _region_run(0.25, clear=False)
    _, tiles2, l_sparse, log_sparse, g_sparse, gn_sparse = _region_run(0.25, clear=True)
    assert torch.equal(tiles, tiles2)
    # a quarter of the 4 x 3 tiles, every pixel with depth, and a neighbour footprint that
    # leaves tiles out
    assert len(pix) == 3 * 16 * 16
    assert 0 < int(tiles.sum()) < tiles.numel()
    assert log_full["mv_valid"] > 300 and log_full["tggc_valid"] > 100
    assert log_full["mv_valid"] == log_sparse["mv_valid"]
    assert log_full["tggc_valid"] == log_sparse["tggc_valid"]
    assert torch.equal(l_full, l_sparse)
    assert torch.equal(g_full, g_sparse)
    keep = tiles[..., None]
    assert gn_full.abs().sum() > 0
    assert torch.count_nonzero(gn_full * ~keep) == 0  # no gradient outside the rendered pixels
    assert torch.allclose(gn_full * keep, gn_sparse)


def test_region_one_keeps_every_pixel():
    cams = ring_cameras(n=3, width=32, height=24, f=32.0)
    terms = MultiViewTerms(
        MultiViewConfig(enabled=True),
        TGGCConfig(),
        extent=3.0,
        iterations=10,
        start_step=0,
        cpu=False,
    )
    state = terms.initialize_state(cams)
    gen = torch.Generator().manual_seed(0)
    assert terms.region == 1.0
    assert terms.region_pixels(state, render(cams[0]), gen) is None
    assert terms.neighbor_pixels(cams[0], render(cams[0]), cams[1], None) is None
    cpu_terms = MultiViewTerms(
        MultiViewConfig(enabled=True),
        TGGCConfig(),
        extent=3.0,
        iterations=10,
        start_step=0,
        cpu=True,
    )
    assert cpu_terms.region == MultiViewConfig().cpu_region < 1.0


def test_spread_gate_keeps_two_layer_pixels_out_of_the_consensus():
    """``tggc.spread_max_rel``: where a view's median and expected depths disagree (a layer in
    front of the surface), that pixel neither enters the depth cache nor draws the pull as a
    reference, and a median-only neighbour render is masked by its view's cached map. With
    ``spread_behind_only`` a median in front of the expected depth is trusted."""
    cams = ring_cameras(n=6, spread_deg=25.0, width=48, height=36, f=48.0)
    behind = (slice(10, 26), slice(14, 34))  # the median 2% behind the expected depth
    ahead = (slice(28, 34), slice(4, 44))  # the median 2% in front of it

    def layered(cam, scale=1.0, median_only=False):
        r = render(cam, scale)
        if median_only:
            return SimpleNamespace(median_depth=r.median_depth, depth=None, normal=None)
        exp = r.median_depth.detach().clone()
        exp[behind] *= 0.98  # the expected depth of a semi-transparent layer in front
        exp[ahead] *= 1.02
        return SimpleNamespace(median_depth=r.median_depth, depth=exp, normal=r.normal)

    def clean(t, fill=1.0):
        """``t`` with the two-layer blocks set to ``fill``."""
        t = t.clone()
        t[behind] = t[ahead] = fill
        return t

    grads = {}
    for tau, side in ((0.0, False), (0.005, False), (0.005, True)):
        gen = torch.Generator().manual_seed(0)
        terms = MultiViewTerms(
            MultiViewConfig(enabled=False),
            TGGCConfig(
                enabled=True, k=4, n_pixels=4096, spread_max_rel=tau, spread_behind_only=side
            ),
            extent=3.0,
            iterations=20,
            start_step=10,
        )
        state = terms.initialize_state(cams)
        for s, c in enumerate(cams, start=1):
            terms.observe(state, s, s - 1, layered(c))
        cached = state.cache.get(0)
        assert (clean(cached) > 0).all()
        assert (cached[behind] == 0).all() == (tau > 0)
        assert (cached[ahead] == 0).all() == (tau > 0 and not side)
        assert (cached[ahead] > 0).all() == (tau == 0 or side)
        ref = layered(cams[2], scale=1.02)
        terms.observe(state, 11, 2, ref)
        j = terms.pick_neighbor(state, 11, 2, gen)
        nb = layered(cams[j], median_only=True)
        loss, log = terms(state, 11, cams, 2, ref, j, nb, image(cams[2]), image(cams[j]), gen)
        loss.backward()
        g = ref.median_depth.grad[..., 0].abs()
        grads[tau, side] = (
            g[behind].sum().item(),
            g[ahead].sum().item(),
            clean(g, 0.0).sum().item(),
        )
        # the median-only neighbour's map is masked where its cached map says so
        masked = terms.reliable_depth(nb, state.cache.get(j))
        assert (masked[behind] == 0).all() == (tau > 0)
        assert (clean(masked) > 0).all()
    (b0, a0, c0), (b1, a1, c1), (b2, a2, c2) = grads.values()
    assert b0 > 0 and a0 > 0 and b1 == 0.0 and a1 == 0.0  # gated pixels draw no pull
    assert b2 == 0.0 and a2 > 0.5 * a0  # one-sided: the median in front still does
    assert min(c1, c2) > 0.5 * c0  # the single-layer pixels keep theirs


def test_spread_gate_filters_the_region_pixels_too():
    """The CPU path passes the region's pixels: the distrusted ones are not drawn from them, so
    the budget of ``n_pixels`` goes to pixels that count (1000 of the 1408 trusted ones)."""
    cams = ring_cameras(n=6, spread_deg=25.0, width=48, height=36, f=48.0)
    block = (slice(10, 26), slice(14, 34))

    def layered(cam, scale=1.0):
        r = render(cam, scale)
        exp = r.median_depth.detach().clone()
        exp[block] *= 0.98
        return SimpleNamespace(median_depth=r.median_depth, depth=exp, normal=r.normal)

    terms = MultiViewTerms(
        MultiViewConfig(enabled=False),
        TGGCConfig(enabled=True, k=4, n_pixels=1000, spread_max_rel=0.005),
        extent=3.0,
        iterations=20,
        start_step=10,
    )
    state = terms.initialize_state(cams)
    for s, c in enumerate(cams, start=1):
        terms.observe(state, s, s - 1, layered(c))
    gen = torch.Generator().manual_seed(0)
    ref = layered(cams[2], scale=1.02)
    terms.observe(state, 11, 2, ref)
    j = terms.pick_neighbor(state, 11, 2, gen)
    rows, cols = torch.meshgrid(torch.arange(36), torch.arange(48), indexing="ij")
    pix = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)
    loss, log = terms(
        state,
        11,
        cams,
        2,
        ref,
        j,
        layered(cams[j]),
        image(cams[2]),
        image(cams[j]),
        gen,
        pixels=pix,
    )
    loss.backward()
    g = ref.median_depth.grad[..., 0].abs()
    assert g[block].sum() == 0.0 and g.sum() > 0
    assert log["tggc_valid"] > 900


@pytest.mark.parametrize("bad", ["abc", -0.01, float("nan"), True])
def test_a_bad_spread_gate_is_a_config_error(bad):
    from triags.errors import ConfigError

    with pytest.raises(ConfigError, match="spread_max_rel"):
        TGGCConfig.from_dict({"enabled": True, "spread_max_rel": bad})


@pytest.mark.parametrize("b", [16, 32])
def test_region_selection_cpp_matches_the_pytorch_definition(b):
    """The C++ block scan and pixel list give what the PyTorch definition gives (the same ids,
    the same pixels in the same order) on an image whose sides are not multiples of the block,
    with empty blocks, zero, negative and NaN depths."""
    from triags import native
    from triags.losses.terms import _block_pixels, _depth_blocks

    if not native.available():
        pytest.skip("the C++ extension is not built here")
    g = torch.Generator().manual_seed(3)
    H, W = 75, 101
    D = torch.rand(H, W, generator=g) + 0.5
    D[torch.rand(H, W, generator=g) < 0.3] = 0.0
    D[:, :40] = 0.0  # whole blocks without depth
    D[60:, 90:] = -1.0
    D[5, 70] = float("nan")
    ids = _depth_blocks(D, b, fused=True)
    assert torch.equal(ids, _depth_blocks(D, b, fused=False))
    by, bx = -(-H // b), -(-W // b)
    assert 0 < len(ids) < by * bx
    chosen = torch.zeros(by * bx, dtype=torch.bool)
    chosen[ids[torch.randperm(len(ids), generator=g)[: len(ids) // 2 + 1]]] = True
    chosen = chosen.reshape(by, bx)
    pix = _block_pixels(D, b, chosen, fused=True)
    ref = _block_pixels(D, b, chosen, fused=False)
    assert pix.dtype == torch.long and len(pix) > 100
    assert torch.equal(pix, ref)
    assert bool((D[pix[:, 1], pix[:, 0]] > 0).all())


def test_grey_images_are_kept_per_view_within_the_budget():
    from triags.losses.multiview import to_gray
    from triags.losses.terms import MultiViewState

    st = MultiViewState([[1], [0]])
    img = torch.rand(12, 16, 3)
    g = st.gray_image(0, img, n_views=2)
    assert torch.equal(g, to_gray(img)) and st.gray_image(0, img, 2) is g
    bigger = torch.rand(24, 32, 3)  # a view at another size is converted again
    assert torch.equal(st.gray_image(0, bigger, 2), to_gray(bigger))
    st2 = MultiViewState([[1], [0]])
    st2.GRAY_CACHE_BYTES = 12 * 16 * 4  # one view's worth: two views do not fit
    st2.gray_image(1, img, n_views=2)
    assert st2.gray == {}
