import csv
import json
import os

import numpy as np
import pytest

from tests.helpers.eval_scenes import DTU_SCALE, make_dtu, write_mesh
from tests.helpers.fake_train import fake_pipeline
from triags.app import cli, suite
from triags.errors import ConfigError, DatasetError
from triags.eval import fixtures


@pytest.fixture(scope="module")
def dtu_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("dtu_root"))
    for scan in (1, 2, 3):
        make_dtu(root, scan=scan)
    return root


def _calls(out):
    p = os.path.join(out, "calls.log")
    return open(p).read().split() if os.path.isfile(p) else []


def test_suite_trains_scores_and_tabulates(dtu_root, tmp_path):
    out = str(tmp_path / "out")
    res = suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline)
    rows = {r["scene"]: r for r in res["rows"]}
    assert set(rows) == {"scan1", "scan2", "scan3"}
    for scan in (1, 2, 3):
        r = rows[f"scan{scan}"]
        assert r["status"] == "done" and r["trained"]
        # the fake mesh is pushed out by 0.2 mm per scan id
        assert r["scores"]["chamfer"] == pytest.approx(0.2 * scan, abs=0.05)
    md = open(res["markdown"]).read()
    assert "mask carving (2DGS)" in md and "| TriaGS | 0.35 | 0.58 |" in md
    assert "| scan2 |" in md
    with open(res["csv"]) as f:
        table = list(csv.DictReader(f))
    ours = [t for t in table if t["source"] == "this run" and t["metric"] == "chamfer"]
    assert len(ours) == 3
    paper = [t for t in table if t["method"] == "TriaGS" and t["scene"] == "scan24"]
    assert float(paper[0]["value"]) == 0.35
    # the paper preset and the suite's call were passed through
    m = json.load(open(os.path.join(out, "scan1", "metrics.json")))
    assert m["preset"] == "dtu" and m["device"] == "cpu"
    assert sorted(_calls(out)) == ["scan1", "scan2", "scan3"]


def test_suite_resumes_and_rescores(dtu_root, tmp_path):
    out = str(tmp_path / "out")
    suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline, scenes=["1", "scan2"])
    assert sorted(_calls(out)) == ["scan1", "scan2"]
    # a second run skips finished scenes entirely
    res = suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline, scenes=["1", "2"])
    assert all(r.get("skipped") for r in res["rows"])
    assert sorted(_calls(out)) == ["scan1", "scan2"]
    # a scene trained but not scored (no suite_result.json) is scored without retraining
    os.remove(os.path.join(out, "scan1", suite.RESULT_FILE))
    res = suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline, scenes=["1"])
    assert res["rows"][0]["trained"] is False and res["rows"][0]["status"] == "done"
    assert sorted(_calls(out)) == ["scan1", "scan2"]


def test_one_failing_scene_does_not_stop_the_others(dtu_root, tmp_path):
    flag = os.path.join(dtu_root, "scan3", "FAIL")
    open(flag, "w").close()
    try:
        res = suite.run_suite(
            "dtu",
            dtu_root,
            str(tmp_path / "out"),
            train_fn=fake_pipeline,
            score_opts={"cull": False},
        )
    finally:
        os.remove(flag)
    st = {r["scene"]: r["status"] for r in res["rows"]}
    assert st == {"scan1": "done", "scan2": "done", "scan3": "failed"}
    md = open(res["markdown"]).read()
    assert "simulated crash in scan3" in md and "none (PGSR convention" in md


def test_force_retrains_from_scratch(dtu_root, tmp_path):
    """--force trains again into a cleared run folder (it used to pass resume=True, so a
    finished run 'retrained' in no time and kept its old files)."""
    out = str(tmp_path / "out")
    suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline, scenes=["2"])
    run = os.path.join(out, "scan2")
    open(os.path.join(run, "stale.txt"), "w").close()
    res = suite.run_suite("dtu", dtu_root, out, train_fn=fake_pipeline, scenes=["2"], force=True)
    assert res["rows"][0]["trained"] and res["rows"][0]["status"] == "done"
    assert json.load(open(os.path.join(run, "metrics.json")))["resume"] is False
    assert not os.path.exists(os.path.join(run, "stale.txt"))
    assert _calls(out) == ["scan2", "scan2"]


def test_a_killed_scene_is_recorded_and_the_others_go_on(dtu_root, tmp_path):
    """A scene whose process dies (SIGKILL, as the OOM killer sends) is a 'crashed' row with the
    signal and its log's last lines; the other scenes run, and the tables say what happened."""
    flag = os.path.join(dtu_root, "scan2", "KILL")
    open(flag, "w").close()
    try:
        res = suite.run_suite(
            "dtu",
            dtu_root,
            str(tmp_path / "out"),
            train_fn=fake_pipeline,
            score_opts={"cull": False},
            jobs=1,
        )
    finally:
        os.remove(flag)
    rows = {r["scene"]: r for r in res["rows"]}
    assert {k: r["status"] for k, r in rows.items()} == {
        "scan1": "done",
        "scan2": "crashed",
        "scan3": "done",
    }
    dead = rows["scan2"]
    assert dead["signal"] == "SIGKILL" and "training scan2 until the kill" in dead["log_tail"]
    saved = json.load(open(os.path.join(str(tmp_path / "out"), "scan2", suite.RESULT_FILE)))
    assert saved["status"] == "crashed"
    md = open(res["markdown"]).read()
    assert "scan2: the scene's process was killed by SIGKILL" in md and "| scan3 |" in md
    # the summary on disk was written as the scenes ended
    summary = json.load(open(os.path.join(str(tmp_path / "out"), "suite.json")))
    assert len(summary["rows"]) == 3


