"""Fixtures of the rasterizer tests: the seeded scene and camera makers, as callables."""

import pytest

from tests.helpers.cameras import ring_pose
from tests.helpers.gaussians import random_gaussians


@pytest.fixture
def scene():
    return random_gaussians


@pytest.fixture
def camera():
    return ring_pose
