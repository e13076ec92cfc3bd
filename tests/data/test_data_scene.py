"""Scene defaults: centre and radius of inward- and forward-facing captures."""

import numpy as np
import pytest

from triags.cameras import Camera, look_at
from triags.data.scene import Scene
from triags.errors import DatasetError


def _scene(eyes, targets, pts):
    cams = [
        Camera(K=np.eye(3) * 50, viewmat=look_at(e, t).numpy(), width=10, height=10, name=str(i))
        for i, (e, t) in enumerate(zip(eyes, targets))
    ]
    return Scene("colmap", "/tmp", cams, [], pts, np.zeros_like(pts), np.zeros(3), {})


def test_inward_capture_centres_on_the_focus():
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    eyes = np.stack([3 * np.cos(a), 3 * np.sin(a), np.full_like(a, 1.0)], 1) + [0.5, -0.2, 0.1]
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 0.3 + [0.5, -0.2, 0.1]
    s = _scene(eyes, [[0.5, -0.2, 0.1]] * 12, pts)
    np.testing.assert_allclose(s.center, [0.5, -0.2, 0.1], atol=1e-9)
    assert s.radius == pytest.approx(np.percentile(np.linalg.norm(pts - s.center, axis=1), 90))


def test_forward_capture_centres_on_the_points():
    xs = np.linspace(-1, 1, 5)
    eyes = [[x, 0, 0] for x in xs]
    rng = np.random.default_rng(1)
    pts = rng.random((200, 3)) + [0, 0, 4.5]
    s = _scene(eyes, [[x, 0, 5] for x in xs], pts)  # parallel axes: no focus point
    np.testing.assert_allclose(s.center, np.median(pts, 0))


def test_scene_needs_training_views_and_matching_colours():
    with pytest.raises(DatasetError, match="no training views"):
        Scene("colmap", "/tmp", [], [], np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(3), {})
    cams = _scene([[0, 0, 0]], [[0, 0, 1]], np.zeros((2, 3))).train_cameras
    with pytest.raises(DatasetError, match="2 initial points but 1 colours"):
        Scene("colmap", "/tmp", cams, [], np.zeros((2, 3)), np.zeros((1, 3)), np.zeros(3), {})
