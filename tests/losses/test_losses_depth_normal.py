import pytest
import torch

from tests.helpers.cameras import camera_at
from tests.helpers.planes import camera_normal, plane_depth
from triags.losses.depth_normal import depth_normal_loss, depth_to_normal


def _plane_view():
    cam = camera_at((2.0, 1.0, 2.5), width=48, height=40)
    nw = torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)
    nw = nw / nw.norm()
    return cam, nw, plane_depth(cam, nw, 0.1)


def test_depth_to_normal_plane_faces_camera():
    cam, nw, D = _plane_view()
    n = depth_to_normal(D[..., None], cam.K)
    n_true = camera_normal(cam, nw)
    inner = (n[1:-1, 1:-1] * n_true[1:-1, 1:-1]).sum(-1)
    assert torch.allclose(inner, torch.ones_like(inner), atol=1e-9)
    assert (n[0] == 0).all() and (n[:, -1] == 0).all()
    assert (n[1:-1, 1:-1, 2] < 0).all()  # toward the camera


def test_depth_normal_loss_values_and_gradient():
    cam, nw, D = _plane_view()
    n_true = camera_normal(cam, nw)
    H, W = D.shape
    border = 1.0 - (H - 2) * (W - 2) / (H * W)  # border pixels have n_d = 0, error 1
    loss = depth_normal_loss(n_true, D, D, cam.K)
    assert abs(float(loss) - border) < 1e-9
    # a wrong normal costs more; masking the border removes its contribution
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[1:-1, 1:-1] = True
    assert float(depth_normal_loss(n_true, D, D, cam.K, mask=mask)) < 1e-9
    flipped = depth_normal_loss(-n_true, D, D, cam.K, mask=mask)
    assert abs(float(flipped) - 2.0) < 1e-9
    # 0.4 / 0.6 split between expected and median depth
    Dbump = D.clone()
    Dbump[10:20, 10:20] *= 1.05
    l_e = depth_normal_loss(n_true, Dbump, D, cam.K, mask=mask)
    l_m = depth_normal_loss(n_true, D, Dbump, cam.K, mask=mask)
    assert abs(float(l_m) / float(l_e) - 1.5) < 1e-6
    d = Dbump.clone().requires_grad_(True)
    depth_normal_loss(n_true, d, d, cam.K).backward()
    assert d.grad.abs().sum() > 0


@pytest.mark.parametrize("use_mask", [False, True])
def test_fused_depth_normal_matches_pytorch(use_mask):
    """The C++ depth-normal errors (value and analytic gradients into the normal and both depth
    maps) equal the autograd definition, including empty (zero) depth where no normal exists."""
    g = torch.Generator().manual_seed(5)
    H, W = 30, 44
    K = torch.tensor([[50.0, 0.4, 21.7], [0.0, 52.0, 15.2], [0.0, 0.0, 1.0]])
    n = torch.nn.functional.normalize(torch.randn(H, W, 3, generator=g), dim=-1)
    n[..., 2] = -n[..., 2].abs()
    d = 2 + 0.1 * torch.rand(H, W, 1, generator=g)
    md = 2 + 0.1 * torch.rand(H, W, 1, generator=g)
    md[4:9, 6:12] = 0.0  # background: degenerate cross products
    mask = (torch.rand(H, W, generator=g) > 0.3) if use_mask else None
    ins = [t.clone().requires_grad_(True) for t in (n, d, md)]
    ref = depth_normal_loss(*ins, K, mask=mask, fused=False)
    ours = depth_normal_loss(*ins, K, mask=mask, fused=True)
    assert float(ours.detach()) == pytest.approx(float(ref.detach()), abs=1e-6)
    for a, b in zip(torch.autograd.grad(ref, ins), torch.autograd.grad(ours, ins)):
        assert float((a - b).abs().max() / a.abs().max()) < 1e-4


def test_kept_ray_maps_follow_the_intrinsics():
    """The per-step ray maps are kept per intrinsics: a second camera, or a changed focal
    length, must get its own map, never the last one's."""
    from triags.losses.depth_normal import _camera_rays, depth_to_points_camera

    like = torch.zeros(1, dtype=torch.float32)
    Ks = [
        torch.tensor([[50.0, 0, 24.0], [0, 52.0, 20.0], [0, 0, 1]]),
        torch.tensor([[61.0, 0.5, 23.0], [0, 60.0, 21.5], [0, 0, 1]]),
    ]
    for K in Ks * 3 + [Ks[0] * torch.tensor([[1.1], [1.1], [1.0]])]:
        want = depth_to_points_camera(torch.ones(40, 48), K)
        assert torch.equal(_camera_rays(K, 40, 48, like), want)
    assert _camera_rays(Ks[0], 20, 24, like).shape == (20, 24, 3)
