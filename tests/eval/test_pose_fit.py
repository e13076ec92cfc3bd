"""Test-view pose fitting against a frozen model: a perturbed camera comes back toward the
truth and its PSNR rises, an exact one stays, the frame similarity is recovered exactly, and
the pipeline fits and reports the test poses only when the run refined its training poses."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from triags.cameras import Camera, camera_center, look_at
from triags.eval.pose_fit import fit_test_poses, frame_similarity, frozen_renderer, map_cameras
from triags.model.poses import se3_exp

W, H, F = 64, 48, 64.0


def _colour(P):
    """The paint: a smooth gradient with ripples."""
    P = np.asarray(P)
    return np.clip(0.5 + 0.6 * P + 0.2 * np.sin(9.0 * P[..., [1, 2, 0]]), 0, 1)


def _disks(p, nrm, size):
    """Flat Gaussians at ``p`` ((n, 3)), each a disk of ``size`` across its normal ``nrm``."""
    n = len(p)
    # the rotation taking +z to the normal: (1 + z.n, z x n), normalised
    q = np.concatenate([1 + nrm[:, 2:], -nrm[:, 1:2], nrm[:, :1], np.zeros((n, 1))], 1)
    return (
        p,
        q / np.linalg.norm(q, axis=1, keepdims=True),
        np.tile([size, size, 0.05 * size], (n, 1)),
        _colour(p),
    )


def _model(n_sphere=2000, n_ground=40):
    """Gaussians painting a sphere (radius 0.5) over a square of ground: the ground's parallax
    pins the camera where a sphere alone would let it slide round (orbiting a sphere keeps its
    silhouette)."""
    i = np.arange(n_sphere) + 0.5
    phi, z = math.pi * (3 - math.sqrt(5)) * i, 1 - 2 * i / n_sphere  # Fibonacci sphere
    r = np.sqrt(1 - z * z)
    nrm = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    sphere = _disks(0.5 * nrm, nrm, 0.4 * math.sqrt(4 * math.pi / n_sphere))
    g = np.linspace(-1.2, 1.2, n_ground)
    gx, gy = (a.ravel() for a in np.meshgrid(g, g))
    ground = np.stack([gx, gy, np.full_like(gx, -0.5)], 1)
    up = np.tile([0.0, 0.0, 1.0], (len(ground), 1))
    ground = _disks(ground, up, 0.7 * (g[1] - g[0]))
    means, quats, scales, colors = (
        torch.tensor(np.concatenate([a, b]), dtype=torch.float32) for a, b in zip(sphere, ground)
    )
    return dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=torch.full((len(means),), 0.98),
        colors=colors,
        sh_degree=None,
    )


def _cameras(n, seed):
    """``n`` views from above the ground, 2.5 from the origin, looking at it."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        e = rng.normal(size=3)
        e[2] = abs(e[2]) + 0.5
        e *= 2.5 / np.linalg.norm(e)
        K = [[F, 0, W / 2 + 0.3], [0, F, H / 2 - 0.2], [0, 0, 1]]
        cams.append(Camera(K, look_at(e, [0, 0, 0]), W, H, name=f"t{i}", uid=i))
    return cams


