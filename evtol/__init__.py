"""The vehicle as data and equations (shared by the plant, the autopilot and the tools)."""

import os

# Single-threaded BLAS. Our matrices are small (at most 120 x 120): a second BLAS thread makes the
# MPC's condensing 1.5x slower on an idle 2-core machine and up to 40x slower when another process
# (the other half of the lockstep pair, or a test) wants the core, because idle OpenBLAS workers
# spin. Set before numpy is first imported; an explicit user setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
