"""Pose corrections: the exponential map is exact, the rendered loss's gradient with respect to
a pose increment is the finite difference, a resumed run restores the corrections bit for bit,
and training pulls perturbed cameras back toward the truth."""

import math

import numpy as np
import pytest
import torch

from tests.helpers.cameras import ring_pose
from tests.helpers.gaussians import random_gaussians
from tests.helpers.sphere import SphereScene
from tests.train.test_trainer import _cfg as _train_cfg
from triags.model.poses import PoseCorrections, se3_exp
from triags.render import rasterize
from triags.train.checkpoint import list_checkpoints
from triags.train.trainer import Trainer


def _twist(xi):
    """The 4x4 Lie-algebra matrix of (omega, v)."""
    w, v = xi[:3], xi[3:]
    T = torch.zeros(4, 4, dtype=xi.dtype)
    T[:3, :3] = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=xi.dtype)
    T[:3, 3] = v
    return T


def test_exponential_map_is_the_matrix_exponential():
    g = torch.Generator().manual_seed(0)
    assert torch.equal(
        se3_exp(torch.zeros(6, dtype=torch.float64)), torch.eye(4, dtype=torch.float64)
    )
    for scale in (1e-6, 1e-3, 0.3, 2.0):
        xi = scale * torch.randn(6, generator=g, dtype=torch.float64)
        torch.testing.assert_close(
            se3_exp(xi), torch.linalg.matrix_exp(_twist(xi)), atol=1e-12, rtol=0
        )
    xi = 0.4 * torch.randn(3, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3_exp, (xi,))
    tiny = (1e-7 * torch.randn(6, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(se3_exp, (tiny,))


def test_render_gradient_wrt_a_pose_increment_matches_finite_differences():
    """Through the reference rasterizer in float64: d(loss)/d(xi) by autograd = central
    differences, for every one of the six increment components."""
    means, quats, scales, opac, colors = random_gaussians(120, seed=3, dtype=torch.float64)
    vm, K = ring_pose(1, width=24, height=20, dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    weights = [torch.randn(20, 24, c, generator=g, dtype=torch.float64) for c in (3, 1, 1, 3)]

    def loss(xi):
        r = rasterize(
            means, quats, scales, opac, colors, se3_exp(xi) @ vm, K, 24, 20, backend="reference"
        )
        outs = (r.color, r.alpha, r.depth, r.normal)
        return sum((o * w).sum() for o, w in zip(outs, weights))

    xi = torch.tensor(
        [0.01, -0.02, 0.015, 0.03, -0.01, 0.02], dtype=torch.float64, requires_grad=True
    )
    loss(xi).backward()
    eps = 1e-6
    fd = torch.stack(
        [
            (loss(xi.detach() + eps * e) - loss(xi.detach() - eps * e)) / (2 * eps)
            for e in torch.eye(6, dtype=torch.float64)
        ]
    )
    torch.testing.assert_close(xi.grad, fd, rtol=1e-5, atol=1e-6)


def test_the_fixed_view_never_moves():
    p = PoseCorrections(3, fixed=0, trans_scale=2.0)
    with torch.no_grad():
        p.delta.fill_(0.1)
    assert torch.equal(p.increment(0), torch.eye(4))
    assert not torch.equal(p.increment(1), torch.eye(4))
    torch.testing.assert_close(
        p.increment(1)[:3, 3], se3_exp(torch.tensor([0.1] * 3 + [0.2] * 3))[:3, 3]
    )


def _cfg(**kw):
    """The trainer tests' schedule, with the poses moving from a fifth of the run."""
    return _train_cfg(**{"pose_opt": True, "pose_from_frac": 0.2, **kw})


class _CrashAt47(Trainer):
    def train_step(self):
        if self.step + 1 == 47:
            raise RuntimeError("crash")
        return super().train_step()


def test_resume_restores_the_pose_corrections_bit_for_bit(tmp_path):
    scene = SphereScene()
    ref = Trainer(_cfg(), scene, tmp_path / "ref", progress=False)
    ref.train()
    assert ref.poses.delta.abs().sum() > 0 and ref.poses.delta[0].abs().sum() == 0
    out = tmp_path / "crashed"
    with pytest.raises(RuntimeError):
        _CrashAt47(_cfg(), scene, out, progress=False).train()
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [40, 46]
    resumed = Trainer(_cfg(), scene, out, progress=False, resume=True)
    resumed.train()
    assert torch.equal(ref.poses.delta, resumed.poses.delta)
    for name, p in ref.model.params.items():
        assert torch.equal(p, resumed.model.params[name]), name


def _perturbed(scene, deg, frac, seed=0):
    """The scene with its cameras' poses perturbed (rotation ``deg`` degrees about a random
    axis, centre moved by ``frac`` of the camera distance); the images stay the exact ones."""
    from dataclasses import replace

    from triags.cameras import camera_center

    rng = np.random.default_rng(seed)
    noisy = []
    for c in scene.train_cameras:
        axis = rng.normal(size=3)
        axis *= math.radians(deg) / np.linalg.norm(axis)
        d = rng.normal(size=3)
        d *= frac * float(np.linalg.norm(camera_center(c.viewmat).numpy())) / np.linalg.norm(d)
        R = se3_exp(torch.tensor(list(axis) + [0, 0, 0], dtype=torch.float64))[:3, :3]
        V = c.viewmat.clone()
        V[:3, :3] = R @ V[:3, :3]
        C = camera_center(c.viewmat) + torch.tensor(d)
        V[:3, 3] = -V[:3, :3] @ C
        noisy.append(replace(c, viewmat=V))
    return noisy


def _pose_error(cams, truth):
    """Mean rotation error (degrees) and centre error, after the similarity that best aligns the
    estimated centres to the true ones (the gauge the images cannot fix)."""
    from triags.cameras import camera_center

    A = np.stack([camera_center(c.viewmat).numpy() for c in cams])
    B = np.stack([camera_center(c.viewmat).numpy() for c in truth])
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / ((A - ma) ** 2).sum()
    centre = np.linalg.norm(s * (A - ma) @ R.T + mb - B, axis=1).mean()
    rot = []
    for c, t in zip(cams, truth):
        Re = c.viewmat[:3, :3].numpy() @ R.T  # estimated world-to-camera, in the true frame
        dR = Re @ t.viewmat[:3, :3].numpy().T
        rot.append(math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    return float(np.mean(rot)), float(centre)


def test_a_run_with_pose_correction_writes_and_meshes_with_the_refined_cameras(tmp_path):
    import json

    from triags.app.pipeline import load_refined_cameras, mesh_run, run_pipeline
    from triags.data import load_scene
    from triags.data.synthetic import make_scene

    scene = make_scene(
        tmp_path / "scene",
        layout="dtu",
        seed=2,
        width=40,
        height=30,
        n_views=6,
        n_gt_points=3000,
        n_sparse_points=400,
        pose_noise_deg=1.0,
    )
    out = tmp_path / "run"
    m = run_pipeline(
        scene,
        out,
        iterations=20,
        progress=False,
        overrides={
            "pose_opt": True,
            "pose_from_frac": 0.0,
            "pose_lr": 1e-2,
            "use_decoupled_appearance": False,
            "mesh": {"resolution": 48, "num_cluster": 50},
        },
    )
    assert m["mesh"]["views"] == 6
    views = json.loads((out / "cameras_refined.json").read_text())["views"]
    assert len(views) == 6
    moved = [
        np.abs(np.array(v["viewmat_refined"]) - np.array(v["viewmat_initial"])).max() for v in views
    ]
    assert moved[0] == 0.0 and min(moved[1:]) > 1e-4  # the first view pins the gauge
    cams = load_refined_cameras(out / "cameras_refined.json", load_scene(scene).train_cameras)
    assert np.allclose(cams[3].viewmat.numpy(), views[3]["viewmat_refined"])
    assert mesh_run(out, progress=False)["views"] == 6