def _photos(render, cams, seed=0):
    """The model's own renders at the true poses with a little noise (std 0.01): the truth is
    then the model's best pose up to that noise, whatever the model's resolution."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for c in cams:
        with torch.no_grad():
            img = render(c.to(dtype=torch.float32)).color
        out.append((img + 0.01 * torch.randn(img.shape, generator=g)).clamp(0, 1))
    return out


def _perturb(cam, deg, frac, rng):
    """``cam`` turned ``deg`` degrees about a random axis and its centre moved ``frac`` of its
    distance to the origin in a random direction."""
    axis = rng.normal(size=3)
    axis *= math.radians(deg) / np.linalg.norm(axis)
    C = camera_center(cam.viewmat)
    d = rng.normal(size=3)
    d *= frac * float(C.norm()) / np.linalg.norm(d)
    V = cam.viewmat.clone()
    V[:3, :3] = se3_exp(torch.tensor([*axis, 0, 0, 0], dtype=torch.float64))[:3, :3] @ V[:3, :3]
    V[:3, 3] = -V[:3, :3] @ (C + torch.tensor(d))
    return replace(cam, viewmat=V)


def _error(cam, truth):
    """(rotation error in degrees, centre error) of ``cam`` against ``truth``."""
    dR = cam.viewmat[:3, :3] @ truth.viewmat[:3, :3].T
    rot = math.degrees(math.acos(min(1.0, max(-1.0, (float(torch.trace(dR)) - 1) / 2))))
    return rot, float((camera_center(cam.viewmat) - camera_center(truth.viewmat)).norm())


def _psnr(render, cam, img):
    with torch.no_grad():
        c = render(cam.to(dtype=torch.float32)).color.clamp(0, 1)
    return -10 * math.log10(float(((c - img) ** 2).mean()))


@pytest.fixture(scope="module")
def scene():
    torch.set_num_threads(1)
    render = frozen_renderer(_model(), torch.full((3,), 0.1), backend="cpu")
    cams = _cameras(2, seed=5)
    return render, cams, _photos(render, cams)


@pytest.mark.slow
def test_a_perturbed_test_camera_is_brought_back_and_its_psnr_rises(scene):
    render, truth, photos = scene
    rng = np.random.default_rng(1)
    start = [_perturb(c, 1.0, 0.01, rng) for c in truth]
    fit = fit_test_poses(render, start, photos, trans_scale=2.5)
    for s, f, t, img, lg, lf in zip(
        start, fit.cameras, truth, photos, fit.loss_given, fit.loss_fitted
    ):
        (r0, c0), (r1, c1) = _error(s, t), _error(f, t)
        assert 0.9 < r0 < 1.1 and c0 > 0.02  # the perturbation is what it says
        assert r1 < 0.1 * r0 and c1 < 0.1 * c0, (r0, r1, c0, c1)
        assert lf < 0.6 * lg
        assert _psnr(render, f, img) > _psnr(render, s, img) + 5.0
    assert fit.similarity is None and all(0 < t < 30 for t in fit.seconds)


@pytest.mark.slow
def test_an_exact_test_camera_stays_where_it_is(scene):
    render, truth, photos = scene
    fit = fit_test_poses(render, truth, photos, trans_scale=2.5)
    for f, t in zip(fit.cameras, truth):
        rot, centre = _error(f, t)
        assert rot < 0.05 and centre < 2e-3, (rot, centre)  # 1 degree is 0.0175 rad
    assert max(fit.loss_fitted[i] - fit.loss_given[i] for i in range(len(truth))) <= 0.0


def _similarity(seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    w *= math.radians(3.0) / np.linalg.norm(w)
    R = se3_exp(torch.tensor([*w, 0, 0, 0], dtype=torch.float64))[:3, :3].numpy()
    return 1.04, R, rng.normal(size=3) * 0.05


def test_the_frame_similarity_is_recovered_and_carries_the_test_cameras(scene):
    """Cameras given in a frame that a similarity maps onto the model's: the similarity of
    the training cameras is found exactly, and the test cameras mapped by it start at their
    true poses in the model's frame (the fit then has nothing to do)."""
    render, truth, photos = scene
    s, R, t = _similarity(2)
    # the input frame: X_in = (R^T (X - t)) / s, so cameras in it map back by (s, R, t)
    inv = (1 / s, R.T, -R.T @ t / s)
    train = _cameras(6, seed=9)
    train_in, test_in = map_cameras(train, inv), map_cameras(truth, inv)
    s2, R2, t2 = frame_similarity(train_in, train)
    assert abs(s2 - s) < 1e-9 and np.abs(R2 - R).max() < 1e-9 and np.abs(t2 - t).max() < 1e-9
    fit = fit_test_poses(
        render,
        test_in,
        photos,
        trans_scale=2.5,
        train_initial=train_in,
        train_refined=train,
        steps=5,
    )
    for m, t_ in zip(fit.mapped, truth):
        assert torch.allclose(m.viewmat, t_.viewmat, atol=1e-9)
    for lg, lm in zip(fit.loss_given, fit.loss_mapped):
        assert lm < 0.5 * lg  # the given poses are off in the model's frame, the mapped ones not


