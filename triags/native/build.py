"""Build (once, cached) and load the C++ CPU extension: the rasterizer's and the losses' kernels.

The extension is compiled by ``torch.utils.cpp_extension.load`` (ninja, -O3, OpenMP,
-march=native) into ``$TRIAGS_EXT_DIR`` or ``~/.cache/triags/ext/<key>``. The key hashes the
sources, the compiler flags, the CPU's instruction-set flags (``-march=native`` code must not run on
another CPU), torch and Python versions, so a cached build is reused only where it is valid.
``python -m triags.native.build`` pre-builds it. Anything missing (compiler, Python or torch
headers, ninja) becomes a :class:`~triags.errors.BackendError` that says what to install.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import sys
import sysconfig
import threading
import time
from pathlib import Path

from ..errors import BackendError

_HERE = Path(__file__).resolve().parent
_CSRC = _HERE / "csrc"
SOURCES = [
    "bindings.cpp",
    "cpu/preprocess.cpp",
    "cpu/binning.cpp",
    "cpu/forward.cpp",
    "cpu/backward.cpp",
    "cpu/sh.cpp",
    "losses/ssim.cpp",
    "losses/depth_normal.cpp",
    "losses/consensus.cpp",
    "losses/tggc_obs.cpp",
    "losses/tggc_loss.cpp",
    "losses/ncc.cpp",
    "losses/footprint.cpp",
    "losses/region.cpp",
    "losses/geo.cpp",
    "losses/homography.cpp",
]
HEADERS = [
    "gaussian_math.h",
    "cpu/simd.h",
    "cpu/raster_cpu.h",
    "losses/losses_cpu.h",
    "losses/tggc_pixel.h",
]
CFLAGS = ["-O3", "-fopenmp", "-march=native", "-fno-math-errno"]
_lock = threading.Lock()
_module = None
_error: BackendError | None = None

INSTALL_HINT = (
    "on Debian/Ubuntu: `apt-get install -y g++ python3-dev` and `pip install ninja`; "
    "or use backend='reference' for tiny scenes"
)


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build_key() -> str:
    import torch

    h = hashlib.sha256()
    for rel in SOURCES + HEADERS:
        h.update(rel.encode())
        h.update((_CSRC / rel).read_bytes())
    for part in (" ".join(CFLAGS), _cpu_flags(), torch.__version__, sys.version):
        h.update(part.encode())
    return h.hexdigest()[:16]


def build_dir() -> Path:
    root = os.environ.get("TRIAGS_EXT_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "triags" / "ext"
    return base / build_key()


def _missing() -> list[str]:
    out = []
    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None and shutil.which("g++") is None:
        out.append(f"a C++ compiler (no `{cxx}` or `g++` on PATH)")
    inc = sysconfig.get_paths().get("include")
    if not inc or not (Path(inc) / "Python.h").exists():
        out.append(f"the Python development headers (no Python.h in {inc})")
    try:
        from torch.utils.cpp_extension import include_paths

        if not any((Path(p) / "torch" / "extension.h").exists() for p in include_paths()):
            out.append("torch's C++ headers (torch/extension.h)")
    except Exception:  # pragma: no cover - torch without cpp_extension
        out.append("torch.utils.cpp_extension")
    try:
        import ninja  # noqa: F401
    except ImportError:
        if shutil.which("ninja") is None:
            out.append("ninja (`pip install ninja`)")
    return out


def load(verbose: bool = False):
    """Return the compiled module, building it on first use; BackendError if impossible."""
    global _module, _error
    if _module is not None:
        return _module
    if _error is not None:
        raise _error
    with _lock:
        if _module is not None:
            return _module
        missing = _missing()
        if missing:
            _error = BackendError(
                "the C++ kernels cannot be built: missing "
                + "; ".join(missing)
                + f" ({INSTALL_HINT})"
            )
            raise _error
        import torch.utils.cpp_extension as ce

        d = build_dir()
        d.mkdir(parents=True, exist_ok=True)
        if "ninja" not in os.environ.get("PATH", ""):
            try:
                import ninja

                os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
            except (ImportError, AttributeError):
                pass
        try:
            _module = ce.load(
                name="triags_native_cpu",
                sources=[str(_CSRC / s) for s in SOURCES],
                extra_cflags=CFLAGS,
                extra_ldflags=["-fopenmp"],
                extra_include_paths=[str(_CSRC)],
                build_directory=str(d),
                verbose=verbose,
            )
        except Exception as e:  # compiler errors, linker errors
            msg = str(e).strip().splitlines()
            tail = "\n".join(msg[-25:])
            _error = BackendError(
                f"building the C++ kernels in {d} failed ({INSTALL_HINT}); "
                f"compiler output (last lines):\n{tail}"
            )
            raise _error from None
        return _module


def missing() -> list[str]:
    """What the CPU build needs and this machine lacks (empty when it can build)."""
    return _missing()


def available() -> bool:
    """Whether the extension loads here (building it on first call); never raises."""
    try:
        load()
        return True
    except BackendError:
        return False


def main(argv: list[str] | None = None) -> int:
    """``python -m triags.native.build [-v]``: compile the C++ kernels now (the install script
    runs it). Exits 0 when they are built or cached, 1 with what is missing otherwise."""
    verbose = "-v" in (argv if argv is not None else sys.argv[1:])
    t0 = time.time()
    try:
        load(verbose=verbose)
    except BackendError as e:
        print(f"triags.native.build: {e}", file=sys.stderr)
        return 1
    print(f"triags.native.build: C++ kernels ready in {build_dir()} ({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
