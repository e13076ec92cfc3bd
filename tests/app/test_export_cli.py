"""``triags export RUN``: a run folder (a small synthetic DTU-like scene, its ground-truth mesh
as the run's mesh, random Gaussians) exported to every format, and the errors a user can make."""

import json
import shutil
import struct

import numpy as np
import open3d as o3d
import pytest
import trimesh

from triags.app.cli import main
from triags.data.synthetic import make_scene
from triags.mesh.export import read_splat
from triags.model.ply import write_gaussian_ply
from triags.train.config import TrainConfig

N_GAUSSIANS = 400


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    scene = make_scene(
        root / "scene",
        layout="dtu",
        seed=3,
        width=64,
        height=48,
        n_views=5,
        n_sparse_points=300,
        n_gt_points=2000,
        write_normals=False,
    )
    out = root / "run"
    out.mkdir()
    TrainConfig(scene_path=str(scene), downscale=1).save(out / "config.json")
    m = trimesh.load(scene / "gt_scene_mesh.ply", process=False)  # 8378 faces
    rgb = np.clip(0.5 + 0.4 * m.vertices, 0, 1)
    m.visual.vertex_colors = np.round(rgb * 255).astype(np.uint8)
    m.export(out / "mesh.ply")
    rng = np.random.default_rng(0)
    n = N_GAUSSIANS
    write_gaussian_ply(
        out / "point_cloud.ply",
        rng.normal(size=(n, 3)),
        rng.normal(-3, 0.5, (n, 3)),
        rng.normal(size=(n, 4)),
        rng.normal(size=n),
        rng.normal(size=(n, 4, 3)),
        extras={"filter_3D": np.full(n, 0.01)},
    )
    return out


def _faces_both(path):
    t = trimesh.load(path, process=False, force="mesh")
    o = o3d.io.read_triangle_mesh(str(path), True)
    return t, o


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_textured_export_reopens_with_the_face_budget(run, tmp_path, fmt, capsys):
    out = tmp_path / f"m.{fmt}"
    args = ["export", str(run), "--format", fmt, "--faces", "1500", "--texture", "128"]
    assert main(args + ["-o", str(out), "--quiet"]) == 0
    said = capsys.readouterr().out
    assert "1500 triangles, 128x128 texture" in said and "from the photos" in said
    if fmt == "obj":
        assert (tmp_path / "m.mtl").is_file() and (tmp_path / "m.png").is_file()
    t, o = _faces_both(out)
    for n in (len(t.faces), len(o.triangles)):
        assert abs(n - 1500) <= 75
    assert t.visual.kind == "texture" and o.has_textures()
    assert t.visual.material is not None
    img = t.visual.material.baseColorTexture if fmt == "glb" else t.visual.material.image
    assert img.size == (128, 128)
    # the fit to the photos ran and lowered the error (measured 0.0356 -> 0.0275 on this mesh
    # decimated to 1500 faces, whose geometry the decimation moved)
    line = [s for s in said.splitlines() if "texture fitted" in s][0]
    before, after = (float(x) for x in line.split("RMS error ")[1].split(" -> "))
    assert after < 0.85 * before, line


def test_no_fit_keeps_the_baked_texture(run, tmp_path, capsys):
    args = ["export", str(run), "--format", "obj", "--texture", "64", "--quiet"]
    assert main(args + ["-o", str(tmp_path / "a.obj"), "--no-fit"]) == 0
    assert "texture fitted" not in capsys.readouterr().out
    assert main(args + ["-o", str(tmp_path / "b.obj")]) == 0
    assert "texture fitted" in capsys.readouterr().out
    a, b = (trimesh.load(tmp_path / n, process=False, force="mesh") for n in ("a.obj", "b.obj"))
    ta, tb = (np.asarray(m.visual.material.image.convert("RGB"), float) for m in (a, b))
    assert np.abs(ta - tb).max() > 5  # 8-bit levels: the fit changed texels


def test_default_paths_vertex_colours_and_ply(run, capsys):
    assert main(["export", str(run), "--format", "glb", "--texture", "0", "--quiet"]) == 0
    glb = run / "export" / "mesh.glb"
    b = glb.read_bytes()
    info = json.loads(b[20 : 20 + struct.unpack("<I", b[12:16])[0]])
    assert "COLOR_0" in info["meshes"][0]["primitives"][0]["attributes"]
    assert "world frame" in info["scenes"][0]["extras"]["triags"]["axes"]
    assert main(["export", str(run), "--format", "ply", "--faces", "2000", "--quiet"]) == 0
    t, o = _faces_both(run / "export" / "mesh.ply")
    assert abs(len(t.faces) - 2000) <= 100 and len(o.triangles) == len(t.faces)
    assert o.has_vertex_colors()
    capsys.readouterr()


def test_splat_export(run, tmp_path, capsys):
    out = tmp_path / "g"
    assert main(["export", str(run), "-o", str(out), "--format", "splat"]) == 0
    path = tmp_path / "g.splat"
    assert path.stat().st_size == 32 * N_GAUSSIANS
    assert len(read_splat(path)["means"]) == N_GAUSSIANS
    assert f"{N_GAUSSIANS} Gaussians" in capsys.readouterr().out


def _fails(args, capsys, *needles):
    assert main(["export", *args]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for s in needles:
        assert s in err, err


def test_bad_inputs_are_clear_errors(run, tmp_path, capsys):
    _fails([str(tmp_path / "nope"), "--format", "obj"], capsys, "run folder not found")
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run / "config.json", bare / "config.json")
    _fails([str(bare), "--format", "glb"], capsys, "mesh.ply", "has no mesh", "triags mesh")
    _fails([str(bare), "--format", "splat"], capsys, "no trained Gaussians")
    _fails([str(run), "--format", "stl"], capsys, "unknown export format 'stl'")
    _fails([str(run)], capsys, "--format obj|glb|ply|splat")
    for n in ("0", "-5"):
        _fails(
            [str(run), "--format", "obj", "--faces", n], capsys, "--faces must be a positive number"
        )
    _fails([str(run), "--format", "ply", "--texture", "512"], capsys, "not a texture")
    _fails([str(run), "--format", "splat", "--faces", "10"], capsys, "do not apply")
    _fails([str(run), "--format", "obj", "--texture", "5"], capsys, "--texture must be")
    _fails([str(run), "--format", "obj", "-o", str(tmp_path / "x.glb")], capsys, "x.glb")
    assert not (run / "export" / "mesh.obj").exists()
