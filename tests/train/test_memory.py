"""The trainer's malloc thresholds: a freed step buffer stays with the process for the next step.

glibc's defaults serve a multi-megabyte buffer from a fresh mapping and hand it back on free,
so the next step's buffer is zero-filled page by page again (bench/RESULTS.md, "Training step,
every method": ~1,200 minor faults a `triags` step with the defaults, ~20 with these settings).
"""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only"
)

_CHILD = r"""
import ctypes, ctypes.util, sys, torch

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.mallinfo2.restype = MallInfo2
if sys.argv[1] == "keep":
    from triags.train.memory import keep_freed_memory
    assert keep_freed_memory()
before = libc.mallinfo2()
x = torch.ones(5_000_000)  # 20 MB, a step-sized buffer
during = libc.mallinfo2()
del x
after = libc.mallinfo2()
# what it added to the mapped blocks while it lived, and to the free heap once gone (MB)
print((during.hblkhd - before.hblkhd) / 1e6, (after.fordblks - before.fordblks) / 1e6)
"""


def _child(mode: str) -> tuple[float, float]:
    # the parent's allocator settings would decide the outcome: none of them here
    drop = ("MALLOC_", "GLIBC_TUNABLES", "LD_PRELOAD", "TRIAGS_KEEP_FREED_MEMORY")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, env=env
    )
    if "mallinfo2" in out.stderr:
        pytest.skip("this C library has no mallinfo2 (glibc >= 2.33)")
    assert out.returncode == 0, out.stderr
    mapped, kept = map(float, out.stdout.split()[-2:])
    return mapped, kept


def test_a_freed_step_buffer_stays_in_the_heap():
    mapped, kept = _child("default")
    # glibc's defaults: the 20 MB buffer is its own mapping, unmapped on free
    assert mapped >= 20.0 and kept < 1.0, (mapped, kept)
    mapped, kept = _child("keep")
    # kept: it came from the heap, and its pages stay for the next step's buffers (the heap's
    # free top before it may have covered part of it, hence not the full 20 MB)
    assert mapped < 1.0 and kept >= 16.0, (mapped, kept)


@pytest.mark.parametrize(
    "var, value", [("MALLOC_TRIM_THRESHOLD_", "131072"), ("TRIAGS_KEEP_FREED_MEMORY", "0")]
)
def test_an_environment_setting_wins(var, value):
    code = "from triags.train.memory import keep_freed_memory; print(keep_freed_memory())"
    env = dict(os.environ, **{var: value})
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "False", out.stderr
