"""bench/ablation.py trains at the image size its table names (not the CPU scale's max_width)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from triags.app.pipeline import prepare_scene
from triags.data.synthetic import make_scene
from triags.train.config import build_config

BENCH = Path(__file__).resolve().parents[2] / "bench" / "ablation.py"


@pytest.fixture(scope="module")
def ablation():
    spec = importlib.util.spec_from_file_location("triags_bench_ablation", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def wide_scene(tmp_path_factory):
    # wider than CPU_SCALE's max_width (256): the case that used to be halved silently
    return make_scene(
        tmp_path_factory.mktemp("wide") / "dtu0",
        layout="dtu",
        seed=0,
        width=320,
        height=240,
        n_views=3,
        n_test=1,
        n_gt_points=2000,
        n_sparse_points=200,
    )


def _trained_width(scene_path, overrides) -> int:
    cfg = build_config("3dgs", scene_format="dtu", device="cpu", overrides=overrides)
    return prepare_scene(scene_path, cfg).train_cameras[0].width


def test_ablation_trains_at_the_requested_width(ablation, wide_scene):
    args = ablation.parse_args(["--width", "320", "--height", "240"])
    extra = ablation.common_overrides(args)
    assert _trained_width(wide_scene, extra) == 320
    # without it the CPU scale halves the scene: what the override is there to prevent
    assert _trained_width(wide_scene, {"mesh": {"num_cluster": 50}}) == 160


def test_ablation_overrides_merge_and_reject_bad_json(ablation):
    args = ablation.parse_args(
        ["--width", "200", "--overrides", '{"filter_3d": true, "mesh": {"resolution": 128}}']
    )
    extra = ablation.common_overrides(args)
    assert extra["max_width"] == 200 and extra["filter_3d"] is True
    assert extra["mesh"] == {"num_cluster": 50, "resolution": 128}
    with pytest.raises(SystemExit, match="not JSON"):
        ablation.common_overrides(ablation.parse_args(["--overrides", "{filter_3d: 1}"]))
