"""Checkpoints are data, never code; a damaged newest one falls back to an older one; one of
another scene is refused before anything loads."""

import os

import pytest
import torch

from tests.helpers.sphere import SphereScene
from tests.train.test_trainer import _cfg
from triags.errors import CheckpointError
from triags.train.checkpoint import UnsafeCheckpoint, list_checkpoints, load_checkpoint
from triags.train.trainer import Trainer


class _RunsCode:
    """Unpickling this runs a shell command: what a planted checkpoint would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(sphere_scene, tmp_path):
    marker = tmp_path / "it_ran"
    ck = tmp_path / "run" / "checkpoints"
    ck.mkdir(parents=True)
    torch.save({"step": 5, "model": _RunsCode(marker)}, ck / "step_000005.pt")
    with pytest.raises(UnsafeCheckpoint, match="refusing to load this checkpoint"):
        load_checkpoint(ck / "step_000005.pt")
    with pytest.raises(CheckpointError, match="Nothing in it was run"):
        Trainer(_cfg(), sphere_scene, tmp_path / "run", progress=False, resume=True)
    assert not marker.exists()


def test_a_damaged_newest_checkpoint_falls_back_to_the_older_one(sphere_scene, tmp_path, caplog):
    out = tmp_path / "run"
    Trainer(_cfg(), sphere_scene, out, progress=False).train()
    (s40, p40), (s60, p60) = list_checkpoints(out / "checkpoints")
    assert (s40, s60) == (40, 60)
    p60.write_bytes(p60.read_bytes()[: p60.stat().st_size // 3])  # a torn write
    with caplog.at_level("WARNING", logger="triags.train"):
        tr = Trainer(_cfg(), sphere_scene, out, progress=False, resume=True)
    assert tr.step == 40 and tr.resumed_from == p40
    assert (
        "step_000060.pt" in caplog.text and "resuming from the older step_000040.pt" in caplog.text
    )
    # set aside, so that keep_checkpoints pruning cannot count it as the newest
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_000040.pt",
        "step_000060.pt.damaged",
    ]
    p40.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="no readable checkpoint to resume from"):
        Trainer(_cfg(), sphere_scene, out, progress=False, resume=True)


def test_a_checkpoint_of_another_scene_is_refused(sphere_scene, tmp_path):
    out = tmp_path / "run"
    Trainer(_cfg(iterations=20), sphere_scene, out, progress=False).train()
    with pytest.raises(CheckpointError, match="trained on 8 views, the scene now has 6"):
        Trainer(_cfg(iterations=20), SphereScene(n=6), out, progress=False, resume=True)
    with pytest.raises(CheckpointError, match="sh_degree=3, the run asks for 1"):
        Trainer(_cfg(iterations=20, sh_degree=1), sphere_scene, out, progress=False, resume=True)
