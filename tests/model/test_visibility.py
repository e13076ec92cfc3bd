"""Free-space pruning against exact depth maps of a ground plane and a box top."""

import pytest
import torch

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import plane_depth, rect_occluder_depth
from triags.model.visibility import contradicted

UP = (0.0, 0.0, 1.0)


def _grid(z, half, n=9):
    t = torch.linspace(-half, half, n, dtype=torch.float64)
    x, y = torch.meshgrid(t, t, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1), torch.full((n * n,), z, dtype=x.dtype)], -1)


@pytest.fixture(scope="module")
def cams():
    return ring_cameras(n=8, radius=3.0, elev=2.0, spread_deg=360, width=80, height=60)


def test_floaters_over_the_ground_are_seen_through_and_the_ground_is_not(cams):
    ground = _grid(0.0, 0.5)
    floaters = _grid(0.3, 0.3, 4)
    one = floaters[5]  # opaque in view 0: it is that view's surface there

    def depth(cam):
        d = plane_depth(cam, UP, 0.0)
        if cam.uid == 0:
            d = rect_occluder_depth(cam, d, one.tolist(), 0.03, UP)
        return d

    mask, st = contradicted(torch.cat([ground, floaters]), cams, depth)
    g, f = mask[: len(ground)], mask[len(ground) :]
    assert not g.any()
    assert (st["supporting"][: len(ground)] == 8).all()  # every view sees the ground there
    assert f.all()
    assert st["supporting"][len(ground) + 5] == 1 and st["contradicting"][len(ground) + 5] == 7
    assert (st["contradicting"][len(ground) :] >= 6).all()


def test_a_centre_on_a_silhouette_is_not_contradicted_by_the_background_beside_it(cams):
    top = _grid(0.3, 0.2, 9)  # the top face of a box, its rim included

    def depth(cam):
        return rect_occluder_depth(cam, plane_depth(cam, UP, 0.0), (0.0, 0.0, 0.3), 0.2, UP)

    mask, st = contradicted(top, cams, depth)
    assert not mask.any()
    # a single-pixel test would count views whose rim pixel shows the ground behind
    _, st1 = contradicted(top, cams, depth, window=1)
    assert st1["contradicting"].sum() > 0 and st["contradicting"].sum() < st1["contradicting"].sum()


def test_min_views_and_empty_pixels(cams):
    floaters = _grid(0.3, 0.3, 4)

    def empty(cam):
        return torch.zeros(cam.height, cam.width, dtype=torch.float64)

    mask, st = contradicted(floaters, cams, empty)
    assert not mask.any() and st["contradicting"].sum() == 0 and st["supporting"].sum() == 0
    mask, _ = contradicted(floaters, cams[:1], lambda c: plane_depth(c, UP, 0.0))
    assert not mask.any()  # one contradicting view is not enough (min_views=2)
    mask, _ = contradicted(floaters, cams[:2], lambda c: plane_depth(c, UP, 0.0))
    assert mask.all()


@pytest.mark.parametrize(
    "kw, match",
    [({"window": 2}, "window"), ({"rel_tol": 0.0}, "rel_tol")],
)
def test_bad_arguments_name_themselves(cams, kw, match):
    with pytest.raises(ValueError, match=match):
        contradicted(torch.zeros(3, 3), cams, lambda c: None, **kw)
    with pytest.raises(ValueError, match="means"):
        contradicted(torch.zeros(3), cams, lambda c: None)
