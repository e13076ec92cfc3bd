"""A run folder holds one run: a used folder is refused or cleared on request, a resume takes
what it can and refuses the rest with the reason, outputs are written whole or not at all."""

import json
import os
import shutil

import pytest

from triags.app.pipeline import mesh_run, prepare_run_dir, run_pipeline
from triags.data.synthetic import make_scene
from triags.errors import ConfigError, OutputError
from triags.outputs import atomic_write, write_text
from triags.train.config import build_config

FAST = {"use_decoupled_appearance": False, "mesh": {"resolution": 64, "num_cluster": 50}}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A scene and a 12-step run of it (a second or two)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("runs")
    scene = make_scene(
        root / "scene",
        layout="dtu",
        seed=1,
        width=48,
        height=36,
        n_views=8,
        n_gt_points=5000,
        n_sparse_points=500,
    )
    out = root / "run"
    run_pipeline(scene, out, method="radegs", iterations=12, progress=False, overrides=FAST)
    yield scene, out
    torch.set_num_threads(n)


def _copy(run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def test_a_fresh_run_into_a_used_folder_is_refused(finished, tmp_path):
    scene, run = finished
    out = _copy(run, tmp_path)
    with pytest.raises(ConfigError, match=r"run folder is not empty .*--resume.*--overwrite"):
        run_pipeline(scene, out, iterations=12, progress=False, overrides=FAST)
    (out / "renders" / "test" / "stale.png").write_bytes(b"old")
    m = run_pipeline(scene, out, iterations=12, overwrite=True, progress=False, overrides=FAST)
    assert m["iterations"] == 12 and not (out / "renders" / "test" / "stale.png").exists()
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["step_000012.pt"]


def test_overwrite_deletes_nothing_when_the_new_run_cannot_start(finished, tmp_path):
    scene, run = finished
    out = _copy(run, tmp_path)
    with pytest.raises(Exception, match="not found|no scene"):
        run_pipeline(tmp_path / "typo", out, overwrite=True, progress=False)
    assert (out / "mesh.ply").is_file() and (out / "config.json").is_file()


def test_outputs_are_readable_by_others(finished):
    _, run = finished
    umask = os.umask(0)
    os.umask(umask)
    for name in ("mesh.ply", "metrics.json", "report.html", "config.json", "log.csv"):
        assert (run / name).stat().st_mode & 0o777 == 0o666 & ~umask, name


def test_overwrite_clears_only_a_run_folder(tmp_path):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    with pytest.raises(ConfigError, match="clears only a triags run folder"):
        prepare_run_dir(other, resume=False, overwrite=True)
    assert (other / "thesis.tex").read_text() == "keep me"
    with pytest.raises(ConfigError, match="exclude each other"):
        prepare_run_dir(other, resume=True, overwrite=True)
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(OutputError, match="it is a file"):
        prepare_run_dir(f, resume=False, overwrite=False)


def test_resume_applies_what_it_can_and_refuses_the_rest(finished, tmp_path, capsys):
    scene, run = finished
    out = _copy(run, tmp_path)
    with pytest.raises(ConfigError, match="keeps its method"):
        run_pipeline(scene, out, method="3dgs", resume=True, progress=False)
    with pytest.raises(
        ConfigError,
        match=r"lambda_dssim is 0\.2 in this run; a resumed run "
        r"cannot change it to 0\.5",
    ):
        run_pipeline(scene, out, resume=True, progress=False, overrides={"lambda_dssim": 0.5})
    other = tmp_path / "other_scene"
    shutil.copytree(scene, other)
    with pytest.raises(ConfigError, match="a resumed run keeps its scene"):
        run_pipeline(other, out, resume=True, progress=False)
    with pytest.raises(ConfigError, match="would end before it"):
        run_pipeline(scene, out, iterations=6, resume=True, progress=False)
    assert json.loads((out / "config.json").read_text())["iterations"] == 12  # left as it was
    m = run_pipeline(
        scene, out, iterations=16, resume=True, progress=True, overrides={"checkpoint_interval": 3}
    )
    err = capsys.readouterr().err
    assert "resume: iterations 12 -> 16 (applied)" in err and "resuming at step 12" in err
    assert m["iterations"] == 16 and m["method"] == "radegs"
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["iterations"] == 16 and cfg["checkpoint_interval"] == 3


def test_a_failed_mesh_write_is_an_error_and_keeps_the_old_mesh(finished, tmp_path, monkeypatch):
    import open3d as o3d

    _, run = finished
    out = _copy(run, tmp_path)
    before = (out / "mesh.ply").read_bytes()
    monkeypatch.setattr(o3d.io, "write_triangle_mesh", lambda *a, **k: False)
    with pytest.raises(OutputError, match=r"mesh\.ply: writing the mesh failed"):
        mesh_run(out, progress=False)
    assert (out / "mesh.ply").read_bytes() == before
    assert not [p for p in os.listdir(out) if ".tmp" in p]


def test_atomic_writes_keep_the_old_file_on_failure(tmp_path):
    p = tmp_path / "metrics.json"
    write_text(p, "old")

    def half_then_fail(tmp):
        tmp.write_text("ne")
        raise OSError(28, "No space left on device")

    with pytest.raises(OutputError, match=r"metrics\.json: cannot write the file \(No space"):
        atomic_write(p, half_then_fail)
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["metrics.json"]
    seen = []
    for _ in range(2):  # every write has a temporary of its own
        atomic_write(p, lambda tmp: (seen.append(tmp), tmp.write_text("new"))[1])
    assert seen[0] != seen[1] and p.read_text() == "new"
    with pytest.raises(OutputError, match="is a file, not a folder"):
        write_text(p / "x.json", "{}")


def test_bad_intervals_are_config_errors():
    for key in ("checkpoint_interval", "log_interval"):
        with pytest.raises(ConfigError, match=f"{key} must be a whole number >= 1, got 0"):
            build_config("radegs", "none", device="cpu", overrides={key: 0})


def test_mesh_overrides_get_the_config_checks(finished):
    """A bad meshing override (``triags mesh --consistency -1``) is refused before any work,
    and the run's mesh is left as it was."""
    _, run = finished
    before = (run / "mesh.ply").stat().st_mtime_ns
    with pytest.raises(ConfigError, match="consistency_views"):
        mesh_run(run, overrides={"consistency_views": -1}, progress=False)
    assert (run / "mesh.ply").stat().st_mtime_ns == before
