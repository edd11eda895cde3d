"""MPC step latency and a solver comparison on the QPs of a real run.

python bench/mpc.py [--json] [--case case3] [--preset paper] [--samples 300]

1. Runs the case in the in-process loop and times every controller step that solves a QP (rho
   update, LPV interpolation, condensing when rho moved, solve): median and p99 in ms, for the
   shipped configuration (compiled step and QP kernel: active-set fast path + PIQP fallback,
   re-condense when rho moves > 1e-3), for the same configuration in the reference implementation
   (``kernels=controller_kernel.REFERENCE, mpc_kernels=mpc_kernels.REFERENCE``: the numpy/scipy code the
   kernels replaced), and for PIQP on every QP with re-condensing every solve (the paper's literal loop).
   The loop is ``sitl.harness.run_closed_loop``, so a step is one ``FlightCore.step`` (known-failure status,
   commander, eq. 14 limits, the controller, clipped commands): before the flight core the timed step was
   ``HoverController.update`` alone (which then computed the limits itself); see ``step_measures``.
2. Records a sample of the QPs of that run (H, c, bounds) and solves each with PIQP dense (our
   setup/update path), our active-set kernel and its reference implementation, and, through
   qpsolvers, PIQP sparse, OSQP, DAQP and ProxQP: time per QP and the largest difference from our
   PIQP solution. Needs the `bench` extra (`make bench` installs it).
3. Times ``CondensedMpc.set_model`` (condensing, eq. 7-9) at the paper's sizes: the structured kernel
   and the dense reference.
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

from autopilot import controller_kernel  # noqa: E402
from autopilot.config import controller_config, load_preset  # noqa: E402
from autopilot.controller import HoverController  # noqa: E402
from autopilot.mpc import CondensedMpc  # noqa: E402
from autopilot.mpc_kernels import COMPILED, REFERENCE  # noqa: E402
from evtol.airframe import load_airframe  # noqa: E402
from evtol.lpv import build_all_families  # noqa: E402
from sitl.harness import run_closed_loop  # noqa: E402
from sitl.scenario import load_scenario  # noqa: E402

#: What the ``mpc_step`` times are now (written into the JSON).
STEP_MEASURES = ("FlightCore.step on the steps that solve a QP (known-failure status, commander, eq. 14 limits, "
                 "HoverController.update, clipped commands), as timed by sitl.harness.run_closed_loop; before the "
                 "flight core this was HoverController.update alone, which then computed the limits itself")


def _controller(af, fams, preset: str, solver: int, rho_tol: float | None, compiled: bool = True) -> HoverController:
    v = load_preset(preset)
    v["MPC_SOLVER"] = float(solver)
    if rho_tol is not None:
        v["MPC_RHO_TOL"] = rho_tol
    if compiled:
        return HoverController(af, controller_config(v), fams)
    return HoverController(af, controller_config(v), fams, kernels=controller_kernel.REFERENCE,
                           mpc_kernels=REFERENCE)


def step_latency(af, fams, case: str, preset: str, solver: int, rho_tol: float | None, duration: float,
                 record: list | None = None, compiled: bool = True) -> dict:
    ctl = _controller(af, fams, preset, solver, rho_tol, compiled)
    if record is not None:
        # The controller calls CondensedMpc.solve (both implementations).
        orig = ctl.mpc.solve

        def recording_solve(dx, dx_ref, lb, ub):
            record.append((ctl.mpc.hessian.copy(), ctl.mpc.gradient(dx, dx_ref), np.tile(lb, ctl.mpc.config.horizon),
                           np.tile(ub, ctl.mpc.config.horizon)))
            return orig(dx, dx_ref, lb, ub)

        ctl.mpc.solve = recording_solve  # type: ignore[method-assign]
    res = run_closed_loop(load_scenario(case), ctl, af, duration_s=duration)
    ms = 1e3 * res.solve_s
    return {"solver": "active_set+piqp" if solver == 1 else "piqp", "implementation": "compiled" if compiled
            else "reference", "rho_rebuild_tol": ctl.config.rho_rebuild_tol,
            "solve_steps": int(ms.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "step_measures": STEP_MEASURES,
            "active_set_solves": ctl.mpc.stats.active_set_solves,
            "piqp_solves": ctl.mpc.stats.piqp_solves, "qp_failures": ctl.counters.qp_failures}


def compare_solvers(qps: list, cfg) -> list[dict]:
    rows = []
    ours = CondensedMpc(cfg)
    ref_x = []
    # Our PIQP dense path (setup once, update per solve), exactly as the controller uses it.
    t = []
    for H, c, xl, xu in qps:
        ours.set_hessian(H)
        t0 = time.perf_counter()
        sol = ours.solve_piqp(c, xl, xu)
        t.append(time.perf_counter() - t0)
        ref_x.append(sol.du.ravel())
    rows.append({"solver": "piqp dense (ours)", "median_ms": 1e3 * float(np.median(t)),
                 "p99_ms": 1e3 * float(np.percentile(t, 99)), "max_abs_diff": 0.0, "failures": ours.stats.failures})
    # Our active set, kernel and reference. Each QP comes with a new H (the factors of the previous one
    # are dropped, so every QP pays one factorization at least) and the previous sample's warm start.
    for kernels, label in ((COMPILED, "active set + KKT check (ours, kernel)"),
                           (REFERENCE, "active set + KKT check (ours, reference)")):
        fast = CondensedMpc(cfg, kernels)
        t, diffs, fails = [], [], 0
        for (H, c, xl, xu), xr in zip(qps, ref_x, strict=True):
            fast.set_hessian(H)
            t0 = time.perf_counter()
            x = fast.active_set(c, xl, xu)
            t.append(time.perf_counter() - t0)
            if x is None:
                fails += 1
            else:
                diffs.append(np.max(np.abs(x - xr)))
        rows.append({"solver": label, "median_ms": 1e3 * float(np.median(t)),
                     "p99_ms": 1e3 * float(np.percentile(t, 99)), "max_abs_diff": float(max(diffs, default=np.nan)),
                     "not_accepted": fails})
    try:
        import qpsolvers
        from scipy.sparse import csc_matrix
    except ImportError:
        rows.append({"solver": "qpsolvers", "error": "not installed (make bench installs the bench extra)"})
        return rows
    for name in ("piqp", "osqp", "daqp", "proxqp"):
        if name not in qpsolvers.available_solvers:
            rows.append({"solver": name, "error": "not available"})
            continue
        t, diffs, fails = [], [], 0
        for (H, c, xl, xu), xr in zip(qps, ref_x, strict=True):
            P = csc_matrix(H) if name in ("piqp", "osqp") else H
            kw = {"eps_abs": 1e-7, "eps_rel": 1e-7} if name in ("osqp",) else {}
            t0 = time.perf_counter()
            x = qpsolvers.solve_qp(P, c, lb=xl, ub=xu, solver=name, **kw)
            t.append(time.perf_counter() - t0)
            if x is None or not np.all(np.isfinite(x)):
                fails += 1
            else:
                diffs.append(np.max(np.abs(x - xr)))
        label = {"piqp": "piqp sparse (qpsolvers)", "osqp": "osqp (qpsolvers, eps 1e-7)",
                 "daqp": "daqp (qpsolvers)", "proxqp": "proxqp (qpsolvers)"}[name]
        rows.append({"solver": label, "median_ms": 1e3 * float(np.median(t)),
                     "p99_ms": 1e3 * float(np.percentile(t, 99)),
                     "max_abs_diff": float(max(diffs, default=np.nan)), "failures": fails})
    return rows


def condensing_cost(af, fams, preset: str, repeats: int = 200) -> list[dict]:
    """Wall time of one set_model at rho = 2.5 of motor 1's family, kernel and reference (median)."""
    cfg = controller_config(load_preset(preset)).mpc
    model = fams[1].evaluate(2.5)
    rows = []
    for kernels in (COMPILED, REFERENCE):
        mpc = CondensedMpc(cfg, kernels)
        mpc.set_model(model.A, model.B)
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            mpc.set_model(model.A, model.B)
            t.append(time.perf_counter() - t0)
        rows.append({"implementation": "structured kernel" if kernels is COMPILED else "dense numpy reference",
                     "median_us": 1e6 * float(np.median(t)), "p99_us": 1e6 * float(np.percentile(t, 99))})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="case3")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--samples", type=int, default=300, help="recorded QPs to compare solvers on")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    af = load_airframe()
    fams = build_all_families(af)
    for compiled in (True, False):  # warm up numba and PIQP
        step_latency(af, fams, args.case, args.preset, 1, None, 0.2, compiled=compiled)
    shipped = step_latency(af, fams, args.case, args.preset, 1, None, args.duration)
    record: list = []  # a separate run: the recording (a copy of H per solve) would be timed with the step
    step_latency(af, fams, args.case, args.preset, 1, None, args.duration, record)
    reference = step_latency(af, fams, args.case, args.preset, 1, None, args.duration, compiled=False)
    literal = step_latency(af, fams, args.case, args.preset, 0, 0.0, args.duration)
    idx = np.linspace(0, len(record) - 1, min(args.samples, len(record))).astype(int)
    qps = [record[i] for i in idx]
    cfg = controller_config(load_preset(args.preset)).mpc
    out = {"case": args.case, "preset": args.preset, "n_variables": int(qps[0][1].size),
           "mpc_step": [shipped, reference, literal], "solvers": compare_solvers(qps, cfg), "qps_compared": len(qps),
           "set_model": condensing_cost(af, fams, args.preset)}
    if args.json:
        print(json.dumps(out))
        return 0
    for r in out["mpc_step"]:
        print(f"MPC step ({r['solver']}, {r['implementation']}, rho tol {r['rho_rebuild_tol']:g}): median "
              f"{r['median_ms']:.3f} ms, "
              f"p99 {r['p99_ms']:.3f} ms, max {r['max_ms']:.3f} ms over {r['solve_steps']} solves")
    print(f"solvers on {len(qps)} recorded QPs ({out['n_variables']} variables):")
    for r in out["solvers"]:
        if "error" in r:
            print(f"  {r['solver']}: {r['error']}")
        else:
            print(f"  {r['solver']:<32} median {r['median_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  "
                  f"max |x - ours| {r['max_abs_diff']:.2e}")
    for r in out["set_model"]:
        print(f"set_model, {r['implementation']}: median {r['median_us']:.0f} us, p99 {r['p99_us']:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
