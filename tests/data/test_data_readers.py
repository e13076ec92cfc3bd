"""DTU (cameras.npz), Tanks and Temples, Mip-NeRF 360, nerfstudio and Blender readers."""

import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from tests.helpers.datasets import copy_scene
from triags.data import detect_format, load_scene
from triags.errors import DatasetError


def _same_cameras(a, b, atol=1e-7, names=True):
    assert not names or [c.name for c in a] == [c.name for c in b]
    for ca, cb in zip(a, b):
        np.testing.assert_allclose(ca.K.numpy(), cb.K.numpy(), atol=atol)
        np.testing.assert_allclose(ca.viewmat.numpy(), cb.viewmat.numpy(), atol=atol)
        assert (ca.width, ca.height) == (cb.width, cb.height)


# -- DTU -----------------------------------------------------------------------------------------
def test_dtu_from_cameras_npz_only(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "scan24", drop=("sparse", "meta.json"))  # IDR/NeuS
    assert detect_format(root) == "dtu"
    s = load_scene(root, downscale=2)
    _same_cameras(s.train_cameras, load_scene(dtu_scene, downscale=2).train_cameras)
    np.testing.assert_array_equal(s.gt["scale_mat"], np.load(root / "cameras.npz")["scale_mat_0"])
    assert s.center.tolist() == [0, 0, 0] and s.radius == 1.0
    assert s.gt["dtu_scan"] == 24
    assert np.abs(s.points).max() <= 1.0 and len(s.points) == 100_000
    assert s.mask(s.train_cameras[0]).shape == (30, 40)


def test_dtu_masks_matched_by_number_and_missing_mask(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "m")
    ref = load_scene(dtu_scene)
    for p in sorted((root / "mask").iterdir()):
        p.rename(p.with_name(f"{int(p.stem):03d}.png"))  # DTU ships mask/000.png
    s = load_scene(root)
    for cam in s.train_cameras[:3]:
        assert s.camera(cam.name).mask_path.endswith(f"{int(cam.name[:-4]):03d}.png")
        torch.testing.assert_close(s.mask(cam), ref.mask(ref.camera(cam.name)))
    (root / "mask" / "003.png").unlink()
    with pytest.raises(DatasetError, match=r"mask: no mask for image 000003\.png"):
        load_scene(root)


def test_dtu_npz_count_mismatch(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "c", drop=("sparse",))
    (root / "images" / "000015.png").rename(root / "images" / "000099.png")
    shutil.copy(root / "images" / "000099.png", root / "images" / "000100.png")
    with pytest.raises(DatasetError, match=r"cameras\.npz: 16 cameras but 17 images"):
        load_scene(root)


# -- Tanks and Temples, Mip-NeRF 360 -------------------------------------------------------------
def test_tnt_ground_truth_files(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "Barn", drop=("cameras.npz", "meta.json", "mask"))
    for f in ("Barn_COLMAP_SfM.log", "Barn_trans.txt", "Barn.json", "Barn.ply"):
        (root / f).write_text("x")
    assert detect_format(root) == "tnt"
    s = load_scene(root, eval_split=True)
    assert s.format == "tnt" and s.gt["tnt_scene"] == "Barn"
    for key, f in (
        ("tnt_log", "Barn_COLMAP_SfM.log"),
        ("tnt_trans", "Barn_trans.txt"),
        ("tnt_crop_json", "Barn.json"),
        ("tnt_gt_ply", "Barn.ply"),
    ):
        assert s.gt[key] == root / f
    (root / "Barn.ply").unlink()
    assert "tnt_gt_ply" not in load_scene(root).gt


def test_mip360_uses_downsampled_folders(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "garden", drop=("cameras.npz", "meta.json"))
    (root / "images_2").mkdir()
    for p in (root / "images").iterdir():
        # a marker colour so the test can tell which folder was read
        Image.new("RGB", (40, 30), (255, 0, 0)).save(root / "images_2" / p.name)
    assert detect_format(root) == "mip360"
    full = load_scene(root)
    half = load_scene(root, downscale=2)
    c = half.train_cameras[0]
    assert "images_2" in c.image_path and (c.width, c.height) == (40, 30)
    np.testing.assert_allclose(c.K.numpy()[:2], full.train_cameras[0].K.numpy()[:2] / 2)
    assert half.image(c)[..., 0].min() == 1.0
    quarter = load_scene(root, downscale=4)  # no images_4: resized from images/
    assert "images_2" not in quarter.train_cameras[0].image_path
    assert quarter.image(quarter.train_cameras[0]).shape == (15, 20, 3)


# -- nerfstudio ----------------------------------------------------------------------------------
def _to_nerfstudio(src_scene, root, **intr):
    cam0 = src_scene.train_cameras[0]
    frames = []
    for cam in src_scene.train_cameras:
        c2w = np.linalg.inv(cam.viewmat.numpy())
        c2w[:3, 1:3] *= -1
        frames.append({"file_path": f"images/{cam.name}", "transform_matrix": c2w.tolist()})
    meta = {
        "camera_model": "OPENCV",
        "fl_x": cam0.fx,
        "fl_y": cam0.fy,
        "cx": cam0.cx,
        "cy": cam0.cy,
        "w": cam0.width,
        "h": cam0.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": frames,
        **intr,
    }
    (root / "transforms.json").write_text(json.dumps(meta))


