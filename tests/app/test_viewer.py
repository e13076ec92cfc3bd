"""The viewer's pieces without a browser: poses, colours, loading, the scene on a real viser
server, the crop box round trip to ``triags mesh``, the live hook and its throttle."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.helpers.ports import port_is_free
from tests.helpers.tiny_run import MAGENTA, colored_sphere, make_tiny_run
from triags.app import viewer
from triags.cameras import Camera, look_at, project, qvec_to_rotmat


def _cam(eye, target=(0, 0, 0), w=64, h=48, f=50.0):
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float64)
    return Camera(K=K, viewmat=look_at(eye, target), width=w, height=h, name="c")


def test_frustum_pose_is_the_inverse_of_the_world_to_camera_pose():
    cam = _cam([0.3, -2.5, 1.2])
    wxyz, pos = viewer.frustum_pose(cam.viewmat)
    R_cw = qvec_to_rotmat(torch.tensor(wxyz)).numpy()
    # a point 1 unit along the camera's +z (OpenCV forward), mapped to the world with viser's
    # camera-to-world pose, projects to the principal point at depth 1
    X = R_cw @ np.array([0.0, 0.0, 1.0]) + pos
    uv, z = project(torch.tensor(X)[None], cam.K, cam.viewmat)
    assert np.allclose(uv[0].numpy(), [32, 24], atol=1e-9) and abs(float(z[0]) - 1) < 1e-9
    assert np.allclose(pos, [0.3, -2.5, 1.2])
    fov, aspect = viewer.frustum_fov(cam)
    assert abs(fov - 2 * np.arctan(24 / 50)) < 1e-12 and aspect == 64 / 48


def test_dc_colours_subsample_and_thumbnails():
    dc = np.array([[[0.0, 0.0, 0.0]], [[10.0, -10.0, 1.0]]])
    assert viewer.dc_colors(dc).tolist() == [[128, 128, 128], [255, 0, 199]]
    assert viewer.subsample(10, 20) is None
    k = viewer.subsample(1000, 100)
    assert len(k) == 100 and len(np.unique(k)) == 100 and np.all(np.diff(k) > 0)
    t = viewer.thumbnail(torch.rand(300, 400, 3))
    assert t.shape == (96, 128, 3) and t.dtype == np.uint8
    assert viewer.thumbnail(np.zeros((20, 30, 3), np.uint8)).shape == (20, 30, 3)


def test_load_a_mesh_a_gaussian_ply_and_a_non_ply(tmp_path):
    import open3d as o3d

    from triags.errors import DatasetError
    from triags.model.gaussians import GaussianModel

    o3d.io.write_triangle_mesh(str(tmp_path / "m.ply"), colored_sphere((0, 0, 0), 1.0))
    c = viewer.load_content(tmp_path / "m.ply")
    assert len(c.faces) > 1000 and c.points is None and c.run_dir is None
    assert tuple(c.vertex_colors[0]) == MAGENTA
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    GaussianModel.from_points(pts, np.full((500, 3), 0.25, np.float32)).save_ply(tmp_path / "g.ply")
    g = viewer.load_content(tmp_path / "g.ply", max_points=100)
    assert g.n_gaussians == 500 and g.points.shape == (100, 3) and g.faces is None
    assert np.all(np.abs(g.point_colors.astype(int) - 64) <= 1)  # 0.25 back from the SH DC
    (tmp_path / "x.txt").write_text("no")
    with pytest.raises(DatasetError, match="run folder or a .ply"):
        viewer.load_content(tmp_path / "x.txt")
    with pytest.raises(DatasetError, match="not a triags run folder"):
        viewer.load_content(tmp_path)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("view"))


def test_load_a_run_folder(tiny_run):
    c = viewer.load_content(tiny_run)
    assert c.run_dir == tiny_run and len(c.faces) > 0 and c.n_gaussians == len(c.points)
    assert len(c.cameras) == 8 and c.image_fn is not None and c.up is not None
    assert c.crop_source.startswith("crop.json") and np.all(c.crop[1] > c.crop[0])


def test_scene_on_a_server_and_the_crop_box_round_trip(tiny_run):
    pytest.importorskip("viser")
    from triags.app.pipeline import load_run, run_crop

    vs = viewer.open_viewer(tiny_run, port=0)
    try:
        assert vs.url.startswith("http://127.0.0.1:") and vs.port > 0
        h = vs.handles
        assert h.mesh is not None and h.points is not None and len(h.frusta) == 8
        assert h.wireframe.visible is False
        h.gui["wireframe"].value = True  # as the GUI toggle does
        assert h.wireframe.visible and not h.mesh.visible
        crop = h.crop
        lo, hi = crop.lo.copy(), crop.hi.copy()
        crop.set(lo + 0.1, hi - 0.2)
        assert np.allclose(crop.f_lo.value, lo + 0.1) and np.allclose(crop.box.scale, hi - lo - 0.3)
        crop.set(hi, lo)  # inverted: every max is kept above its min
        assert np.all(crop.hi > crop.lo)
        crop.set(lo + 0.1, hi - 0.2)
        path = crop.save()
        d = json.loads(path.read_text())
        assert d["source"] == "viewer" and np.allclose(d["min"], lo + 0.1)
        # what triags mesh RUN reuses
        _, scene, _ = load_run(tiny_run)
        box = run_crop(tiny_run, None, scene, reuse=True, write=False)
        assert np.allclose(box.lo, lo + 0.1) and np.allclose(box.hi, hi - 0.2)
        assert box.source == "viewer"
    finally:
        port = vs.port
        vs.stop()
    assert port_is_free(port)


def _fake_trainer(n, scene):
    model = SimpleNamespace(
        params={"means": torch.randn(n, 3), "sh_dc": torch.zeros(n, 1, 3)}, num=n
    )
    return SimpleNamespace(
        model=model,
        scene=scene,
        cameras=scene.train_cameras,
        cfg=SimpleNamespace(method="3dgs"),
        sched=SimpleNamespace(iterations=100),
        loss_ema=0.1,
        psnr_ema=20.0,
    )


def test_live_view_updates_at_most_every_interval(tiny_run):
    pytest.importorskip("viser")
    from triags.app.pipeline import load_run

    _, scene, _ = load_run(tiny_run)
    vs = viewer.ViewerServer(port=0)
    try:
        live = viewer.LiveView(vs, interval_s=0.0, max_points=300)
        tr = _fake_trainer(1000, scene)
        for step in range(1, 4):
            live(tr, step)
        assert live.updates == 3 and live.failed is None
        assert len(live._points.points) == 300 and len(live._history) == 3
        live.interval_s = 3600.0
        live(tr, 4)
        assert live.updates == 3  # throttled: returned at once
        live.interval_s = 0.0
        tr.model = None  # a broken update is logged and switches the hook off, never raises
        live(tr, 5)
        assert live.failed and live.updates == 3
        live.finish(tiny_run)
        assert vs.handles.mesh is not None
    finally:
        vs.stop()


@pytest.mark.slow
def test_the_trainer_calls_on_step_after_every_step(tiny_run):
    from triags.app.pipeline import load_run
    from triags.train.config import build_config
    from triags.train.trainer import Trainer

    _, scene, _ = load_run(tiny_run)
    cfg = build_config("3dgs", "none", overrides={"iterations": 4, "max_init_points": 200})
    tr = Trainer(cfg, scene, None, progress=False)
    seen = []
    tr.on_step = lambda t, step: seen.append((t is tr, step))
    tr.train()
    assert seen == [(True, 1), (True, 2), (True, 3), (True, 4)]


def test_view_is_a_command_and_train_has_view():
    from triags.app.cli import build_parser

    p = build_parser()
    a = p.parse_args(["view", "RUN", "--port", "9000"])
    assert a.target == "RUN" and a.port == 9000 and a.host == "127.0.0.1"
    for cmd in (["train", "S", "-o", "O"], ["run", "S", "-o", "O"]):
        a = p.parse_args(cmd + ["--view", "--view-port", "9001"])
        assert a.view and a.view_port == 9001
