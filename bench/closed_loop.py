"""Closed-loop benchmark: case 3, 20 s, adaptive MPC, nonlinear plant, in process.

python bench/closed_loop.py [--json] [--case case3] [--controller ampc] [--preset paper] [--compare]
                            [--thrash-mb 4] [--no-replay]

Prints sim_s, wall_s, realtime_factor and the per-step latency of the controller (median, p99) for the
shipped controller (compiled control step and QP kernel) and for its reference implementation
(``HoverController(..., kernels=controller_kernel.REFERENCE, mpc_kernels=mpc_kernels.REFERENCE)``: the
numpy/scipy formulation, i.e. the code before the kernels). ``--compare`` adds PIQP-only and
rebuild-every-solve variants. The in-process loop is ``sitl.harness.run_closed_loop``: each step is one
``FlightCore.step`` (known-failure status, commander, eq. 14 limits, controller, clipped commands), so
``controller_step_ms`` and ``solve_step_ms`` time that whole step (before the flight core they timed
``HoverController.update``, which then computed the limits itself; see ``controller_step_measures``).

Then (unless ``--no-replay``) the cost of one ``HoverController.update`` call alone: the (t_s, state,
status, u_max) inputs of the run (and the hold point the commander set before each call) are recorded
and replayed into a fresh controller, timing each call, once back to
back (warm caches, as in the in-process loop) and once with a cache-thrashing workload between calls
(a write to every cache line of a ``--thrash-mb`` array, 4 MB by default: more than this machine's L2,
as the ~1 ms of other Python code and socket waits between two steps of the autopilot process are).
Plan steps (apply the next move) and solve steps (a QP) are reported apart, with the mean per step.
Compare ratios within one run: the machine is shared.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from autopilot import controller_kernel, mpc_kernels  # noqa: E402
from autopilot.config import controller_config, load_preset  # noqa: E402
from autopilot.controller import HoverController  # noqa: E402
from evtol.airframe import load_airframe  # noqa: E402
from evtol.lpv import build_all_families  # noqa: E402
from sitl.harness import metrics, run_closed_loop  # noqa: E402
from sitl.scenario import load_scenario  # noqa: E402

#: What ``controller_step_ms`` / ``solve_step_ms`` time now (written into the JSON).
STEP_MEASURES = ("FlightCore.step per 1 ms step (known-failure status, commander, eq. 14 limits, "
                 "HoverController.update, clipped commands), as timed by sitl.harness.run_closed_loop; before the "
                 "flight core this was HoverController.update alone, which then computed the limits itself")


def make_controller(controller: str, preset: str, solver: str, rho_tol: float | None, af, fams,
                    compiled: bool = True) -> HoverController:
    """The shipped controller (compiled kernels) or, with compiled=False, its numpy/scipy reference."""
    values = load_preset(preset)
    values["MPC_MODE"] = 0.0 if controller == "ampc" else 1.0
    values["MPC_SOLVER"] = 1.0 if solver == "active_set" else 0.0
    if rho_tol is not None:
        values["MPC_RHO_TOL"] = rho_tol
    if compiled:
        return HoverController(af, controller_config(values), fams)
    return HoverController(af, controller_config(values), fams, kernels=controller_kernel.REFERENCE,
                           mpc_kernels=mpc_kernels.REFERENCE)


def run(case: str, controller: str, preset: str, solver: str, rho_tol: float | None, duration: float,
        af, fams, compiled: bool = True) -> dict:
    ctl = make_controller(controller, preset, solver, rho_tol, af, fams, compiled)
    res = run_closed_loop(load_scenario(case), ctl, af, duration_s=duration, controller_name=controller)
    m = metrics(res)
    step_ms = 1e3 * res.step_s
    return {
        "case": case, "controller": controller, "preset": preset, "solver": solver,
        "implementation": "compiled" if compiled else "reference",
        "rho_rebuild_tol": ctl.config.rho_rebuild_tol,
        "sim_s": m["sim_s"], "wall_s": m["wall_s"], "realtime_factor": m["realtime_factor"],
        "controller_step_ms": {"median": float(np.median(step_ms)), "p99": float(np.percentile(step_ms, 99)),
                               "max": float(step_ms.max())},
        "solve_step_ms": m["solve_ms"],
        "controller_step_measures": STEP_MEASURES,
        "rebuilds": ctl.counters.rebuilds, "solves": ctl.counters.solves,
        "active_set_solves": ctl.mpc.stats.active_set_solves, "piqp_solves": ctl.mpc.stats.piqp_solves,
        "rmse_sum": m["rmse"]["sum"], "recovered": m["recovered"],
    }


def record_inputs(case: str, controller: str, preset: str, duration: float, af, fams) -> list:
    """The (t_s, state, status, u_max, hold point, reset before) of every ``update`` of a closed-loop run of
    the shipped controller: the hold point the commander set before that call, and whether the flight core
    reset the controller since the previous one."""
    ctl = make_controller(controller, preset, "active_set", None, af, fams)
    inputs: list = []
    update, reset = ctl.update, ctl.reset
    pending_reset = [False]

    def recording_update(t_s, x, status, u_max):
        inputs.append((t_s, np.array(x, dtype=float), status, np.array(u_max, dtype=float), ctl.hold,
                       pending_reset[0]))
        pending_reset[0] = False
        return update(t_s, x, status, u_max)

    def recording_reset():
        pending_reset[0] = True
        reset()

    ctl.update = recording_update  # type: ignore[method-assign]
    ctl.reset = recording_reset  # type: ignore[method-assign]
    run_closed_loop(load_scenario(case), ctl, af, duration_s=duration, controller_name=controller)
    return inputs


def _stats_us(seconds: np.ndarray) -> dict:
    us = 1e6 * seconds
    return {"median": float(np.median(us)), "mean": float(us.mean()), "p99": float(np.percentile(us, 99))}


def replay(inputs: list, ctl: HoverController, thrash_mb: float) -> dict:
    """Time each ``ctl.update`` of the recorded inputs; with thrash_mb > 0, dirty every cache line of a
    thrash_mb array before each call."""
    buf = np.zeros(max(1, int(thrash_mb * 2**20) // 8)) if thrash_mb > 0 else None
    t = np.empty(len(inputs))
    solve = np.zeros(len(inputs), dtype=bool)
    perf = time.perf_counter
    for k, (t_s, x, status, u_max, hold, reset) in enumerate(inputs):
        if reset:
            ctl.reset()
        ctl.set_hold(hold)  # as the flight core does before each update (untimed)
        if buf is not None:
            buf[::8] += 1.0  # one write per 64-byte line
        t0 = perf()
        out = ctl.update(t_s, x, status, u_max)
        t1 = perf()
        t[k] = t1 - t0
        solve[k] = out.solved or out.qp_status != "plan"
    return {"thrash_mb": thrash_mb, "steps": len(inputs), "plan_step_us": _stats_us(t[~solve]),
            "solve_step_us": _stats_us(t[solve]), "mean_step_us": float(1e6 * t.mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="case3")
    ap.add_argument("--controller", default="ampc")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--compare", action="store_true",
                    help="also run PIQP-only and rebuild-every-solve variants for the ratio")
    ap.add_argument("--thrash-mb", type=float, default=4.0, help="cache-thrashing array between replayed calls")
    ap.add_argument("--no-replay", action="store_true", help="skip the per-call replay timing")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    af = load_airframe()
    fams = build_all_families(af)
    # Warm up numba and PIQP so compile time is not measured.
    for compiled in (True, False):
        run(args.case, args.controller, args.preset, "active_set", None, 0.2, af, fams, compiled)
    out = run(args.case, args.controller, args.preset, "active_set", None, args.duration, af, fams)
    out["reference_implementation"] = run(args.case, args.controller, args.preset, "active_set", None,
                                          args.duration, af, fams, compiled=False)
    if args.compare:
        out["variants"] = [
            run(args.case, args.controller, args.preset, "piqp", None, args.duration, af, fams),
            run(args.case, args.controller, args.preset, "piqp", 0.0, args.duration, af, fams),
        ]
    if not args.no_replay:
        inputs = record_inputs(args.case, args.controller, args.preset, args.duration, af, fams)
        rows = []
        for compiled in (True, False):
            for mb in (0.0, args.thrash_mb):
                ctl = make_controller(args.controller, args.preset, "active_set", None, af, fams, compiled)
                replay(inputs[:200], ctl, 0.0)  # first calls: PIQP setup, pages of the factor pool
                ctl = make_controller(args.controller, args.preset, "active_set", None, af, fams, compiled)
                rows.append({"implementation": "compiled" if compiled else "reference", **replay(inputs, ctl, mb)})
        out["update_per_call"] = rows
        out["update_per_call_measures"] = ("HoverController.update(t_s, x, status, u_max) alone; the eq. 14 limits "
                                           "it computed itself before the flight core are now an input (computed "
                                           "by FlightCore, not timed here)")
    if args.json:
        print(json.dumps(out))
        return 0
    rows = [out, out["reference_implementation"]] + out.get("variants", [])
    for r in rows:
        print(f"{r['case']} {r['controller']} {r['implementation']:<9} solver={r['solver']:<10} "
              f"rho_tol={r['rho_rebuild_tol']:<6g} {r['sim_s']:.0f} s sim in {r['wall_s']:.2f} s = "
              f"{r['realtime_factor']:.1f}x real time; flight-core step median {r['controller_step_ms']['median']:.3f}"
              f" ms p99 {r['controller_step_ms']['p99']:.3f} ms; QP step median {r['solve_step_ms']['median']:.3f} ms"
              f" p99 {r['solve_step_ms']['p99']:.3f} ms; rmse sum {r['rmse_sum']:.10f}")
    for r in out.get("update_per_call", []):
        p, s = r["plan_step_us"], r["solve_step_us"]
        print(f"update() alone, {r['implementation']:<9} thrash {r['thrash_mb']:g} MB: plan step median "
              f"{p['median']:.1f} us (mean {p['mean']:.1f}), solve step median {s['median']:.1f} us (mean "
              f"{s['mean']:.1f}, p99 {s['p99']:.0f}); mean per step {r['mean_step_us']:.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
