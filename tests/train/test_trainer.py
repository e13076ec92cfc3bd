"""The training loop: it learns, resumes bit-for-bit after a kill, and survives a NaN."""

import math

import pytest
import torch

from triags.train.checkpoint import latest_checkpoint, list_checkpoints
from triags.train.config import build_config
from triags.train.trainer import Trainer, TrainingDiverged

STEPS = 60


def _cfg(method="radegs", **kw):
    ov = {
        "iterations": STEPS,
        "checkpoint_interval": 20,
        "log_interval": 5,
        "densification_interval": 15,
        "densify_from_iter": 200,
        "opacity_reset_interval": 3000,
        "regularization_from_iter": 10000,
        "sh_increase_interval": 500,
    }
    # with these 30k-frame values and 60 steps: densify every 15 steps from step 1 to 30,
    # depth-normal from step 20, SH degree up every 10 steps
    ov.update(kw)
    return build_config(method, "none", device="cpu", overrides=ov)


class Killed(Exception):
    pass


class KilledAt(Trainer):
    """Crashes at the start of step ``kill_step`` (an exception; tests/train/test_faults.py
    kills real processes)."""

    kill_step = 47

    def train_step(self):
        if self.step + 1 == self.kill_step:
            raise Killed()
        return super().train_step()


def test_training_reduces_the_loss_and_densifies(sphere_scene):
    tr = Trainer(_cfg(), sphere_scene, progress=False)
    n0 = tr.model.num
    tr.train()
    rows = tr.log_rows
    assert rows[0]["step"] == 1 and rows[-1]["step"] == STEPS
    first = sum(r["loss"] for r in rows[:2]) / 2
    last = sum(r["loss"] for r in rows[-3:]) / 3
    assert last < 0.85 * first
    assert sum(r["psnr"] for r in rows[-3:]) / 3 > rows[0]["psnr"] + 2
    assert tr.densifier.history and tr.model.num != n0
    assert tr.model.active_sh_degree == 3
    assert any(r["depth_normal"] > 0 for r in rows) and rows[0]["depth_normal"] == 0


def test_resume_after_a_crash_is_bit_for_bit(sphere_scene, tmp_path):
    ref = Trainer(_cfg(), sphere_scene, tmp_path / "ref", progress=False)
    ref.train()

    out = tmp_path / "killed"
    with pytest.raises(Killed):
        KilledAt(_cfg(), sphere_scene, out, progress=False).train()
    steps = [s for s, _ in list_checkpoints(out / "checkpoints")]
    assert steps == [40, 46]  # keep_checkpoints=2; the crash in step 47 saved the end of 46
    resumed = Trainer(_cfg(), sphere_scene, out, progress=False, resume=True)
    assert resumed.step == 46
    resumed.train()
    assert latest_checkpoint(out / "checkpoints").name == f"step_{STEPS:06d}.pt"
    for name, p in ref.model.params.items():
        q = resumed.model.params[name]
        assert p.shape == q.shape, name
        assert torch.equal(p, q), f"{name} differs after resume"
    assert [r["loss"] for r in ref.log_rows] == [r["loss"] for r in resumed.log_rows]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]  # noqa
    assert strip(ref.log_rows) == strip(resumed.log_rows)
    head = (out / "log.csv").read_text().splitlines()
    assert head[0].startswith("step,loss") and len(head) == len(ref.log_rows) + 1


def test_resume_with_multiview_terms_is_bit_for_bit(sphere_scene, tmp_path):
    """pgsr/triags carry more state than the model: the depth cache of the k neighbours and the
    pixel sampler. Both are in the checkpoint, so a killed triags run resumes bit-for-bit."""
    kw = dict(
        method="triags",
        regularization_from_iter=5000,
        tggc={"start_frac": 0.25, "n_pixels": 256, "cpu_n_pixels": 256},
    )
    ref = Trainer(_cfg(**kw), sphere_scene, tmp_path / "ref", progress=False)
    ref.train()
    # the multi-view terms ran before the step-40 checkpoint, with TGGC's depth cache filled
    assert sum(r["multiview"] > 0 for r in ref.log_rows if r["step"] <= 40) >= 2
    assert ref.mv_terms.tggc.enabled and len(ref.mv_state.cache) > 1
    out = tmp_path / "killed"
    with pytest.raises(Killed):
        KilledAt(_cfg(**kw), sphere_scene, out, progress=False).train()
    resumed = Trainer(_cfg(**kw), sphere_scene, out, progress=False, resume=True)
    assert resumed.step == 46 and len(resumed.mv_state.cache) > 1
    resumed.train()
    for name, p in ref.model.params.items():
        assert torch.equal(p, resumed.model.params[name]), f"{name} differs after resume"
    assert [r["loss"] for r in ref.log_rows] == [r["loss"] for r in resumed.log_rows]


class NaNAt(Trainer):
    nan_steps = {33}
    one_shot = True

    def render(self, cam, sh_degree=None, **kw):
        r = super().render(cam, sh_degree, **kw)
        if self.step + 1 in self.nan_steps and r.color is not None:
            if self.one_shot:  # a transient fault: it does not recur after the rollback
                self.nan_steps = self.nan_steps - {self.step + 1}
            r.color = r.color * float("nan")
        return r


def test_nan_loss_rolls_back_with_lower_learning_rate(sphere_scene, tmp_path):
    tr = NaNAt(_cfg(), sphere_scene, tmp_path, progress=False)
    tr.nan_steps = {33}
    tr.train()
    assert tr.step == STEPS
    assert (
        len(tr.events) == 1
        and "step 33" in tr.events[0]
        and "rolled back to step 20" in tr.events[0]
    )
    assert tr.lr_scale == 0.5
    assert all(torch.isfinite(p).all() for p in tr.model.params.values())
    assert math.isfinite(tr.log_rows[-1]["loss"])


def test_persistent_nan_stops_with_a_clear_error(sphere_scene):
    tr = NaNAt(_cfg(max_rollbacks=2), sphere_scene, progress=False)
    tr.nan_steps, tr.one_shot = set(range(10, STEPS + 1)), False
    with pytest.raises(TrainingDiverged, match="diverged at step 10"):
        tr.train()
