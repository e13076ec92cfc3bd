"""``python -m triags.render.build``: compile the C++ rasterizer now (CI runs it before tests).

Exits 0 when the extension is built (or already cached), 1 with a message saying what is
missing otherwise.
"""

from __future__ import annotations

import sys
import time

from ..errors import BackendError
from . import _ext


def main(argv: list[str] | None = None) -> int:
    verbose = "-v" in (argv if argv is not None else sys.argv[1:])
    t0 = time.time()
    try:
        _ext.load(verbose=verbose)
    except BackendError as e:
        print(f"triags.render.build: {e}", file=sys.stderr)
        return 1
    print(f"triags.render.build: C++ rasterizer ready in {_ext.build_dir()} "
          f"({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