def test_nerfstudio_transforms(dtu_scene, tmp_path):
    ref = load_scene(dtu_scene, format="colmap")
    root = tmp_path / "ns"
    shutil.copytree(dtu_scene / "images", root / "images")
    _to_nerfstudio(ref, root)
    assert detect_format(root) == "nerfstudio"
    s = load_scene(root, eval_split=True)
    _same_cameras(
        [c for c in s.cameras],
        [ref.camera(c.name.removeprefix("images/")) for c in s.cameras],
        atol=1e-9,
        names=False,
    )
    assert len(s.test_cameras) == 2 and s.mask(s.train_cameras[0]) is None
    torch.testing.assert_close(
        s.image(s.train_cameras[0]), ref.image(ref.camera(s.train_cameras[0].name[7:]))
    )


def test_nerfstudio_distortion_and_fisheye(dtu_scene, tmp_path, caplog):
    ref = load_scene(dtu_scene, format="colmap")
    root = tmp_path / "nsd"
    shutil.copytree(dtu_scene / "images", root / "images")
    _to_nerfstudio(ref, root, k1=-0.1, p1=0.001)
    with caplog.at_level("INFO", logger="triags.data"):
        s = load_scene(root)
    assert "(OPENCV) undistorted to PINHOLE" in caplog.text
    c = s.train_cameras[0]
    assert s.image(c).shape == (c.height, c.width, 3)
    _to_nerfstudio(ref, root, camera_model="OPENCV_FISHEYE")
    with pytest.raises(DatasetError, match="OPENCV_FISHEYE is not supported"):
        load_scene(root)


# -- Blender bad input ---------------------------------------------------------------------------
def test_blender_bad_input(blender_scene, tmp_path):
    root = copy_scene(blender_scene, tmp_path / "b")
    meta = json.loads((root / "transforms_train.json").read_text())
    assert len(load_scene(root).points) == 100_000  # random init, no points3d.ply
    Image.new("RGBA", (50, 40)).save(root / "train" / "r_3.png")
    with pytest.raises(DatasetError, match=r"r_3\.png: image is 50x40 .*48x40 \(mismatched image"):
        load_scene(root)
    (root / "train" / "r_3.png").unlink()
    with pytest.raises(DatasetError, match=r"1 of 8 images are missing: \./train/r_3"):
        load_scene(root)
    shutil.copy(blender_scene / "train" / "r_3.png", root / "train" / "r_3.png")
    meta["frames"][2]["transform_matrix"][0][3] = float("inf")
    (root / "transforms_train.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"train/r_2.*non-finite pose"):
        load_scene(root)
    (root / "transforms_train.json").write_text("{ not json")
    with pytest.raises(DatasetError, match=r"transforms_train\.json: not valid JSON"):
        load_scene(root)


def test_masks_from_alpha_in_colmap_and_has_masks(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "rgba", drop=("cameras.npz", "meta.json", "mask"))
    s = load_scene(root)
    assert s.format == "colmap" and not s.has_masks() and s.mask(s.train_cameras[0]) is None
    for p in (root / "images").iterdir():
        rgb = np.asarray(Image.open(p))
        alpha = np.zeros(rgb.shape[:2], np.uint8)
        alpha[:, : rgb.shape[1] // 2] = 255
        Image.fromarray(np.dstack([rgb, alpha])).save(p)
    s = load_scene(root, white_background=True)
    assert s.has_masks()
    cam = s.train_cameras[0]
    m = s.mask(cam)
    assert m[:, :40].all() and not m[:, 40:].any()
    assert torch.all(s.image(cam)[:, 40:] == 1.0)  # composited on white


def test_nerfstudio_mask_paths_and_bad_frames(dtu_scene, tmp_path):
    ref = load_scene(dtu_scene, format="colmap")
    root = tmp_path / "nsm"
    shutil.copytree(dtu_scene / "images", root / "images")
    shutil.copytree(dtu_scene / "mask", root / "masks")
    _to_nerfstudio(ref, root)
    meta = json.loads((root / "transforms.json").read_text())
    for fr in meta["frames"]:
        fr["mask_path"] = fr["file_path"].replace("images/", "masks/")
    (root / "transforms.json").write_text(json.dumps(meta))
    s = load_scene(root)
    assert s.has_masks()
    torch.testing.assert_close(
        s.mask(s.train_cameras[3]),
        load_scene(dtu_scene).mask(ref.camera(s.train_cameras[3].name[7:])),
    )
    meta["frames"][1]["mask_path"] = "masks/nope.png"
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"mask masks/nope\.png .* not found"):
        load_scene(root)
    del meta["fl_x"]
    meta["frames"][1]["mask_path"] = meta["frames"][0]["mask_path"]
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"transforms\.json: missing intrinsic 'fl_x'"):
        load_scene(root)


def test_scene_path_is_a_file(tmp_path):
    (tmp_path / "x.ply").write_text("")
    with pytest.raises(DatasetError, match=r"x\.ply: is a file"):
        load_scene(tmp_path / "x.ply")
