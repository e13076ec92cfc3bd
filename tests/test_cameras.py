"""The camera conventions: projection, back-projection, pixel centres, rotations."""

import math
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from triags.cameras import (
    Camera,
    backproject_depth,
    camera_center,
    camera_tensors,
    focus_point,
    look_at,
    pixel_centers,
    project,
    qvec_to_rotmat,
    rotmat_to_qvec,
)


def _cam(width=40, height=30, cx=17.3, cy=12.9):
    K = torch.tensor([[50.0, 0, cx], [0, 55.0, cy], [0, 0, 1]], dtype=torch.float64)
    V = look_at([2.0, -3.0, 1.5], [0.1, 0.2, -0.1])
    return Camera(K=K, viewmat=V, width=width, height=height, name="c")


def test_pixel_centres_are_half_integers():
    uv = pixel_centers(4, 3, dtype=torch.float64)
    assert uv.shape == (3, 4, 2)
    assert uv[0, 0].tolist() == [0.5, 0.5]
    assert uv[2, 3].tolist() == [3.5, 2.5]


def test_backproject_then_project_is_identity_with_offcentre_principal_point():
    cam = _cam()
    depth = 1.0 + torch.rand(cam.height, cam.width, dtype=torch.float64)
    X = backproject_depth(depth, cam.K, cam.viewmat)
    uv, z = project(X, cam.K, cam.viewmat)
    assert torch.allclose(uv, pixel_centers(cam.width, cam.height, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(z, depth, atol=1e-12)


def test_look_at_puts_target_on_the_optical_axis_and_centre_at_eye():
    V = look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert torch.allclose(camera_center(V), torch.tensor([1.0, 2.0, 3.0], dtype=V.dtype))
    Xc = V[:3, :3] @ torch.zeros(3, dtype=V.dtype) + V[:3, 3]
    assert abs(Xc[0]) < 1e-12 and abs(Xc[1]) < 1e-12 and Xc[2] > 0
    assert torch.allclose(V[:3, :3] @ V[:3, :3].T, torch.eye(3, dtype=V.dtype), atol=1e-12)
    # world "up" (+z) appears upward in the image, i.e. along camera -y
    assert (V[:3, :3] @ torch.tensor([0.0, 0.0, 1.0], dtype=V.dtype))[1] < 0


def test_quaternion_round_trip():
    torch.manual_seed(0)
    q = torch.randn(20, 4, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    q = q * torch.sign(q[:, :1])
    for qi in q:
        R = qvec_to_rotmat(qi)
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=R.dtype), atol=1e-12)
        assert torch.allclose(rotmat_to_qvec(R), qi, atol=1e-9)


def test_rotation_about_z_by_90_degrees():
    c = math.cos(math.pi / 4)
    R = qvec_to_rotmat(torch.tensor([c, 0.0, 0.0, c], dtype=torch.float64))
    assert torch.allclose(
        R @ torch.tensor([1.0, 0, 0], dtype=R.dtype),
        torch.tensor([0.0, 1, 0], dtype=R.dtype),
        atol=1e-12,
    )


def test_downscale_keeps_pixel_edges_aligned():
    cam = _cam(width=40, height=30)
    small = cam.scaled(2)
    assert (small.width, small.height) == (20, 15)
    X = torch.tensor([[0.2, -0.1, 0.3]], dtype=torch.float64)
    uv, _ = project(X, cam.K, cam.viewmat)
    uv2, _ = project(X, small.K, small.viewmat)
    assert torch.allclose(uv2, uv / 2, atol=1e-12)


def test_focus_point_of_cameras_looking_at_a_point():
    target = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    eyes = [[2, 0, 1], [0, 2, 1], [-2, 0, 1.5], [0, -2, 0.5]]
    V = torch.stack([look_at(e, target) for e in eyes])
    assert torch.allclose(focus_point(V), target, atol=1e-9)


def test_non_finite_pose_is_rejected():
    V = torch.eye(4, dtype=torch.float64)
    V[0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        Camera(K=torch.eye(3), viewmat=V, width=4, height=4, name="bad")


def test_intrinsics_inverse_closed_form_and_fallback():
    from triags.cameras import intrinsics_inverse

    K = torch.tensor([[410.5, 0.7, 131.2], [0.0, 398.25, 97.6], [0.0, 0.0, 1.0]])
    for dt in (torch.float32, torch.float64):
        Ki = intrinsics_inverse(K.to(dt))
        assert Ki.dtype == dt
        ref = torch.linalg.inv(K.double())
        assert (Ki.double() - ref).abs().max() < (1e-12 if dt == torch.float64 else 1e-7)
    odd = torch.tensor([[2.0, 0.0, 1.0], [0.5, 3.0, 1.0], [0.0, 0.1, 1.0]])  # not a pinhole K
    assert torch.allclose(intrinsics_inverse(odd) @ odd, torch.eye(3), atol=1e-6)


def test_camera_tensors_are_kept_until_the_matrices_change():
    K = torch.tensor([[200.0, 0.0, 64.0], [0.0, 210.0, 48.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = Camera(K=K, viewmat=torch.eye(4, dtype=torch.float64), width=128, height=96)
    K32, V32 = cam.tensors("cpu", torch.float32)
    assert K32.dtype == torch.float32 and torch.equal(K32, K.float())
    again = cam.tensors("cpu", torch.float32)
    assert again[0] is K32 and again[1] is V32  # converted once
    cam.K[0, 0] = 300.0  # in place: the copy is stale
    assert float(cam.tensors("cpu", torch.float32)[0][0, 0]) == 300.0
    cam.viewmat = torch.diag(torch.tensor([1.0, 1.0, 1.0, 1.0], dtype=torch.float64)) * 2
    assert float(cam.tensors("cpu", torch.float32)[1][0, 0]) == 2.0  # a new tensor
    moved = replace(cam, viewmat=torch.eye(4, dtype=torch.float64))
    assert float(moved.tensors("cpu", torch.float32)[1][0, 0]) == 1.0  # its own copies


def test_camera_tensors_of_matrices_with_gradient_stay_in_the_graph():
    K = torch.tensor([[200.0, 0.0, 64.0], [0.0, 210.0, 48.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cam = Camera(K=K.clone().requires_grad_(True), viewmat=torch.eye(4), width=128, height=96)
    for _ in range(2):  # a cached copy would carry the first graph into the second backward
        K32, _ = cam.tensors("cpu", torch.float32)
        K32[0, 0].backward()
    assert float(cam.K.grad[0, 0]) == 2.0
    # any object with K and viewmat is converted too
    K32, V32 = camera_tensors(SimpleNamespace(K=K, viewmat=torch.eye(4)), "cpu", torch.float32)
    assert K32.dtype == V32.dtype == torch.float32
