"""COLMAP reader: binary/text, layouts, split, downscale, undistortion, and every bad input."""

import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

from tests.helpers.datasets import copy_scene
from triags.cameras import look_at, project
from triags.data import load_scene
from triags.data.colmap import write_colmap_text
from triags.errors import DatasetError


def _tiny_colmap(
    root, camera=("PINHOLE", 16, 12, [14.0, 14.0, 8.2, 5.9]), n=3, size=None, points=True
):
    """n views of a 16x12 noise image looking at the origin; returns root."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    w, h = size or camera[1:3]
    views = []
    for i in range(n):
        name = f"im{i:02d}.png"
        Image.fromarray((rng.random((h, w, 3)) * 255).astype(np.uint8)).save(root / "images" / name)
        views.append((name, look_at([np.cos(i), np.sin(i), 1.0], [0, 0, 0]).numpy()))
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]) if points else None
    tracks = [[(0, np.array([8.0, 6.0])), (1, np.array([8.0, 6.0]))]] * 2 if points else None
    write_colmap_text(root / "sparse" / "0", camera, views, pts, np.full((2, 3), 0.5), tracks)
    return root


def _to_binary(root, classic=True):
    """Rewrite ``root/sparse/0`` as a binary model, by default the classic three-file one
    (pycolmap also writes rigs.bin and frames.bin); returns (model folder, reconstruction)."""
    model = root / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    for f in model.iterdir():
        f.unlink()
    rec.write_binary(str(model))
    if classic:
        for f in ("rigs.bin", "frames.bin"):
            (model / f).unlink(missing_ok=True)
    return model, rec


def test_text_and_binary_models_agree(dtu_scene, tmp_path):
    root = copy_scene(dtu_scene, tmp_path / "bin")
    _to_binary(root, classic=False)
    a, b = load_scene(dtu_scene, format="colmap"), load_scene(root, format="colmap")
    for ca, cb in zip(a.train_cameras, b.train_cameras):
        assert ca.name == cb.name
        torch.testing.assert_close(ca.K, cb.K)
        torch.testing.assert_close(ca.viewmat, cb.viewmat, atol=1e-12, rtol=0)
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)
    np.testing.assert_allclose(a.point_colors, b.point_colors)


def test_model_in_sparse_root_and_simple_pinhole(tmp_path):
    root = _tiny_colmap(tmp_path / "s", camera=("SIMPLE_PINHOLE", 16, 12, [14.0, 7.5, 6.5]))
    for f in (root / "sparse" / "0").iterdir():
        f.rename(root / "sparse" / f.name)
    (root / "sparse" / "0").rmdir()
    s = load_scene(root)
    np.testing.assert_allclose(
        s.train_cameras[0].K.numpy(), [[14, 0, 7.5], [0, 14, 6.5], [0, 0, 1]]
    )
    assert s.points.shape == (2, 3)


def test_eval_split_every_8th_and_uids(dtu_scene):
    s = load_scene(dtu_scene, eval_split=True)
    names = sorted(c.name for c in s.cameras)
    assert [c.name for c in s.test_cameras] == names[::8]
    assert [c.uid for c in s.train_cameras] == list(range(14))
    assert [c.uid for c in s.test_cameras] == [14, 15]
    centres = torch.stack([c.center for c in s.train_cameras])
    assert s.extent == pytest.approx(1.1 * (centres - centres.mean(0)).norm(dim=1).max().item())


def test_downscale_scales_intrinsics_and_images(dtu_scene):
    full, half = load_scene(dtu_scene), load_scene(dtu_scene, downscale=2)
    cf, ch = full.train_cameras[4], half.train_cameras[4]
    assert (ch.width, ch.height) == (40, 30)
    np.testing.assert_allclose(ch.K.numpy()[:2], cf.K.numpy()[:2] / 2)
    img = half.image(ch)
    assert img.shape == (30, 40, 3)
    box = full.image(cf).reshape(30, 2, 40, 2, 3).mean((1, 3))
    assert (img - box).abs().mean() < 0.04  # a resize of the same picture
    # a sparse point projects to the same relative place at both scales
    p = torch.from_numpy(full.points[:20]).double()
    uv_f, _ = project(p, cf.K, cf.viewmat)
    uv_h, _ = project(p, ch.K, ch.viewmat)
    torch.testing.assert_close(uv_h, uv_f / 2)
    # a camera asked at another size gets the picture at that size
    assert full.image(cf.scaled(4)).shape == (15, 20, 3)


def test_image_cache_is_lazy_and_bounded(dtu_scene):
    s = load_scene(dtu_scene, cache_bytes=3 * 80 * 60 * 3 * 4)
    assert len(s._cache) == 0  # nothing decoded at load time
    a = s.image(s.train_cameras[0])
    assert s.image(s.train_cameras[0]) is a
    for c in s.train_cameras[1:6]:
        s.image(c)
    assert len(s._cache) == 3 and s._cache.nbytes <= s.cache_bytes
    assert s.image(s.train_cameras[0]) is not a  # evicted, decoded again
    torch.testing.assert_close(s.image(s.train_cameras[0]), a)


@pytest.mark.parametrize(
    "model,params",
    [
        ("OPENCV", [70.0, 72.0, 47.3, 35.6, -0.25, 0.06, 0.002, -0.001]),
        ("SIMPLE_RADIAL", [70.0, 47.3, 35.6, -0.2]),
        ("RADIAL", [70.0, 47.3, 35.6, -0.2, 0.04]),
        ("FULL_OPENCV", [70.0, 72.0, 47.3, 35.6, -0.25, 0.06, 0.002, -0.001, 0.01, 0.0, 0.0, 0.0]),
    ],
)
def test_distorted_camera_is_undistorted(tmp_path, caplog, model, params):
    """Dots drawn at the distorted projections of 3D points land, after undistortion, at the
    pinhole projections through the undistorted K."""
    W, H = 96, 72
    cam = pycolmap.Camera(model=model, width=W, height=H, params=params, camera_id=1)
    V = np.eye(4)
    grid = np.array([[x, y, 2.0] for x in (-0.9, -0.3, 0.3, 0.9) for y in (-0.6, 0.0, 0.6)])
    uv_d = cam.img_from_cam(grid)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    img = np.zeros((H, W))
    for u, v in uv_d:
        img += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.2**2))
    root = tmp_path / "opencv"
    (root / "images").mkdir(parents=True)
    Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8)).convert("RGB").save(
        root / "images" / "a.png"
    )
    write_colmap_text(root / "sparse" / "0", (model, W, H, params), [("a.png", V)])
    with caplog.at_level("INFO", logger="triags.data"):
        s = load_scene(root)
    assert "undistorted to PINHOLE" in caplog.text
    c = s.train_cameras[0]
    out = s.image(c)[..., 0].numpy()
    assert out.shape == (c.height, c.width)
    uv_p, _ = project(torch.from_numpy(grid), c.K, c.viewmat)
    yy, xx = np.mgrid[0 : c.height, 0 : c.width] + 0.5
    errs = []
    for u, v in uv_p.numpy():
        win = (np.abs(xx - u) < 3) & (np.abs(yy - v) < 3)
        wgt = out * win
        if wgt.sum() < 1e-3 or not (3 < u < c.width - 3 and 3 < v < c.height - 3):
            continue
        errs.append(np.hypot((wgt * xx).sum() / wgt.sum() - u, (wgt * yy).sum() / wgt.sum() - v))
    assert len(errs) >= 8
    assert max(errs) < 0.35
    # the raw image is visibly distorted: its corner dot is far from the pinhole position
    assert np.linalg.norm(uv_d[0] - uv_p.numpy()[0]) > 2.0
    # downscaling composes with undistortion
    c2 = load_scene(root, downscale=2).train_cameras[0]
    assert (c2.width, c2.height) == (round(c.width / 2), round(c.height / 2))
    np.testing.assert_allclose(c2.K.numpy()[0], c.K.numpy()[0] * c2.width / c.width)


def test_fisheye_is_a_clear_error(tmp_path):
    root = _tiny_colmap(
        tmp_path / "f", camera=("OPENCV_FISHEYE", 16, 12, [14, 14, 8, 6, 0.01, 0.0, 0.0, 0.0])
    )
    with pytest.raises(DatasetError, match="fisheye model OPENCV_FISHEYE.*not supported"):
        load_scene(root)


# -- bad input ---------------------------------------------------------------------------------
def test_missing_folder_and_unknown_layout(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_scene(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the scene layout"):
        load_scene(tmp_path / "empty")
    with pytest.raises(DatasetError, match="unknown scene format"):
        load_scene(tmp_path / "empty", format="llff")
    (tmp_path / "empty" / "sparse").mkdir()
    with pytest.raises(DatasetError, match="holds no COLMAP model"):
        load_scene(tmp_path / "empty")


def test_missing_images(tmp_path):
    root = _tiny_colmap(tmp_path / "m", n=4)
    (root / "images" / "im01.png").unlink()
    (root / "images" / "im03.png").unlink()
    with pytest.raises(DatasetError, match=r"2 of 4 images .* missing .*im01\.png, im03\.png"):
        load_scene(root)


def test_mismatched_image_size(tmp_path):
    root = _tiny_colmap(tmp_path / "z", size=(20, 12))
    with pytest.raises(
        DatasetError,
        match=r"im00\.png: image is 20x12 but the COLMAP camera 1 "
        r"expects 16x12",
    ):
        load_scene(root)


def test_empty_model(tmp_path):
    root = _tiny_colmap(tmp_path / "e", n=0, points=False)
    with pytest.raises(DatasetError, match="no images"):
        load_scene(root)


def test_incomplete_model(tmp_path):
    root = _tiny_colmap(tmp_path / "i")
    (root / "sparse" / "0" / "points3D.txt").unlink()
    with pytest.raises(DatasetError, match=r"incomplete COLMAP model, missing points3D"):
        load_scene(root)


def test_non_finite_pose(tmp_path):
    root = _tiny_colmap(tmp_path / "n")
    model, _ = _to_binary(root)
    data = bytearray((model / "images.bin").read_bytes())
    # second image record: skip the count and the first record (id, q, t, camera, name, points)
    pos = 8
    pos += 4 + 56 + 4
    pos = data.index(b"\0", pos) + 1
    n2d = int.from_bytes(data[pos : pos + 8], "little")
    pos += 8 + 24 * n2d
    assert int.from_bytes(data[pos : pos + 4], "little") == 2
    data[pos + 4 + 32 : pos + 4 + 40] = np.float64(np.nan).tobytes()  # tvec x
    (model / "images.bin").write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"im01\.png.*non-finite pose"):
        load_scene(root)
    # a text model that cannot be parsed names the folder
    (model / "images.bin").unlink()
    for f in ("cameras", "points3D"):
        (model / f"{f}.bin").unlink()
    _tiny_colmap(tmp_path / "n")
    txt = model / "images.txt"
    txt.write_text(txt.read_text().replace(" 1 im01.png", " x im01.png"))
    with pytest.raises(DatasetError, match=r"sparse/0: cannot parse the COLMAP txt model"):
        load_scene(root)


@pytest.mark.parametrize("which", ["cameras", "images", "points3D"])
def test_truncated_or_corrupt_binary(tmp_path, which):
    root = _tiny_colmap(tmp_path / "b")
    model, rec = _to_binary(root)
    assert len(load_scene(root).train_cameras) == 3
    p = model / f"{which}.bin"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 5])
    with pytest.raises(DatasetError, match=rf"{which}\.bin: truncated or corrupt"):
        load_scene(root)
    p.write_bytes(data + b"\x00" * 3)
    with pytest.raises(DatasetError, match=rf"{which}\.bin: corrupt binary file"):
        load_scene(root)
    # a text model next to the broken binary one is used instead
    rec.write_text(str(model))
    assert len(load_scene(root).train_cameras) == 3
