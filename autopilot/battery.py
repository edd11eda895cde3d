"""The autopilot's battery monitor: charge, energy and hover endurance from the ESCs' electrical reports,
and the low / critical levels (PX4's BAT_LOW_THR, BAT_CRIT_THR, COM_LOW_BAT_ACT).

Inputs (``update``, every electrical report, 10 Hz): the simulated time and an
``evtol.messages.EscElectricalReport`` (each ESC's bus voltage, current and temperature).
Outputs: ``BatteryStatus`` (pack voltage and current, charge and energy used, remaining fraction, energy
left, hover endurance at the present power, the level) and, on a change of level, a ``FlightEvent``.
State: the remaining fraction, the charge and energy counted, the time of the last report, the level.

Estimate: at the first report the state of charge is read off the open-circuit curve of the autopilot's
own airframe copy (``battery_cell_ocv_V``), with the voltage under load corrected by the pack resistance
(OCV = V + R I); from then on the charge is counted (coulomb counting, I dt) against
``Airframe.battery_capacity_Ah``. Energy used is counted as V I dt (at the terminals, as BATTERY_STATUS
says). The energy left is the open-circuit voltage integrated over the charge left
(``Airframe.battery_energy_below_Wh``); the endurance is that over the power the cells give now,
(V + R I) I (to an empty pack, no reserve). The level only rises (NONE -> LOW -> CRITICAL)
until ``reset`` (a new simulation).
"""

from __future__ import annotations

import bisect
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from autopilot.params import check_tunables, config_from_values, tunable
from evtol.airframe import Airframe
from evtol.messages import EscElectricalReport, FlightEvent, Severity


class BatteryLevel(enum.IntEnum):
    """Charge state, as MAV_BATTERY_CHARGE_STATE numbers it (OK 1, LOW 2, CRITICAL 3)."""

    OK = 1
    LOW = 2
    CRITICAL = 3


@dataclass(frozen=True)
class BatteryConfig:
    """Battery levels and the action at the critical one, each a MAVLink parameter (PX4's names)."""

    low_threshold: float = tunable(0.15, "BAT_LOW_THR", "", 0.12, 0.5,
                                   "Low battery level, remaining fraction: a warning to the pilot (PX4 BAT_LOW_THR)")
    critical_threshold: float = tunable(0.07, "BAT_CRIT_THR", "", 0.05, 0.25, "Critical battery level, remaining "
                                        "fraction: COM_LOW_BAT_ACT is taken (PX4 BAT_CRIT_THR)")
    action: int = tunable(2, "COM_LOW_BAT_ACT", "enum", 0, 3, "At the critical level: 0 or 1 a warning only, 2 or 3 "
                          "land in place (PX4 COM_LOW_BAT_ACT; no return to launch in a hover)", kind="int")

    def __post_init__(self) -> None:
        check_tunables(self)
        if not self.critical_threshold < self.low_threshold:
            raise ValueError(f"BAT_CRIT_THR ({self.critical_threshold:g}) must be below BAT_LOW_THR "
                             f"({self.low_threshold:g})")

    @property
    def lands(self) -> bool:
        """True when the critical level lands the vehicle (COM_LOW_BAT_ACT 2 or 3)."""
        return self.action >= 2


def check_params(values: Mapping[str, float]) -> str | None:
    """BAT_CRIT_THR must be below BAT_LOW_THR (the store's cross-check)."""
    try:
        config_from_values(BatteryConfig, values)
    except ValueError as exc:
        return str(exc)
    return None


@dataclass(frozen=True)
class BatteryStatus:
    """The pack as the autopilot sees it. Units in the names; ``remaining`` in [0, 1] (NaN before a report)."""

    voltage_V: float
    current_A: float
    charge_used_Ah: float
    energy_used_Wh: float
    remaining: float
    energy_left_Wh: float
    endurance_s: float
    temperature_C: float
    level: BatteryLevel


UNKNOWN = BatteryStatus(math.nan, math.nan, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan, BatteryLevel.OK)


