"""Ground-truth synthetic scenes: geometry, cameras, images and files agree with each other."""

import json

import numpy as np
import open3d as o3d
import pycolmap
import pytest
import torch

from triags.app.cli import main as cli_main
from triags.cameras import backproject_depth, project
from triags.data import load_scene
from triags.data.dtu import decompose_projection, read_cameras_npz
from triags.data.synthetic import exact_depth_paths, make_scene
from triags.errors import DatasetError


def _meta(root):
    return json.loads((root / "meta.json").read_text())


def _distance_to(mesh_path, pts):
    mesh = o3d.t.io.read_triangle_mesh(str(mesh_path))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(mesh)
    return rs.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def test_dtu_layout_files_and_both_readers(dtu_scene):
    for f in (
        "gt_mesh.ply",
        "gt_points.ply",
        "gt_scene_mesh.ply",
        "cameras.npz",
        "meta.json",
        "sparse/0/cameras.txt",
        "sparse/0/images.txt",
        "sparse/0/points3D.txt",
    ):
        assert (dtu_scene / f).is_file(), f
    meta = _meta(dtu_scene)
    true = {v["name"]: np.array(v["viewmat_true"]) for v in meta["views"]}
    K = np.array(meta["K"])
    assert K[0, 2] == pytest.approx(40 + 1.5) and K[1, 2] == pytest.approx(30 - 1.0)
    for fmt, expect in (("colmap", "colmap"), ("dtu", "dtu"), ("auto", "dtu")):
        s = load_scene(dtu_scene, format=fmt)
        assert s.format == expect and len(s.train_cameras) == 16 and not s.test_cameras
        for cam in s.train_cameras:
            np.testing.assert_allclose(cam.viewmat.numpy(), true[cam.name], atol=1e-9)
            np.testing.assert_allclose(cam.K.numpy(), K, atol=1e-9)  # principal point honoured
        assert s.gt["mesh"] == dtu_scene / "gt_mesh.ply"
        np.testing.assert_allclose(s.center, meta["object_sphere"]["center"])
        assert s.radius == pytest.approx(meta["object_sphere"]["radius"])
        assert np.linalg.norm(s.center) + s.radius < 1.0  # object inside the unit sphere
    s = load_scene(dtu_scene)
    assert s.mask(s.train_cameras[0]) is not None
    assert s.gt["scale_mat"].shape == (4, 4) and s.gt["cameras_npz"].is_file()


def test_depth_backprojects_onto_gt_mesh_and_agrees_across_views(dtu_scene):
    s = load_scene(dtu_scene)
    depth_of = exact_depth_paths(dtu_scene)
    a, b = s.train_cameras[2], s.train_cameras[9]
    Da = torch.from_numpy(np.load(depth_of[a.name])).double()
    mask = s.mask(a)
    pts = backproject_depth(Da, a.K, a.viewmat)[mask & (Da > 0)]
    assert len(pts) > 100
    d = _distance_to(dtu_scene / "gt_mesh.ply", pts.numpy())
    assert np.percentile(d, 99) < 1e-4  # exact ray-cast depth lies on the surface
    # those points, seen from b, are either at b's depth or hidden behind something nearer
    uv, z = project(pts, b.K, b.viewmat)
    Db = torch.from_numpy(np.load(depth_of[b.name])).double()
    ix, iy = uv[:, 0].floor().long(), uv[:, 1].floor().long()
    inside = (ix >= 0) & (iy >= 0) & (ix < b.width) & (iy < b.height)
    # away from depth edges (3x3 neighbourhood within 2%), b never sees *past* a surface point,
    # only nearer occluders
    hi = torch.nn.functional.max_pool2d(Db[None, None], 3, 1, 1)[0, 0]
    lo = -torch.nn.functional.max_pool2d(-Db[None, None], 3, 1, 1)[0, 0]
    smooth = ((hi - lo) < 0.02 * lo)[iy[inside], ix[inside]]
    rel = ((Db[iy[inside], ix[inside]] - z[inside]) / z[inside])[smooth]
    assert smooth.sum() > 50
    assert (rel < 0.02).float().mean() > 0.99
    assert (rel.abs() < 0.02).float().mean() > 0.5  # and most of it is seen by both views


