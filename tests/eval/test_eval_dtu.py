import json
import os

import numpy as np
import pytest
import scipy.io
from scipy.spatial import cKDTree

from tests.helpers.eval_scenes import DTU_RADIUS, DTU_SCALE, make_dtu, write_mesh
from triags.errors import DatasetError
from triags.eval import dtu, fixtures


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    return make_dtu(str(tmp_path_factory.mktemp("dtu")))


def test_cameras_npz_round_trip(scan):
    scene, _, cams = scan
    Ks, Vs, S = dtu.load_cameras_npz(os.path.join(scene, "cameras.npz"))
    assert len(Ks) == len(cams)
    for K, V, c in zip(Ks, Vs, cams):
        np.testing.assert_allclose(K, c.K.numpy(), atol=1e-9)
        np.testing.assert_allclose(V, c.viewmat.numpy(), atol=1e-9)
    np.testing.assert_allclose(S, DTU_SCALE)


def test_lattice_sampling_density():
    # right triangle with 10 mm legs: step 0.2 mm, 50 x 50 candidates, the half below the diagonal
    V = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    pts = dtu.sample_lattice(V, np.array([[0, 1, 2]]), 0.2)
    assert len(pts) == 50 * 49 // 2 + 3  # i + j + 1 < 50 pairs, plus the 3 vertices
    d, _ = cKDTree(pts[:-3]).query(pts[:-3], k=2)
    assert d[:, 1].max() == pytest.approx(0.2)
    # a zero-area triangle gives only the vertices
    assert len(dtu.sample_lattice(V, np.array([[0, 0, 1]]), 0.2)) == 3


def test_radius_reduce_equals_the_sequential_greedy_walk():
    rng = np.random.default_rng(3)
    pts = rng.random((3000, 3)) * 2.0
    fast = dtu.radius_reduce(pts, 0.2, seed=5)
    # the eval.py loop, written out, on the same shuffled order
    order = np.random.default_rng(5).permutation(len(pts))
    sh = pts[order]
    nbrs = cKDTree(sh).query_ball_point(sh, 0.2)
    alive = np.ones(len(sh), bool)
    for i, idx in enumerate(nbrs):
        if alive[i]:
            alive[idx] = False
            alive[i] = True
    np.testing.assert_array_equal(fast, sh[alive])
    assert cKDTree(fast).query(fast, k=2)[0][:, 1].min() > 0.2


def test_gt_against_itself_is_the_sampling_floor(scan, tmp_path):
    scene, gt, _ = scan
    V, F = fixtures.sphere_mesh(DTU_RADIUS, resolution=60)
    r = dtu.evaluate_scan(
        write_mesh(str(tmp_path / "m.ply"), V, F), 24, scene, gt, str(tmp_path / "out")
    )
    # the same surface, lattice-sampled and thinned at 0.2 mm with another shuffle: the floor is
    # ~0.07 mm (measured 0.070)
    assert r["mean_d2s"] < 0.1 and r["mean_s2d"] < 0.1
    assert r["overall"] == pytest.approx(0.07, abs=0.02)
    assert "mask carving" in r["culling"]
    out = json.load(open(tmp_path / "out" / "results.json"))
    assert out["overall"] == pytest.approx(r["overall"])
    for f in ("culled_mesh.ply", "vis_024_d2s.ply", "vis_024_s2d.ply"):
        assert (tmp_path / "out" / f).is_file()


@pytest.mark.parametrize("d_mm", [0.5, 2.0])
def test_offset_surface_scores_the_offset(scan, tmp_path, d_mm):
    scene, gt, _ = scan
    V, F = fixtures.sphere_mesh(DTU_RADIUS + d_mm / DTU_SCALE[0, 0], resolution=60)
    r = dtu.evaluate_scan(
        write_mesh(str(tmp_path / "m.ply"), V, F),
        24,
        scene,
        gt,
        str(tmp_path / "out"),
        write_vis=False,
    )
    # + faceting of the 60-segment UV spheres (<0.3 %) and the 0.07 mm floor in quadrature
    assert r["mean_d2s"] == pytest.approx(d_mm, rel=0.04, abs=0.02)
    assert r["mean_s2d"] == pytest.approx(d_mm, rel=0.04, abs=0.02)


