"""Input that used to be taken silently or to fail late: mixed image sizes under one DTU
calibration, a damaged PNG, EXIF-rotated photos, frames outside the scene folder, a one-view
scene, non-finite Gaussians in a PLY."""

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from tests.data.test_data_readers import _to_nerfstudio
from triags.data import load_scene
from triags.data.images import image_size, read_image
from triags.errors import DatasetError
from triags.model.ply import read_gaussian_ply


def _npz_only_copy(dtu_scene, root):
    """The synthetic DTU scene read through cameras.npz (no COLMAP model to fall back on)."""
    shutil.copytree(dtu_scene, root)
    shutil.rmtree(root / "sparse")
    return root


def test_dtu_cameras_npz_refuses_mixed_image_sizes(dtu_scene, tmp_path):
    root = _npz_only_copy(dtu_scene, tmp_path / "dtu")
    assert len(load_scene(root, format="dtu").train_cameras) == 16
    img = sorted((root / "images").iterdir())[5]
    Image.open(img).resize((40, 30)).save(img)
    with pytest.raises(DatasetError, match=r"images differ in size .* 40x30.*cameras\.npz"):
        load_scene(root, format="dtu")


def test_a_damaged_png_is_found_when_the_scene_loads(dtu_scene, tmp_path):
    root = _npz_only_copy(dtu_scene, tmp_path / "dtu")
    img = sorted((root / "images").iterdir())[3]
    data = bytearray(img.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 8] = bytes(
        255 - b for b in data[mid : mid + 8]
    )  # flip bytes in the pixel data
    img.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=rf"{img.name}: damaged or unreadable image"):
        load_scene(root, format="dtu")


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_exif_orientation_is_honoured_where_asked(tmp_path, suffix):
    """A phone photo stored landscape with 'rotate 90 degrees' (orientation 6) is portrait when
    oriented; calibrated scenes read the stored pixels, as COLMAP calibrates them."""
    a = np.zeros((20, 30, 3), np.uint8)
    a[:, :10] = 255  # the stored image's left third is white
    exif = Image.Exif()
    exif[0x0112] = 6
    p = tmp_path / f"phone{suffix}"
    Image.fromarray(a).save(p, exif=exif)
    assert image_size(p) == (30, 20) and read_image(p).shape == (20, 30, 3)
    assert image_size(p, orient=True) == (20, 30)
    img = read_image(p, orient=True)
    assert img.shape == (30, 20, 3)
    # orientation 6: the stored left edge becomes the top
    assert img[:8].mean() > 0.9 and img[-8:].mean() < 0.1


def test_nerfstudio_frames_outside_the_scene_folder_are_named(dtu_scene, tmp_path, caplog):
    ref = load_scene(dtu_scene, format="colmap")
    root = tmp_path / "ns"
    shutil.copytree(dtu_scene / "images", tmp_path / "elsewhere")
    root.mkdir()
    _to_nerfstudio(ref, root)
    meta = json.loads((root / "transforms.json").read_text())
    for fr in meta["frames"]:
        fr["file_path"] = fr["file_path"].replace("images/", "../elsewhere/")
    (root / "transforms.json").write_text(json.dumps(meta))
    with caplog.at_level("WARNING", logger="triags.data"):
        s = load_scene(root)
    assert len(s.cameras) == 16
    assert "16 frame(s) name images outside the scene folder" in caplog.text


def test_a_single_view_scene_is_warned_about(dtu_scene, tmp_path, caplog):
    ref = load_scene(dtu_scene, format="colmap")
    root = tmp_path / "one"
    shutil.copytree(dtu_scene / "images", root / "images")
    _to_nerfstudio(ref, root)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:1]
    (root / "transforms.json").write_text(json.dumps(meta))
    with caplog.at_level("WARNING", logger="triags.data"):
        s = load_scene(root)
    assert len(s.train_cameras) == 1
    assert "1 training view(s)" in caplog.text


def test_a_ply_with_nan_positions_is_refused_on_read(tmp_path):
    from plyfile import PlyData, PlyElement

    names = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
        + [f"scale_{i}" for i in range(3)]
        + [f"rot_{i}" for i in range(4)]
    )
    rec = np.zeros(5, dtype=[(n, "<f4") for n in names])
    rec["rot_0"] = 1.0
    rec["x"][2] = np.nan
    p = tmp_path / "gauss.ply"
    PlyData([PlyElement.describe(rec, "vertex")]).write(str(p))
    with pytest.raises(DatasetError, match=r"gauss\.ply: 1 of 5 Gaussians have non-finite means"):
        read_gaussian_ply(p)
