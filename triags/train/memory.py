"""How a training process keeps the memory it frees.

A training step allocates and frees the same few-megabyte buffers (gradients, rendered planes,
loss maps) every step. glibc's malloc hands the top of its heap back to the system once more
than 128 KiB of it is free, and serves blocks above its (adaptive) mmap threshold with fresh
mappings, so the next step touches new pages and the kernel zero-fills each on first touch: a
`triags` step of the step bench took ~1,200 minor page faults, the same step with the freed
memory kept ~20 (bench/RESULTS.md, "Training step, every method"; 0-5% of the step's time,
within this VM's run-to-run noise). Kept: a trim threshold of 1 GiB and a fixed mmap threshold
at glibc's ceiling (32 MiB), set once per process when the first trainer starts.

Buffers above 32 MiB (a scene of millions of Gaussians has some) are still mapped per step.
A ``MALLOC_TRIM_THRESHOLD_``, ``MALLOC_MMAP_THRESHOLD_`` or a ``GLIBC_TUNABLES`` malloc
threshold in the environment wins (glibc read it at start-up); ``TRIAGS_KEEP_FREED_MEMORY=0``
keeps glibc's defaults (a process that must give memory back between steps); other C
libraries are left alone.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
TRIM_BYTES = 1 << 30
DEFAULT_TRIM_BYTES = 128 << 10
MMAP_BYTES = 32 << 20  # glibc refuses more on 64-bit (HEAP_MAX_SIZE / 2)

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Set the malloc thresholds above (once); True when they are in force."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or not _glibc():
        return False
    if any(k in os.environ for k in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_")):
        return False
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if "malloc.trim_threshold" in tunables or "malloc.mmap_threshold" in tunables:
        return False
    if os.environ.get("TRIAGS_KEEP_FREED_MEMORY", "1").strip() in ("0", "false", "no", "off"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    if mallopt(_M_TRIM_THRESHOLD, TRIM_BYTES) != 1:
        return False
    if mallopt(_M_MMAP_THRESHOLD, MMAP_BYTES) != 1:  # both or neither
        mallopt(_M_TRIM_THRESHOLD, DEFAULT_TRIM_BYTES)
        log.debug("mallopt refused the mmap threshold; malloc keeps its defaults")
        return False
    _applied = True
    return True


def _glibc() -> bool:
    try:
        return bool(os.confstr("CS_GNU_LIBC_VERSION"))
    except (ValueError, OSError, AttributeError):  # not glibc (musl has no such name)
        return False
