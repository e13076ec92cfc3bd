"""Find a CUDA toolchain, compile-check the CUDA rasterizer sources, and build/load the extension.

Kept apart from the C++ CPU build (``build.py``): nothing here runs unless the CUDA backend is
asked for, so the CPU build never depends on CUDA being present.

Toolchain search order (first hit wins), see :func:`find_toolchain`:

1. ``TRIAGS_CUDA_HOME``, then ``CUDA_HOME`` / ``CUDA_PATH`` (a folder with ``bin/nvcc``);
2. ``nvcc`` on ``PATH``;
3. the PyPI wheels: ``nvidia/cu13/bin/nvcc`` (``pip install "nvidia-cuda-nvcc==13.2.*"``, CUDA 13
   layout, runtime headers beside it), or ``nvidia/cuda_nvcc/bin/nvcc`` (CUDA 12 wheels, runtime
   headers in ``nvidia/cuda_runtime/include``).

Design: the ``.cu`` kernels include only CUDA headers and the shared math header (never torch), so
they compile in seconds per architecture and the compile check needs no torch headers in nvcc;
the thin torch-facing layer is ``csrc/cuda/bindings.cpp``, compiled by the host compiler.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from ..errors import BackendError

CSRC = Path(__file__).resolve().parent / "csrc"
CUDA_DIR = CSRC / "cuda"
EXT_NAME = "triags_cuda"
# Flags shared by the compile check and the real build, so the check compiles what ships.
# No --use_fast_math: IEEE division/sqrt keep the GPU within float rounding of the CPU kernels.
NVCC_FLAGS = ["-std=c++20", "-O3", "-lineinfo", "--expt-relaxed-constexpr"]
INSTALL_HINT = (
    "install a CUDA toolkit whose major version matches torch.version.cuda, or "
    'pip install "triags[cuda]" (PyPI nvcc: nvidia-cuda-nvcc, nvidia-nvvm and '
    "nvidia-cuda-crt of the same version), or set CUDA_HOME to a folder with bin/nvcc"
)


@dataclass(frozen=True)
class Toolchain:
    """A usable nvcc: ``home`` plays the role of CUDA_HOME (``bin/nvcc``, ``include``, ``lib``)."""

    home: Path
    nvcc: Path
    include_dirs: tuple[Path, ...]  # CUDA runtime + CCCL (cub/thrust) headers
    lib_dirs: tuple[Path, ...]  # where libcudart.so* lives
    version: str  # "13.2"


def _nvcc_version(nvcc: Path) -> str | None:
    try:
        out = subprocess.run(
            [str(nvcc), "--version"], capture_output=True, text=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    m = re.search(r"release (\d+\.\d+)", out)
    return m.group(1) if m else None


def _site_dirs() -> list[Path]:
    dirs = [Path(p) for p in sys.path if p]
    for key in ("purelib", "platlib"):
        p = sysconfig.get_paths().get(key)
        if p:
            dirs.append(Path(p))
    seen, out = set(), []
    for d in dirs:
        if d not in seen and (d / "nvidia").is_dir():
            seen.add(d)
            out.append(d)
    return out


def _candidates() -> list[Path]:
    """Folders that may be a CUDA home, in search order."""
    homes = [os.environ.get(k) for k in ("TRIAGS_CUDA_HOME", "CUDA_HOME", "CUDA_PATH")]
    out = [Path(h) for h in homes if h]
    on_path = shutil.which("nvcc")
    if on_path:
        out.append(Path(on_path).resolve().parent.parent)
    for site in _site_dirs():
        out += [site / "nvidia" / "cu13", site / "nvidia" / "cuda_nvcc"]
    return out


def _headers_for(home: Path) -> tuple[list[Path], list[Path]]:
    """Include and library folders for a home, covering the PyPI wheel layouts."""
    inc = [home / "include", home / "include" / "cccl"]
    lib = [home / "lib64", home / "lib"]
    nvidia = home.parent
    if nvidia.name == "nvidia":  # a wheel layout: sibling packages hold runtime and CCCL
        for pkg in ("cu13", "cuda_runtime", "cuda_cccl"):
            inc += [nvidia / pkg / "include", nvidia / pkg / "include" / "cccl"]
            lib += [nvidia / pkg / "lib"]
    keep = lambda ps: list(dict.fromkeys(p for p in ps if p.is_dir()))  # noqa: E731
    return keep(inc), keep(lib)


def _torch_cuda_major() -> str | None:
    try:
        import torch
    except ImportError:
        return None
    return torch.version.cuda.split(".")[0] if torch.version.cuda else None


def find_toolchain() -> Toolchain | None:
    """A working nvcc with CUDA runtime headers (``cuda_runtime.h``), or None: the first in
    search order whose major version matches torch's CUDA, else the first found (so that a
    system toolkit of another major version does not hide pip's matching nvcc)."""
    found = []
    for home in dict.fromkeys(h.resolve() for h in _candidates() if h.is_dir()):
        nvcc = home / "bin" / "nvcc"
        if not nvcc.is_file():
            continue
        inc, lib = _headers_for(home)
        if not any((d / "cuda_runtime.h").is_file() for d in inc):
            continue
        ver = _nvcc_version(nvcc)
        if ver is None:
            continue
        found.append(Toolchain(home, nvcc, tuple(inc), tuple(lib), ver))
    major = _torch_cuda_major()
    for tc in found:
        if major is None or tc.version.split(".")[0] == major:
            return tc
    return found[0] if found else None


