import json
import os

import numpy as np
import open3d as o3d
import pytest

from tests.helpers.eval_scenes import (
    TNT_TAU,
    TNT_TRANS,
    apply,
    frame_trajectory,
    make_tnt,
    similarity,
    write_log,
    write_recon,
)
from triags.errors import DatasetError
from triags.eval import fixtures, tnt


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_tnt(str(tmp_path_factory.mktemp("tnt")))


def test_log_round_trip_and_crop_json(toy, tmp_path):
    gt_dir, c2ws, _ = toy
    back = tnt.read_trajectory(os.path.join(gt_dir, "Toy_COLMAP_SfM.log"))
    assert len(back) == 16
    np.testing.assert_allclose(back[3], c2ws[3], atol=1e-9)
    meta = json.load(open(os.path.join(gt_dir, "Toy.json")))
    assert meta["class_name"] == "SelectionPolygonVolume" and meta["orthogonal_axis"] == "Z"
    vol = tnt.read_crop_volume(os.path.join(gt_dir, "Toy.json"))
    c = apply(TNT_TRANS, np.zeros((1, 3)))[0]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.stack([c, c + 5.0])))
    assert len(vol.crop_point_cloud(pcd).points) == 1


def test_gt_against_itself_scores_one(toy, tmp_path):
    gt_dir, c2ws, (V, F) = toy
    rec = write_recon(str(tmp_path / "rec.ply"), V, F)  # COLMAP frame, other samples
    r = tnt.evaluate_scene(rec, "Toy", gt_dir, str(tmp_path / "out"), tau=TNT_TAU)
    assert r["precision"] > 0.999 and r["recall"] > 0.999 and r["fscore"] > 0.999
    np.testing.assert_allclose(np.array(r["transform_final"]), TNT_TRANS, atol=2e-3)
    for f in ("result.json", "Toy.histogram.csv", "Toy.precision.ply", "Toy.recall.ply"):
        assert (tmp_path / "out" / f).is_file()
    assert r["plot"].endswith(".png") and os.path.isfile(r["plot"])


def test_misaligned_reconstruction_is_realigned(toy, tmp_path):
    gt_dir, c2ws, (V, F) = toy
    # the reconstruction and its trajectory live in a frame 0.7x scaled, rotated ~30 deg, shifted
    S = similarity([0.4, -0.3, 0.2], 0.7, [-0.5, 0.3, 0.8])
    rec = write_recon(str(tmp_path / "rec.ply"), V, F, S)
    # ... and the trajectory is off by a further 1.5 deg: only the ICP passes can fix that
    E = similarity([0.0, 0.0, np.deg2rad(1.5)], 1.0, [0.0, 0.0, 0.0])
    log = write_log(str(tmp_path / "est.log"), frame_trajectory(E @ S, c2ws))
    r = tnt.evaluate_scene(rec, "Toy", gt_dir, str(tmp_path / "out"), traj_path=log, tau=TNT_TAU)
    assert r["fscore"] > 0.99
    # ICP shrinks the residual rotation (1.5 deg -> ~1.2 deg; 30-iteration passes) to well below
    # tau over the object; the remaining offset is what the official protocol tolerates
    resid = np.linalg.inv(TNT_TRANS) @ np.array(r["transform_final"]) @ S
    coarse_resid = np.linalg.inv(TNT_TRANS) @ np.array(r["transform_coarse"]) @ S
    assert abs(resid[0, 1]) < abs(coarse_resid[0, 1])
    # the coarse (trajectory-only) alignment alone is measurably worse
    recon = tnt.mesh_to_points(rec)
    gt = o3d.io.read_point_cloud(os.path.join(gt_dir, "Toy.ply"))
    vol = tnt.read_crop_volume(os.path.join(gt_dir, "Toy.json"))
    coarse = tnt.evaluate_histogram(recon, gt, np.array(r["transform_coarse"]), vol, TNT_TAU)
    assert coarse["fscore"] < 0.9


@pytest.mark.parametrize("offset_tau,expect", [(0.5, 1.0), (2.0, 0.0)])
def test_metric_of_an_offset_surface(toy, offset_tau, expect):
    gt_dir, _, _ = toy
    # EvaluateHisto alone (the alignment fixed): a sphere against one offset along its normals
    V, F = fixtures.sphere_mesh(0.4, resolution=80)
    Vd, _ = fixtures.sphere_mesh(0.4 + offset_tau * TNT_TAU, resolution=80)
    from triags.eval.geometry import sample_mesh

    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample_mesh(Vd, F, 60000, 1)))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample_mesh(V, F, 60000, 2)))
    vol = tnt.read_crop_volume(os.path.join(gt_dir, "Toy.json"))
    T = np.eye(4)
    T[:3, 3] = apply(TNT_TRANS, np.zeros((1, 3)))[0]  # into the crop volume
    b.transform(T)
    r = tnt.evaluate_histogram(a, b, T, vol, TNT_TAU)
    assert r["precision"] == pytest.approx(expect, abs=0.01)
    assert r["recall"] == pytest.approx(expect, abs=0.01)
    # the cumulative curves reach 1 at ~offset_tau * tau
    i = np.searchsorted(r["edges"], (offset_tau + 0.3) * TNT_TAU)
    assert r["cum_precision"][i] > 0.99 and r["cum_recall"][i] > 0.99


def test_mesh_points_modes(tmp_path):
    V, F = fixtures.sphere_mesh(1.0, resolution=10)
    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.concatenate([V, [[9, 9, 9]]])), o3d.utility.Vector3iVector(F)
    )
    p = str(tmp_path / "m.ply")
    o3d.io.write_triangle_mesh(p, m)
    assert len(tnt.mesh_to_points(p).points) == len(V)  # the unreferenced vertex is dropped
    assert len(tnt.mesh_to_points(p, "vertices+centroids").points) == len(V) + len(F)


def test_bad_inputs(toy, tmp_path):
    gt_dir, _, (V, F) = toy
    bad = tmp_path / "bad.log"
    bad.write_text("0 0 0\n1 0 0 0\n0 1 0\n")
    with pytest.raises(DatasetError, match="bad.log"):
        tnt.read_trajectory(str(bad))
    rec = write_recon(str(tmp_path / "rec.ply"), V, F)
    with pytest.raises(DatasetError, match="no official tau"):
        tnt.evaluate_scene(rec, "Toy", gt_dir, str(tmp_path / "o"))
    short = write_log(str(tmp_path / "short.log"), [np.eye(4)] * 5)
    with pytest.raises(DatasetError, match="index to index"):
        tnt.evaluate_scene(rec, "Toy", gt_dir, str(tmp_path / "o"), traj_path=short, tau=0.02)
