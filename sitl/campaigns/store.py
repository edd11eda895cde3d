"""The results file: one CSV row per finished run, appended, flushed and fsync'ed the moment it arrives.

Columns (``columns()``): ``run_id``, ``index`` (the run's place in the campaign), the ``RunSpec`` fields, the
outcome and its figures, then ``sitl.run --json``'s metrics flattened (``rmse_sum``, ``solve_ms_p99``,
``energy_soc_end``, ``final_rotor_speeds_rad_s_1``..``_6``), then ``attempts`` and ``error``. Floats are
written as ``repr`` (exact round trip), None as an empty cell.

A killed campaign leaves at most one torn last line; ``open_for_resume`` cuts it off, keeps every whole row and
tells which runs are done. When the campaign ends the file is rewritten in campaign order (``finalize``, an
atomic replace), so the same campaign gives the same file however the runs were scheduled: every column but
``TIMING_COLUMNS`` (wall-clock figures) and ``attempts`` is identical, bit for bit.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sitl.campaigns.spec import RunSpec

SPEC_COLUMNS = tuple(f.name for f in dataclasses.fields(RunSpec))
OUTCOME_COLUMNS = ("outcome", "survived", "max_drift_m", "final_max_abs_vz_m_s", "settle_time_without_yaw_s",
                   "final_yaw_rate_deg_s")
#: ``python -m sitl.run --json``'s metrics, flattened (nested keys joined with '_', lists numbered from 1).
METRIC_COLUMNS = (
    "case", "plant", "sim_s", "wall_s", "realtime_factor",
    "rmse_vx_m_s", "rmse_vy_m_s", "rmse_vz_m_s", "rmse_pitch_rate_deg_s", "rmse_roll_rate_deg_s",
    "rmse_yaw_rate_deg_s", "rmse_sum",
    "peak_motor_power_pct", "peak_power_motor", "peak_motor_power_eq10_pct", "peak_power_eq10_motor",
    "max_abs_vx_m_s", "max_abs_vy_m_s", "max_abs_vz_m_s", "max_abs_yaw_deg", "max_tilt_deg", "altitude_loss_m",
    "final_altitude_error_m", "settle_time_s", "settle_band_speed_m_s", "settle_band_rate_deg_s", "recovered",
    "input_limit_violation_rad_s2", "qp_failures", "fallback_steps",
    "solve_ms_median", "solve_ms_p99", "solve_ms_count",
    *(f"final_rotor_speeds_rad_s_{i}" for i in range(1, 7)),
    "energy_energy_used_Wh", "energy_battery_energy_Wh", "energy_soc_start", "energy_soc_end",
    "energy_hover_power_before_kW", "energy_hover_power_after_kW", "energy_hover_power_increase_pct",
    "energy_endurance_before_min", "energy_endurance_after_min", "energy_endurance_lost_min",
    "failure_status",
)
TAIL_COLUMNS = ("attempts", "error")
#: Wall-clock figures: they differ from run to run of the same spec; everything else is bit for bit.
TIMING_COLUMNS = ("wall_s", "realtime_factor", "solve_ms_median", "solve_ms_p99")

_STR = {"run_id", "controller", "preset", "outcome", "case", "plant", "error", "failure_status"}
_BOOL = {"detector", "survived", "recovered"}
_INT = {"index", "motor", "motor2", "peak_power_motor", "peak_power_eq10_motor", "qp_failures", "fallback_steps",
        "solve_ms_count", "attempts"}


class StoreError(ValueError):
    """A results file that does not belong to this campaign or cannot be read; the message says which."""


def columns() -> tuple[str, ...]:
    """Every column of a results file, in order."""
    return ("run_id", "index", *SPEC_COLUMNS, *OUTCOME_COLUMNS, *METRIC_COLUMNS, *TAIL_COLUMNS)


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dicts joined with '_', lists numbered from 1: {'rmse': {'sum': 1}} -> {'rmse_sum': 1}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, f"{name}_"))
        elif isinstance(v, (list, tuple)):
            out.update({f"{name}_{i}": e for i, e in enumerate(v, 1)})
        else:
            out[name] = v
    return out


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v).replace("\n", " ").replace("\r", " ")


def format_row(row: dict) -> list[str]:
    """A row as the CSV cells of ``columns()`` (missing keys empty)."""
    return [_cell(row.get(c)) for c in columns()]


def parse_cell(column: str, text: str) -> Any:
    """The value of a CSV cell of ``column`` (None for an empty cell)."""
    if text == "":
        return None
    if column in _STR:
        return text
    if column in _BOOL:
        return text == "True"
    if column in _INT:
        return int(text)
    return float(text)


def read_rows(path: Path) -> list[dict]:
    """Every whole row of a results file, typed (``parse_cell``); a torn last line or a row with the wrong
    number of cells is left out. StoreError when the header is not this version's."""
    text = Path(path).read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        return []
    if tuple(header) != columns():
        raise StoreError(f"{path}: not a results file of this version (its columns differ)")
    return [{c: parse_cell(c, v) for c, v in zip(header, cells, strict=True)}
            for cells in reader if len(cells) == len(header)]


class ResultsFile:
    """Append-only writer of a results file; each ``append`` is on disk when it returns (flush + fsync)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._f = self.path.open("a", newline="")
        self._w = csv.writer(self._f)
        if new:
            self._w.writerow(columns())
            self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def append(self, row: dict) -> None:
        self._w.writerow(format_row(row))
        self._sync()

    def close(self) -> None:
        self._f.close()


def open_for_resume(path: Path, run_ids: Iterable[str], retry_failed: bool = False) -> set[str]:
    """Prepare ``path`` for a resumed campaign and return the ids of the runs already done: cut a torn last
    line; StoreError when the file holds runs that are not in this campaign. ``retry_failed``: failed runs
    count as not done."""
    path = Path(path)
    if not path.exists():
        return set()
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        with path.open("r+b") as f:
            f.truncate(raw.rfind(b"\n") + 1)
    rows = read_rows(path)
    wanted = set(run_ids)
    foreign = {r["run_id"] for r in rows} - wanted
    if foreign:
        raise StoreError(f"{path}: holds {len(foreign)} run(s) that are not in this campaign "
                         f"(e.g. {sorted(foreign)[0]}); resume with the same specification or use another --out")
    return {r["run_id"] for r in rows if not (retry_failed and r["outcome"] == "failed")}


def finalize(path: Path, order: list[str]) -> list[dict]:
    """Rewrite ``path`` with one row per run in campaign ``order`` (a run written twice: its last row that is
    not failed, else its last), atomically; returns the rows."""
    rows = read_rows(path)
    best: dict[str, dict] = {}
    for r in rows:
        prev = best.get(r["run_id"])
        if prev is None or r["outcome"] != "failed" or prev["outcome"] == "failed":
            best[r["run_id"]] = r
    out = [best[i] for i in order if i in best]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns())
        w.writerows(format_row(r) for r in out)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return out


def comparable(rows: list[dict]) -> list[tuple]:
    """The rows without ``TIMING_COLUMNS`` and ``attempts``, as tuples of CSV cells: equal lists mean the same
    results bit for bit."""
    skip = set(TIMING_COLUMNS) | {"attempts"}
    keep = [c for c in columns() if c not in skip]
    return [tuple(_cell(r.get(c)) for c in keep) for r in rows]
