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


def test_scene_specs_expand_over_seeds_and_name_their_options(ablation):
    specs = ablation.expand_specs(["dtu:0:obj+wall", "dtu:5", "blender:0"], [1, 2])
    assert specs == ["dtu:1:obj+wall", "dtu:2:obj+wall", "dtu:1", "dtu:2", "blender:1", "blender:2"]
    assert ablation.expand_specs(["dtu:4"], None) == ["dtu:4"]
    assert ablation.scene_options("blocks+wall+obj+tex0.3") == {
        "objects": "blocks",
        "back_wall": True,
        "sparse_on": "object",
        "ground_texture": 0.3,
    }
    assert ablation.scene_kind("dtu12_obj_wall") == "dtu_obj_wall"
    assert ablation.scene_kind("dtu3") == "dtu"
    with pytest.raises(SystemExit, match="unknown scene option 'teapot'"):
        ablation.scene_options("teapot")
    with pytest.raises(SystemExit, match="tex takes a number"):
        ablation.scene_options("texhigh")


def test_the_summary_gives_a_student_t_interval_over_scenes_and_seeds(ablation):
    # mean 2, sample std 1, n 3: half-width t(0.975, 2) / sqrt(3) = 4.303 / 1.732
    mean, half = ablation.interval([1.0, 2.0, 3.0])
    assert mean == pytest.approx(2.0) and half == pytest.approx(2.4841, abs=1e-4)
    assert ablation.interval([1.0]) is None
    res = {
        ("dtu1_obj", "radegs"): {"chamfer": 0.010, "depth_background_median": 0.01},
        ("dtu2_obj", "radegs"): {"chamfer": 0.020, "depth_background_median": 0.03},
        ("dtu1_obj", "pgsr"): {"chamfer": 0.012},
    }
    text = "\n".join(ablation.summary_lines(res))
    assert "over 2 dtu scenes" in text
    assert "| radegs | 2 | 0.01500 +- 0.06353 |" in text
    assert "| pgsr | 1 | - |" in text  # one run: no interval
    assert "### chamfer per scene kind" in text