def test_culling_removes_what_the_masks_exclude_and_pgsr_mode_keeps_it(scan, tmp_path):
    scene, gt, _ = scan
    V, F = fixtures.sphere_mesh(DTU_RADIUS, resolution=60)
    # a floater 3 mm above the sphere top: in every view's frame, outside every silhouette
    Vb, Fb = fixtures.sphere_mesh(0.1, center=(0, 0, DTU_RADIUS + 0.25), resolution=20)
    path = write_mesh(
        str(tmp_path / "m.ply"), np.concatenate([V, Vb]), np.concatenate([F, Fb + len(V)])
    )
    # our views are 160x120, a tenth of DTU's 1600x1200: the 24 px disk becomes 3 px
    culled = dtu.evaluate_scan(
        path, 24, scene, gt, str(tmp_path / "a"), write_vis=False, dilation_radius=3
    )
    raw = dtu.evaluate_scan(path, 24, scene, gt, str(tmp_path / "b"), cull=False, write_vis=False)
    assert culled["n_vertices_after_cull"] == len(V)
    assert raw["n_vertices_after_cull"] == len(V) + len(Vb)
    assert culled["mean_d2s"] < 0.1
    assert raw["mean_d2s"] > culled["mean_d2s"] + 0.2
    assert raw["culling"].startswith("none (PGSR")
    # completeness is untouched by a floater
    assert raw["mean_s2d"] == pytest.approx(culled["mean_s2d"], abs=0.01)


def test_outliers_beyond_20mm_are_excluded_not_clamped():
    stl = np.array([[0.0, 0, 0], [1, 0, 0]])
    data = np.array([[0.0, 0.5, 0], [1, 0.5, 0], [0, 30, 0]])
    obs = np.ones((80, 80, 80), bool)
    bb = np.array([[-5.0, -5, -5], [5, 5, 5]], np.float32)
    plane = np.array([0, 0, 1.0, 1.0])
    r = dtu.evaluate_points(data, stl, obs, bb, 1.0, plane)
    assert r["mean_d2s"] == pytest.approx(0.5)  # the 30 mm point is dropped, not counted as 20
    assert r["frac_d2s_outliers"] == pytest.approx(1 / 3)
    assert r["mean_s2d"] == pytest.approx(0.5)


def test_obs_mask_bounds_and_plane_rules():
    stl = np.array([[0.0, 0, 0], [0, 0, -3.0]])  # the second one is below the table
    obs = np.zeros((20, 20, 20), bool)
    obs[:10] = True  # observed only where x < 5 (voxel index < 10 at Res 0.5 from BB_min -5)
    bb = np.array([[-5.0, -5, -5], [5, 5, 5]], np.float32)
    data = np.array([[0.0, 0.1, 0], [2.0, 0, 0], [-66.0, 0, 0], [124.0, 0, 0]])
    r = dtu.evaluate_points(data, stl, obs, bb, 0.5, np.array([0, 0, 1.0, 1.0]))
    # data_in: BB_min - 60 <= x < BB_max + 120, so -66 is out and 124 is in
    assert r["n_data_in"] == 3
    # ObsMask voxel = round((x - BB_min) / Res): x = 0 -> 10 and x = 2 -> 14, both unobserved
    assert r["n_data_in_obs"] == 0
    obs[:] = True
    r = dtu.evaluate_points(data, stl, obs, bb, 0.5, np.array([0, 0, 1.0, 1.0]))
    assert r["n_data_in_obs"] == 2  # 124 is in the BB margin but outside the voxel grid
    assert r["n_stl_above"] == 1
    assert r["mean_s2d"] == pytest.approx(0.1)


def test_bad_gt_files_raise_dataset_errors(scan, tmp_path):
    scene, gt, _ = scan
    V, F = fixtures.sphere_mesh(DTU_RADIUS, resolution=20)
    mesh = write_mesh(str(tmp_path / "m.ply"), V, F)
    with pytest.raises(DatasetError, match="stl037_total.ply"):
        dtu.evaluate_scan(mesh, 37, scene, gt, str(tmp_path / "o"))
    bad = tmp_path / "ObsMask" / "x.mat"
    bad.parent.mkdir()
    scipy.io.savemat(bad, {"ObsMask": np.ones((2, 2, 2), bool)})
    with pytest.raises(DatasetError, match="missing variable"):
        dtu.load_obs_mask(str(bad))
    with pytest.raises(DatasetError, match="cameras.npz"):
        dtu.load_cameras_npz(str(tmp_path / "cameras.npz"))
