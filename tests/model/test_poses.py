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
from triags.model.poses import PoseCorrections, se3_exp, se3_log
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


def test_the_logarithm_inverts_the_exponential():
    g = torch.Generator().manual_seed(4)
    for scale in (0.0, 1e-9, 1e-4, 3e-3, 0.2, 1.5):
        xi = scale * torch.randn(6, generator=g, dtype=torch.float64)
        torch.testing.assert_close(se3_log(se3_exp(xi)), xi, atol=1e-14, rtol=1e-12)


def _ring(n):
    return torch.stack([ring_pose(k, dtype=torch.float64)[0] for k in range(n)])


def test_the_gauge_projection_removes_a_common_motion_and_keeps_the_rest():
    """A similarity motion of the whole rig (which changes no image when the Gaussians follow)
    is taken out of the corrections (the rigid gauge: its rigid part only); a correction of one camera alone is kept; projecting twice
    is projecting once."""
    V = _ring(8)
    # a shifted centre: the world origin is not the rig's
    V[:, :3, 3] += torch.einsum(
        "nij,j->ni", V[:, :3, :3], torch.tensor([0.3, -0.2, 0.5], dtype=V.dtype)
    )
    ext = 2.0
    p = PoseCorrections(8, fixed=None, trans_scale=ext).double()
    p.set_gauge(V, scale=True)
    G = se3_exp(torch.tensor([0.004, -0.003, 0.002, 0.01, 0.02, -0.015], dtype=torch.float64))
    with torch.no_grad():
        for k in range(8):
            moved = V[k] @ G
            moved[:3, 3] *= 1.003  # and a common scale of the world about its origin
            p.delta[k] = se3_log(moved @ torch.linalg.inv(V[k])) / p.scale
    before = p.delta.detach().abs().max()
    p.remove_common_motion()
    assert before > 5e-3
    assert p.delta.abs().max() < 0.02 * before  # second-order remainder only
    with torch.no_grad():
        p.delta.zero_()
        p.delta[3] = torch.tensor([0.01, 0.0, -0.01, 0.002, 0.0, 0.001])
    one = p.delta.detach().clone()
    p.remove_common_motion()
    kept = float((p.delta.detach() * one).sum() / (one * one).sum())
    assert kept > 0.7, kept  # a single camera's own motion is mostly its own
    again = p.delta.detach().clone()
    p.remove_common_motion()
    torch.testing.assert_close(p.delta, again, atol=1e-12, rtol=0)
    # the rigid gauge takes out a common rigid motion and leaves a common scale
    rigid = PoseCorrections(8, fixed=None, trans_scale=ext).double()
    rigid.set_gauge(V)
    with torch.no_grad():
        for k in range(8):
            rigid.delta[k] = se3_log(V[k] @ G @ torch.linalg.inv(V[k])) / rigid.scale
    rigid.remove_common_motion()
    assert rigid.delta.detach().abs().max() < 0.02 * before
    with torch.no_grad():
        for k in range(8):
            scaled = V[k].clone()
            scaled[:3, 3] *= 1.003
            rigid.delta[k] = se3_log(scaled @ torch.linalg.inv(V[k])) / rigid.scale
    s0 = rigid.delta.detach().clone()
    rigid.remove_common_motion()
    kept = float((rigid.delta.detach() * s0).sum() / (s0 * s0).sum())
    assert kept > 0.5, kept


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
    assert ref.poses.delta.abs().sum() > 0
    out = tmp_path / "crashed"
    with pytest.raises(RuntimeError):
        _CrashAt47(_cfg(), scene, out, progress=False).train()
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [40, 46]
    resumed = Trainer(_cfg(), scene, out, progress=False, resume=True)
    resumed.train()
    assert torch.equal(ref.poses.delta, resumed.poses.delta)

    def _what(r):  # the wall time aside
        return [{k: v for k, v in e.items() if k != "seconds"} for e in r]

    # the early refit (one step before the poses move) and the late one
    assert [r["step"] for r in ref.relocalized] == [ref._pose_from - 1, ref._relocalize_at]
    assert _what(ref.relocalized) == _what(resumed.relocalized)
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
    """Mean rotation error (degrees) and mean centre error after the similarity that best aligns
    the estimated centres to the true ones (the gauge the images cannot fix)."""
    from triags.eval.poses import pose_errors

    e = pose_errors(
        np.stack([c.viewmat.double().numpy() for c in cams]),
        np.stack([c.viewmat.double().numpy() for c in truth]),
    )
    return e["mean_rotation_deg"], float(e["position"].mean())


def _reprojection_px(cams, truth, points):
    """Per camera, the mean image distance (pixels) between ``points`` projected by the
    estimated and by the true camera: the error the geometry sees (a camera orbiting the object
    moves its pose a lot and its image little)."""
    out = []
    for c, t in zip(cams, truth):
        K = c.K.double()

        def proj(V):
            x = points @ V[:3, :3].T + V[:3, 3]
            u = x @ K.T
            return u[:, :2] / u[:, 2:]

        out.append(float((proj(c.viewmat.double()) - proj(t.viewmat.double())).norm(dim=1).mean()))
    return np.array(out)


