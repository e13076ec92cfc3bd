import json
from types import SimpleNamespace

import torch

from loss_scenes import camera_normal, plane_depth, plane_texture, ring_cameras
from triags.losses.hook import MultiViewTerms

NW = torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
NW = NW / NW.norm()


class FakeTrainer:
    """Renders the analytic plane (depth scaled by ``err`` for the reference) for the hook."""

    def __init__(self, cams):
        self.cams = cams
        self.gen = torch.Generator().manual_seed(0)
        self.renders = 0

    def render(self, cam, scale=1.0):
        self.renders += 1
        d = (plane_depth(cam, NW, 0.05) * scale).float()[..., None].requires_grad_(True)
        return SimpleNamespace(median_depth=d, depth=d, normal=camera_normal(cam, NW).float())

    def gt_image(self, cam):
        return plane_texture(cam, NW, 0.05).float()[..., None].expand(-1, -1, 3)


def test_hook_runs_pgsr_and_tggc_with_one_extra_render(tmp_path):
    cams = ring_cameras(n=6, spread_deg=25.0, width=48, height=36, f=48.0)
    tr = FakeTrainer(cams)
    hook = MultiViewTerms({"enabled": True}, {"enabled": True, "k": 4, "n_pixels": 512,
                                             "dump_dir": str(tmp_path / "res"), "dump_every": 1},
                          cams, extent=3.0, iterations=20, start_step=10, out_dir=tmp_path)
    assert (tmp_path / "multi_view.json").is_file()
    assert all(len(nb) > 0 for nb in hook.neighbors)
    # warm-up: no loss, but every rendered view lands in the depth cache
    for step, c in enumerate(cams, start=1):
        loss, terms = hook(tr, step, c, tr.render(c))
        assert loss is None and terms == {}
    assert len(hook.cache) == len(cams) and tr.renders == len(cams)
    # after the warm-up, with a 2% depth error on the reference view
    ref = tr.render(cams[2], scale=1.02)
    before = tr.renders
    loss, terms = hook(tr, 11, cams[2], ref)
    assert tr.renders == before + 1  # exactly one neighbour rendered
    assert {"mv_geo", "mv_ncc", "tggc", "tggc_views", "tggc_sigma"} <= set(terms)
    assert terms["tggc_valid"] > 100 and terms["tggc_views"] > 1.5
    loss.backward()
    assert ref.median_depth.grad.abs().sum() > 0
    meta = [json.loads(x) for x in (tmp_path / "res" / "index.jsonl").read_text().splitlines()]
    assert meta[-1]["median_residual"] > 0.01  # ~2% of a ~3-unit depth
    assert len(list((tmp_path / "res").glob("*.png"))) == 1


def test_hook_disabled_does_nothing():
    cams = ring_cameras(n=3, width=16, height=12, f=16.0)
    hook = MultiViewTerms({}, {}, cams, extent=3.0, iterations=10, start_step=0)
    tr = FakeTrainer(cams)
    assert hook(tr, 5, cams[0], tr.render(cams[0])) == (None, {})


def test_config_dicts_reject_unknown_keys():
    import pytest

    from triags.errors import ConfigError
    from triags.losses.multiview import MultiViewConfig
    from triags.losses.triangulation import TGGCConfig

    assert MultiViewConfig.from_dict({"enabled": True, "num_neighbors": 12, "ncc_scale": 0.5}).enabled
    assert TGGCConfig.from_dict({"enabled": True, "k": 4}).k == 4
    with pytest.raises(ConfigError, match="multi_view"):
        MultiViewConfig.from_dict({"enabeld": True})
    with pytest.raises(ConfigError, match="tggc"):
        TGGCConfig.from_dict({"kk": 4})
    with pytest.raises(ConfigError):
        TGGCConfig.from_dict({"robust": "huber"})
