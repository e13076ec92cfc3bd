"""Checkpoints: atomic save, latest lookup, pruning of old ones.

A checkpoint is one ``torch.save`` dict (``OUT/checkpoints/step_000123.pt``) holding everything the
trainer needs to continue bit-for-bit: parameters, Adam moments, densification statistics, the
camera order still to visit, every RNG state and the log so far. Files are written to a temporary
name and renamed, so a run killed mid-write never leaves a truncated "latest" checkpoint.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch

from ..errors import TriagsError

__all__ = ["save_checkpoint", "load_checkpoint", "latest_checkpoint", "list_checkpoints"]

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


def save_checkpoint(folder: str | Path, step: int, state: dict, keep: int = 2) -> Path:
    """Write ``state`` as ``folder/step_<step>.pt`` atomically; keep the newest ``keep`` files."""
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"step_{step:06d}.pt"
    tmp = d / f".{path.name}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)
    if keep > 0:
        for _, old in list_checkpoints(d)[:-keep]:
            old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict:
    p = Path(path)
    try:
        # our own files: they hold numpy RNG state and plain python objects, not only tensors
        return torch.load(p, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise TriagsError(f"{p}: checkpoint not found") from None
    except Exception as e:  # truncated or foreign file
        raise TriagsError(f"{p}: not a readable triags checkpoint ({type(e).__name__}: {e})") from None