@pytest.mark.slow
def test_joint_refinement_brings_noisy_cameras_back(tmp_path):
    """1 degree of rotation noise and a centre shift of 1% of the camera distance on every view
    of a small DTU-like scene, and one view 4 degrees off: trained jointly with the Gaussians
    (the default pose settings: the common motion projected out, the worst views refitted
    before the poses move and at 0.55 of the run), the refined rotations end closer to the
    truth than the noisy ones by a factor, after a similarity alignment, the reprojection error
    falls by a factor, and the far-off view is brought back. The centres barely move: at 64x48
    a camera orbiting the object (rotation plus the centre shift that keeps the object in
    place) is seen through parallax alone (docs/method.md), so their error after a centre
    alignment is held to within 5% of the input's, not below it."""
    import open3d as o3d

    from triags.data import load_scene
    from triags.data.synthetic import make_scene
    from triags.train.config import build_config

    path = make_scene(
        tmp_path / "scene",
        layout="dtu",
        seed=0,
        width=64,
        height=48,
        n_views=16,
        n_gt_points=2000,
        n_sparse_points=1500,
    )
    scene = load_scene(path)
    truth = list(scene.train_cameras)
    noisy = _perturbed(scene, 1.0, 0.01)
    noisy[5] = _perturbed(scene, 4.0, 0.01, seed=1)[5]
    scene.train_cameras = noisy
    cfg = build_config(
        "radegs",
        scene_format=scene.format,
        overrides={"iterations": 600, "pose_opt": True, "checkpoint_interval": 10**6},
    )
    trainer = Trainer(cfg, scene, None, progress=False)
    trainer.train()
    refined = trainer.refined_cameras()
    rot0, centre0 = _pose_error(noisy, truth)
    rot, centre = _pose_error(refined, truth)
    pts = torch.from_numpy(np.asarray(o3d.io.read_point_cloud(str(path / "gt_points.ply")).points))
    px0, px = _reprojection_px(noisy, truth, pts), _reprojection_px(refined, truth, pts)
    refit = [v["view"] for r in trainer.relocalized for v in r["views"]]
    print(
        f"rotation {rot0:.3f} -> {rot:.3f} deg, centre {centre0:.4f} -> {centre:.4f}, "
        f"reprojection {px0.mean():.3f} -> {px.mean():.3f} px, view 5 {px0[5]:.2f} -> "
        f"{px[5]:.2f} px, refitted {refit}"
    )
    # measured (pose_lr 1e-3): 1.161 -> 0.686 deg, 0.0192 -> 0.0197, 1.469 -> 0.721 px, view 5
    # 5.41 -> 0.68 px, refitted [5] (seeded: the same every run); pose_lr 3e-3 gave 0.743 deg,
    # 0.0188, 0.771 px
    assert rot < rot0 / 1.4, (rot0, rot)
    assert centre < 1.05 * centre0, (centre0, centre)
    assert 5 in refit
    assert px[5] < px0[5] / 4, (px0[5], px[5])
    assert np.median(px) < np.median(px0) / 1.3, (px0, px)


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
            "pose_fixed_view": 0,
            "pose_gauge": "none",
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


def test_pose_opt_follows_the_scene_unless_told():
    from types import SimpleNamespace

    from triags.train.config import TrainConfig, resolve_pose_opt

    def scene(fmt, **meta):
        return SimpleNamespace(format=fmt, gt={"meta": meta} if meta else {})

    auto = TrainConfig()
    assert auto.pose_opt is None
    assert resolve_pose_opt(auto, scene("colmap"))  # SfM poses, `triags process` output
    assert not resolve_pose_opt(auto, scene("dtu"))
    assert not resolve_pose_opt(auto, scene("blender"))
    # a synthetic scene says whether its written poses were perturbed
    assert not resolve_pose_opt(auto, scene("colmap", pose_noise_deg=0.0, pose_noise_trans=0.0))
    assert resolve_pose_opt(auto, scene("dtu", pose_noise_deg=1.0, pose_noise_trans=0.0))
    assert not resolve_pose_opt(TrainConfig(pose_opt=False), scene("colmap"))
    assert resolve_pose_opt(TrainConfig(pose_opt=True), scene("dtu"))