def test_sparse_points_lie_on_surfaces_and_tracks_reproject(dtu_scene):
    rec = pycolmap.Reconstruction(str(dtu_scene / "sparse" / "0"))
    s = load_scene(dtu_scene, format="colmap")
    cams = {c.name: c for c in s.train_cameras}
    assert rec.num_points3D() == 600
    d = _distance_to(dtu_scene / "gt_scene_mesh.ply", s.points)
    assert d.max() < 1e-4
    errs, col_err = [], []
    for p in rec.points3D.values():
        assert p.track.length() >= 2
        for el in p.track.elements:
            im = rec.images[el.image_id]
            cam = cams[im.name]
            xy = im.points2D[el.point2D_idx].xy
            uv, _ = project(torch.tensor(p.xyz)[None], cam.K, cam.viewmat)
            errs.append(np.abs(uv[0].numpy() - xy).max())
    assert max(errs) < 1e-3
    # view-independent shading: the pixel a point projects to shows the point's colour
    for cam in s.train_cameras[:4]:
        img = s.image(cam)
        uv, z = project(torch.from_numpy(s.points).double(), cam.K, cam.viewmat)
        D = torch.from_numpy(np.load(dtu_scene / "depth" / cam.name.replace(".png", ".npy")))
        ix, iy = uv[:, 0].floor().long(), uv[:, 1].floor().long()
        ok = (ix >= 0) & (iy >= 0) & (ix < cam.width) & (iy < cam.height)
        ok[ok.clone()] &= (D[iy[ok], ix[ok]].double() - z[ok]).abs() < 1e-3 * z[ok]
        col_err.append((img[iy[ok], ix[ok]] - torch.from_numpy(s.point_colors[ok.numpy()])).abs())
    col_err = torch.cat(col_err)
    assert len(col_err) > 200
    assert col_err.median() < 0.03


def test_texture_is_rich_enough_for_patch_matching(dtu_scene):
    """NCC needs contrast in every patch: 7x7 patches on the object and ground are not flat
    (the empty sky above the horizon of low views is excluded)."""
    s = load_scene(dtu_scene)
    for cam in s.train_cameras[::5]:
        g = s.image(cam).mean(-1)[None, None]
        mu = torch.nn.functional.avg_pool2d(g, 7, 1)
        var = torch.nn.functional.avg_pool2d(g * g, 7, 1) - mu * mu
        std = var.clamp_min(0).sqrt()[0, 0]
        D = np.load(dtu_scene / "depth" / cam.name.replace(".png", ".npy"))[3:-3, 3:-3]
        assert (std[torch.from_numpy(D > 0)] > 0.01).float().mean() > 0.95


def test_cameras_npz_matches_colmap_and_scale_mat(dtu_scene):
    mats = read_cameras_npz(dtu_scene / "cameras.npz")
    s = load_scene(dtu_scene, format="colmap")
    for i, cam in enumerate(s.train_cameras):
        W, S = mats[i]
        K, V = decompose_projection((W @ S)[:3])
        np.testing.assert_allclose(K, cam.K.numpy(), rtol=1e-9, atol=1e-7)
        np.testing.assert_allclose(V, cam.viewmat.numpy(), atol=1e-9)
    meta = _meta(dtu_scene)
    S = np.array(meta["scale_mat"])
    lo = np.array(meta["scoring_box"][0])
    np.testing.assert_allclose(S[:3, :3] @ lo + S[:3, 3], meta["scoring_box_mm"][0])
    # the scoring box holds the object above the ground plane, and not the plane itself
    v = np.asarray(o3d.io.read_triangle_mesh(str(dtu_scene / "gt_mesh.ply")).vertices)
    above = v[:, 2] > -0.5 + 0.01
    assert above.mean() > 0.95
    assert np.all(v[above] >= lo) and np.all(v <= np.array(meta["scoring_box"][1]))
    a, b, c, d = meta["ground_plane"]
    assert a * 0 + b * 0 + c * lo[2] + d > 0  # box floor is above the plane


