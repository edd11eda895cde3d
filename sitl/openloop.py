"""python -m sitl.openloop --motor M --power R --duration S [--json]

Open-loop failure demo: start in steady healthy hover, hold the hover trim inputs, fail motor M to
fraction R of hover power at t = 0 with no controller. The failed rotor decays along eq. (12)
toward n_h R^(1/3); the attitude diverges because nothing corrects the lost thrust and torque.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, fraction, motor_number, positive_seconds, run_cli
from evtol.dynamics import hover_state, pack_params, simulate_hold
from evtol.frames import S_N1, X_PITCH, X_ROLL, X_YAW, plant_to_design
from evtol.messages import N_ROTORS, STEP_S
from evtol.trim import failed_rotor_speed
from sitl.esc import MotorFailure, available_power_W

DT_S = STEP_S  # the 1 ms step (evtol.messages)
MAX_DURATION_S = 600.0


def run_openloop(af, motor: int, power: float, duration_s: float) -> dict:
    """Simulate and summarize; returns the JSON-able result (see module docstring)."""
    p = pack_params(af)
    s0 = hover_state(af)
    u_hold = np.full(N_ROTORS, af.hover_input_rad_s2)
    p_avail = available_power_W(af, (MotorFailure(motor, power, 0.0),), 0.0)
    n_steps = int(round(duration_s / DT_S))
    traj = simulate_hold(s0, u_hold, p_avail, p, DT_S, n_steps)
    stride = max(1, n_steps // 2000)
    x = np.array([plant_to_design(s) for s in traj[::stride]])
    t = np.arange(0, n_steps + 1, stride) * DT_S
    failed = traj[:, S_N1 + motor - 1]
    expected = failed_rotor_speed(af, power)
    return {
        "motor": motor,
        "power": power,
        "duration_s": n_steps * DT_S,
        "final_failed_rotor_speed_rad_s": float(failed[-1]),
        "expected_rad_s": float(expected),
        "max_abs_pitch_deg": float(np.degrees(np.max(np.abs(x[:, X_PITCH])))),
        "max_abs_roll_deg": float(np.degrees(np.max(np.abs(x[:, X_ROLL])))),
        "max_abs_yaw_deg": float(np.degrees(np.max(np.abs(x[:, X_YAW])))),
        "altitude_change_m": float(-traj[-1, 2] + traj[0, 2]),
        "series": {
            "t_s": t.tolist(),
            "failed_rotor_speed_rad_s": failed[::stride].tolist(),
            "pitch_deg": np.degrees(x[:, X_PITCH]).tolist(),
            "roll_deg": np.degrees(x[:, X_ROLL]).tolist(),
        },
    }


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.openloop", description=__doc__.splitlines()[2])
    ap.add_argument("--motor", type=motor_number, required=True, help="failed motor, 1..6")
    ap.add_argument("--power", type=fraction, required=True, help="remaining power fraction, 0..1")
    ap.add_argument("--duration", type=positive_seconds, default=5.0, help="seconds of flight (default 5)")
    ap.add_argument("--airframe", default=None,
                    help="airframe: TOML path or packaged name (default hexa_evtol; paper-fit)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (without the series)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.duration > MAX_DURATION_S:
        raise CliError(f"--duration at most {MAX_DURATION_S:.0f} s")
    try:
        af = load_airframe(args.airframe)
    except (AirframeError, OSError) as exc:
        raise CliError(str(exc)) from None
    res = run_openloop(af, args.motor, args.power, args.duration)
    if args.json:
        res.pop("series")
        print(json.dumps(res))
        return 0
    ser = res["series"]
    print(f"open loop: motor {args.motor} fails to {100 * args.power:.0f}% of hover power at t = 0, inputs held")
    print(f"{'t s':>6} {'n_fail rad/s':>12} {'pitch deg':>10} {'roll deg':>10}")
    every = max(1, int(round(0.5 / (ser["t_s"][1] - ser["t_s"][0])))) if len(ser["t_s"]) > 1 else 1
    for i in range(0, len(ser["t_s"]), every):
        print(
            f"{ser['t_s'][i]:>6.2f} {ser['failed_rotor_speed_rad_s'][i]:>12.3f} "
            f"{ser['pitch_deg'][i]:>10.3f} {ser['roll_deg'][i]:>10.3f}"
        )
    err = res["final_failed_rotor_speed_rad_s"] - res["expected_rad_s"]
    print(
        f"failed rotor: {res['final_failed_rotor_speed_rad_s']:.3f} rad/s at t = {res['duration_s']:.1f} s, "
        f"eq. (12) equilibrium {res['expected_rad_s']:.3f} rad/s ({err:+.3f})"
    )
    print(
        f"attitude diverges without control: max |pitch| {res['max_abs_pitch_deg']:.2f} deg, "
        f"max |roll| {res['max_abs_roll_deg']:.2f} deg, altitude change {res['altitude_change_m']:+.2f} m"
    )
    if not math.isfinite(res["final_failed_rotor_speed_rad_s"]):
        raise CliError("simulation produced non-finite values")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
