"""Config composition, schedule rescaling and JSON round trips."""

import json

import pytest

from triags.errors import ConfigError
from triags.train.config import TGGCConfig, TrainConfig, build_config, load_config


def test_schedule_keeps_the_30k_proportions():
    full = build_config("radegs", "none", device="cuda").schedule()
    assert (full.densify_from_iter, full.densify_until_iter, full.opacity_reset_interval) == (
        500,
        15000,
        3000,
    )
    assert (
        full.densification_interval,
        full.sh_increase_interval,
        full.regularization_from_iter,
    ) == (100, 1000, 15000)
    s = build_config("radegs", "none", device="cpu").schedule()  # cpu scale: 3000 steps
    assert s.iterations == 3000
    assert s.densify_until_iter == 1500 and s.densify_from_iter == 50
    assert s.regularization_from_iter == 1500 and s.sh_increase_interval == 100
    assert s.opacity_reset_interval == 300
    # floor in real steps: opacities need ~100 steps to recover from a reset before a prune
    assert s.densification_interval == 100


def test_presets_and_overrides_compose_in_order():
    c = build_config("3dgs", "dtu", device="cuda")
    assert c.lambda_depth_normal == 0.0 and c.use_decoupled_appearance and c.downscale == 2
    assert c.regularization_from_iter == 12000 and c.mesh.num_cluster == 1
    c = build_config("radegs", "dtu", device="cpu")
    assert c.iterations == 3000 and c.downscale is None and c.max_width == 256
    assert c.mesh.voxel_size is None  # the GPU recipe's 0.002 is too fine at CPU resolution
    c = build_config(
        "radegs",
        "auto",
        scene_format="blender",
        device="cpu",
        overrides={"iterations": 77, "mesh": {"resolution": 99}},
    )
    assert c.preset == "blender" and c.eval_split and c.iterations == 77 and c.mesh.resolution == 99
    c = build_config("triags", "dtu", device="cpu", overrides={"tggc": {"k": 4}})
    assert c.tggc == TGGCConfig(enabled=True, k=4) and c.multi_view.enabled
    assert c.multi_view.num_neighbors == 12 and c.multi_view.ncc_scale == 0.5  # the dtu preset
    assert not build_config("radegs", device="cpu").tggc.enabled
    with pytest.raises(ConfigError, match="tggc"):
        build_config("triags", device="cpu", overrides={"tggc": {"kk": 4}})
    with pytest.raises(ConfigError, match="multi_view"):
        build_config("pgsr", device="cpu", overrides={"multi_view": 3})


def test_bad_options_raise_config_errors():
    with pytest.raises(ConfigError, match="unknown method"):
        build_config("nerf")
    with pytest.raises(ConfigError, match="unknown preset"):
        build_config("radegs", "llff")
    with pytest.raises(ConfigError, match="lamda_dssim"):
        build_config(overrides={"lamda_dssim": 0.1})
    with pytest.raises(ConfigError, match="iterations"):
        build_config(overrides={"iterations": 0})
    with pytest.raises(ConfigError, match="init_ray_min_std"):
        build_config(overrides={"init_ray_min_std": -0.01})
    with pytest.raises(ConfigError, match="pose_relocalize_early_ratio"):
        build_config(overrides={"pose_relocalize_early_ratio": -1.0})
    # below 1 the early refit tests every view above that share of the median loss
    assert (
        build_config(overrides={"pose_relocalize_early_ratio": 0.5}).pose_relocalize_early_ratio
        == 0.5
    )


def test_config_json_round_trip(tmp_path):
    c = build_config("radegs", "tnt", device="cpu", overrides={"seed": 5})
    c.save(tmp_path / "config.json")
    back = load_config(tmp_path / "config.json")
    assert back == c
    assert json.loads((tmp_path / "config.json").read_text())["mesh"]["resolution"] == 256
    with pytest.raises(ConfigError, match="no config.json"):
        load_config(tmp_path / "missing.json")
    assert TrainConfig.from_dict(TrainConfig().to_dict()) == TrainConfig()


def test_thread_count_from_the_environment(monkeypatch):
    import torch

    from triags.train.threads import configure_threads

    n = torch.get_num_threads()
    try:
        monkeypatch.setenv("TRIAGS_THREADS", "1")
        assert configure_threads() == 1 == torch.get_num_threads()
        monkeypatch.setenv("TRIAGS_THREADS", "two")
        with pytest.raises(ConfigError, match="TRIAGS_THREADS must be a whole number"):
            configure_threads()
    finally:
        torch.set_num_threads(n)


def test_importing_triags_asks_openmp_threads_to_sleep():
    """Set before torch loads (a fresh interpreter); an explicit setting wins."""
    import os
    import subprocess
    import sys

    code = "import triags, os; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "PASSIVE"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
        capture_output=True,
        text=True,
    )
    assert out.stdout.strip() == "ACTIVE"
