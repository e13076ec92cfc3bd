"""A training process for the fault-injection tests: ``python -m tests.helpers.fault_child OUT
STEP MODE`` trains the sphere scene into OUT (resuming whatever is there) and, at step STEP,
dies the way MODE says:

* ``kill``: SIGKILL in the middle of the step (after the render and losses, before the update);
* ``kill-write``: SIGKILL in the middle of writing the checkpoint of step STEP (half a file in
  its temporary);
* ``sigint`` / ``sigterm``: the signal arrives in the middle of the step, and the trainer
  stops after it;
* ``none``: run to the end, then write the final parameters to OUT/final.pt.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

STEPS = 40


def config():
    """triags with everything that carries state across steps inside the 40 steps: SH degree
    rises every 10 steps, densification at step 15, PGSR's terms and TGGC (depth cache, pixel
    sampler) from step 17."""
    from triags.train.config import build_config

    return build_config(
        "triags",
        "none",
        device="cpu",
        overrides={
            "iterations": STEPS,
            "checkpoint_interval": 5,
            "keep_checkpoints": 2,
            "log_interval": 5,
            "densification_interval": 15,
            "densify_from_iter": 200,
            "opacity_reset_interval": 3000,
            "regularization_from_iter": 12000,
            "sh_increase_interval": 7500,
            "tggc": {"n_pixels": 256, "cpu_n_pixels": 256},
        },
    )


def main(out: str, step: int, mode: str) -> int:
    import torch

    torch.set_num_threads(1)
    from tests.helpers.sphere import SphereScene
    from triags.train import checkpoint
    from triags.train.trainer import Trainer

    class Faulty(Trainer):
        def _losses(self, s, cam, r):
            res = super()._losses(s, cam, r)
            if s == step and mode == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            if s == step and mode in ("sigint", "sigterm"):
                os.kill(os.getpid(), signal.SIGINT if mode == "sigint" else signal.SIGTERM)
            return res

    if mode == "kill-write":
        save = torch.save

        def torn_save(obj, path, *a, **k):
            save(obj, path, *a, **k)
            if obj.get("step") == step:
                data = Path(path).read_bytes()
                Path(path).write_bytes(data[: len(data) // 2])
                os.kill(os.getpid(), signal.SIGKILL)

        checkpoint.torch.save = torn_save
    tr = Faulty(config(), SphereScene(), out, progress=False, resume=True)
    try:
        tr.train()
    except KeyboardInterrupt:
        return 130
    torch.save({k: v.detach() for k, v in tr.model.params.items()}, Path(out) / "final.pt")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]), sys.argv[3]))
