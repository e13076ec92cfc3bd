"""Initial points along the training rays: each lies on a pixel's ray, between the view's
nearest SfM depth and 1.5x its farthest, coloured with that pixel."""

import numpy as np
import torch

from tests.helpers.cameras import sphere_cameras
from triags.cameras import project
from triags.model.init import ray_points


def test_ray_points_lie_on_pixel_rays_within_the_sfm_depth_range():
    cams = sphere_cameras(np.random.default_rng(0), 4, 3.0, 32, 24, 30.0, offset=(1.0, 0.5))
    rng = np.random.default_rng(1)
    sfm = rng.normal(scale=0.3, size=(200, 3))
    images = {c.uid: rng.random((24, 32, 3)) for c in cams}
    pts, cols = ray_points(cams, sfm, lambda c: images[c.uid], 42, np.random.default_rng(2))
    assert pts.shape == (42, 3) and cols.shape == (42, 3)
    # 42 over 4 views: 11, 11, 10, 10, in camera order
    start = 0
    for cam, m in zip(cams, (11, 11, 10, 10)):
        p = torch.from_numpy(pts[start : start + m])
        uv, z = project(p, cam.K.double(), cam.viewmat.double())
        # on a pixel centre's ray, so it projects back to a pixel centre
        frac = uv.numpy() - np.floor(uv.numpy())
        np.testing.assert_allclose(frac, 0.5, atol=1e-6)
        _, zs = project(torch.from_numpy(sfm), cam.K.double(), cam.viewmat.double())
        lo, hi = np.percentile(zs.numpy(), [2, 98])
        assert (z.numpy() >= lo - 1e-9).all() and (z.numpy() <= 1.5 * hi + 1e-9).all()
        ix, iy = np.floor(uv.numpy()).astype(int).T
        np.testing.assert_allclose(cols[start : start + m], images[cam.uid][iy, ix])
        start += m
    empty, _ = ray_points(cams, sfm, lambda c: images[c.uid], 0, rng)
    assert empty.shape == (0, 3)
