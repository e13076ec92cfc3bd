import numpy as np
import pytest

from tests.helpers.eval_scenes import write_mesh
from triags.errors import DatasetError
from triags.eval import fixtures, geometry


def test_sphere_against_larger_sphere_gives_radius_gap(tmp_path):
    V, F = fixtures.sphere_mesh(1.0, resolution=120)
    V2, F2 = fixtures.sphere_mesh(1.05, resolution=120)
    pred = write_mesh(str(tmp_path / "pred.ply"), V2, F2)
    gt = write_mesh(str(tmp_path / "gt.ply"), V, F)
    r = geometry.score_geometry(pred, gt, threshold=0.1, n_samples=40_000)
    # surface distances: only the faceting of the two UV spheres (~3e-4 of radius) is left
    assert r["accuracy"] == pytest.approx(0.05, abs=0.001)
    assert r["completeness"] == pytest.approx(0.05, abs=0.001)
    assert r["chamfer"] == pytest.approx(0.05, abs=0.001)
    assert r["f1"] == 1.0
    assert r["distance"] == {
        "accuracy": "to the GT surface",
        "completeness": "to the predicted surface",
    }
    # point-to-point: the sampling floor (~3e-3 here) adds to the gap
    p = geometry.score_geometry(pred, gt, threshold=0.1, n_samples=40_000, distance="points")
    assert p["chamfer"] == pytest.approx(0.05, abs=0.004) and p["chamfer"] > r["chamfer"] + 5e-4
    r = geometry.score_geometry(pred, gt, threshold=0.03, n_samples=40_000)
    assert r["precision"] < 0.01 and r["recall"] < 0.01 and r["f1"] < 0.01


def test_self_score_is_the_sampling_floor():
    V, F = fixtures.sphere_mesh(1.0, resolution=60)
    a = geometry.sample_mesh(V, F, 50_000, seed=0)
    b = geometry.sample_mesh(V, F, 50_000, seed=1)
    r = geometry.distance_metrics(a, b, threshold=0.02)
    # mean NN spacing of 50k uniform points on a unit sphere: ~0.5 * sqrt(4 pi / 5e4) = 0.008
    assert 0.002 < r["chamfer"] < 0.012
    assert r["f1"] > 0.95


def test_surface_distance_self_score_is_zero_and_points_score_uses_the_gt_surface(tmp_path):
    V, F = fixtures.sphere_mesh(1.0, resolution=60)
    mesh = write_mesh(str(tmp_path / "m.ply"), V, F)
    r = geometry.score_geometry(mesh, mesh, threshold=0.02, n_samples=50_000)
    assert r["chamfer"] < 1e-6 and r["f1"] == 1.0  # no sampling floor
    # GT given as points on the surface, plus the surface itself: accuracy is exact, and
    # completeness (measured from the GT points) too
    pts = geometry.sample_mesh(V, F, 5_000, seed=3)
    pts_path = str(tmp_path / "pts.ply")
    import open3d as o3d

    o3d.io.write_point_cloud(pts_path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    V2, F2 = fixtures.sphere_mesh(1.02, resolution=60)
    pred = write_mesh(str(tmp_path / "p.ply"), V2, F2)
    r = geometry.score_geometry(
        pred, pts_path, threshold=0.1, n_samples=50_000, gt_surface_path=mesh
    )
    assert r["accuracy"] == pytest.approx(0.02, abs=5e-4)
    assert r["completeness"] == pytest.approx(0.02, abs=5e-4)
    with pytest.raises(DatasetError, match="pts.ply: the ground-truth surface has no triangles"):
        geometry.score_geometry(pred, pts_path, threshold=0.1, gt_surface_path=pts_path)


def test_precision_recall_and_crop():
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    pred = np.array([[0.0, 0.05, 0], [1, 0.05, 0], [10, 0, 0]])
    r = geometry.distance_metrics(pred, gt, threshold=0.1)
    assert r["precision"] == pytest.approx(2 / 3)
    assert r["recall"] == pytest.approx(2 / 4)
    assert r["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    assert r["accuracy"] == pytest.approx((0.05 + 0.05 + 7) / 3)
    cropped = geometry.crop_to_box(pred, [-1, -1, -1], [5, 1, 1])
    assert len(cropped) == 2


def test_empty_prediction_scores_inf_and_zero():
    r = geometry.distance_metrics(np.zeros((0, 3)), np.ones((5, 3)), threshold=0.1)
    assert r["accuracy"] == float("inf") and r["f1"] == 0.0


def test_missing_and_empty_files_raise_dataset_error(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        geometry.read_geometry(str(tmp_path / "nope.ply"))
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply")
    with pytest.raises(DatasetError, match="bad.ply"):
        geometry.read_geometry(str(bad))