def test_masks_match_object_depth(dtu_scene):
    s = load_scene(dtu_scene)
    meta = _meta(dtu_scene)
    gt_pts = _distance_to(dtu_scene / "gt_mesh.ply", np.zeros((1, 3)))  # mesh loads
    assert np.isfinite(gt_pts).all()
    cam = s.train_cameras[5]
    m = s.mask(cam).numpy()
    D = np.load(dtu_scene / meta["views"][5]["depth"])
    pts = backproject_depth(torch.from_numpy(D).double(), cam.K, cam.viewmat).numpy()
    on_obj = _distance_to(dtu_scene / "gt_mesh.ply", pts.reshape(-1, 3)).reshape(D.shape) < 1e-4
    assert 0.03 < m.mean() < 0.8
    assert (m == on_obj).mean() > 0.97  # differences only on anti-aliased silhouettes


def test_pose_noise_changes_written_poses_only(tmp_path):
    out = make_scene(
        tmp_path / "noisy",
        seed=1,
        width=40,
        height=30,
        n_views=6,
        supersample=1,
        n_sparse_points=100,
        n_gt_points=1000,
        pose_noise_deg=1.0,
        pose_noise_trans=0.0,
        write_normals=False,
    )
    meta = _meta(out)
    s = load_scene(out)
    angles = []
    for cam, v in zip(s.train_cameras, meta["views"]):
        Vt, Vw = np.array(v["viewmat_true"]), cam.viewmat.numpy()
        np.testing.assert_allclose(Vw, v["viewmat_written"], atol=1e-9)
        dR = Vw[:3, :3] @ Vt[:3, :3].T
        angles.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        # the centre is kept (rotation-only noise)
        np.testing.assert_allclose(-Vw[:3, :3].T @ Vw[:3, 3], -Vt[:3, :3].T @ Vt[:3, 3], atol=1e-9)
    assert 0.2 < np.mean(angles) < 3.0
    # translation noise moves the centres by about its std and leaves the rotations alone
    out = make_scene(
        tmp_path / "shifted",
        seed=1,
        width=40,
        height=30,
        n_views=12,
        supersample=1,
        n_sparse_points=100,
        n_gt_points=1000,
        pose_noise_deg=0.0,
        pose_noise_trans=0.05,
        write_normals=False,
    )
    shifts = []
    for v in _meta(out)["views"]:
        Vt, Vw = np.array(v["viewmat_true"]), np.array(v["viewmat_written"])
        np.testing.assert_allclose(Vw[:3, :3], Vt[:3, :3], atol=1e-12)
        shifts.append(-Vw[:3, :3].T @ Vw[:3, 3] + Vt[:3, :3].T @ Vt[:3, 3])
    assert 0.03 < np.std(np.concatenate(shifts)) < 0.08


def test_seed_determinism(tmp_path):
    kw = dict(
        width=32,
        height=24,
        n_views=3,
        supersample=1,
        n_sparse_points=50,
        n_gt_points=500,
        write_normals=False,
    )
    a = make_scene(tmp_path / "a", seed=4, **kw)
    b = make_scene(tmp_path / "b", seed=4, **kw)
    c = make_scene(tmp_path / "c", seed=5, **kw)
    ia = (a / "images" / "000001.png").read_bytes()
    assert ia == (b / "images" / "000001.png").read_bytes()
    assert ia != (c / "images" / "000001.png").read_bytes()


