"""The paper's runs give the metrics they gave before the flight software was restructured around one step
core (tests/data/golden_metrics.json: recorded from the code at commit 4efa429). The restructuring was shown
bit-identical on this machine for all 38 recorded runs (docs/performance.md, "Restructuring"); this test
keeps a representative subset in the suite: both presets, both MPC modes, the LPV plant, the fault detector.

Tolerance: 1e-7 relative (1e-12 absolute for values that are zero up to rounding). Numba compiles for the
host CPU, so another CPU's instruction selection (e.g. fused multiply-add) can move the last bits; a change
of the flight software moves these numbers by far more (the 2e-16 change of the default R moved a mission
by 1e-14 relative; any real change of a gain, a limit or the order of a step, by 1e-3 or more).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sitl.run import run_case

GOLDEN = json.loads((Path(__file__).parent / "data" / "golden_metrics.json").read_text())["runs"]
SUBSET = [
    "case3/ampc/nonlinear/paper/known",
    "case3/mpc/nonlinear/paper/known",
    "case1/mpc/nonlinear/calibrated/known",
    "case5/ampc/nonlinear/calibrated/known",
    "fig5/ampc/lpv/paper/known",
    "case6/ampc/nonlinear/paper/detector",
]
SKIP = {"wall_s", "realtime_factor", "solve_ms", "outputs"}


def _flat(d: dict, pre: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if k in SKIP:
            continue
        if isinstance(v, dict):
            out.update(_flat(v, f"{pre}{k}."))
        elif isinstance(v, list):
            out.update({f"{pre}{k}[{i}]": x for i, x in enumerate(v)})
        else:
            out[f"{pre}{k}"] = v
    return out


@pytest.mark.parametrize("key", SUBSET)
def test_the_papers_runs_give_the_metrics_recorded_before_the_restructuring(key):
    case, controller, plant, preset, status = key.split("/")
    _, m = run_case(case, controller, plant, None, preset, detector=(status == "detector"))
    want, got = _flat(GOLDEN[key]), _flat(m)
    assert set(want) <= set(got)
    for name, w in want.items():
        g = got[name]
        if isinstance(w, float) and isinstance(g, float):
            assert math.isclose(g, w, rel_tol=1e-7, abs_tol=1e-12), (name, g, w)
        else:
            assert g == w, (name, g, w)
