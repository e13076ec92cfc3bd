import pytest

from tests.helpers.cameras import ring_cameras
from triags.cameras import Camera
from triags.errors import ConfigError, DatasetError
from triags.losses.neighbors import load_neighbors, save_neighbors, select_neighbors


def _scaled(cams, s):
    out = []
    for c in cams:
        V = c.viewmat.clone()
        V[:3, 3] *= s
        out.append(Camera(K=c.K, viewmat=V, width=c.width, height=c.height, name=c.name, uid=c.uid))
    return out


def test_nearest_first_and_angle_limit():
    cams = ring_cameras(n=9, spread_deg=80.0)  # 10 degrees apart
    nbs = select_neighbors(cams, extent=3.0, k=4, max_angle_deg=30.0, max_dist_rel=10.0)
    assert nbs[4][:2] in ([3, 5], [5, 3])  # the two adjacent views come first
    assert set(nbs[4]) == {2, 3, 5, 6}
    assert nbs[0] == [1, 2, 3]  # 8.3 degrees apart (the views look down): view 4 is at 33 degrees
    assert all(i not in nb for i, nb in enumerate(nbs))


def test_distances_relative_to_extent():
    cams = ring_cameras(n=7, spread_deg=30.0)
    a = select_neighbors(cams, extent=3.0, k=12, max_dist_rel=0.3)
    b = select_neighbors(_scaled(cams, 100.0), extent=300.0, k=12, max_dist_rel=0.3)
    assert a == b
    # chord between adjacent views: 2 r sin(2.5 deg) ~ 0.26 > 0.3 * 0.5
    tight = select_neighbors(cams, extent=0.5, k=12, max_dist_rel=0.3)
    assert all(len(nb) == 0 for nb in tight)
    # a duplicate camera (distance 0) is never its own neighbour
    dup = select_neighbors(cams + [cams[0]], extent=3.0)
    assert 7 not in dup[0]


def test_save_load_roundtrip(tmp_path):
    cams = ring_cameras(n=5)
    nbs = select_neighbors(cams, extent=3.0, k=2)
    p = tmp_path / "sub" / "neighbors.json"
    save_neighbors(str(p), nbs, cams)
    assert load_neighbors(str(p), cams) == nbs
    with pytest.raises(DatasetError, match="different views"):
        load_neighbors(str(p), cams[:4])
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(DatasetError, match="bad.json"):
        load_neighbors(str(tmp_path / "bad.json"), cams)
    with pytest.raises(ConfigError):
        select_neighbors(cams, extent=0.0)
