"""Fault injection: training processes killed at random steps (also in the middle of writing a
checkpoint) and resumed each time end with a model bit-identical to an uninterrupted run;
SIGINT and SIGTERM stop a run after a checkpoint of the step they arrived in."""

import random
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.helpers import fault_child
from tests.helpers.sphere import SphereScene
from triags.train.checkpoint import list_checkpoints
from triags.train.trainer import Trainer

ROOT = Path(__file__).resolve().parents[2]


def _child(out, step, mode):
    return subprocess.run(
        [sys.executable, "-m", "tests.helpers.fault_child", str(out), str(step), mode],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def reference():
    """The uninterrupted run's final parameters (in this process: same code, one thread)."""
    tr = Trainer(fault_child.config(), SphereScene(), None, progress=False)
    tr.train()
    return {k: v.detach().clone() for k, v in tr.model.params.items()}


def _same(reference, out):
    final = torch.load(out / "final.pt", weights_only=True)
    assert set(final) == set(reference)
    for k, v in reference.items():
        assert torch.equal(v, final[k]), f"{k} differs from the uninterrupted run"


@pytest.mark.slow
def test_random_kills_and_resumes_end_bit_identical(reference, tmp_path):
    rng = random.Random(7)
    modes = ["kill", "kill-write", "kill", "kill-write"]
    rng.shuffle(modes)
    plan, last = [], 0
    for mode in modes:  # strictly later each time, checkpoint steps for the torn writes
        step = rng.randint(last + 1, last + 8)
        if mode == "kill-write":
            step = -(-step // 5) * 5
        plan.append((step, mode))
        last = step
    assert last <= fault_child.STEPS
    out = tmp_path / "run"
    for step, mode in plan:
        p = _child(out, step, mode)
        assert p.returncode == -9, (step, mode, p.stderr[-2000:])
        # a kill never leaves a truncated checkpoint under a real name
        for _, ck in list_checkpoints(out / "checkpoints"):
            torch.load(ck, weights_only=True)
    p = _child(out, 0, "none")
    assert p.returncode == 0, p.stderr[-2000:]
    _same(reference, out)


@pytest.mark.slow
@pytest.mark.parametrize("mode,code", [("sigint", 130), ("sigterm", 143)])
def test_a_signal_stops_after_a_checkpoint_of_that_step(reference, tmp_path, mode, code):
    out = tmp_path / "run"
    p = _child(out, 13, mode)
    assert p.returncode == code, p.stderr[-2000:]
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [10, 13]
    assert f"{mode.upper()} at step 13" in p.stdout + p.stderr
    p = _child(out, 0, "none")
    assert p.returncode == 0, p.stderr[-2000:]
    _same(reference, out)


class _CrashInUpdate(Trainer):
    """Raises inside the densification/update part of step 27: the model may be half
    changed, so nothing of that step may be saved."""

    def train_step(self):
        if self.step + 1 == 27:
            orig = self.densifier.step_post_backward

            def boom(*a, **k):
                self.densifier.step_post_backward = orig
                raise RuntimeError("crash while updating")

            self.densifier.step_post_backward = boom
        return super().train_step()


def test_a_crash_during_the_update_saves_nothing_of_that_step(tmp_path, reference):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="crash while updating"):
        _CrashInUpdate(fault_child.config(), SphereScene(), out, progress=False).train()
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [20, 25]
    tr = Trainer(fault_child.config(), SphereScene(), out, progress=False, resume=True)
    assert tr.step == 25
    tr.train()
    for k, v in reference.items():
        assert torch.equal(v, tr.model.params[k]), k
