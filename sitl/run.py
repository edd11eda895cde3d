"""python -m sitl.run --case NAME|FILE.toml [--controller ampc|mpc|lqr|pkg.mod:Class] [--plant nonlinear|lpv] [--json]

Runs a scenario in process (the plant core + the flight core, no sockets) and reports the paper's Table 5
metrics. ``--case`` takes a shipped scenario's name or the path of your own scenario file (docs/scenarios.md);
``--controller`` a shipped controller or your own class (docs/controllers.md). ``--out DIR`` writes the time
series (CSV) and PNG figures there.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from autopilot.config import PresetError, load_preset, preset_names
from autopilot.control import (
    CONTROLLER_HELP,
    Controller,
    ControllerContext,
    ControllerSpecError,
    implied_params,
    make_controller,
)
from evtol.airframe import AirframeError, load_airframe
from evtol.cli import CliError, Parser, positive_seconds, run_cli
from evtol.frames import DESIGN_STATE_NAMES, X_ROTOR
from sitl.harness import RunResult, metrics, run_closed_loop
from sitl.scenario import MAX_DURATION_S, ScenarioError, load_scenario, scenario_names

PLANTS = ("nonlinear", "lpv")


def controller_params(controller: str, preset: str, params: dict | None = None) -> dict[str, float]:
    """The parameter values a run uses: the preset's, what the controller choice implies (MPC_MODE for
    ampc / mpc), then ``params`` (NAME -> value)."""
    values = load_preset(preset)
    values.update(implied_params(controller))
    values.update(params or {})
    return values


def build_controller(af, controller: str, preset: str, params: dict | None = None,
                     families: dict | None = None) -> Controller:
    """The controller named ``controller`` (shipped or ``pkg.mod:Class``) with the preset's parameters."""
    return make_controller(controller, ControllerContext(af, controller_params(controller, preset, params),
                                                         _families=families))


def run_case(
    case: str,
    controller: str = "ampc",
    plant: str = "nonlinear",
    duration_s: float | None = None,
    preset: str = "paper",
    airframe_path: str | None = None,
    plant_airframe_path: str | None = None,
    detector: bool = False,
) -> tuple[RunResult, dict]:
    """Run a scenario; returns the recorded result and its metrics (with the preset named).

    ``detector``: the failure status comes from the fault detector (ESC telemetry), as in the flight
    stack, instead of the scenario (the paper's known-failure assumption).
    """
    sc = load_scenario(case)
    af = load_airframe(airframe_path)
    plant_af = af if plant_airframe_path is None else load_airframe(plant_airframe_path)
    ctl = build_controller(af, controller, preset)
    source = None
    if detector:
        from autopilot.detector import FaultDetector

        source = FaultDetector(af)
    res = run_closed_loop(sc, ctl, plant_af, plant=plant, duration_s=duration_s, controller_name=controller,
                          status_source=source, airframe=af)
    m = metrics(res)
    m["preset"] = preset
    m["failure_status"] = "detector" if detector else "known"
    return res, m