def require_toolchain(check_torch: bool = True) -> Toolchain:
    """Like :func:`find_toolchain` but raises :class:`BackendError` saying how to get one."""
    tc = find_toolchain()
    if tc is None:
        raise BackendError(
            f"CUDA backend: no nvcc found (looked in TRIAGS_CUDA_HOME, CUDA_HOME, "
            f"PATH and pip's nvidia/* wheels); {INSTALL_HINT}"
        )
    if check_torch:
        import torch

        if not torch.version.cuda:
            raise BackendError(
                f"CUDA backend: this torch ({torch.__version__}) is a CPU-only "
                f"build; install a CUDA build of torch"
            )
        if tc.version.split(".")[0] != torch.version.cuda.split(".")[0]:
            raise BackendError(
                f"CUDA backend: nvcc {tc.version} at {tc.nvcc} does not match "
                f"torch's CUDA {torch.version.cuda} (major versions must agree); "
                f"{INSTALL_HINT}"
            )
    return tc


def cuda_sources() -> list[Path]:
    """The kernel translation units (``csrc/cuda/*.cu``), sorted."""
    return sorted(CUDA_DIR.glob("*.cu"))


def gencode_flags(archs) -> list[str]:
    """``("80", "90")`` -> ``-gencode arch=compute_80,code=sm_80 ...``."""
    out = []
    for a in archs:
        out += ["-gencode", f"arch=compute_{a},code=sm_{a}"]
    return out


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        msg = (res.stderr or res.stdout).strip()
        raise BackendError(
            f"CUDA backend: compiling {what} failed (exit {res.returncode}):\n"
            f"{' '.join(cmd)}\n{msg[-6000:]}"
        )


