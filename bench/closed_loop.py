"""Closed-loop benchmark: case 3, 20 s, adaptive MPC, nonlinear plant, in process.

python bench/closed_loop.py [--json] [--case case3] [--controller ampc] [--preset paper] [--solver active_set|piqp]
Prints sim_s, wall_s, realtime_factor and the per-step latency of the controller (median, p99).
Compare ratios within one run: the machine is shared.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402

from autopilot.config import controller_config, load_preset  # noqa: E402
from autopilot.controller import HoverController  # noqa: E402
from evtol.airframe import load_airframe  # noqa: E402
from evtol.lpv import build_all_families  # noqa: E402
from sitl.harness import metrics, run_closed_loop  # noqa: E402
from sitl.scenario import load_scenario  # noqa: E402


def run(case: str, controller: str, preset: str, solver: str, rho_tol: float | None, duration: float,
        af, fams) -> dict:
    values = load_preset(preset)
    values["MPC_MODE"] = 0.0 if controller == "ampc" else 1.0
    values["MPC_SOLVER"] = 1.0 if solver == "active_set" else 0.0
    if rho_tol is not None:
        values["MPC_RHO_TOL"] = rho_tol
    ctl = HoverController(af, controller_config(values), fams)
    res = run_closed_loop(load_scenario(case), ctl, af, duration_s=duration, controller_name=controller)
    m = metrics(res)
    step_ms = 1e3 * res.step_s
    return {
        "case": case, "controller": controller, "preset": preset, "solver": solver,
        "rho_rebuild_tol": ctl.config.rho_rebuild_tol,
        "sim_s": m["sim_s"], "wall_s": m["wall_s"], "realtime_factor": m["realtime_factor"],
        "controller_step_ms": {"median": float(np.median(step_ms)), "p99": float(np.percentile(step_ms, 99)),
                               "max": float(step_ms.max())},
        "solve_step_ms": m["solve_ms"],
        "rebuilds": ctl.counters.rebuilds, "solves": ctl.counters.solves,
        "active_set_solves": ctl.mpc.stats.active_set_solves, "piqp_solves": ctl.mpc.stats.piqp_solves,
        "rmse_sum": m["rmse"]["sum"], "recovered": m["recovered"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="case3")
    ap.add_argument("--controller", default="ampc")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--compare", action="store_true",
                    help="also run PIQP-only and rebuild-every-solve variants for the ratio")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    af = load_airframe()
    fams = build_all_families(af)
    # Warm up numba and PIQP so compile time is not measured.
    run(args.case, args.controller, args.preset, "active_set", None, 0.2, af, fams)
    out = run(args.case, args.controller, args.preset, "active_set", None, args.duration, af, fams)
    if args.compare:
        out["variants"] = [
            run(args.case, args.controller, args.preset, "piqp", None, args.duration, af, fams),
            run(args.case, args.controller, args.preset, "piqp", 0.0, args.duration, af, fams),
        ]
    if args.json:
        print(json.dumps(out))
    else:
        rows = [out] + out.get("variants", [])
        for r in rows:
            print(f"{r['case']} {r['controller']} solver={r['solver']:<10} rho_tol={r['rho_rebuild_tol']:<6g} "
                  f"{r['sim_s']:.0f} s sim in {r['wall_s']:.2f} s = {r['realtime_factor']:.1f}x real time; "
                  f"controller step median {r['controller_step_ms']['median']:.3f} ms p99 "
                  f"{r['controller_step_ms']['p99']:.3f} ms; rmse sum {r['rmse_sum']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
