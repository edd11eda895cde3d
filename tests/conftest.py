"""Shared fixtures: the packaged airframe, its parameter vector, trims and LPV families.

Everything here is session-scoped and deterministic: the numba kernels compile (or load from the
__pycache__ cache) once per process, and the trims and families are built once for all test files.
"""

from __future__ import annotations

import os

# Single-threaded BLAS before numpy loads (evtol/__init__.py explains why; it does the same for
# every entry point, but pytest imports numpy before evtol here).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import re  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from evtol.airframe import Airframe, load_airframe  # noqa: E402
from evtol.dynamics import pack_params  # noqa: E402
from evtol.lpv import LPVFamily, build_family  # noqa: E402
from evtol.trim import Trim, trim  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]

# Tests stop the processes they start with SIGINT (Ctrl-C), as a user would. A suite started in the
# background of a non-interactive shell (`make test &`, nohup) inherits SIGINT as ignored, and an ignored
# signal stays ignored across exec, so those children could not be stopped. A handled signal is reset to its
# default on exec: restore Python's own handler here, in the pytest process and in every xdist worker.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def airframe() -> Airframe:
    """The paper's aircraft from the packaged hexa_evtol.toml."""
    return load_airframe()


@pytest.fixture(scope="session")
def params(airframe: Airframe) -> np.ndarray:
    """Packed parameter vector (N_PARAMS,) with every model effect as the TOML sets it."""
    return pack_params(airframe)


@pytest.fixture(scope="session")
def healthy_trim(airframe: Airframe) -> Trim:
    """The healthy hover (r = 1), all rotors at n_h = 100.7 rad/s."""
    return trim(airframe, None, 1.0)


@pytest.fixture(scope="session")
def family_motor1(airframe: Airframe) -> LPVFamily:
    """LPV family for a front-right (motor 1) failure at rho = 1, 2, 3, 4, ZOH at 1 ms."""
    return build_family(airframe, 1)


@pytest.fixture(scope="session")
def family_motor4(airframe: Airframe) -> LPVFamily:
    """LPV family for a mid-left (motor 4) failure at rho = 1, 2, 3, 4, ZOH at 1 ms."""
    return build_family(airframe, 4)


@pytest.fixture(scope="session")
def venv_python() -> str:
    """The interpreter running the tests (the project's .venv under `make test`)."""
    return sys.executable


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


# ---- two lanes under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``) -------------------------
# The tests that start the plant and autopilot pair (``tests.procs.stack``) or other processes go to one
# worker, one at a time, as they would run without xdist: a lockstep pair ping-pongs on about one core and
# its timing checks (commanding within 2 s of a heartbeat, telemetry rates) keep the machine they were
# written for. Everything else (in-process, CPU-bound on one core; the Dask campaign tests' own workers)
# runs on the other worker beside them. A test is in the first lane when its function or one of its
# fixtures starts a process.
_STARTS_PROCESSES = re.compile(r"(?<![\w.])stack\(|Popen\(")


def _starts_processes(item) -> bool:
    import inspect

    funcs = [getattr(item, "function", None)]
    info = getattr(item, "_fixtureinfo", None)
    if info is not None:
        for defs in info.name2fixturedefs.values():
            funcs.extend(d.func for d in defs)
    for f in funcs:
        try:
            src = inspect.getsource(f)
        except (OSError, TypeError):
            continue
        if _STARTS_PROCESSES.search(src):
            return True
    return False


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rpartition(".")[2] != "test_campaign" and _starts_processes(item):
            item.add_marker(pytest.mark.xdist_group("processes"))
