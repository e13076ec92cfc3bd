"""Where the benchmarks keep their scenes and runs by default: a per-user cache folder
(``$TRIAGS_BENCH_DIR`` or ``~/.cache/triags/bench``), not a fixed, shared ``/tmp`` path that
another user or a second checkout could own or clobber."""

from __future__ import annotations

import os
from pathlib import Path


def work_dir(name: str) -> str:
    root = os.environ.get("TRIAGS_BENCH_DIR") or Path.home() / ".cache" / "triags" / "bench"
    return str(Path(root) / name)
