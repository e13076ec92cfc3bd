"""The fusion-time layer gate (``mesh.spread_max_rel``): where a view's median and expected
depths part (a ray through two layers) its depth is not fused; single-layer pixels are."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.helpers.sphere import SphereScene, sphere_hits
from triags.errors import ConfigError
from triags.mesh import extract
from triags.train.config import MeshConfig, build_config

R = 0.5


def _fake_render(inputs, cam, bg, **kw):
    """The sphere, except where its surface point has x > 0.15: there each view's median sits on
    a false layer 0.12 in front (a floater population) and the expected depth between the two."""
    t, P, hit = sphere_hits(cam, R)
    layered = hit & (P[..., 0] > 0.15)
    median = np.where(hit, np.where(layered, t - 0.12, t), 0.0)
    expected = np.where(layered, t - 0.06, median)
    f = lambda a: torch.tensor(a, dtype=torch.float32)[..., None]  # noqa: E731
    return SimpleNamespace(
        median_depth=f(median),
        depth=f(expected),
        alpha=f(hit.astype(np.float32)),
        color=torch.full((cam.height, cam.width, 3), 0.5),
    )


class _Model:
    def render_inputs(self, use_filter_3d=True):
        return None


def _mesh(monkeypatch, spread):
    monkeypatch.setattr(extract, "render_camera", _fake_render)
    scene = SphereScene(n=24, W=64, H=48, f=60.0, seed=2)
    cfg = MeshConfig(resolution=96, num_cluster=50, color=False, spread_max_rel=spread)
    mesh, info = extract.extract_mesh(_Model(), scene, cfg)
    return np.asarray(mesh.vertices), info["layered_pixels"]


def test_layered_pixels_are_not_fused(monkeypatch):
    off, n_off = _mesh(monkeypatch, 0.0)
    on, n_on = _mesh(monkeypatch, 0.01)
    assert n_off == 0 and n_on > 1000
    err_off = np.abs(np.linalg.norm(off, axis=1) - R)
    err_on = np.abs(np.linalg.norm(on, axis=1) - R)
    # ungated, the false layer is fused: a large share of the mesh lies well off the sphere
    assert (err_off > 0.04).mean() > 0.3
    # gated, what is left is the single-layer part, on the sphere, and none of the false layer
    assert len(on) > 500
    assert (err_on > 0.04).mean() < 0.01
    assert np.median(err_on) < 0.01
    assert on[:, 0].max() < 0.15 + 0.05
    # the single-layer side is still complete
    assert on[:, 0].min() < -0.9 * R


def test_spread_must_not_be_negative():
    with pytest.raises(ConfigError, match="spread_max_rel"):
        build_config("radegs", "none", overrides={"mesh": {"spread_max_rel": -0.1}})
