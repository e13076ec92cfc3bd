"""The compiled kernels of triags, in one package: the rasterizer and the training losses.

* ``csrc/``: C++ sources. ``gaussian_math.h`` (math shared by the CPU and CUDA rasterizers),
  ``cpu/`` (projection, SH colours, tile binning, compositing and their backwards, OpenMP +
  SIMD), ``losses/`` (fused SSIM, depth-normal consistency, TGGC's neighbour observations and
  consensus solve, with analytic backwards), ``cuda/`` (the compositing stage in CUDA; ``emu/``
  runs those kernels on the CPU for tests), ``bindings.cpp`` (the raw-address CPU binding).
* :mod:`triags.native.build`: the cached JIT build of the CPU extension
  (``python -m triags.native.build``); :mod:`triags.native.cuda_build`: nvcc discovery, compile
  check and the CUDA build.
* :mod:`triags.native.cpu` and :mod:`triags.native.cuda`: the thin wrappers. They take tensors,
  check shape, dtype and device, and are the only callers of the compiled modules.

Every kernel is held to a PyTorch definition (beside its caller) by the tests.
"""

__all__ = ["available", "build_dir", "load"]


# Thin forwards rather than re-exports, so that ``python -m triags.native.build`` runs a module
# the package has not imported yet.
def load(verbose: bool = False):
    """The compiled CPU module, built on first use (:func:`triags.native.build.load`)."""
    from . import build

    return build.load(verbose)


def available() -> bool:
    """Whether the CPU extension loads here (:func:`triags.native.build.available`)."""
    from . import build

    return build.available()


def build_dir():
    from . import build

    return build.build_dir()