def write_outputs(res: RunResult, out: Path) -> list[Path]:
    """Time series CSV and the figures of one run into directory ``out``."""
    from evtol import plots

    out.mkdir(parents=True, exist_ok=True)
    stem = f"{res.case}_{res.controller}_{res.plant}"
    header = ["t_s", *DESIGN_STATE_NAMES, *[f"u{i}_rad_s2" for i in range(1, 7)],
              *[f"power{i}_pct" for i in range(1, 7)], "rho", "vz_ref_m_s", "pitch_rate_ref_rad_s",
              "roll_rate_ref_rad_s", "yaw_rate_ref_rad_s"]
    data = np.column_stack([res.t_s, res.x, res.u, res.power_pct, res.rho, res.ref])
    csv = out / f"{stem}.csv"
    np.savetxt(csv, data, delimiter=",", header=",".join(header), comments="", fmt="%.9g")
    title = f"{res.case}, {res.controller}, {res.plant} plant"
    paths = [csv]
    paths.append(plots.plot_velocities([(res.controller, res.t_s, res.x)], out / f"{stem}_velocities.png", title))
    paths.append(
        plots.plot_rates_with_refs([(res.controller, res.t_s, res.x, res.ref)], out / f"{stem}_rates.png", title)
    )
    paths.append(plots.plot_rotor_speeds([(res.controller, res.t_s, res.x[:, X_ROTOR])], out / f"{stem}_rotors.png",
                                         title))
    paths.append(plots.plot_motor_power(res.t_s, res.power_pct, out / f"{stem}_power.png", title))
    paths.append(plots.plot_vertical([(res.controller, res.t_s, res.x)], out / f"{stem}_vertical.png", title))
    return paths


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="python -m sitl.run", description=__doc__.splitlines()[2])
    ap.add_argument("--case", required=True,
                    help=f"scenario: {', '.join(scenario_names())}, or the path of a scenario .toml file")
    ap.add_argument("--controller", default="ampc", help=CONTROLLER_HELP)
    ap.add_argument("--plant", default="nonlinear", help="nonlinear (rigid body) or lpv (the LPV model, Fig. 5)")
    ap.add_argument("--duration", type=positive_seconds, default=None, help="seconds (default: the scenario's)")
    ap.add_argument("--preset", default="paper", help=f"controller tuning: {', '.join(preset_names())}")
    ap.add_argument("--airframe", default=None,
                    help="the autopilot's airframe: TOML path or packaged name (default hexa_evtol; paper-fit)")
    ap.add_argument("--plant-airframe", default=None, help="a different airframe for the plant (perturbed)")
    ap.add_argument("--detector", action="store_true",
                    help="failure status from the fault detector instead of the scenario (known failure)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--out", type=Path, default=None, help="write time series and PNG figures to this directory")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.plant not in PLANTS:
        raise CliError(f"unknown plant {args.plant!r}; valid: {', '.join(PLANTS)}")
    if args.duration is not None and args.duration > MAX_DURATION_S:
        raise CliError(f"--duration at most {MAX_DURATION_S:.0f} s")
    try:
        res, m = run_case(args.case, args.controller, args.plant, args.duration, args.preset,
                          args.airframe, args.plant_airframe, args.detector)
    except (ScenarioError, PresetError, AirframeError, ControllerSpecError, OSError) as exc:
        raise CliError(str(exc)) from None
    if args.out is not None:
        m["outputs"] = [str(p) for p in write_outputs(res, args.out)]
    if args.json:
        print(json.dumps(m))
        return 0
    r = m["rmse"]
    print(f"{m['case']} ({args.controller}, {args.plant} plant, preset {args.preset}): "
          f"{m['sim_s']:.1f} s simulated in {m['wall_s']:.2f} s ({m['realtime_factor']:.1f}x real time)")
    print(f"  RMSE  Vx {r['vx_m_s']:.4f}  Vy {r['vy_m_s']:.4f}  Vz {r['vz_m_s']:.4f} m/s   "
          f"pitch {r['pitch_rate_deg_s']:.4f}"
          f"  roll {r['roll_rate_deg_s']:.4f}  yaw {r['yaw_rate_deg_s']:.4f} deg/s   sum {r['sum']:.4f}")
    print(f"  peak motor power {m['peak_motor_power_pct']:.1f}% (motor {m['peak_power_motor']}), "
          f"max |Vy| {m['max_abs_vy_m_s']:.3f} m/s, max |Vz| {m['max_abs_vz_m_s']:.3f} m/s, "
          f"altitude loss {m['altitude_loss_m']:.3f} m")
    settle = "not settled" if m["settle_time_s"] is None else f"{m['settle_time_s']:.2f} s"
    print(f"  settle {settle}, recovered {m['recovered']}, QP failures {m['qp_failures']}, "
          f"solve median {m['solve_ms']['median']:.3f} ms p99 {m['solve_ms']['p99']:.3f} ms")
    for p in m.get("outputs", []):
        print(f"  wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