@pytest.mark.slow
def test_the_pipeline_fits_and_reports_test_poses_only_when_poses_were_refined(tmp_path):
    from triags.app.pipeline import render_run, run_pipeline
    from triags.data.synthetic import make_scene

    torch.set_num_threads(1)
    scene = make_scene(
        tmp_path / "scene",
        layout="dtu",
        seed=2,
        width=64,
        height=48,
        n_views=10,
        n_gt_points=2000,
        n_sparse_points=500,
        pose_noise_deg=1.0,
        pose_noise_trans=0.024,
    )
    common = {"use_decoupled_appearance": False, "test_pose_fit_steps": 30}
    runs = {}
    for tag, ov in (
        ("refined", {"pose_opt": True, "pose_from_frac": 0.3}),
        ("plain", {"pose_opt": False}),
    ):
        out = tmp_path / tag
        m = run_pipeline(
            scene,
            out,
            iterations=300,
            eval_split=True,
            mesh=False,
            progress=False,
            overrides={**common, **ov},
        )
        runs[tag] = (out, m)

    out, m = runs["refined"]
    info = m["images"]["test_poses"]
    assert info["psnr_fitted"] == m["images"]["psnr"]
    assert info["psnr_fitted"] > info["psnr_given"] + 0.7, info
    assert info["loss_fitted"] < info["loss_mapped"]
    d = json.loads((out / "cameras_test_fitted.json").read_text())
    assert [v["name"] for v in d["views"]] == ["000000.png", "000008.png"]
    for v in d["views"]:
        moved = np.abs(np.array(v["viewmat_fitted"]) - np.array(v["viewmat_mapped"])).max()
        assert moved > 1e-4 and v["loss_fitted"] < v["loss_given"]
    assert abs(d["frame_similarity"]["scale"] - 1) < 0.1
    assert sorted(p.name for p in (out / "renders" / "test_given_poses").glob("*.png")) == [
        "000000.png",
        "000008.png",
    ]
    saved = json.loads((out / "metrics.json").read_text())["images"]["test_poses"]
    assert saved["psnr_given"] == info["psnr_given"]
    assert "PSNR (test, given poses, dB)" in (out / "report.html").read_text()
    # triags render reuses the fitted poses: the same scores, nothing refitted
    again = render_run(out, tmp_path / "again", progress=False)
    assert again["test_poses"]["reused"] is True
    assert again["psnr"] == pytest.approx(m["images"]["psnr"], abs=1e-6)
    assert (tmp_path / "again" / "cameras_test_fitted.json").is_file()

    out, m = runs["plain"]
    assert "test_poses" not in m["images"]
    assert not (out / "cameras_test_fitted.json").exists()
    assert not (out / "renders" / "test_given_poses").exists()
    assert "given poses" not in (out / "report.html").read_text()


class _Recorder:
    """A renderer that records the poses it is asked for and renders grey."""

    def __init__(self):
        self.viewmats = []

    def render(self, cam):
        from types import SimpleNamespace

        self.viewmats.append(cam.viewmat.clone())
        z = torch.zeros(cam.height, cam.width, 1)
        return SimpleNamespace(color=z.expand(-1, -1, 3) + 0.5, median_depth=z, alpha=z, normal=z)


def test_without_a_test_split_the_training_views_are_scored_at_their_refined_poses(tmp_path):
    """No test split: the few training views scored are rendered at the poses the model was
    trained with; nothing is fitted, and the unrefined run renders the given poses."""
    from types import SimpleNamespace

    from triags.app.pipeline import evaluate_views

    train = _cameras(4, seed=3)
    refined = map_cameras(train, (1.0, np.eye(3), np.array([0.01, 0.0, 0.0])))
    scene = SimpleNamespace(
        test_cameras=[], train_cameras=train, image=lambda c: torch.full((H, W, 3), 0.5)
    )
    cfg = SimpleNamespace(device="cpu", test_pose_fit=True)
    for cams, want in ((refined, refined), (None, train)):
        rec = _Recorder()
        views, res = evaluate_views(rec, scene, cfg, tmp_path / str(cams is None), cams)
        assert views["split"] == "train" and len(rec.viewmats) == 4
        for got, c in zip(rec.viewmats, want):
            assert torch.equal(got, c.viewmat)
        assert "test_poses" not in res and res["psnr"] > 40
        assert not (tmp_path / str(cams is None) / "cameras_test_fitted.json").exists()


def test_the_frozen_renderer_leaves_a_models_sh_without_gradient():
    """A model's render inputs carry its SH as the (DC, rest) pair: frozen, a pose gradient
    flows and no parameter of the model receives one."""
    from triags.model.gaussians import GaussianModel

    g = np.random.default_rng(0)
    m = GaussianModel.from_points(g.uniform(-0.4, 0.4, (200, 3)), sh_degree=3, init_opacity=0.5)
    m.active_sh_degree = 3
    render = frozen_renderer(m.render_inputs(), backend="cpu")
    vm = look_at([0.2, -0.3, -2.0], [0, 0, 0]).requires_grad_(True)
    cam = Camera(
        K=torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), viewmat=vm, width=W, height=H
    )
    r = render(cam)
    r.color.sum().backward()
    assert float(vm.grad.abs().max()) > 0
    assert all(p.grad is None for p in m.params.values())
