"""Fixtures of the training tests: one intra-op thread, and a small analytic scene."""

import pytest
import torch

from tests.helpers.sphere import SphereScene


@pytest.fixture(autouse=True)
def _one_thread():
    """One intra-op thread: on a shared 2-core machine OpenMP spin-waits make the small ops
    here 10-20x slower with two threads under load; results do not depend on it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def sphere_scene():
    return SphereScene()
