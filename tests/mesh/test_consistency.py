"""Multi-view consistency at fusion: a depth map that its neighbours contradict (a surface
floating in front of the true one, seen by one view only) is dropped, the true surface kept."""

import numpy as np
import pytest

from tests.helpers.cameras import sphere_cameras
from tests.helpers.sphere import sphere_hits
from triags.errors import ConfigError
from triags.losses.neighbors import select_neighbors
from triags.mesh.consistency import agreement, consistent_masks
from triags.mesh.tsdf import clean_mesh, fuse, mesh_bounds

R = 0.5
W, H, F = 64, 48, 60.0


def _depth(cam, r=R):
    t, _, hit = sphere_hits(cam, r)
    return np.where(hit, t, 0.0)


def _setup():
    cams = sphere_cameras(np.random.default_rng(1), 20, 2.0, W, H, F, offset=(2.0, -1.0))
    depths = [_depth(c) for c in cams]
    bad = 5
    # view 5 sees a sphere 20% larger: a surface 0.1 in front of the truth no other view has
    depths[bad] = _depth(cams[bad], 1.2 * R)
    return cams, depths, bad


def test_a_neighbour_confirms_exact_depth_and_not_a_shifted_one():
    cams, depths, bad = _setup()
    nb = select_neighbors(cams, 4.0, k=4)
    j = nb[0][0]
    ok = agreement(cams[0], depths[0], cams[j], depths[j], 0.01)
    # the sphere's pixels that view j also sees agree; some fall outside j's view or behind
    # its silhouette, so not all
    assert ok.sum() > 0.5 * (depths[0] > 0).sum()
    assert not (ok & (depths[0] == 0)).any()
    # 5% too far: a handful of silhouette pixels meet the neighbour's far side (measured 4)
    shifted = agreement(cams[0], 1.05 * depths[0], cams[j], depths[j], 0.01)
    assert shifted.sum() < 0.02 * ok.sum()


def test_the_filter_drops_an_inconsistent_view_and_fusion_loses_its_surface():
    cams, depths, bad = _setup()
    nb = select_neighbors(cams, 4.0, k=8, max_angle_deg=90, max_dist_rel=2.0)
    # 2%: nearest-pixel lookups on a sphere this coarse (64x48) miss 1% near silhouettes
    masks = consistent_masks(cams, depths, nb, rel_tol=0.02, min_views=2)
    kept = [m.sum() / max((d > 0).sum(), 1) for m, d in zip(masks, depths)]
    assert kept[bad] < 0.02  # measured 0.0
    assert min(k for i, k in enumerate(kept) if i != bad) > 0.5  # measured 0.61-1.0

    params = mesh_bounds(cams, center=[0, 0, 0], object_radius=1.2 * R, resolution=64)

    def radii(ds):
        m = clean_mesh(fuse([(c, d, None) for c, d in zip(cams, ds)], params), num_cluster=5)
        return np.linalg.norm(np.asarray(m.vertices), axis=1)

    raw = radii(depths)
    filtered = radii([np.where(m, d, 0.0) for m, d in zip(masks, depths)])
    # unfiltered, pieces of the injected surface (radius 0.6) survive the other 19 views'
    # averaging (measured 96 vertices); filtered, nothing beyond the sphere's voxel-scale error
    assert (raw > 0.57).sum() > 40
    assert (filtered > 0.57).mean() == 0.0
    assert np.median(np.abs(filtered - R)) < 0.01


def test_bad_arguments_are_clear():
    cams, depths, _ = _setup()
    with pytest.raises(ConfigError, match="min_views"):
        consistent_masks(cams, depths, [[]] * len(cams), min_views=0)
    with pytest.raises(ValueError, match="depth maps"):
        consistent_masks(cams, depths[:3], [[]] * len(cams))