def compile_objects(
    out_dir: Path, archs=("80", "90"), sources=None, jobs: int = 2, tc: Toolchain | None = None
) -> list[Path]:
    """nvcc ``-c`` every kernel source for the given SM architectures (no linking, no GPU).

    Returns the object files; raises :class:`BackendError` with nvcc's message on the first
    failure. This is the compile check: it catches syntax and type errors in host and device
    code for each architecture, and in the shared math header as nvcc sees it.
    """
    tc = tc or require_toolchain(check_torch=False)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    srcs = [Path(s) for s in (sources if sources is not None else cuda_sources())]
    if not srcs:
        raise BackendError(f"CUDA backend: no .cu sources in {CUDA_DIR}")
    incs = [f"-I{CSRC}", f"-I{CUDA_DIR}"]
    for d in tc.include_dirs:  # system headers: their warnings must not trip -Werror
        incs += ["-isystem", str(d)]

    def one(src: Path) -> Path:
        obj = out_dir / (src.stem + ".o")
        cmd = (
            [
                str(tc.nvcc),
                "-c",
                str(src),
                "-o",
                str(obj),
                "--compiler-options",
                "-fPIC",
                "-Werror",
                "all-warnings",
            ]
            + NVCC_FLAGS
            + incs
            + gencode_flags(archs)
        )
        _run(cmd, src.name)
        return obj

    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        return list(pool.map(one, srcs))


def syntax_check_bindings(tc: Toolchain | None = None) -> None:
    """Host-compiler ``-fsyntax-only`` pass over ``csrc/cuda/bindings.cpp`` with torch's and
    CUDA's headers: catches type errors in the torch-facing layer without building it."""
    from torch.utils.cpp_extension import include_paths

    tc = tc or require_toolchain(check_torch=False)
    cxx = os.environ.get("CXX", "c++")
    incs = [f"-I{CSRC}", f"-I{CUDA_DIR}"]
    for d in list(include_paths()) + [sysconfig.get_paths()["include"]] + list(tc.include_dirs):
        incs += ["-isystem", str(d)]
    cmd = [
        cxx,
        "-fsyntax-only",
        "-std=c++20",
        "-Wall",
        "-Werror",
        "-DTORCH_EXTENSION_NAME=" + EXT_NAME,
        "-DTORCH_API_INCLUDE_EXTENSION_H",
        *incs,
        str(CUDA_DIR / "bindings.cpp"),
    ]
    _run(cmd, "bindings.cpp")


def _cudart_shim(tc: Toolchain, build_dir: Path) -> list[str]:
    """torch links ``-lcudart``; pip wheels ship only ``libcudart.so.<major>``, so give the
    linker an unversioned symlink in the build folder when there is none."""
    for d in tc.lib_dirs:
        if (d / "libcudart.so").exists():
            return [f"-L{d}"]
    for d in tc.lib_dirs:
        versioned = sorted(d.glob("libcudart.so.*"))
        if versioned:
            shim = build_dir / "cudart_shim"
            shim.mkdir(parents=True, exist_ok=True)
            link = shim / "libcudart.so"
            if not link.exists():
                link.symlink_to(versioned[0])
            return [f"-L{shim}", f"-Wl,-rpath,{d}"]
    return []


_MODULE = None
_ERROR: BackendError | None = None


