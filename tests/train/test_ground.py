"""Background that SfM did not seed: on a scene whose SfM-like points lie on the objects only,
training with ray points (``init_ray_points``, swept placement) puts the ground where it is, and without them it
floats in front of it (the depth rendered at the ground's pixels against the exact depth)."""

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from triags.data import load_scene
from triags.data.synthetic import make_scene
from triags.train.config import build_config
from triags.train.trainer import Trainer


def _ground_error(tr, scene, scene_dir: Path) -> float:
    """Median |relative error| of the rendered median depth over the ground's pixels."""
    errs = []
    with torch.no_grad():
        for cam in scene.train_cameras:
            stem = Path(cam.name).stem
            gt = np.load(scene_dir / "depth" / f"{stem}.npy")
            obj = imageio.imread(scene_dir / "mask" / f"{stem}.png") > 127
            obj = obj[..., 0] if obj.ndim == 3 else obj
            d = tr.render(cam).median_depth[..., 0].numpy()
            ok = ~obj & np.isfinite(gt) & (gt > 0)
            errs.append(np.abs(d[ok] - gt[ok]) / gt[ok])
    return float(np.median(np.concatenate(errs)))


@pytest.mark.slow
def test_object_seeded_ground_trains_to_the_truth_with_ray_points(tmp_path):
    scene_dir = make_scene(
        tmp_path / "scene",
        seed=1,
        width=80,
        height=60,
        n_views=16,
        n_gt_points=2000,
        n_sparse_points=1500,
        sparse_on="object",
    )
    scene = load_scene(scene_dir)
    err = {}
    for ray in (0.0, 0.5):
        cfg = build_config(
            "radegs",
            "none",
            device="cpu",
            overrides={
                "iterations": 1500,
                "init_ray_points": ray,
                "mask_mode": "off",
                "use_decoupled_appearance": False,
                "checkpoint_interval": 10**6,
            },
        )
        tr = Trainer(cfg, scene, progress=False)
        tr.train()
        err[ray] = _ground_error(tr, scene, scene_dir)
    # measured (2026-12-17, uniform placement): 8.8% without ray points, 1.3% with them; the
    # swept placement, the default since, passes the same bounds (2026-12-21, 150 s)
    assert err[0.5] < 0.02, err
    assert err[0.0] > 3.0 * err[0.5], err
