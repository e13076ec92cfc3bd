import torch

from tests.helpers.cameras import ring_cameras
from tests.helpers.planes import camera_normal, plane_depth, plane_texture
from triags.losses.multiview import (
    MultiViewConfig,
    multiview_losses,
    ncc_homography_loss,
    sample_depth,
)

NW = (
    torch.tensor([0.2, -0.1, 1.0], dtype=torch.float64)
    / torch.tensor([0.2, -0.1, 1.0]).norm().item()
)
OFF = 0.05


def _views():
    cams = ring_cameras(n=5, spread_deg=20.0, width=80, height=60, f=80.0)
    D = [plane_depth(c, NW, OFF) for c in cams]
    G = [plane_texture(c, NW, OFF) for c in cams]
    N = [camera_normal(c, NW) for c in cams]
    return cams, D, G, N


def test_sample_depth_exact_on_planes_and_gates_holes():
    cams, D, _, _ = _views()
    uv = torch.tensor([[10.3, 7.9], [40.0, 30.0], [70.2, 50.1]], dtype=torch.float64)
    z, ok = sample_depth(D[0], uv)
    exact = plane_depth_at(cams[0], uv)
    assert ok.all() and torch.allclose(z, exact, rtol=1e-12)
    hole = D[0].clone()
    hole[29:31, 39:41] = 0
    _, ok = sample_depth(hole, uv)
    assert ok.tolist() == [True, False, True]


def plane_depth_at(cam, uv):
    from triags.cameras import backproject_depth

    X1 = backproject_depth(torch.ones(len(uv), dtype=torch.float64), cam.K, cam.viewmat, uv)
    C = cam.center
    return (OFF - NW @ C) / ((X1 - C) @ NW)


def test_geo_loss_zero_for_exact_depth_and_grows_with_error():
    cams, D, G, N = _views()
    ref = {"median_depth": D[2][..., None], "normal": N[2]}
    nb = {"median_depth": D[3][..., None]}
    geo, ncc, info = multiview_losses(cams[2], ref, cams[3], nb, G[2], G[3])
    assert info["n_geo"] > 0.8 * 80 * 60
    assert info["error"][info["mask"]].max() < 1e-6
    assert float(geo) < 1e-8
    errs = []
    for s in (1.005, 1.01, 1.02):
        d = (D[2] * s).requires_grad_(True)
        geo_s, _, info_s = multiview_losses(
            cams[2], {"median_depth": d, "normal": N[2]}, cams[3], nb
        )
        errs.append(info_s["error"][info_s["mask"]].mean().item())
        geo_s.backward()
        assert d.grad.abs().sum() > 0
    assert errs[0] > 0.01 and errs[0] < errs[1] < errs[2]
    # the error is first-order in the depth error
    assert abs(errs[1] / errs[0] - 2.0) < 0.2
    assert abs(float(geo_s.detach()) - 0.03 * info_s["geo_raw"]) < 1e-9


def test_ncc_homography_aligns_patches_only_with_the_right_plane():
    cams, D, G, N = _views()
    cfg = MultiViewConfig()
    rows, cols = torch.meshgrid(torch.arange(8, 52, 3), torch.arange(8, 72, 3), indexing="ij")
    pix = torch.stack([cols.reshape(-1), rows.reshape(-1)], -1)
    w = torch.ones(len(pix), dtype=torch.float64)
    good, n_good = ncc_homography_loss(cams[1], D[1], N[1], cams[3], G[1], G[3], pix, w, cfg)
    bad, n_bad = ncc_homography_loss(cams[1], D[1] * 1.15, N[1], cams[3], G[1], G[3], pix, w, cfg)
    assert n_good > 0.9 * len(pix)
    assert float(good) < 0.01
    assert float(bad) > 5 * float(good)
    # gradient reaches depth and normal through the homography
    d = D[1].clone().mul(1.05).requires_grad_(True)
    n = N[1].clone().requires_grad_(True)
    loss, _ = ncc_homography_loss(cams[1], d, n, cams[3], G[1], G[3], pix, w, cfg)
    loss.backward()
    assert d.grad.abs().sum() > 0 and n.grad.abs().sum() > 0


def test_ncc_with_a_double_resolution_grey_image():
    """PGSR's ncc_scale: grey images at 2x the render size give the same alignment."""
    cams, D, _, N = _views()
    big = [c.scaled(0.5) for c in cams]
    Gb = [plane_texture(c, NW, OFF) for c in big]
    pix = torch.tensor([[20, 20], [40, 30], [60, 40]])
    w = torch.ones(3, dtype=torch.float64)
    loss, n = ncc_homography_loss(
        cams[1], D[1], N[1], cams[3], Gb[1], Gb[3], pix, w, MultiViewConfig()
    )
    assert n == 3 and float(loss) < 0.01
