"""Choosing the plant integrator by measurement: RK4 vs explicit Euler at the 1 ms plant step.

    python bench/integrators.py [--json] [--duration 5] [--repeats 5]

Scenario: a 5 s failure transient (steady hover, hover inputs held, motor 1 drops to 33% of hover
power at t = 0, no controller): the failed rotor decays along eq. (12), the aircraft rolls, pitches
and falls, so every state moves. The reference is RK4 at 0.05 ms (20 substeps per 1 ms).

For each candidate the state error against the reference is measured on the common 1 ms grid,
per state group (position m, body velocity m/s, attitude angle rad, body rates rad/s, rotor speeds
rad/s), as the maximum over the run; the cost is the wall time per call of the step function
from a Python loop (how the closed loop calls it) and per 1 ms of simulated time.

Candidates: RK4 at 1 ms (the plant's choice), explicit Euler at 1 ms, Euler at 0.1 ms (10 substeps
per plant step, to see what Euler costs for comparable accuracy) and RK4 at 2 ms (order check).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from evtol.airframe import load_airframe  # noqa: E402
from evtol.dynamics import euler_step, hover_state, pack_params, rk4_step, simulate_hold  # noqa: E402
from sitl.esc import MotorFailure, available_power_W  # noqa: E402

PLANT_DT_S = 1e-3
REF_DT_S = 5e-5
CANDIDATES = (("rk4", 1e-3), ("euler", 1e-3), ("euler", 1e-4), ("rk4", 2e-3))
STEP = {"rk4": rk4_step, "euler": euler_step}


def _run(step, s0, u, p_avail, p, dt_s: float, n_steps: int) -> np.ndarray:
    out = np.empty((n_steps + 1, s0.size))
    out[0] = s0
    s = s0
    for k in range(n_steps):
        s = step(s, u, p_avail, p, dt_s)
        out[k + 1] = s
    return out


def _errors(traj: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Max-over-time errors per state group; attitude as the rotation angle between quaternions."""
    # Rotation angle of q_ref^-1 (x) q, as 2 atan2(|vector part|, |scalar part|): accurate near zero
    # (2 arccos(q_ref . q) bottoms out at 2 sqrt(2 eps) = 4e-8 rad).
    qr, q = ref[:, 6:10], traj[:, 6:10]
    w = np.sum(qr * q, axis=1)
    vec = qr[:, :1] * q[:, 1:] - q[:, :1] * qr[:, 1:] - np.cross(qr[:, 1:], q[:, 1:])
    att = 2.0 * np.arctan2(np.linalg.norm(vec, axis=1), np.abs(w))
    return {
        "position_m": float(np.max(np.linalg.norm(traj[:, 0:3] - ref[:, 0:3], axis=1))),
        "velocity_m_s": float(np.max(np.linalg.norm(traj[:, 3:6] - ref[:, 3:6], axis=1))),
        "attitude_rad": float(np.max(att)),
        "rates_rad_s": float(np.max(np.linalg.norm(traj[:, 10:13] - ref[:, 10:13], axis=1))),
        "rotor_speed_rad_s": float(np.max(np.abs(traj[:, 13:19] - ref[:, 13:19]))),
    }


def run(duration_s: float = 5.0, repeats: int = 5) -> dict:
    af = load_airframe()
    p = pack_params(af)
    s0 = hover_state(af)
    u = np.full(6, af.hover_input_rad_s2)
    p_avail = available_power_W(af, (MotorFailure(1, 0.33),), 0.0)
    n_plant = int(round(duration_s / PLANT_DT_S))

    for step in STEP.values():  # warm-up (JIT or numba cache)
        step(s0, u, p_avail, p, PLANT_DT_S)
    ref_sub = int(round(PLANT_DT_S / REF_DT_S))
    ref = simulate_hold(s0, u, p_avail, p, REF_DT_S, n_plant * ref_sub)[::ref_sub]
    assert ref.shape[0] == n_plant + 1

    grid_dt_s = max(dt for _, dt in CANDIDATES)  # common comparison grid (every candidate lands on it)
    results = []
    for name, dt_s in CANDIDATES:
        n_steps = int(round(duration_s / dt_s))
        traj = _run(STEP[name], s0, u, p_avail, p, dt_s, n_steps)
        stride = int(round(grid_dt_s / dt_s))
        ref_stride = int(round(grid_dt_s / PLANT_DT_S))
        err = _errors(traj[::stride], ref[::ref_stride])
        timed = []
        n_timed = n_steps
        for _ in range(repeats):
            t0 = time.perf_counter()
            _run(STEP[name], s0, u, p_avail, p, dt_s, n_timed)
            timed.append(time.perf_counter() - t0)
        per_step_us = 1e6 * statistics.median(timed) / n_timed
        results.append(
            {
                "integrator": name,
                "dt_s": dt_s,
                "steps": n_steps,
                "derivative_evaluations_per_step": 4 if name == "rk4" else 1,
                "max_error": err,
                "cost_per_step_us": per_step_us,
                "cost_per_sim_ms_us": per_step_us * PLANT_DT_S / dt_s,
                "finite": bool(np.all(np.isfinite(traj))),
            }
        )

    final = ref[-1]
    rk4, euler = results[0], results[1]
    return {
        "benchmark": "integrators",
        "scenario": "open loop, hover inputs held, motor 1 at 33% hover power from t = 0",
        "duration_s": duration_s,
        "reference": {"integrator": "rk4", "dt_s": REF_DT_S},
        "comparison_grid_s": grid_dt_s,
        "reference_final_state": {
            "failed_rotor_speed_rad_s": float(final[13]),
            "speed_m_s": float(np.linalg.norm(final[3:6])),
            "altitude_change_m": float(-(final[2] - s0[2])),
        },
        "candidates": results,
        "euler_over_rk4_error_ratio_at_1ms": {
            k: euler["max_error"][k] / max(rk4["max_error"][k], 1e-300) for k in rk4["max_error"]
        },
        "rk4_over_euler_cost_ratio_at_1ms": rk4["cost_per_step_us"] / euler["cost_per_step_us"],
        "repeats": repeats,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/integrators.py", description="RK4 vs Euler at the 1 ms plant step.")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions, median reported (default 5)")
    args = ap.parse_args(argv)
    if not (0.0 < args.duration <= 60.0) or not (1 <= args.repeats <= 50):
        ap.error("--duration must be in (0, 60] s and --repeats in 1..50")
    res = run(args.duration, args.repeats)
    if args.json:
        print(json.dumps(res))
        return 0
    print(
        f"integrators: {res['duration_s']:.1f} s failure transient, reference RK4 at "
        f"{1e3 * res['reference']['dt_s']:.2f} ms, errors on a {1e3 * res['comparison_grid_s']:.0f} ms grid"
    )
    keys = list(res["candidates"][0]["max_error"])
    print(f"{'method':>12} " + " ".join(f"{k:>18}" for k in keys) + f" {'us/step':>8} {'us/sim-ms':>9}")
    for c in res["candidates"]:
        label = f"{c['integrator']} {1e3 * c['dt_s']:g}ms"
        errs = " ".join(f"{c['max_error'][k]:>18.3e}" for k in keys)
        print(f"{label:>12} {errs} {c['cost_per_step_us']:>8.2f} {c['cost_per_sim_ms_us']:>9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
