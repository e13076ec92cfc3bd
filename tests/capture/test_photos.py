"""Photo preparation for SfM: EXIF orientation, size bound, alpha and mask files, resume."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from triags.capture.photos import list_photos, prepare_photos
from triags.data.colmap import find_mask_file
from triags.errors import CaptureError


def _photo(path, w=40, h=30, orientation=None, rgba=False, seed=0):
    rng = np.random.default_rng(seed)
    arr = rng.integers(0, 255, (h, w, 4 if rgba else 3), dtype=np.uint8)
    if rgba:
        arr[..., 3] = 0
        arr[: h // 2, : w // 2, 3] = 255  # object: the top-left quarter
    im = Image.fromarray(arr)
    kw = {}
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        kw["exif"] = exif.tobytes()
    im.save(path, **kw)
    return arr


def test_exif_rotation_is_applied_and_the_tag_dropped(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    yy, xx = np.mgrid[0:30, 0:40]
    smooth = np.stack([xx * 6, yy * 8, 255 - xx * 6], -1).astype(np.uint8)
    exif = Image.Exif()
    exif[0x0112] = 6  # shown turned 90 degrees clockwise
    Image.fromarray(smooth).save(src / "a.jpg", exif=exif.tobytes(), quality=98)
    stored = np.asarray(Image.open(src / "a.jpg"), np.float32)
    prep = prepare_photos(list_photos(src), tmp_path / "out", max_size=0)
    with Image.open(prep.folder / "a.jpg") as im:
        assert im.size == (30, 40)
        assert im.getexif().get(0x0112) is None
        out = np.asarray(im, np.float32)
    want = np.rot90(stored, k=-1)  # clockwise
    assert np.abs(out - want).mean() < 3.0
    assert np.abs(out - np.rot90(stored, k=1)).mean() > 30.0


def test_long_side_bounded_and_scale_recorded(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _photo(src / "big.png", 200, 100)
    prep = prepare_photos(list_photos(src), tmp_path / "out", max_size=50)
    assert prep.names == ["big.png"]
    assert prep.sizes()["big.png"] == (50, 25)
    assert prep.scale["big.png"] == pytest.approx(0.25)


def test_alpha_becomes_a_mask(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _photo(src / "a.png", 40, 30, rgba=True)
    prep = prepare_photos(list_photos(src), tmp_path / "out", max_size=0)
    m = np.asarray(Image.open(prep.masks / "a.png.png")) > 127
    assert m[:15, :20].all() and not m[15:, :].any() and not m[:, 20:].any()
    with Image.open(prep.folder / "a.png") as im:
        assert im.mode == "RGB"


def test_mask_folder_names_and_invert(tmp_path):
    src, masks = tmp_path / "in", tmp_path / "masks"
    src.mkdir()
    masks.mkdir()
    _photo(src / "a.jpg", 40, 30)
    _photo(src / "b.jpg", 40, 30, seed=1)
    m = np.zeros((30, 40), np.uint8)
    m[5:10, 5:10] = 255
    Image.fromarray(m).save(masks / "a.png")  # same stem
    Image.fromarray(m).save(masks / "b.jpg.png")  # COLMAP's <name>.png
    assert find_mask_file(masks, "a.jpg") == masks / "a.png"
    assert find_mask_file(masks, "b.jpg") == masks / "b.jpg.png"
    prep = prepare_photos(list_photos(src), tmp_path / "out", max_size=0, masks=masks)
    got = np.asarray(Image.open(prep.masks / "a.jpg.png")) > 127
    assert got.sum() == 25
    inv = prepare_photos(
        list_photos(src), tmp_path / "out2", max_size=0, masks=masks, invert_masks=True
    )
    assert (np.asarray(Image.open(inv.masks / "b.jpg.png")) > 127).sum() == 30 * 40 - 25


def test_missing_mask_and_bad_mask_size_name_the_files(tmp_path):
    src, masks = tmp_path / "in", tmp_path / "masks"
    src.mkdir()
    masks.mkdir()
    _photo(src / "a.jpg")
    _photo(src / "b.jpg", seed=1)
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(masks / "a.png")
    with pytest.raises(CaptureError, match="no mask for photo b.jpg"):
        prepare_photos(list_photos(src), tmp_path / "out", masks=masks)
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(masks / "b.png")
    with pytest.raises(CaptureError, match=r"b.png: mask is 10x10 but its photo is 40x30"):
        prepare_photos(list_photos(src), tmp_path / "out", masks=masks)


def test_unreadable_photo_skipped_and_second_run_reuses_copies(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _photo(src / "a.jpg")
    _photo(src / "b.jpg", seed=1)
    (src / "broken.jpg").write_bytes(b"not a jpeg")
    prep = prepare_photos(list_photos(src), tmp_path / "out")
    assert prep.names == ["a.jpg", "b.jpg"]
    assert [s[0].endswith("broken.jpg") for s in prep.skipped] == [True]
    before = (prep.folder / "a.jpg").stat().st_mtime_ns
    again = prepare_photos(list_photos(src), tmp_path / "out")
    assert (again.folder / "a.jpg").stat().st_mtime_ns == before  # not rewritten
    _photo(src / "a.jpg", seed=5)  # the photo changed: its copy is redone
    prepare_photos(list_photos(src), tmp_path / "out")
    assert (prep.folder / "a.jpg").stat().st_mtime_ns != before


def test_no_readable_photo_names_the_files_and_why(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    (src / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(CaptureError) as e:
        prepare_photos(list_photos(src), tmp_path / "out")
    msg = str(e.value)
    assert msg.startswith(f"{src}: no readable photos among 1 input file: broken.jpg: ")
    assert "cannot decode" in msg
    for i in range(5):
        (src / f"x{i}.jpg").write_bytes(b"")
    with pytest.raises(CaptureError, match=r"among 6 input files: broken.jpg: .*\(and 3 more\)"):
        prepare_photos(list_photos(src), tmp_path / "out")


def test_name_collision_and_empty_folder(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _photo(src / "a.png")
    _photo(src / "a.tif")
    with pytest.raises(CaptureError, match="same name"):
        prepare_photos(list_photos(src), tmp_path / "out")
    with pytest.raises(CaptureError, match="not a folder of photos"):
        list_photos(tmp_path / "nope")