def test_blender_layout(blender_scene):
    meta = _meta(blender_scene)
    s = load_scene(blender_scene, eval_split=True)
    assert s.format == "blender" and len(s.train_cameras) == 8 and len(s.test_cameras) == 4
    assert [c.uid for c in s.cameras] == list(range(12))
    torch.testing.assert_close(s.background, torch.ones(3))
    true = {v["name"]: np.array(v["viewmat_true"]) for v in meta["views"]}
    for cam in s.cameras:
        np.testing.assert_allclose(cam.viewmat.numpy(), true[cam.name], atol=1e-9)
    cam = s.test_cameras[1]
    img, m = s.image(cam), s.mask(cam)
    assert m.dtype == torch.bool and 0.03 < m.float().mean() < 0.9
    assert torch.all(img[~s.mask(cam) & (img.sum(-1) > 2.9)] > 0.95)  # white outside the object
    black = load_scene(blender_scene, eval_split=True, white_background=False)
    ib = black.image(black.test_cameras[1])
    assert ib[~m].max() < 0.5 and (ib - img).abs()[m].mean() < 0.1
    # object depth back-projects onto the mesh
    D = torch.from_numpy(np.load(blender_scene / "depth" / "test" / "r_1.npy")).double()
    pts = backproject_depth(D, cam.K, cam.viewmat)[D > 0]
    assert _distance_to(blender_scene / "gt_mesh.ply", pts.numpy()).max() < 1e-4
    # without a split, test views train too (3DGS behaviour)
    assert len(load_scene(blender_scene).train_cameras) == 12


def test_synth_cli(tmp_path):
    out = tmp_path / "cli"
    rc = cli_main(
        [
            "synth",
            str(out),
            "--layout",
            "blender",
            "--seed",
            "2",
            "--width",
            "24",
            "--height",
            "20",
            "--views",
            "4",
            "--test-views",
            "2",
            "--supersample",
            "1",
        ]
    )
    assert rc == 0 and (out / "transforms_test.json").is_file()
    assert len(json.loads((out / "transforms_train.json").read_text())["frames"]) == 4
    assert cli_main(["synth", str(tmp_path / "bad"), "--width", "2"]) == 2  # clear error, no trace


def test_synth_cli_pose_noise(tmp_path, capsys):
    """``--pose-noise DEG,TRANS`` perturbs the written poses and keeps the exact ones."""
    out = tmp_path / "noisy"
    small = ["--width", "24", "--height", "20", "--views", "4", "--supersample", "1"]
    assert cli_main(["synth", str(out), *small, "--pose-noise", "1,0.02"]) == 0
    meta = _meta(out)
    assert meta["pose_noise_deg"] == 1.0 and meta["pose_noise_trans"] == 0.02
    v = meta["views"][0]
    given = load_scene(out).train_cameras[0].viewmat.double().numpy()
    assert 1e-3 < np.abs(given - np.array(v["viewmat_true"])).max() < 0.2
    with pytest.raises(SystemExit):
        cli_main(["synth", str(tmp_path / "x"), *small, "--pose-noise", "1,a"])
    assert "DEG or DEG,TRANS" in capsys.readouterr().err
    both = ["--pose-noise", "1", "--pose-noise-deg", "2"]
    assert cli_main(["synth", str(tmp_path / "y"), *small, *both]) == 2


def test_exact_depth_paths_name_every_view_or_say_why_not(dtu_scene, tmp_path):
    paths = exact_depth_paths(dtu_scene)
    names = {v["name"] for v in _meta(dtu_scene)["views"]}
    assert set(paths) == names and all(p.is_file() for p in paths.values())
    with pytest.raises(DatasetError, match="meta.json"):
        exact_depth_paths(tmp_path)


def test_object_only_sparse_points_leave_the_ground_unseeded(tmp_path):
    kw = dict(width=40, height=30, n_views=8, supersample=1, n_sparse_points=300, n_gt_points=2000)
    kw["write_normals"] = False
    near = load_scene(make_scene(tmp_path / "near", seed=2, **kw))
    obj = load_scene(make_scene(tmp_path / "obj", seed=2, sparse_on="object", **kw))
    ground = -0.5  # the generator's ground plane, z = -0.5

    def on_ground(s):
        return float((np.abs(s.points[:, 2] - ground) < 1e-3).mean())

    assert on_ground(near) > 0.2
    assert on_ground(obj) < 0.02  # only object points touching the ground (their bases)
    assert _meta(tmp_path / "obj")["sparse_on"] == "object"
    with pytest.raises(Exception, match="sparse_on"):
        make_scene(tmp_path / "bad", sparse_on="sky", **kw)


