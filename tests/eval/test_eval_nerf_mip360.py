import numpy as np
import pytest

from tests.helpers.cameras import ring_cameras
from tests.helpers.eval_scenes import ALL_ROUND, write_mesh
from triags.errors import DatasetError
from triags.eval import fixtures, mip360, nerf


@pytest.fixture(scope="module")
def cams():
    return ring_cameras(n=6, radius=4.0, elev=1.5, width=128, height=128, f=160.0, **ALL_ROUND)


def test_ray_hits_lie_on_the_visible_surface(cams):
    V, F = fixtures.sphere_mesh(1.0, resolution=80)
    hits = nerf.ray_hits(V, F, cams[:1])
    r = np.linalg.norm(hits, axis=1)
    assert np.abs(r - 1.0).max() < 2e-3  # on the (faceted) sphere
    c = cams[0].center.numpy()
    # all hits face the camera: the near hemisphere only
    assert (hits @ c > 0).all()


@pytest.mark.parametrize(
    "combine,squared,expect",
    [("sum", False, 0.1), ("mean", False, 0.05), ("sum", True, 2 * 0.05**2)],
)
def test_offset_sphere_chamfer_conventions(tmp_path, cams, combine, squared, expect):
    gt = write_mesh(str(tmp_path / "gt.ply"), *fixtures.sphere_mesh(1.0, resolution=80))
    pr = write_mesh(str(tmp_path / "pr.ply"), *fixtures.sphere_mesh(1.05, resolution=80))
    r = nerf.evaluate_mesh(
        pr, gt, cams, n_points=20_000, combine=combine, squared=squared, out_dir=str(tmp_path)
    )
    assert r["chamfer"] == pytest.approx(expect, rel=0.08)
    assert r["chamfer_x1e2"] == pytest.approx(100 * r["chamfer"])
    assert r["n_gt_points"] == 20_000 and r["n_gt_hits"] > 20_000
    assert ("squared" in r["convention"]["distance"]) == squared
    assert (tmp_path / "nerf_cd.json").is_file()


def test_self_chamfer_is_the_sampling_floor(tmp_path, cams):
    gt = write_mesh(str(tmp_path / "gt.ply"), *fixtures.sphere_mesh(1.0, resolution=80))
    r = nerf.evaluate_mesh(gt, gt, cams, n_points=20_000)
    # the same rays hit the same points; only the two random 20k draws differ
    assert r["chamfer"] < 0.02


def test_uniform_sampling_variant(tmp_path, cams):
    gt = write_mesh(str(tmp_path / "gt.ply"), *fixtures.sphere_mesh(1.0, resolution=80))
    pr = write_mesh(str(tmp_path / "pr.ply"), *fixtures.sphere_mesh(1.05, resolution=80))
    r = nerf.evaluate_mesh(pr, gt, cams, n_points=20_000, sampling="uniform", combine="mean")
    assert r["chamfer"] == pytest.approx(0.05, rel=0.08)
    assert r["convention"]["protocol"].startswith("uniform")


def test_scale_undo(tmp_path, cams):
    gt = write_mesh(str(tmp_path / "gt.ply"), *fixtures.sphere_mesh(1.0, resolution=80))
    pr = write_mesh(str(tmp_path / "pr.ply"), *fixtures.sphere_mesh(0.8, resolution=80))
    r = nerf.evaluate_mesh(pr, gt, cams, n_points=20_000, scale=0.8)
    assert r["chamfer"] < 0.02


def test_no_hits_is_an_error(tmp_path, cams):
    gt = write_mesh(
        str(tmp_path / "gt.ply"), *fixtures.sphere_mesh(0.1, center=(50, 0, 0), resolution=10)
    )
    with pytest.raises(DatasetError, match="no test-camera ray"):
        nerf.evaluate_mesh(gt, gt, cams, n_points=100)


def test_mip360_split_and_folders():
    names = [f"img_{i:03d}.jpg" for i in range(20)][::-1]
    train, test = mip360.llff_split(names)
    assert test == ["img_000.jpg", "img_008.jpg", "img_016.jpg"]
    assert len(train) == 17 and not set(train) & set(test)
    assert mip360.image_folder("garden") == "images_4"
    assert mip360.image_folder("kitchen") == "images_2"
    with pytest.raises(DatasetError, match="not a Mip-NeRF 360 scene"):
        mip360.image_folder("lego")
    g = mip360.group_means(
        {
            "garden": {"psnr": 25.0, "ssim": 0.8, "lpips": None},
            "stump": {"psnr": 27.0, "ssim": 0.7, "lpips": None},
            "room": {"psnr": 30.0, "ssim": 0.9, "lpips": 0.2},
        }
    )
    assert g["outdoor"]["psnr"] == 26.0 and g["outdoor"]["lpips"] is None
    assert g["indoor"]["lpips"] == 0.2 and g["indoor"]["n_scenes"] == 1
