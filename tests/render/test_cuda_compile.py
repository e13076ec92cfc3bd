"""Compile check of the CUDA rasterizer without a GPU: nvcc -c for sm_80 and sm_90.

Needs nvcc (``pip install -e ".[cuda]"``); skipped with that hint when it is absent, unless
``TRIAGS_REQUIRE_CUDA_COMPILE=1`` (CI sets it), which turns the skip into a failure. Runs in about
1-2 minutes on 2 cores (three kernel files for two architectures, plus a host-compiler syntax pass
over the torch bindings), so those two tests are marked ``slow``. Runtime equivalence on a GPU
is ``scripts/gpu_check.sh``.
"""

import os

import pytest
import torch

from tests.helpers.gaussians import random_gaussians
from triags.errors import BackendError
from triags.native import cuda_build as cb

REQUIRED = os.environ.get("TRIAGS_REQUIRE_CUDA_COMPILE") == "1"


@pytest.fixture(scope="module")
def toolchain():
    tc = cb.find_toolchain()
    if tc is None:
        msg = (
            'no nvcc found; pip install "nvidia-cuda-nvcc==13.2.*" "nvidia-nvvm==13.2.*" '
            '"nvidia-cuda-crt==13.2.*" (or pip install -e ".[cuda]")'
        )
        if REQUIRED:
            pytest.fail(msg + " (TRIAGS_REQUIRE_CUDA_COMPILE=1)")
        pytest.skip(msg)
    return tc


@pytest.mark.slow  # ~20 s: three kernel files for two architectures
def test_kernels_compile_for_sm80_and_sm90(toolchain, tmp_path):
    objs = cb.compile_objects(tmp_path, archs=("80", "90"), tc=toolchain)
    names = sorted(o.name for o in objs)
    assert names == sorted(s.stem + ".o" for s in cb.cuda_sources())
    assert {"binning.o", "forward.o", "backward.o"} <= set(names)
    for o in objs:
        data = o.read_bytes()
        # An ELF object carrying a fat binary with device code for both architectures.
        assert data[:4] == b"\x7fELF" and b".nv_fatbin" in data
        assert b"sm_80" in data and b"sm_90" in data, o.name


@pytest.mark.slow  # ~20 s: the host compiler over the torch headers
def test_bindings_pass_host_syntax_check(toolchain):
    cb.syntax_check_bindings(toolchain)  # raises BackendError with the compiler output


def test_compile_errors_are_reported_with_the_file(toolchain, tmp_path):
    bad = tmp_path / "broken.cu"
    bad.write_text(
        '#include "gaussian_math.h"\n'
        "__global__ void k(float* x) { x[0] = triags::falloff_power(1.0f); }\n"
    )
    with pytest.raises(BackendError, match=r"broken\.cu") as info:
        cb.compile_objects(tmp_path / "obj", archs=("80",), sources=[bad], tc=toolchain)
    assert "falloff_power" in str(info.value)


def test_toolchain_version_matches_torch(toolchain):
    if not torch.version.cuda:
        pytest.skip("CPU-only torch build")
    assert toolchain.version.split(".")[0] == torch.version.cuda.split(".")[0]
    assert (toolchain.nvcc).is_file()


def test_cuda_backend_without_gpu_is_a_clear_error():
    if torch.cuda.is_available():
        pytest.skip("a GPU is present: scripts/gpu_check.sh covers the CUDA backend")
    from triags.cameras import look_at
    from triags.render import rasterize

    means, quats, scales, opac, colors = random_gaussians(10)  # any valid scene
    vm = look_at([0.0, -3.0, 0.5], [0.0, 0.0, 0.0])
    K = torch.tensor([[40.0, 0.0, 16.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]])
    with pytest.raises(BackendError, match="CUDA"):
        rasterize(means, quats, scales, opac, colors, vm, K, 32, 24, backend="cuda")


def _fake_home(root, release):
    """A folder that looks like a CUDA home whose nvcc reports ``release``."""
    (root / "bin").mkdir(parents=True)
    (root / "include").mkdir()
    (root / "include" / "cuda_runtime.h").write_text("// fake\n")
    nvcc = root / "bin" / "nvcc"
    nvcc.write_text(f"#!/bin/sh\necho 'Cuda compilation tools, release {release}, V{release}.0'\n")
    nvcc.chmod(0o755)
    return root


def test_toolchain_search_prefers_torch_major_over_cuda_home(toolchain, tmp_path, monkeypatch):
    if not torch.version.cuda:
        pytest.skip("CPU-only torch build")
    major = int(torch.version.cuda.split(".")[0])
    other = _fake_home(tmp_path / "other", f"{major - 1}.8")
    monkeypatch.setenv("CUDA_HOME", str(other))
    monkeypatch.delenv("TRIAGS_CUDA_HOME", raising=False)
    # A CUDA_HOME of another major version does not hide a matching nvcc further down the list.
    assert cb.find_toolchain().home != other.resolve()
    same = _fake_home(tmp_path / "same", f"{major}.9")
    monkeypatch.setenv("TRIAGS_CUDA_HOME", str(same))
    tc = cb.find_toolchain()  # a matching one is taken in search order: TRIAGS_CUDA_HOME first
    assert tc.home == same.resolve() and tc.version == f"{major}.9"