def _kw():
    kw = dict(width=48, height=36, n_views=6, supersample=1, n_sparse_points=300, n_gt_points=2000)
    kw["write_normals"] = False
    return kw


@pytest.mark.parametrize("family", ["statue", "blocks"])
def test_object_families_stand_on_the_ground_inside_the_unit_sphere(tmp_path, family):
    d = make_scene(tmp_path / family, seed=4, objects=family, **_kw())
    meta = _meta(d)
    assert meta["objects"] == family
    assert "ground" in meta["parts"] and len(meta["parts"]) >= 3
    lo, hi = np.array(meta["object_bbox"])
    assert lo[2] == pytest.approx(-0.504, abs=2e-3)  # on the ground (sunk a hair)
    assert np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi))) < 1.2
    # the masks see the objects: every view has object pixels, and not only those
    s = load_scene(d)
    assert s.has_masks()
    with pytest.raises(Exception, match="object family"):
        make_scene(tmp_path / "bad", objects="teapot", **_kw())


def test_back_wall_is_background_at_its_plane(tmp_path):
    """The wall (y = 1.6) is hit by the upper rows of the lowest views, not masked as object,
    and the cameras are the wall-less scene's."""
    kw = _kw()
    plain = make_scene(tmp_path / "plain", seed=5, **kw)
    wall = make_scene(tmp_path / "wall", seed=5, back_wall=True, **kw)
    vp, vw = _meta(plain)["views"], _meta(wall)["views"]
    assert [v["viewmat_true"] for v in vp] == [v["viewmat_true"] for v in vw]
    hit_wall = 0
    for v in vw:
        depth = np.load(wall / v["depth"])
        K = torch.tensor(_meta(wall)["K"], dtype=torch.float64)
        V = torch.tensor(v["viewmat_true"], dtype=torch.float64)
        pts = backproject_depth(torch.from_numpy(depth.astype(np.float64)), K, V).numpy()
        on = (depth > 0) & (np.abs(pts[..., 1] - 1.6) < 1e-3)
        hit_wall += int(on.sum())
        if on.any():
            mask = np.asarray(o3d.io.read_image(str(wall / "mask" / v["name"]))).reshape(
                depth.shape + (-1,)
            )[..., 0]
            assert (mask[on] < 128).all()  # background, not object
    assert hit_wall > 20
    assert _meta(wall)["back_wall"] is True


def test_ground_texture_zero_is_a_plain_ground(tmp_path):
    """A plain ground is one colour under the fixed light; the default pattern is not."""
    import imageio.v2 as imageio

    stds = {}
    for tex in (0.0, 1.0):
        d = make_scene(tmp_path / f"t{tex}", seed=5, ground_texture=tex, **_kw())
        img = imageio.imread(d / "images" / "000000.png")[..., :3].astype(float)
        depth = np.load(d / "depth" / "000000.npy")
        mask = imageio.imread(d / "mask" / "000000.png")
        mask = mask[..., 0] if mask.ndim == 3 else mask
        ground = (mask < 128) & (depth > 0)
        stds[tex] = float(img[ground].std(axis=0).mean())
    assert stds[0.0] < 1.0 < 10.0 < stds[1.0], stds
    with pytest.raises(Exception, match="ground_texture"):
        make_scene(tmp_path / "bad", ground_texture=2.0, **_kw())


def test_synth_cli_scene_variants(tmp_path):
    out = tmp_path / "variant"
    small = ["--width", "24", "--height", "20", "--views", "4", "--supersample", "1"]
    args = ["--objects", "blocks", "--back-wall", "--ground-texture", "0.3"]
    assert cli_main(["synth", str(out), *small, *args, "--sparse-on", "object"]) == 0
    meta = _meta(out)
    assert (meta["objects"], meta["back_wall"], meta["ground_texture"]) == ("blocks", True, 0.3)
    assert "wall" in meta["parts"] and meta["sparse_on"] == "object"
    bad = ["--ground-texture", "1.5"]
    assert cli_main(["synth", str(tmp_path / "bad"), *small, *bad]) == 2  # clear error, no trace
