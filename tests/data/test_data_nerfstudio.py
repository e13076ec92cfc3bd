"""nerfstudio / instant-ngp ``transforms.json`` as published: intrinsics written for another image
size than the files (instant-ngp's fox: 1080x1920 for 540x960 files), frames whose image is
missing (``skip_missing`` / ``--skip-missing``); and the same option for COLMAP models."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from triags.data import load_scene
from triags.data.colmap import write_colmap_text
from triags.data.common import rescale_K
from triags.errors import DatasetError

W, H = 40, 30  # size of the image files
INTR = {"fl_x": 35.3, "fl_y": 36.1, "cx": 19.7, "cy": 15.2}  # at W x H


def _c2w(i: int) -> list:
    """Camera-to-world (OpenGL axes) of view i: on a circle, looking at the origin."""
    a = 0.4 * i
    eye = np.array([2.0 * np.sin(a), 0.3, 2.0 * np.cos(a)])
    back = eye / np.linalg.norm(eye)  # OpenGL: the camera looks down -z
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, up, back, eye
    return M.tolist()


def _images(root, n: int, size=(W, H), folder="images", seed=0) -> None:
    """n noise PNGs root/folder/0000.png ... at ``size``."""
    (root / folder).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        px = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
        Image.fromarray(px).save(root / folder / f"{i:04d}.png")


def _transforms(root, n: int, factor: float = 1.0, size=(W, H), per_frame=None, **extra) -> dict:
    """Write root/transforms.json for n frames images/0000.png ...: the intrinsics INTR (and the
    ``extra`` ones) written for ``size`` times ``factor``. ``per_frame``: {frame index: dict}
    merged into that frame. Returns the JSON."""
    meta = {
        **{k: v * factor for k, v in INTR.items()},
        "w": size[0] * factor,
        "h": size[1] * factor,
        **extra,
        "frames": [
            {
                "file_path": f"images/{i:04d}.png",
                "transform_matrix": _c2w(i),
                **(per_frame or {}).get(i, {}),
            }
            for i in range(n)
        ],
    }
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta


def _scene(root, n: int = 6, factor: float = 1.0, **kw):
    root.mkdir(parents=True, exist_ok=True)
    _images(root, n)
    _transforms(root, n, factor, **kw)
    return root


def _assert_same_cameras(a, b):
    assert [c.name for c in a.cameras] == [c.name for c in b.cameras]
    for ca, cb in zip(a.cameras, b.cameras):
        assert (ca.width, ca.height) == (cb.width, cb.height)
        torch.testing.assert_close(ca.K, cb.K, rtol=0, atol=0)
        torch.testing.assert_close(ca.viewmat, cb.viewmat, rtol=0, atol=0)


# -- intrinsics written for another size -----------------------------------------------------
@pytest.mark.parametrize("downscale", [1, 2])
def test_intrinsics_written_for_twice_the_file_size_are_halved(tmp_path, downscale):
    ref = load_scene(_scene(tmp_path / "at_size"), downscale=downscale)
    big = load_scene(_scene(tmp_path / "twice", factor=2.0), downscale=downscale)
    _assert_same_cameras(big, ref)
    c = big.cameras[0]
    w, h = W // downscale, H // downscale
    assert (c.width, c.height) == (w, h)
    K = np.array([[2 * INTR["fl_x"], 0, 2 * INTR["cx"]], [0, 2 * INTR["fl_y"], 2 * INTR["cy"]]])
    np.testing.assert_array_equal(
        c.K.numpy()[:2], rescale_K(np.r_[K, [[0, 0, 1]]], 80, 60, w, h)[:2]
    )
    np.testing.assert_array_equal(c.K.numpy()[:2], K * 0.5 / downscale)


def test_distortion_is_undistorted_with_the_rescaled_camera(tmp_path):
    dist = {"camera_model": "OPENCV", "k1": -0.08, "k2": 0.01, "p1": 0.002, "p2": -0.001}
    ref = load_scene(_scene(tmp_path / "at_size", **dist))
    big = load_scene(_scene(tmp_path / "twice", factor=2.0, **dist))
    _assert_same_cameras(big, ref)
    for s in (ref, big):
        und = s.sources[s.cameras[0].name].undistort
        assert und is not None and (und.src.width, und.src.height) == (W, H)
        np.testing.assert_array_equal(  # fx fy cx cy at the file's size; k1 k2 p1 p2 as written
            und.src.params,
            [INTR["fl_x"], INTR["fl_y"], INTR["cx"], INTR["cy"], -0.08, 0.01, 0.002, -0.001],
        )
    for cb in big.cameras[:2]:
        torch.testing.assert_close(big.image(cb), ref.image(ref.camera(cb.name)), rtol=0, atol=0)


def test_per_frame_intrinsics_each_rescaled_to_their_file(tmp_path):
    # top-level intrinsics written for 2x, frame 3's own at the file size, frame 4's at 4x
    per = {
        3: {**INTR, "w": W, "h": H},
        4: {**{k: 4 * v for k, v in INTR.items()}, "w": 4 * W, "h": 4 * H},
    }
    ref = load_scene(_scene(tmp_path / "at_size"), downscale=2)
    mixed = load_scene(_scene(tmp_path / "mixed", factor=2.0, per_frame=per), downscale=2)
    _assert_same_cameras(mixed, ref)


def test_downscaled_copies_with_intrinsics_for_another_size(tmp_path):
    # images/ at 40x30, images_2/ at 20x15, intrinsics for 80x60 (2x images/)
    ref, big = _scene(tmp_path / "at_size"), _scene(tmp_path / "twice", factor=2.0)
    for root in (ref, big):
        _images(root, 6, size=(W // 2, H // 2), folder="images_2", seed=1)
    a, b = load_scene(ref, downscale=2), load_scene(big, downscale=2)
    assert "images_2" in b.cameras[0].image_path
    _assert_same_cameras(b, a)
    assert (b.cameras[0].width, b.cameras[0].height) == (W // 2, H // 2)


def test_rounded_sizes_are_rescaled_per_axis(tmp_path):
    # 81x61 resized by 1/2 with each side rounded is 40x30: within half a pixel, accepted
    root = _scene(tmp_path / "odd")
    _transforms(root, 6, size=(81, 61))
    c = load_scene(root).cameras[0]
    assert (c.width, c.height) == (W, H)
    sx, sy = 40 / 81, 30 / 61
    np.testing.assert_allclose(
        c.K.numpy()[0, [0, 2]], [INTR["fl_x"] * sx, INTR["cx"] * sx], rtol=1e-12
    )
    np.testing.assert_allclose(
        c.K.numpy()[1, [1, 2]], [INTR["fl_y"] * sy, INTR["cy"] * sy], rtol=1e-12
    )


@pytest.mark.parametrize("size", [(40, 40), (80, 64), (W + 2, H)])
def test_aspect_mismatch_names_the_file(tmp_path, size):
    root = _scene(tmp_path / "sq")
    _transforms(root, 6, size=size)
    with pytest.raises(
        DatasetError,
        match=rf"images/0000\.png: image is 40x30 but transforms\.json has intrinsics written "
        rf"for {size[0]}x{size[1]}, a different aspect ratio",
    ):
        load_scene(root)


# -- missing frames ---------------------------------------------------------------------------
def test_missing_frames_error_by_default_and_skip_missing_trains_on_the_rest(tmp_path, caplog):
    root = _scene(tmp_path / "gaps", n=6, factor=2.0)
    for i in (1, 4):
        (root / "images" / f"{i:04d}.png").unlink()
    with pytest.raises(
        DatasetError,
        match=r"transforms\.json: 2 of 6 images are missing: images/0001\.png, images/0004\.png",
    ):
        load_scene(root)
    with caplog.at_level("WARNING", logger="triags.data"):
        s = load_scene(root, skip_missing=True, eval_split=True)
    assert "transforms.json: skipped 2 of 6 frames whose images are missing" in caplog.text
    assert "images/0001.png, images/0004.png" in caplog.text and "the other 4" in caplog.text
    names = sorted(c.name for c in s.cameras)
    assert names == [f"images/{i:04d}.png" for i in (0, 2, 3, 5)]
    assert len(s.train_cameras) == 3 and len(s.test_cameras) == 1
    for i in (0, 2, 3, 5):
        (root / "images" / f"{i:04d}.png").unlink(missing_ok=True)
    with pytest.raises(DatasetError, match=r"all 6 images are missing"):
        load_scene(root, skip_missing=True)


def _tiny_colmap(root, n: int = 4):
    """n views of 16x12 noise images in a COLMAP text model; returns root."""
    from triags.cameras import look_at

    _images(root, n, size=(16, 12))
    views = [
        (f"{i:04d}.png", look_at([np.cos(i), np.sin(i), 1.0], [0, 0, 0]).numpy()) for i in range(n)
    ]
    write_colmap_text(root / "sparse" / "0", ("PINHOLE", 16, 12, [14.0, 14.0, 8.2, 5.9]), views)
    return root


def test_colmap_skip_missing(tmp_path, caplog):
    root = _tiny_colmap(tmp_path / "c", n=4)
    (root / "images" / "0002.png").unlink()
    with pytest.raises(
        DatasetError, match=r"1 of 4 images named in the model are missing .*0002\.png"
    ):
        load_scene(root)
    with caplog.at_level("WARNING", logger="triags.data"):
        s = load_scene(root, skip_missing=True)
    assert "skipped 1 of 4 images of the model missing from" in caplog.text
    assert [c.name for c in s.cameras] == ["0000.png", "0001.png", "0003.png"]
    for i in (0, 1, 3):
        (root / "images" / f"{i:04d}.png").unlink()
    with pytest.raises(DatasetError, match=r"4 of 4 images named in the model are missing"):
        load_scene(root, skip_missing=True)


# -- the option through the pipeline and the command line -------------------------------------
def test_skip_missing_from_the_command_line_reaches_the_config(tmp_path, monkeypatch):
    import triags.app.pipeline as pipeline
    from triags.app.cli import main

    root = _scene(tmp_path / "gaps", n=6)
    (root / "images" / "0001.png").unlink()
    seen = []

    def stop(scene_path, cfg):
        seen.append(cfg)
        raise DatasetError("stopped by the test")

    monkeypatch.setattr(pipeline, "prepare_scene", stop)
    for i, flags in enumerate(([], ["--skip-missing"])):
        argv = ["train", str(root), "-o", str(tmp_path / f"run{i}"), "--device", "cpu", "--quiet"]
        assert main(argv + flags) == 2
    assert [c.skip_missing for c in seen] == [False, True]


def test_prepare_scene_hands_skip_missing_only_to_readers_that_take_it(tmp_path):
    from triags.app.pipeline import prepare_scene
    from triags.train.config import TrainConfig

    root = _scene(tmp_path / "gaps", n=6)
    (root / "images" / "0001.png").unlink()
    with pytest.raises(DatasetError, match="1 of 6 images are missing"):
        prepare_scene(root, TrainConfig(downscale=1))
    assert len(prepare_scene(root, TrainConfig(downscale=1, skip_missing=True)).cameras) == 5
    # a Blender scene: its reader has no such option, and is not handed one
    blender = tmp_path / "blender"
    _images(blender, 3, folder="train")
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"] = [
        {**f, "file_path": f"./train/{i:04d}"} for i, f in enumerate(meta["frames"][:3])
    ]
    (blender / "transforms_train.json").write_text(json.dumps(meta))
    s = prepare_scene(blender, TrainConfig(downscale=1, skip_missing=True))
    assert s.format == "blender" and len(s.cameras) == 3
