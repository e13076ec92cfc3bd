"""Small synthetic scenes shared by the data tests (made once per session, read-only)."""

import pytest

from triags.data.synthetic import make_scene


@pytest.fixture(scope="session")
def dtu_scene(tmp_path_factory):
    """16 views at 80x60 of the DTU-like layout (COLMAP text + DTU files)."""
    return make_scene(
        tmp_path_factory.mktemp("syn") / "dtu",
        layout="dtu",
        seed=3,
        width=80,
        height=60,
        n_views=16,
        n_sparse_points=600,
        n_gt_points=20000,
    )


@pytest.fixture(scope="session")
def blender_scene(tmp_path_factory):
    """8 train + 4 test views at 48x40 of the Blender-like layout."""
    return make_scene(
        tmp_path_factory.mktemp("syn") / "blender",
        layout="blender",
        seed=5,
        width=48,
        height=40,
        n_views=8,
        n_test=4,
        n_gt_points=20000,
    )