class BatteryMonitor:
    """See the module docstring. ``airframe`` is the autopilot's own copy (the pack it believes it has)."""

    def __init__(self, airframe: Airframe, config: BatteryConfig | None = None) -> None:
        self.config = config or BatteryConfig()
        self.airframe = airframe
        self._capacity_Ah = airframe.battery_capacity_Ah
        self._energy_Wh = float(airframe.battery_energy_Wh)
        self._R = float(airframe.battery_resistance_ohm)
        cells = int(airframe.battery_cells_series)
        self._ocv = [cells * float(v) for v in airframe.battery_cell_ocv_V]
        self.reset()

    def reset(self) -> None:
        """A new simulation: nothing known, level OK."""
        self.status = UNKNOWN
        self._last_t: float | None = None
        self._soc: float | None = None
        self._charge_Ah = 0.0
        self._energy_Wh_used = 0.0
        self._level = BatteryLevel.OK
        self.last_events: tuple[FlightEvent, ...] = ()

    def soc_from_ocv(self, ocv_V: float) -> float:
        """State of charge whose open-circuit pack voltage is ``ocv_V`` (the curve inverted, clamped to [0, 1])."""
        v = self._ocv
        if ocv_V <= v[0]:
            return 0.0
        if ocv_V >= v[-1]:
            return 1.0
        i = min(max(bisect.bisect_right(v, ocv_V) - 1, 0), len(v) - 2)
        span = v[i + 1] - v[i]
        w = (ocv_V - v[i]) / span if span > 0 else 0.0
        return (i + w) / (len(v) - 1)

    def update(self, t_s: float, report: EscElectricalReport) -> BatteryStatus:
        """One electrical report: the pack's voltage (the ESCs' mean) and current (their sum) -> status."""
        self.last_events = ()
        volts = np.asarray(report.voltage_V, dtype=float)
        amps = np.asarray(report.current_A, dtype=float)
        temps = np.asarray(report.temperature_C, dtype=float)
        if volts.shape != (6,) or amps.shape != (6,) or not (np.all(np.isfinite(volts)) and np.all(np.isfinite(amps))):
            return self.status  # a malformed report changes nothing (the shell counts it)
        v = float(volts.mean())
        i = float(amps.sum())
        if self._soc is None:
            self._soc = self.soc_from_ocv(v + self._R * i)
        elif self._last_t is not None and t_s > self._last_t:
            dt = t_s - self._last_t
            self._charge_Ah += i * dt / 3600.0
            self._energy_Wh_used += v * i * dt / 3600.0
        self._last_t = t_s
        remaining = max(0.0, self._soc - self._charge_Ah / self._capacity_Ah)
        left = self.airframe.battery_energy_below_Wh(remaining)
        cells_W = (v + self._R * i) * i  # what the cells give: the terminal power plus the R I^2 lost inside
        endurance = 3600.0 * left / cells_W if cells_W > 0 else math.inf
        level = self._level
        c = self.config
        if remaining <= c.critical_threshold:
            level = BatteryLevel.CRITICAL
        elif remaining <= c.low_threshold and level < BatteryLevel.LOW:
            level = BatteryLevel.LOW
        if level > self._level:
            pct = int(round(100.0 * remaining))
            mins = endurance / 60.0
            if level is BatteryLevel.CRITICAL:
                text = f"battery critical: {pct}% left, {mins:.1f} min" + (", landing" if c.lands else "")
                self.last_events = (FlightEvent(t_s, "battery", Severity.CRITICAL, text),)
            else:
                self.last_events = (FlightEvent(t_s, "battery", Severity.WARNING,
                                                f"battery low: {pct}% left, {mins:.1f} min of hover"),)
            self._level = level
        tmax = float(np.max(temps)) if temps.shape == (6,) and np.all(np.isfinite(temps)) else math.nan
        self.status = BatteryStatus(v, i, self._charge_Ah, self._energy_Wh_used, remaining, left, endurance, tmax,
                                    self._level)
        return self.status
