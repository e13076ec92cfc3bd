"""The shared focal-length correction: the C++ rasterizer's intrinsics gradient is the
reference's (and that the finite difference), the corrected cameras scale the focal length and
nothing else, and a resumed run restores the correction bit for bit."""

import pytest
import torch

from tests.helpers.cameras import ring_pose
from tests.helpers.gaussians import random_gaussians
from tests.helpers.sphere import SphereScene
from tests.model.test_poses import _CrashAt47
from tests.train.test_trainer import _cfg as _train_cfg
from triags.cameras import Camera
from triags.model.poses import PoseCorrections, scale_focal
from triags.render import rasterize
from triags.train.trainer import Trainer

W, H = 40, 30


def _loss(backend, s, median_only=False, dtype=torch.float32):
    # drawn in float32 whatever the dtype, so that both backends see the same scene
    means, quats, scales, opac, colors = (t.to(dtype) for t in random_gaussians(150, seed=4))
    vm, K = (t.to(dtype) for t in ring_pose(2, width=W, height=H))
    K = K.clone()
    K[0, 1] = 0.7  # a skew, scaled with the focal length
    g = torch.Generator().manual_seed(2)
    wts = [torch.randn(H, W, c, generator=g).to(dtype) for c in (3, 1, 1, 1, 3)]
    r = rasterize(
        means,
        quats,
        scales,
        opac,
        colors,
        vm,
        scale_focal(K, s.exp()),
        W,
        H,
        backend=backend,
        kernel_size=0.3,
        median_only=median_only,
    )
    outs = (r.color, r.alpha, r.depth, r.median_depth, r.normal)
    return sum((o * w).sum() for o, w in zip(outs, wts) if o is not None)


@pytest.mark.parametrize("median_only", [False, True])
def test_the_cpu_focal_gradient_is_the_reference_one(median_only):
    s_cpu = torch.tensor(0.02, requires_grad=True)
    _loss("cpu", s_cpu, median_only).backward()
    s_ref = torch.tensor(0.02, dtype=torch.float64, requires_grad=True)
    _loss("reference", s_ref, median_only, torch.float64).backward()
    assert abs(float(s_ref.grad)) > 1.0  # the test means something
    assert abs(float(s_cpu.grad) - float(s_ref.grad)) < 2e-3 * abs(float(s_ref.grad)) + 1e-3


def test_the_reference_focal_gradient_is_the_finite_difference():
    s = torch.tensor(0.02, dtype=torch.float64, requires_grad=True)
    _loss("reference", s, dtype=torch.float64).backward()
    eps = 1e-6
    hi = _loss("reference", torch.tensor(0.02 + eps, dtype=torch.float64), dtype=torch.float64)
    lo = _loss("reference", torch.tensor(0.02 - eps, dtype=torch.float64), dtype=torch.float64)
    fd = float(hi - lo) / (2 * eps)
    assert abs(float(s.grad) - fd) < 1e-5 * abs(fd) + 1e-6, (float(s.grad), fd)


def test_the_focal_correction_scales_the_focal_length_only():
    K = torch.tensor([[100.0, 0.5, 31.0], [0.0, 90.0, 22.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cams = [
        Camera(K=K, viewmat=torch.eye(4, dtype=torch.float64), width=64, height=48, uid=i)
        for i in range(3)
    ]
    plain = PoseCorrections(3, fixed=None)
    assert plain.log_focal is None and plain.focal_scale() == 1.0
    assert plain.camera(cams[1], 1).K is cams[1].K
    p = PoseCorrections(3, fixed=None, focal=True)
    with torch.no_grad():
        p.log_focal.fill_(0.05)
    f = float(torch.tensor(0.05).exp())
    want = K.clone()
    want[0, :2] *= f
    want[1, 1] *= f
    for c in p.corrected(cams) + p.unseen(cams):
        torch.testing.assert_close(c.K, want)
        assert c.K.dtype == torch.float64
    live = p.camera(cams[2], 2)
    live.K[0, 0].backward()
    assert abs(float(p.log_focal.grad) - 100.0 * f) < 1e-3


def _cfg(**kw):
    return _train_cfg(**{"pose_opt": True, "pose_focal": True, "pose_from_frac": 0.2, **kw})


def test_resume_restores_the_focal_correction_bit_for_bit(tmp_path):
    scene = SphereScene()
    ref = Trainer(_cfg(), scene, tmp_path / "ref", progress=False)
    ref.train()
    assert float(ref.poses.log_focal.detach()) != 0.0
    out = tmp_path / "crashed"
    with pytest.raises(RuntimeError):
        _CrashAt47(_cfg(), scene, out, progress=False).train()
    resumed = Trainer(_cfg(), scene, out, progress=False, resume=True)
    resumed.train()
    assert torch.equal(ref.poses.log_focal, resumed.poses.log_focal)
    assert torch.equal(ref.poses.delta, resumed.poses.delta)


def test_the_refined_intrinsics_are_written_and_read_back(tmp_path):
    from triags.app.pipeline import focal_factor, load_refined_cameras, save_refined_cameras

    K = torch.tensor([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    cams = [
        Camera(K=K, viewmat=torch.eye(4, dtype=torch.float64), width=64, height=48, name=f"{i}")
        for i in range(2)
    ]
    p = PoseCorrections(2, fixed=None, focal=True)
    with torch.no_grad():
        p.log_focal.fill_(-0.02)
    refined = p.corrected(cams)
    save_refined_cameras(tmp_path / "cameras_refined.json", cams, refined)
    back = load_refined_cameras(tmp_path / "cameras_refined.json", cams)
    for a, b in zip(refined, back):
        torch.testing.assert_close(a.K, b.K)
    assert abs(focal_factor(cams, back) - float(torch.tensor(-0.02).exp())) < 1e-6
    assert focal_factor(cams, cams) == 1.0
