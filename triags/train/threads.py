"""How many threads a training process uses, and how they wait.

``TRIAGS_THREADS`` (or the ``threads`` argument) sets torch's intra-op threads, which the C++
kernels use too; the default is torch's (the cores). How idle OpenMP threads wait is set when
the OpenMP runtimes load, at the first ``import torch``: ``triags/__init__.py`` chooses it (see
there and ``bench/background_load.py``), and an ``OMP_WAIT_POLICY`` in the environment wins.
"""

from __future__ import annotations

import os

import torch

from ..errors import ConfigError


def configure_threads(threads: int | None = None) -> int:
    """Apply ``threads`` (else ``TRIAGS_THREADS``, else leave torch's default); returns the
    thread count in force."""
    if threads is None:
        env = os.environ.get("TRIAGS_THREADS")
        if env:
            try:
                threads = int(env)
            except ValueError:
                raise ConfigError(f"TRIAGS_THREADS must be a whole number, got {env!r}") from None
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"the thread count must be >= 1, got {threads}")
        torch.set_num_threads(int(threads))
    return torch.get_num_threads()
