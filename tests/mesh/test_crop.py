"""The crop box: parsing, ``auto`` from the cameras and SfM points, and its use in fusion."""

from __future__ import annotations

import numpy as np
import pytest

from tests.helpers.cameras import camera_at, ring_cameras
from triags.errors import ConfigError
from triags.mesh.crop import CropBox, auto_crop, parse_crop


def test_parse_crop_forms_and_errors():
    assert parse_crop(None) is None and parse_crop("none") is None
    assert parse_crop("auto") == "auto"
    assert parse_crop("-1,-2,-3,1,2,3") == [-1.0, -2.0, -3.0, 1.0, 2.0, 3.0]
    assert parse_crop([0, 0, 0, 1, 1, 1]) == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    with pytest.raises(ConfigError, match="six numbers"):
        parse_crop("1,2,3")
    with pytest.raises(ConfigError, match="every max must exceed its min"):
        parse_crop("0,0,0,1,-1,1")


def test_auto_crop_keeps_the_object_and_drops_the_far_background():
    rng = np.random.default_rng(0)
    cams = ring_cameras(n=12, radius=3.0, elev=1.0, spread_deg=360, width=64, height=48, f=60.0)
    obj = rng.uniform(-0.4, 0.4, (600, 3))
    # a far wall on one side (each camera sees it only at the edge, or behind it) and sky points
    wall = np.stack([np.full(300, 6.0), rng.uniform(-5, 5, 300), rng.uniform(-1, 4, 300)], -1)
    sky = rng.normal(size=(100, 3)) * 20 + np.array([0, 0, 30])
    box = auto_crop(cams, np.concatenate([obj, wall, sky]))
    assert box.source == "auto"
    assert box.contains(obj).mean() > 0.95
    assert box.contains(wall).mean() < 0.05 and not box.contains(sky).any()
    # tight: the box is at most ~1.5x the object's size on every axis
    assert np.all(box.hi - box.lo < 1.5 * 0.8 + 1e-9)


def test_auto_crop_falls_back_when_no_point_is_central():
    # cameras at the centre of a room looking outward: every wall point is central to few
    cams = []
    for i in range(12):
        a = 2 * np.pi * i / 12
        eye = (0.1 * np.cos(a), 0.1 * np.sin(a), 0.0)
        cams.append(camera_at(eye, (4 * np.cos(a), 4 * np.sin(a), 0.0), uid=i, f=30.0))
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 2 * np.pi, 2000)
    room = np.stack([4 * np.cos(a), 4 * np.sin(a), rng.uniform(-1, 1, 2000)], -1)
    far = rng.normal(size=(50, 3)) * 200  # stray far points must not blow the box up
    box = auto_crop(cams, np.concatenate([room, far]))
    assert box.contains(room).mean() > 0.8
    assert box.radius < 10  # a bounded box around what is near, not sky-sized


def test_box_properties():
    b = CropBox([0, 0, 0], [2, 2, 2])
    assert np.allclose(b.center, 1) and b.radius == pytest.approx(np.sqrt(3))
    assert b.contains(np.array([[1, 1, 1], [3, 1, 1]])).tolist() == [True, False]