def test_a_scene_row_larger_than_a_pipe_comes_back(dtu_root, tmp_path):
    flag = os.path.join(dtu_root, "scan1", "BIGFAIL")
    open(flag, "w").close()
    try:
        res = suite.run_suite(
            "dtu", dtu_root, str(tmp_path / "out"), train_fn=fake_pipeline, scenes=["1"]
        )
    finally:
        os.remove(flag)
    assert res["rows"][0]["status"] == "failed" and len(res["rows"][0]["error"]) > 300_000


def test_the_suite_clears_only_folders_it_made(dtu_root, tmp_path):
    """-o on the dataset itself is refused; a folder in the way that the suite did not make is
    an error for that scene, never deleted."""
    with pytest.raises(ConfigError, match="overlaps its scene folder|is the dataset root"):
        suite.run_suite("dtu", dtu_root, dtu_root, train_fn=fake_pipeline)
    out = tmp_path / "out"
    (out / "scan1").mkdir(parents=True)
    (out / "scan1" / "mine.txt").write_text("keep")
    res = suite.run_suite("dtu", dtu_root, str(out), train_fn=fake_pipeline, scenes=["1", "2"])
    rows = {r["scene"]: r for r in res["rows"]}
    assert (
        rows["scan1"]["status"] == "failed" and "not made by triags suite" in rows["scan1"]["error"]
    )
    assert (out / "scan1" / "mine.txt").read_text() == "keep"
    assert rows["scan2"]["status"] == "done"


def test_unknown_scene_and_bad_root(dtu_root, tmp_path):
    with pytest.raises(DatasetError, match="scan99"):
        suite.discover("dtu", dtu_root, ["99"])
    with pytest.raises(DatasetError, match="no dtu scenes"):
        suite.discover("dtu", str(tmp_path), None)


def test_cli_suite_and_eval(dtu_root, tmp_path, capsys):
    out = str(tmp_path / "out")
    rc = cli.main(
        [
            "suite",
            "--dataset",
            "dtu",
            "--root",
            dtu_root,
            "-o",
            out,
            "--scenes",
            "2",
            "--train-fn",
            "tests.helpers.fake_train:fake_pipeline",
        ]
    )
    assert rc == 0
    assert "| scan2 |" in capsys.readouterr().out
    # re-score the run directory with the generic metrics against the GT sphere
    V, F = fixtures.sphere_mesh(0.5, resolution=60)
    gt = write_mesh(str(tmp_path / "gt.ply"), V, F)
    rc = cli.main(
        [
            "eval",
            os.path.join(out, "scan2"),
            "--gt",
            gt,
            "--threshold",
            "0.05",
            "--samples",
            "20000",
        ]
    )
    assert rc == 0
    m = json.load(open(os.path.join(out, "scan2", "metrics.json")))
    assert m["preset"] == "dtu"  # the pipeline's keys are kept
    assert m["eval"]["geometry"]["chamfer"] == pytest.approx(0.02, abs=0.004)
    assert m["eval"]["geometry"]["f1"] == pytest.approx(1.0)
    # and with the DTU protocol, in mm
    rc = cli.main(
        [
            "eval",
            os.path.join(out, "scan2"),
            "--protocol",
            "dtu",
            "--gt",
            os.path.join(dtu_root, "Offical_DTU_Dataset"),
            "--scene",
            os.path.join(dtu_root, "scan2"),
        ]
    )
    assert rc == 0
    m = json.load(open(os.path.join(out, "scan2", "metrics.json")))
    assert m["eval"]["dtu"]["overall"] == pytest.approx(0.02 * DTU_SCALE[0, 0], abs=0.05)
    # user errors are messages, not tracebacks
    assert cli.main(["eval", str(tmp_path / "nope"), "--gt", gt]) == 2


def test_ablation_k_rows(dtu_root, tmp_path):
    res = suite.run_suite(
        "dtu",
        dtu_root,
        str(tmp_path / "out"),
        train_fn=fake_pipeline,
        scenes=["1"],
        ablation_k=[1, 12],
        score_opts={"cull": False},
    )
    ks = sorted(r["ablation_k"] for r in res["rows"] if "ablation_k" in r)
    assert ks == [1, 12]
    md = open(res["markdown"]).read()
    assert "| k=12 |" in md and "0.71" in md  # the paper's F1 for k = 12


def test_parallel_local_workers(dtu_root, tmp_path):
    res = suite.run_suite(
        "dtu",
        dtu_root,
        str(tmp_path / "out"),
        train_fn=fake_pipeline,
        jobs=2,
        score_opts={"cull": False},
    )
    assert [r["status"] for r in res["rows"]] == ["done"] * 3
    assert {r["device"] for r in res["rows"]} == {"cpu"}


@pytest.mark.skipif(
    bool(os.environ.get("TRIAGS_SKIP_RAY")),
    reason="TRIAGS_SKIP_RAY set (a local Ray instance takes 8-27 s to start here)",
)
def test_ray_backend_local(dtu_root, tmp_path):
    ray = pytest.importorskip("ray")
    try:
        res = suite.run_suite(
            "dtu",
            dtu_root,
            str(tmp_path / "out"),
            train_fn=fake_pipeline,
            scenes=["1", "2"],
            ray_address="local",
            score_opts={"cull": False},
        )
    finally:
        ray.shutdown()
    st = [r["status"] for r in res["rows"]]
    assert st == ["done", "done"], [r.get("error") for r in res["rows"]]
    assert res["rows"][1]["scores"]["chamfer"] == pytest.approx(0.4, abs=0.05)
    assert np.isfinite(res["rows"][0]["scores"]["accuracy"])
