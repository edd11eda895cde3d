"""Plant speed: 20 s of open-loop flight at 1 ms, per-step from Python and all-compiled.

    python bench/plant.py [--json] [--duration 20] [--repeats 5]

Scenario (the same as ``python -m sitl.openloop --motor 1 --power 0.33``): steady healthy hover,
hover inputs held, motor 1 left with 33% of hover power from t = 0, no controller.

Two ways of stepping the same compiled physics (evtol.dynamics, RK4 with the ESC limit in every
stage) are timed:

- ``python_loop``: a Python ``for`` loop calling ``rk4_step`` once per 1 ms step. This is how the
  closed loop (plant process, in-process harness) calls the plant, so its ``realtime_factor`` is the
  honest headline number.
- ``python_loop_with_failure_schedule``: the same loop, plus ``sitl.esc.available_power_W`` per step
  (the failure schedule a plant shell evaluates every step).
- ``compiled``: ``simulate_hold``, the whole run inside one numba function (no per-step Python
  overhead): the ceiling for open-loop batch runs.

Both are warmed up (JIT compiled or loaded from the numba cache) before timing; each is run
``--repeats`` times and the median wall time is reported. Output: one JSON object with --json.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numba  # noqa: E402
import numpy as np  # noqa: E402

from evtol.airframe import load_airframe  # noqa: E402
from evtol.dynamics import hover_state, pack_params, rk4_step, simulate_hold  # noqa: E402
from sitl.esc import MotorFailure, available_power_W  # noqa: E402

DT_S = 1e-3
TARGET_REALTIME_FACTOR = 50.0  # issue 2: 20 s of flight in 0.4 s or less


def _python_loop(s0: np.ndarray, u: np.ndarray, p_avail: np.ndarray, p: np.ndarray, n_steps: int) -> np.ndarray:
    s = s0
    for _ in range(n_steps):
        s = rk4_step(s, u, p_avail, p, DT_S)
    return s


def _python_loop_with_schedule(af, s0, u, failures, p, n_steps: int) -> np.ndarray:
    s = s0
    for k in range(n_steps):
        s = rk4_step(s, u, available_power_W(af, failures, k * DT_S), p, DT_S)
    return s


def run(duration_s: float = 20.0, repeats: int = 5) -> dict:
    """Time both variants; returns the JSON-able result."""
    af = load_airframe()
    p = pack_params(af)
    s0 = hover_state(af)
    u = np.full(6, af.hover_input_rad_s2)
    failures = (MotorFailure(1, 0.33),)
    p_avail = available_power_W(af, failures, 0.0)
    n_steps = int(round(duration_s / DT_S))

    # Warm-up: compile (or load from cache) both entry points with the exact argument types.
    _python_loop(s0, u, p_avail, p, 10)
    simulate_hold(s0, u, p_avail, p, DT_S, 10)
    _python_loop_with_schedule(af, s0, u, failures, p, 10)

    loop_s, compiled_s, sched_s = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s_loop = _python_loop(s0, u, p_avail, p, n_steps)
        loop_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        traj = simulate_hold(s0, u, p_avail, p, DT_S, n_steps)
        compiled_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        s_sched = _python_loop_with_schedule(af, s0, u, failures, p, n_steps)
        sched_s.append(time.perf_counter() - t0)
    if not (np.array_equal(s_loop, traj[-1]) and np.array_equal(s_loop, s_sched)):  # bit-identical end states
        raise RuntimeError("python-loop and compiled runs disagree")
    if not np.all(np.isfinite(s_loop)):
        raise RuntimeError("non-finite state")

    sim_s = n_steps * DT_S
    wall_loop = statistics.median(loop_s)
    wall_comp = statistics.median(compiled_s)
    wall_sched = statistics.median(sched_s)
    return {
        "benchmark": "plant",
        "scenario": "open loop, hover inputs held, motor 1 at 33% hover power from t = 0",
        "integrator": "rk4_step, ESC limit in every stage",
        "dt_s": DT_S,
        "steps": n_steps,
        "repeats": repeats,
        "sim_s": sim_s,
        "wall_s": wall_loop,
        "realtime_factor": sim_s / wall_loop,
        "per_step_us": 1e6 * wall_loop / n_steps,
        "wall_s_all": loop_s,
        "target_realtime_factor": TARGET_REALTIME_FACTOR,
        "meets_target": sim_s / wall_loop >= TARGET_REALTIME_FACTOR,
        "compiled": {
            "entry": "simulate_hold",
            "wall_s": wall_comp,
            "realtime_factor": sim_s / wall_comp,
            "per_step_us": 1e6 * wall_comp / n_steps,
            "wall_s_all": compiled_s,
        },
        "python_loop_with_failure_schedule": {
            "entry": "rk4_step per step plus sitl.esc.available_power_W per step (as a plant shell would)",
            "wall_s": wall_sched,
            "realtime_factor": sim_s / wall_sched,
            "per_step_us": 1e6 * wall_sched / n_steps,
            "wall_s_all": sched_s,
        },
        "final_failed_rotor_speed_rad_s": float(s_loop[13]),
        "machine": {
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "numba": numba.__version__,
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/plant.py", description="Plant speed at 1 ms (RK4).")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions, median reported (default 5)")
    args = ap.parse_args(argv)
    if not (0.0 < args.duration <= 600.0) or not (1 <= args.repeats <= 50):
        ap.error("--duration must be in (0, 600] s and --repeats in 1..50")
    res = run(args.duration, args.repeats)
    if args.json:
        print(json.dumps(res))
        return 0
    c = res["compiled"]
    print(f"plant benchmark: {res['sim_s']:.1f} s simulated at {1e3 * res['dt_s']:.0f} ms, median of {res['repeats']}")
    print(
        f"  python loop (rk4_step per step): {res['wall_s']:.3f} s wall, {res['realtime_factor']:.0f}x real time, "
        f"{res['per_step_us']:.1f} us/step (target {res['target_realtime_factor']:.0f}x: "
        f"{'met' if res['meets_target'] else 'NOT met'})"
    )
    print(
        f"  compiled (simulate_hold):        {c['wall_s']:.3f} s wall, {c['realtime_factor']:.0f}x real time, "
        f"{c['per_step_us']:.1f} us/step"
    )
    sc = res["python_loop_with_failure_schedule"]
    print(
        f"  python loop + failure schedule:  {sc['wall_s']:.3f} s wall, {sc['realtime_factor']:.0f}x real time, "
        f"{sc['per_step_us']:.1f} us/step"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