def test_the_gauge_follows_where_the_intrinsics_come_from():
    from types import SimpleNamespace

    from triags.errors import ConfigError
    from triags.train.config import TrainConfig, resolve_pose_gauge, validate

    def scene(fmt, **meta):
        return SimpleNamespace(format=fmt, gt={"meta": meta} if meta else {})

    auto = TrainConfig()
    assert resolve_pose_gauge(auto, scene("colmap")) == "rigid"  # SfM intrinsics
    assert resolve_pose_gauge(auto, scene("dtu")) == "similarity"
    assert resolve_pose_gauge(auto, scene("colmap", pose_noise_deg=1.0)) == "similarity"
    assert resolve_pose_gauge(TrainConfig(pose_fixed_view=0), scene("colmap")) == "none"
    assert resolve_pose_gauge(TrainConfig(pose_gauge="none"), scene("dtu")) == "none"
    with pytest.raises(ConfigError, match="pose_gauge"):
        validate(TrainConfig(pose_gauge="mean"))
    with pytest.raises(ConfigError, match="pose_fixed_view"):
        validate(TrainConfig(pose_gauge="rigid", pose_fixed_view=0))


def test_the_trainer_records_the_resolved_pose_opt():
    cfg = _train_cfg()
    assert cfg.pose_opt is None
    t = Trainer(cfg, SphereScene(), None, progress=False)  # exact poses: off
    assert t.cfg.pose_opt is False and t.state_dict()["config"]["pose_opt"] is False


def test_a_cached_depth_keeps_the_pose_it_was_rendered_with():
    from triags.losses.triangulation import DepthCache, pose_shift

    cache = DepthCache()
    V = torch.eye(4, dtype=torch.float64)
    cache.update(3, torch.ones(4, 5), step=7, viewmat=V)
    moved = se3_exp(torch.tensor([0.002, 0, 0, 0, 0, 0], dtype=torch.float64)) @ V
    assert torch.equal(cache.viewmat(3), V)
    assert not cache.stale(3, V, extent=2.0, tol=1e-3)
    assert cache.stale(3, moved, extent=2.0, tol=1e-3)
    assert math.isclose(pose_shift(V, moved, 2.0), 0.002, rel_tol=1e-6)
    restored = DepthCache()
    restored.load_state_dict(cache.state_dict())
    assert torch.equal(restored.viewmat(3), V)


def _grads_per_step(tggc_pose_gradient: bool, steps: int = 6):
    """The pose increments' and the means' gradients of the first ``steps`` steps of a triags
    run whose TGGC term runs from the start."""
    cfg = _cfg(
        method="triags",
        pose_from_frac=0.0,
        tggc={"start_frac": 0.0, "pose_gradient": tggc_pose_gradient},
    )
    t = Trainer(cfg, SphereScene(), None, progress=False)
    seen = []
    step = t.pose_optimizer.step

    def record(*a, **k):
        seen.append((t.poses.delta.grad.clone(), t.model.params["means"].grad.clone()))
        return step(*a, **k)

    t.pose_optimizer.step = record
    for _ in range(steps):
        t.train_step()
    return seen


def test_the_tggc_gradient_cut_reaches_the_poses_only():
    full, cut = _grads_per_step(True), _grads_per_step(False)
    assert len(full) == len(cut) > 0
    # up to the first step where the pose gradients part, both runs are in the same state
    for (pose_f, means_f), (pose_c, means_c) in zip(full, cut):
        assert torch.equal(means_f, means_c)  # the Gaussians keep TGGC's whole gradient
        if not torch.allclose(pose_f, pose_c, rtol=0, atol=1e-9):
            break  # the poses lost its part
    else:
        raise AssertionError("the cut never changed the poses' gradient")


@pytest.mark.parametrize("focal", [False, True])
def test_a_cached_neighbour_under_its_old_pose_keeps_this_steps_intrinsics(focal):
    """TGGC reads a cached map with the pose it was rendered with: the multi-view terms' view
    of the cameras hands that camera out without building its corrected pose, and with a
    refined focal length it carries the corrected intrinsics."""
    from triags.train.trainer import _PosedViews

    t = Trainer(_cfg(pose_focal=focal), SphereScene(), None, progress=False)
    with torch.no_grad():
        t.poses.delta.add_(0.01)
        if focal:
            t.poses.log_focal.fill_(0.05)
    step = t._pose_from + 1
    built = []
    real = t.poses.camera
    t.poses.camera = lambda cam, view: built.append(view) or real(cam, view)
    views = _PosedViews(t, step)
    old = se3_exp(torch.tensor([0.0, 0.01, 0, 0, 0, 0], dtype=torch.float64)) @ t.cameras[2].viewmat
    cam = views.with_pose(2, old)
    torch.testing.assert_close(cam.viewmat, old.to(cam.viewmat.dtype), rtol=0, atol=0)
    assert cam.uid == t.cameras[2].uid and cam.width == t.cameras[2].width
    if focal:
        assert built == [2]
        torch.testing.assert_close(cam.K, views[2].K)
        assert float(cam.K[0, 0].detach()) == pytest.approx(
            float(t.cameras[2].K[0, 0]) * math.exp(0.05)
        )
    else:
        assert built == []
        assert torch.equal(cam.K, t.cameras[2].K)
