"""python -m sitl.trim --motor M --power R [--json] [--airframe PATH]

Prints the minimum-power hover trim with motor M (1..6) left with fraction R of hover power.
"""

from __future__ import annotations

import argparse
import json
import sys

from evtol.airframe import MOTOR_NAMES, AirframeError, load_airframe
from evtol.cli import CliError, Parser, fraction, motor_number, run_cli
from evtol.frames import DESIGN_STATE_NAMES
from evtol.trim import TrimError, trim


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.trim", description=__doc__.splitlines()[2])
    ap.add_argument("--motor", type=motor_number, required=True, help="failed motor, 1..6 (paper numbering)")
    ap.add_argument("--power", type=fraction, required=True, help="remaining power fraction of hover, 0..1")
    ap.add_argument("--airframe", default=None,
                    help="airframe: TOML path or packaged name (default hexa_evtol; paper-fit)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        af = load_airframe(args.airframe)
        t = trim(af, args.motor, args.power)
    except (AirframeError, TrimError, OSError) as exc:
        raise CliError(str(exc)) from None
    out = {
        "motor": t.motor,
        "power": t.power,
        "rho": t.rho,
        "rotor_speeds_rad_s": t.rotor_speeds_rad_s.tolist(),
        "u0_rad_s2": t.u0.tolist(),
        "motor_power_pct": t.motor_power_pct.tolist(),
        "x0": dict(zip(DESIGN_STATE_NAMES, t.x0.tolist(), strict=True)),
        "residual_max": t.residual,
        "hover_speed_rad_s": af.hover_speed_rad_s,
        "hover_power_W": af.hover_power_W,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"hover trim, motor {t.motor} at {100 * t.power:.1f}% of hover power (rho = {t.rho:.3f})")
    print(f"{'motor':>5} {'position':<12} {'speed rad/s':>11} {'u0 rad/s^2':>11} {'power %':>8}")
    for i in range(6):
        print(
            f"{i + 1:>5} {MOTOR_NAMES[i]:<12} {t.rotor_speeds_rad_s[i]:>11.3f} "
            f"{t.u0[i]:>11.3f} {t.motor_power_pct[i]:>8.1f}"
        )
    print(f"roll {t.x0[6]:.2e} rad, pitch {t.x0[7]:.2e} rad, max |f(x0, u0)| = {t.residual:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
