"""A campaign run as files ``python -m sitl.run`` takes, and the command that replays it.

``scenario_of(spec)`` is the scenario every campaign run flies (failures, gust, duration, named
``run_<run_id>``); ``scenario_toml`` writes it in the scenario-file schema (sitl/scenario.py) and
``airframe_toml`` a mismatched plant in the airframe-file schema (evtol/airframe.py), floats as ``repr`` so the
files load back to the same numbers bit for bit. ``replay_command`` is then
``python -m sitl.run --case FILE --controller C --preset P --duration D [--detector]
[--plant-airframe FILE] --json``, whose metrics equal the row's.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from evtol.airframe import Airframe
from sitl.campaigns.spec import RunSpec, mismatch_label
from sitl.esc import MotorFailure
from sitl.scenario import Scenario


def failures_of(spec: RunSpec) -> tuple[MotorFailure, ...]:
    """The run's motor failures (none, one or two), the second with the same ramp as the first."""
    out = []
    if spec.motor:
        out.append(MotorFailure(spec.motor, spec.power, spec.at_s, spec.ramp_s))
    if spec.motor2:
        out.append(MotorFailure(spec.motor2, spec.power2, spec.at2_s, spec.ramp_s))
    return tuple(out)


def scenario_of(spec: RunSpec) -> Scenario:
    """The scenario of a campaign run, named ``run_<run_id>``."""
    return Scenario(f"run_{spec.run_id}", describe(spec), spec.duration_s, failures_of(spec),
                    spec.pitch_rate_deg_s, spec.roll_rate_deg_s)


def describe(spec: RunSpec) -> str:
    """One line: 'motor 1 at 33% (t 0 s), gust pitch -2.9 roll 0 deg/s, mismatch nominal, ampc'."""
    fails = [f"motor {f.motor} at {100 * f.power:g}% (t {f.at_s:g} s, ramp {f.ramp_s:g} s)" for f in failures_of(spec)]
    return (f"{' + '.join(fails) or 'healthy'}, gust pitch {spec.pitch_rate_deg_s:g} roll {spec.roll_rate_deg_s:g}"
            f" deg/s, mismatch {mismatch_label(spec)}, {spec.controller} ({spec.preset})")


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml(e) for e in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def scenario_toml(spec: RunSpec) -> str:
    """The run's scenario as a scenario file."""
    sc = scenario_of(spec)
    lines = [f"# campaign run {spec.run_id}: replay with python -m sitl.run --case THIS_FILE (see the report)",
             f"name = {_toml(sc.name)}", f"description = {_toml(sc.description)}",
             f"duration_s = {_toml(sc.duration_s)}", f"pitch_rate_deg_s = {_toml(sc.pitch_rate_deg_s)}",
             f"roll_rate_deg_s = {_toml(sc.roll_rate_deg_s)}", "failures = ["]
    lines += [f"  {{ motor = {f.motor}, power = {_toml(f.power)}, at_s = {_toml(f.at_s)}, "
              f"ramp_s = {_toml(f.ramp_s)} }}," for f in sc.failures]
    lines.append("]")
    return "\n".join(lines) + "\n"


def airframe_toml(af: Airframe, source: str) -> str:
    """An airframe as an airframe file (every value with its unit; ``source`` for every entry)."""
    sections: dict[str, list[str]] = {}
    for f in dataclasses.fields(Airframe):
        entry = (f"{f.name} = {{ value = {_toml(getattr(af, f.name))}, unit = {_toml(f.metadata['unit'])}, "
                 f"source = {_toml(source)} }}")
        sections.setdefault(f.metadata["section"], []).append(entry)
    return "".join(f"[{name}]\n" + "\n".join(entries) + "\n\n" for name, entries in sections.items())


def replay_command(spec: RunSpec, scenario_path: Path, plant_path: Path | None) -> str:
    """The ``python -m sitl.run`` command that flies the run again (its --json metrics equal the row's)."""
    cmd = (f"python -m sitl.run --case {scenario_path} --controller {spec.controller} --preset {spec.preset} "
           f"--duration {spec.duration_s:g}")
    if spec.detector:
        cmd += " --detector"
    if plant_path is not None:
        cmd += f" --plant-airframe {plant_path}"
    return cmd + " --json"


def write_replay(spec: RunSpec, af: Airframe, plant_af: Airframe, folder: Path) -> str:
    """Write the run's scenario file (and its plant's airframe file when mismatched) into ``folder``; return
    the replay command."""
    folder.mkdir(parents=True, exist_ok=True)
    scenario_path = folder / f"run_{spec.run_id}.toml"
    scenario_path.write_text(scenario_toml(spec))
    plant_path = None
    if spec.mismatched:
        plant_path = folder / f"run_{spec.run_id}_plant.toml"
        plant_path.write_text(airframe_toml(plant_af, f"campaign run {spec.run_id}: {mismatch_label(spec)} "
                                                      "of the packaged hexa_evtol.toml"))
    return replay_command(spec, scenario_path, plant_path)
