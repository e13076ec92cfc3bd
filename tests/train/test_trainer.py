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


def test_free_space_pruning_drops_floaters_and_keeps_the_ground(sphere_scene):
    """A model that is a ground square (flat discs on it) plus small floaters 0.15 above it,
    seen by a ring of views looking down: the pruning renders the model's own depths and
    removes the floaters alone, and the optimiser's state follows the removed rows."""
    import copy

    from tests.helpers.cameras import ring_cameras
    from triags.model.gaussians import inverse_sigmoid

    t = torch.linspace(-1.0, 1.0, 40)
    gx, gy = torch.meshgrid(t, t, indexing="ij")
    ground = torch.stack([gx.reshape(-1), gy.reshape(-1), torch.zeros(1600)], 1)
    g = torch.Generator().manual_seed(3)
    floaters = torch.rand(40, 3, generator=g) - 0.5
    floaters[:, 2] = 0.15
    sc = copy.copy(sphere_scene)
    # 160x120: at 40x30 one pixel of a ground seen at 34 degrees spans ~4% of its depth,
    # which the 3x3 nearest-surface window takes off the margin
    sc.train_cameras = ring_cameras(
        n=8, radius=3.0, elev=2.0, spread_deg=360, width=160, height=120, f=160.0
    )
    sc.image = lambda cam: torch.full((cam.height, cam.width, 3), 0.5)
    sc.points = torch.cat([ground, floaters]).numpy()
    sc.point_colors = torch.full((1640, 3), 0.5).numpy()
    tr = Trainer(_cfg(), sc, progress=False)
    m = tr.model
    with torch.no_grad():  # discs flat on the ground, floaters small and half transparent
        m.params["quats"][:] = torch.tensor([1.0, 0.0, 0.0, 0.0])
        m.params["log_scales"][:1600] = torch.tensor([0.03, 0.03, 0.002]).log()
        m.params["log_scales"][1600:] = math.log(0.01)
        m.params["opacity_logits"][:1600] = inverse_sigmoid(torch.tensor(0.95))
        m.params["opacity_logits"][1600:] = inverse_sigmoid(torch.tensor(0.3))
    assert tr.train_step() is not None  # Adam has state for every row now
    removed = tr.prune_contradicted()
    z = m.means.detach()[:, 2]
    assert (z > 0.1).sum() == 0, int((z > 0.1).sum())  # the floaters went
    assert removed <= 40 + 0.02 * 1600, removed  # and hardly any of the ground
    assert m.filter_3d.shape[0] == m.num == tr.densifier.accum.shape[0]
    assert tr.optimizer.state[m.params["means"]]["exp_avg"].shape[0] == m.num
    assert tr.train_step() is not None


def test_free_space_pruning_waits_for_opacities_to_recover_from_a_reset(sphere_scene):
    """Pruning runs at the last densification event before each opacity reset and at the
    last event, never at or right after a reset (when every view sees through everything)."""

    def due(until):
        tr = Trainer(_cfg(densify_until_iter=until), sphere_scene, progress=False)
        s = tr.sched
        assert (s.densification_interval, s.opacity_reset_interval) == (15, 45)
        return [k for k in range(1, 60) if k % 15 == 0 and tr._prune_due(k)]

    # events 15, 30, 45 and a reset at 45: the event before it; the last one is the reset's
    assert due(30000) == [30]
    # events 15, 30 (the last), the reset at 45 after densification ends
    assert due(20000) == [30]
