"""``triags process`` end to end on renders of a synthetic scene whose poses are thrown away.

The renders' exact cameras are the reference: SfM must register every view and recover the
rotations to within 0.3 degrees (median, after a similarity alignment of the camera centres),
and a mesh trained on the recovered poses must score within 1.3x of one trained on the exact
ones from the same SfM points (so the two runs differ in the poses alone: seeded with the
generator's own points instead, the exact-pose run scores ~1.9x better, because SIFT finds
most of its points on the ground and few on the object; that is the seeding question of
unseeded surfaces, not a pose error). The synthetic camera has its principal point at the image centre here, as phone cameras
nearly do: COLMAP keeps the principal point fixed at the centre, so an off-centre one (the
generator's default, for testing the +0.5 convention) would cost a constant rotation bias.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

from triags.capture import SfMOptions, process
from triags.data import load_scene
from triags.data.synthetic import make_scene
from triags.errors import CaptureError
from triags.eval.poses import pose_errors, umeyama

pytestmark = pytest.mark.slow


def _viewmats(scene) -> dict[str, np.ndarray]:
    return {c.name.rsplit(".", 1)[0]: c.viewmat.double().numpy() for c in scene.cameras}


def _pose_error(gt_scene, est_scene):
    g, e = _viewmats(gt_scene), _viewmats(est_scene)
    names = sorted(set(g) & set(e))
    return names, pose_errors(np.stack([e[n] for n in names]), np.stack([g[n] for n in names]))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("sfm")
    gt = make_scene(root / "gt", width=320, height=240, seed=1, principal_offset=(0.0, 0.0))
    photos = root / "photos"
    shutil.copytree(gt / "images", photos)  # the renders alone: no poses, no points
    # one thread: COLMAP's multi-threaded matching and mapping are not repeatable (thread order
    # moves the poses by ~1e-4, the points more), and the mesh-ratio test below would ride on it
    res = process(photos, root / "scene", max_size=1600, sfm=SfMOptions(threads=1))
    return root, gt, res


def test_every_view_registers_with_accurate_rotations(synthetic):
    root, gt, res = synthetic
    assert res.stats.registered == res.stats.images == 49
    assert res.stats.advice == []
    assert res.stats.mean_reprojection_error < 1.0
    est = load_scene(res.scene)
    names, err = _pose_error(load_scene(gt), est)
    assert len(names) == 49
    assert err["median_rotation_deg"] <= 0.3, err["median_rotation_deg"]
    # the scene is a plain COLMAP scene: undistorted PINHOLE, images beside the model
    assert est.format == "colmap" and len(est.points) > 500
    assert (res.scene / "sparse" / "0").is_dir() and (res.scene / "process.json").is_file()


def test_second_run_resumes_from_the_database(synthetic):
    root, gt, res = synthetic
    again = process(root / "photos", root / "scene")
    assert again.stats.registered == 49
    # extraction and matching found everything in the kept database
    assert again.seconds["extract"] < 0.5 * max(res.seconds["extract"], 1.0)
    assert again.seconds["prepare"] < 0.5 * max(res.seconds["prepare"], 1.0)


def _exact_pose_scene(gt, out, points, colors):
    """The renders with their exact cameras and the given (SfM's, aligned) points: the run on
    exact poses differs from the run on recovered poses in the poses alone."""
    import pycolmap

    shutil.copytree(gt / "images", out / "images")
    rec = pycolmap.Reconstruction(gt / "sparse" / "0")
    rec.delete_all_points2D_and_points3D()
    for p, c in zip(points, colors):
        rec.add_point3D(p, pycolmap.Track(), (np.asarray(c) * 255).astype(np.uint8))
    (out / "sparse" / "0").mkdir(parents=True)
    rec.write(out / "sparse" / "0")
    return out


def test_mesh_on_recovered_poses_close_to_exact_poses(synthetic, tmp_path):
    import open3d as o3d

    from triags.app.pipeline import load_refined_cameras, run_pipeline, score_mesh

    root, gt, res = synthetic
    gt_scene, est_scene = load_scene(gt), load_scene(res.scene)
    g, e = _viewmats(gt_scene), _viewmats(est_scene)
    names = sorted(set(g) & set(e))
    centre = lambda V: -V[:3, :3].T @ V[:3, 3]  # noqa: E731
    s, R, t = umeyama(
        np.stack([centre(e[n]) for n in names]), np.stack([centre(g[n]) for n in names])
    )
    exact_dir = _exact_pose_scene(
        gt, tmp_path / "exact_scene", s * est_scene.points @ R.T + t, est_scene.point_colors
    )
    kw = dict(method="radegs", preset="none", iterations=600, progress=False)
    exact = run_pipeline(exact_dir, tmp_path / "exact", overrides={"seed": 0}, **kw)
    run_pipeline(res.scene, tmp_path / "sfm", overrides={"seed": 0}, **kw)
    # pose refinement moves the cameras the mesh was fused from, so the mesh lives in the frame
    # of the refined poses: align by those, or a common drift of the refined orbit reads as
    # geometry error
    refined = load_refined_cameras(
        tmp_path / "sfm" / "cameras_refined.json", est_scene.train_cameras
    )
    if refined is not None:
        r = {c.name.rsplit(".", 1)[0]: c.viewmat.double().numpy() for c in refined}
        both = sorted(set(g) & set(r))
        s, R, t = umeyama(
            np.stack([centre(r[n]) for n in both]), np.stack([centre(g[n]) for n in both])
        )
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "sfm" / "mesh.ply"))
    v = np.asarray(mesh.vertices)
    mesh.vertices = o3d.utility.Vector3dVector(s * v @ R.T + t)
    aligned = tmp_path / "sfm_aligned.ply"
    o3d.io.write_triangle_mesh(str(aligned), mesh)
    sfm = score_mesh(aligned, gt_scene, {"triangles": len(mesh.triangles)})
    ref = score_mesh(tmp_path / "exact" / "mesh.ply", gt_scene, exact["mesh"])["chamfer"]
    print(f"Chamfer on SfM poses {sfm['chamfer']:.5f}, exact poses {ref:.5f}")
    assert sfm["chamfer"] <= 1.3 * ref, (sfm["chamfer"], ref)


def test_video_path(synthetic, tmp_path):
    import imageio_ffmpeg

    root, gt, _ = synthetic
    frames = sorted((gt / "images").iterdir())
    video = tmp_path / "walk.mp4"
    w = imageio_ffmpeg.write_frames(str(video), (320, 240), fps=10, quality=9, macro_block_size=16)
    w.send(None)
    for f in frames:
        arr = np.ascontiguousarray(np.asarray(Image.open(f).convert("RGB")))
        w.send(arr)
        w.send(arr)  # two copies per bin: the selection keeps one of each pair
    w.close()
    res = process(video, tmp_path / "scene", frames=len(frames))
    assert res.video and res.stats.matcher == "sequential"
    assert len(res.prepared.names) == len(frames)
    assert res.stats.registered >= 0.9 * len(frames)


def test_unrelated_images_fail_with_advice(tmp_path):

    src = tmp_path / "noise"
    src.mkdir()
    for i in range(3):
        rng = np.random.default_rng(i)
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(src / f"{i}.png")
    with pytest.raises(CaptureError, match="no model could be built") as e:
        process(src, tmp_path / "scene", sfm=SfMOptions(fallback=False))
    assert "What to try" in str(e.value)


def test_cli_failure_is_a_message_and_exit_code(tmp_path, capsys):
    from triags.app.cli import main

    src = tmp_path / "noise"
    src.mkdir()
    for i in range(3):
        rng = np.random.default_rng(10 + i)
        Image.fromarray(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)).save(src / f"{i}.png")
    code = main(["process", str(src), "-o", str(tmp_path / "scene"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert "structure from motion failed" in err and "Traceback" not in err


def test_masks_go_through_undistortion_into_the_scene(synthetic, tmp_path):
    root, gt, _ = synthetic
    res = process(root / "photos", tmp_path / "scene", masks=gt / "mask")
    scene = load_scene(res.scene)
    assert scene.has_masks()
    for cam in scene.train_cameras[:5]:
        m = scene.mask(cam).numpy()
        want = np.asarray(Image.open(gt / "mask" / f"{cam.name.rsplit('.', 1)[0]}.png"))
        want = want[..., 0] if want.ndim == 3 else want
        h, w = m.shape  # the undistorted image may lose a border column/row
        agree = (m == (want[:h, :w] > 127)).mean()
        assert agree > 0.98, (cam.name, agree)


def test_run_command_from_photos(synthetic, tmp_path, capsys):
    from triags.app.cli import main

    root, _, _ = synthetic
    out = tmp_path / "out"
    shutil.copytree(root / "scene", out / "scene")  # the SfM database: run resumes it
    code = main(["run", str(root / "photos"), "-o", str(out), "--iterations", "60", "--quiet"])
    assert code == 0
    text = capsys.readouterr()
    assert "49 of 49 images registered" in text.err
    assert (out / "run" / "mesh.ply").is_file() and (out / "run" / "crop.json").is_file()
    import json

    crop = json.loads((out / "run" / "crop.json").read_text())
    assert crop["source"] == "auto"