def source_hash() -> str:
    """Hash of every file the CUDA build reads (kernels, headers, shared math, flags): torch's
    JIT hashes only the listed sources, so a header edit alone would reuse a stale build."""
    h = hashlib.sha256(" ".join(NVCC_FLAGS).encode())
    files = sorted(p for p in CUDA_DIR.rglob("*") if p.is_file()) + [CSRC / "gaussian_math.h"]
    for p in files:
        h.update(str(p.relative_to(CSRC)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def build_dir() -> Path:
    """Where the extension is built and cached (``TRIAGS_CACHE`` or ~/.cache/triags), keyed on
    torch, Python and :func:`source_hash`."""
    root = Path(os.environ.get("TRIAGS_CACHE", Path.home() / ".cache" / "triags"))
    import torch

    tag = (
        f"{EXT_NAME}_torch{torch.__version__}_py{sys.version_info[0]}{sys.version_info[1]}"
        f"_{source_hash()}"
    )
    return root / re.sub(r"[^A-Za-z0-9_.]", "_", tag)


def load(verbose: bool = False):
    """Build (once, cached) and import the CUDA extension; raises :class:`BackendError`.

    The architectures are torch's choice: ``TORCH_CUDA_ARCH_LIST`` if set, else those of the
    visible GPUs.
    """
    global _MODULE, _ERROR
    if _MODULE is not None:
        return _MODULE
    if _ERROR is not None:  # a failed build is not retried on every render call
        raise _ERROR
    try:
        _MODULE = _build(verbose)
    except BackendError as exc:
        _ERROR = exc
        raise
    return _MODULE


def _build(verbose: bool):
    import torch

    tc = require_toolchain(check_torch=True)
    if not torch.cuda.is_available() and not os.environ.get("TORCH_CUDA_ARCH_LIST"):
        raise BackendError(
            "CUDA backend: torch sees no GPU (torch.cuda.is_available() is "
            "False); set TORCH_CUDA_ARCH_LIST to build without one"
        )
    import torch.utils.cpp_extension as cpp_ext

    # cpp_extension reads CUDA_HOME once at import; point it at the toolchain found here.
    os.environ["CUDA_HOME"] = str(tc.home)
    cpp_ext.CUDA_HOME = str(tc.home)
    bdir = build_dir()
    bdir.mkdir(parents=True, exist_ok=True)
    sources = [str(CUDA_DIR / "bindings.cpp")] + [str(s) for s in cuda_sources()]
    incs = [str(CSRC), str(CUDA_DIR)] + [str(d) for d in tc.include_dirs]
    try:
        return cpp_ext.load(
            name=EXT_NAME,
            sources=sources,
            extra_include_paths=incs,
            extra_cflags=["-O3"],
            extra_cuda_cflags=NVCC_FLAGS,
            extra_ldflags=_cudart_shim(tc, bdir),
            build_directory=str(bdir),
            verbose=verbose,
        )
    except Exception as exc:  # the build log is the useful part; keep it
        raise BackendError(
            f"CUDA backend: building the extension in {bdir} with nvcc "
            f"{tc.version} ({tc.nvcc}) failed: {exc}"
        ) from exc


def load_emulator(verbose: bool = False):
    """The CUDA kernels (pack, forward, backward) built by the host compiler against the CPU
    emulation of ``csrc/cuda/emu/cuda_emu.h``: the kernels' own source run without a GPU or nvcc,
    for tests on tiny scenes (binning, which uses CUB, is the caller's). Raises BackendError."""
    import torch.utils.cpp_extension as cpp_ext

    from . import build as _cpu_build

    bdir = build_dir().with_name(build_dir().name + "_emu")
    bdir.mkdir(parents=True, exist_ok=True)
    missing = _cpu_build.missing()  # the CPU build's prerequisites
    if missing:
        raise BackendError("CUDA emulator: cannot build: missing " + "; ".join(missing))
    try:
        return cpp_ext.load(
            name=EXT_NAME + "_emu",
            sources=[str(CUDA_DIR / "emu" / "emu_ext.cpp")],
            extra_include_paths=[str(CSRC), str(CUDA_DIR)],
            extra_cflags=["-O2", "-DTRIAGS_CUDA_EMU=1", "-pthread"],
            extra_ldflags=["-pthread"],
            build_directory=str(bdir),
            verbose=verbose,
        )
    except Exception as exc:
        raise BackendError(f"CUDA emulator: building in {bdir} failed: {exc}") from exc


def main(argv=None) -> int:
    """``python -m triags.native.cuda_build [--check]``: build+load, or compile-check only."""
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--check",
        action="store_true",
        help="nvcc -c for sm_80 and sm_90 plus a bindings syntax check; no GPU",
    )
    ap.add_argument("--out", default="build/cuda_check", help="object folder for --check")
    args = ap.parse_args(argv)
    try:
        if args.check:
            tc = require_toolchain(check_torch=False)
            objs = compile_objects(Path(args.out), tc=tc)
            syntax_check_bindings(tc)
            print(f"[cuda] nvcc {tc.version}: compiled {len(objs)} sources for sm_80, sm_90")
        else:
            load(verbose=True)
            print("[cuda] extension built and loaded")
    except BackendError as exc:
        print(f"[cuda] {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
