"""Checkpoints: atomic save, safe load, latest lookup with fall-back, pruning of old ones.

A checkpoint is one ``torch.save`` dict (``OUT/checkpoints/step_000123.pt``) holding everything the
trainer needs to continue bit-for-bit: parameters, Adam moments, densification statistics, the
camera order still to visit, every RNG state and the log so far, as tensors and plain Python
values only. It is loaded with ``torch.load(weights_only=True)``, which refuses any other object,
so a file planted in ``checkpoints/`` cannot run code. Files are written under a unique temporary
name and renamed (:func:`triags.outputs.atomic_write`), so a run killed mid-write never leaves a
truncated "latest" checkpoint; a damaged one found anyway is skipped for the newest readable one.
"""

from __future__ import annotations

import logging
import pickle
import re
from pathlib import Path

import numpy as np
import torch

from ..errors import CheckpointError
from ..outputs import atomic_write

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "load_latest",
    "latest_checkpoint",
    "list_checkpoints",
    "plain",
]

log = logging.getLogger("triags.train")

_NAME = re.compile(r"^step_(\d+)\.pt$")


def list_checkpoints(folder: str | Path) -> list[tuple[int, Path]]:
    """``[(step, path), ...]`` sorted by step (empty if the folder does not exist)."""
    d = Path(folder)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest_checkpoint(folder: str | Path) -> Path | None:
    cks = list_checkpoints(folder)
    return cks[-1][1] if cks else None


def plain(x):
    """``x`` with numpy values turned into tensors and Python scalars, the only kinds
    ``weights_only`` loading accepts besides containers, strings and None."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(plain(v) for v in x)
    if isinstance(x, np.ndarray):  # (int64: older torch has no uint32 tensors)
        a = x.astype(np.int64) if x.dtype == np.uint32 else x
        return torch.from_numpy(np.ascontiguousarray(a))
    if isinstance(x, np.generic):
        return x.item()
    return x


def save_checkpoint(folder: str | Path, step: int, state: dict, keep: int = 2) -> Path:
    """Write ``state`` as ``folder/step_<step>.pt`` atomically; keep the newest ``keep`` files
    (0 keeps all)."""
    d = Path(folder)
    path = d / f"step_{step:06d}.pt"
    state = plain(state)
    atomic_write(path, lambda p: torch.save(state, p), "checkpoint")
    if keep > 0:
        for _, old in list_checkpoints(d)[:-keep]:
            old.unlink(missing_ok=True)
    return path


class UnsafeCheckpoint(CheckpointError):
    """The file holds objects other than tensors and plain data."""


def load_checkpoint(path: str | Path) -> dict:
    """Read one checkpoint. CheckpointError when it is missing, unreadable or not a triags
    checkpoint; :class:`UnsafeCheckpoint` when it holds anything but tensors and plain data."""
    p = Path(path)
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{p}: checkpoint not found") from None
    except pickle.UnpicklingError as e:
        # torch names the refused global ("unsupported GLOBAL posix.system ..."); other
        # unpickling errors are damage
        if re.search(r"GLOBAL|Unsupported global", str(e)):
            raise UnsafeCheckpoint(
                f"{p}: refusing to load this checkpoint: it holds objects other than tensors "
                f"and plain data, so it was not written by triags (or was altered). Nothing in "
                f"it was run. Delete it to resume from an older checkpoint."
            ) from None
        raise CheckpointError(f"{p}: damaged checkpoint ({e})") from None
    except Exception as e:  # truncated or foreign file
        raise CheckpointError(
            f"{p}: not a readable triags checkpoint ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(state, dict) or "step" not in state or "model" not in state:
        raise CheckpointError(f"{p}: not a triags checkpoint (no step / model entries)")
    return state


def load_latest(folder: str | Path) -> tuple[Path, dict] | None:
    """The newest readable checkpoint in ``folder`` and its state, or None when there is none.
    A damaged newer one is skipped with a warning that names it; an unsafe one stops the
    resume (UnsafeCheckpoint); so does finding checkpoints of which none is readable."""
    cks = list_checkpoints(folder)
    errors = []
    for _, path in reversed(cks):
        try:
            state = load_checkpoint(path)
        except UnsafeCheckpoint:
            raise
        except CheckpointError as e:
            errors.append((str(e), path))
            continue
        for msg, bad in errors:
            # set aside, so that pruning by step number cannot delete good ones in its favour
            kept = bad.with_name(bad.name + ".damaged")
            bad.replace(kept)
            log.warning(
                "%s; resuming from the older %s instead (the damaged file is now %s)",
                msg,
                path.name,
                kept.name,
            )
        return path, state
    if errors:
        raise CheckpointError(
            "no readable checkpoint to resume from: " + "; ".join(m for m, _ in errors)
        )
    return None
