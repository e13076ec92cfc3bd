"""End to end on a tiny synthetic DTU-like scene: train, render, mesh, score, report, CLI.

The Chamfer bound: at 64x48 the object (radius 0.70, cameras 2.4 away, focal ~79 px) is seen
at ~0.03 scene units per pixel, and 200 CPU steps get the surface to under one pixel. The test
asks for < 2 pixels (0.06); a mesh in the wrong place, at the wrong scale, or half missing
fails it (the object's own bounding sphere scores ~0.3).
"""

import json

import numpy as np
import open3d as o3d
import pytest

from triags.app.cli import main
from triags.app.pipeline import mesh_run, render_run, run_pipeline
from triags.data.synthetic import make_scene

PIXEL = 0.03  # scene units per pixel on the object at 64x48


# ~4 s of training for the tests that use it: those are marked slow
@pytest.fixture(scope="module")
def run(tmp_path_factory):
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)  # see conftest: faster on a shared 2-core machine
    root = tmp_path_factory.mktemp("e2e")
    scene = make_scene(
        root / "scene",
        layout="dtu",
        seed=0,
        width=64,
        height=48,
        n_views=16,
        n_gt_points=20000,
        n_sparse_points=2000,
    )
    out = root / "run"
    metrics = run_pipeline(
        scene,
        out,
        method="radegs",
        iterations=200,
        eval_split=True,
        progress=False,
        overrides={"use_decoupled_appearance": False, "mesh": {"num_cluster": 50}},
    )
    yield scene, out, metrics
    torch.set_num_threads(n)


@pytest.mark.slow
def test_run_folder_layout(run):
    _, out, metrics = run
    for f in (
        "config.json",
        "point_cloud.ply",
        "mesh.ply",
        "metrics.json",
        "report.html",
        "log.csv",
    ):
        assert (out / f).is_file(), f
    assert list((out / "checkpoints").glob("step_*.pt"))
    names = sorted(p.name for p in (out / "renders" / "test").glob("*.png"))
    assert names and names == sorted(p.name for p in (out / "renders" / "test_gt").glob("*.png"))
    assert json.loads((out / "metrics.json").read_text())["geometry"]["chamfer"] == pytest.approx(
        metrics["geometry"]["chamfer"]
    )
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["method"] == "radegs" and cfg["iterations"] == 200 and cfg["scene_path"]
    html = (out / "report.html").read_text()
    assert html.count("<svg") >= 3 and html.count("data:image/png;base64,") >= 5 + 4
    assert "Chamfer" in html


@pytest.mark.slow
def test_mesh_is_close_to_the_ground_truth(run):
    _, _, m = run
    geo = m["geometry"]
    assert geo["chamfer"] < 2 * PIXEL, geo
    assert geo["accuracy"] < 2 * PIXEL and geo["completeness"] < 2.5 * PIXEL
    assert m["mesh"]["triangles"] > 1000
    assert m["images"]["split"] == "test" and m["images"]["psnr"] > 17
    assert m["train"]["n_gaussians"] > 0 and set(m["train"]["step_time_split_s"]) == {
        "render",
        "losses",
        "backward",
        "densify",
        "optimizer",
    }


@pytest.mark.slow
def test_bounding_sphere_is_a_much_worse_mesh(run):
    # the yardstick for the bound above: the object's bounding sphere as a "reconstruction"
    from triags.eval.geometry import score_geometry

    scene, out, m = run
    meta = json.loads((scene / "meta.json").read_text())
    sph = o3d.geometry.TriangleMesh.create_sphere(radius=meta["object_sphere"]["radius"])
    sph.translate(meta["object_sphere"]["center"])
    o3d.io.write_triangle_mesh(str(out / "sphere.ply"), sph)
    box = tuple(np.asarray(b) for b in meta["scoring_box"])
    ref = score_geometry(
        str(out / "sphere.ply"),
        str(scene / "gt_points.ply"),
        threshold=0.014,
        box=box,
        n_samples=20000,
    )
    assert ref["chamfer"] > 3 * m["geometry"]["chamfer"]


@pytest.mark.slow
def test_re_mesh_and_re_render_a_finished_run(run, tmp_path):
    _, out, m = run
    info = mesh_run(out, tmp_path / "again.ply", overrides={"num_cluster": 50}, progress=False)
    assert info["triangles"] == m["mesh"]["triangles"]
    res = render_run(out, tmp_path, progress=False)
    assert res["psnr"] == pytest.approx(m["images"]["psnr"], abs=1e-6)


def test_cli_bad_scene_exits_nonzero_without_traceback(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["train", str(tmp_path / "empty"), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "cannot tell the scene layout" in err and "Traceback" not in err
    assert main(["train", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["mesh", str(tmp_path / "nothing")]) == 2
