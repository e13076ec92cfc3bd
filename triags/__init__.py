"""triags: surface meshes from posed photographs with RaDe-GS Gaussian splatting and TriaGS
multi-view triangulation consistency."""

import os

__version__ = "0.1.0"

# Idle OpenMP threads sleep instead of spinning. On a 2-core machine beside another busy
# program, spinning threads steal the cores the work needs: a training step beside a second
# training ran 2.8x its quiet time with the runtime's default, 1.8x with this
# (bench/background_load.py). It only takes effect if torch has not been imported yet; an
# OMP_WAIT_POLICY already in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
