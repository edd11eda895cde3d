"""autopilot package."""

import evtol  # noqa: F401  (sets single-threaded BLAS before numpy loads; see evtol/__init__.py)
