"""The aircraft's battery pack: energy, open-circuit voltage against state of charge, internal resistance.

A pure stepping core (no clock, no I/O), stepped by the plant core once per 1 ms step with the electrical
power the six motors drew over the step.

Model (parameters in the airframe's [battery] section, each with its source):
    OCV(soc)   = cells x cell_ocv(soc), linear between the 11 points of ``battery_cell_ocv_V``
    terminal   V = OCV - R I, with the power P = V I delivered: V = (OCV + sqrt(OCV^2 - 4 R P)) / 2
    current    I = P / V
    charge     soc(k+1) = soc(k) - I dt / (3600 C), C = ``Airframe.battery_capacity_Ah``
    energy     drawn from the cells (at open-circuit voltage): OCV I dt, in Wh
A demand above the pack's maximum power OCV^2 / (4 R) is counted (``overloads``) and delivered at that
maximum (V = OCV / 2); the pack never limits the motors (eq. 13-14's available power is the motors').
An empty pack (soc 0) stays at the curve's first voltage. Inputs: electrical power W (>= 0), dt s.
Outputs: ``BatteryState``. State: soc, the charge and energy drawn.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from evtol.airframe import Airframe


@dataclass(frozen=True)
class BatteryState:
    """The pack now. Units in the names; ``soc`` in [0, 1]."""

    soc: float
    ocv_V: float
    voltage_V: float
    current_A: float
    power_W: float
    charge_used_Ah: float
    energy_used_Wh: float
    energy_left_Wh: float
    overloads: int


class BatteryPack:
    """The pack of an airframe (module docstring). ``soc`` None starts at ``battery_soc_initial``."""

    def __init__(self, airframe: Airframe, soc: float | None = None) -> None:
        self.airframe = airframe
        self._cells = int(airframe.battery_cells_series)
        self._ocv_cell = [float(v) for v in airframe.battery_cell_ocv_V]
        self._soc_grid = [i / (len(self._ocv_cell) - 1) for i in range(len(self._ocv_cell))]
        self._R = float(airframe.battery_resistance_ohm)
        self._capacity_As = airframe.battery_capacity_Ah * 3600.0
        self.energy_Wh = float(airframe.battery_energy_Wh)
        soc = airframe.battery_soc_initial if soc is None else soc
        if not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
            raise ValueError(f"battery state of charge must be in [0, 1], got {soc!r}")
        self.soc = float(soc)
        self.charge_used_Ah = 0.0
        self.energy_used_Wh = 0.0
        self.overloads = 0
        self._power_W = 0.0
        self._voltage_V, self._current_A = self.ocv_V(), 0.0

    def ocv_V(self, soc: float | None = None) -> float:
        """Pack open-circuit voltage at ``soc`` (default: now), V."""
        s = self.soc if soc is None else min(max(soc, 0.0), 1.0)
        g = self._soc_grid
        i = min(max(bisect.bisect_right(g, s) - 1, 0), len(g) - 2)
        w = (s - g[i]) / (g[i + 1] - g[i])
        return self._cells * ((1.0 - w) * self._ocv_cell[i] + w * self._ocv_cell[i + 1])

    def terminal(self, power_W: float) -> tuple[float, float]:
        """(terminal voltage V, current A) for a delivered power now, without drawing it."""
        ocv = self.ocv_V()
        p = max(power_W, 0.0)
        disc = ocv * ocv - 4.0 * self._R * p
        if disc < 0.0:
            return 0.5 * ocv, (0.5 * ocv / self._R if self._R > 0 else math.inf)
        v = 0.5 * (ocv + math.sqrt(disc))
        return v, (p / v if v > 0 else 0.0)

    def step(self, power_W: float, dt_s: float) -> None:
        """Deliver ``power_W`` (electrical, >= 0) for ``dt_s``: voltage, current, charge and energy drawn."""
        ocv = self.ocv_V()
        p = max(power_W, 0.0) if math.isfinite(power_W) else 0.0
        disc = ocv * ocv - 4.0 * self._R * p
        if disc < 0.0:
            self.overloads += 1
            v = 0.5 * ocv
            i = v / self._R if self._R > 0 else 0.0
        else:
            v = 0.5 * (ocv + math.sqrt(disc))
            i = p / v if v > 0 else 0.0
        dq = i * dt_s
        self.soc = max(0.0, self.soc - dq / self._capacity_As)
        self.charge_used_Ah += dq / 3600.0
        self.energy_used_Wh += ocv * dq / 3600.0
        self._power_W, self._voltage_V, self._current_A = v * i, v, i

    @property
    def energy_left_Wh(self) -> float:
        """Energy the cells still hold (to an empty pack, no reserve), Wh: the open-circuit voltage integrated
        over the charge left (``Airframe.battery_energy_below_Wh``)."""
        return self.airframe.battery_energy_below_Wh(self.soc)

    def state(self) -> BatteryState:
        return BatteryState(self.soc, self.ocv_V(), self._voltage_V, self._current_A, self._power_W,
                            self.charge_used_Ah, self.energy_used_Wh, self.energy_left_Wh, self.overloads)


def run_summary(pack: BatteryPack, soc_start: float) -> dict:
    """The pack over a run, for ``sitl.metrics.energy_metrics`` (JSON-able): its energy, the state of charge at
    the start and the end, the energy drawn from the cells, the healthy hover's electrical power at the
    terminals (six rotors at hover power / motor efficiency) and what that hover draws from the cells at the
    start's charge (P x OCV / V: the R I^2 the pack loses inside), and the cells-to-terminals power ratio
    OCV / V of the run's last step."""
    af = pack.airframe
    hover_W = 6 * af.hover_power_W / af.motor_efficiency
    start = BatteryPack(af, soc_start)
    v0, _ = start.terminal(hover_W)
    st = pack.state()
    return {"energy_Wh": pack.energy_Wh, "soc_start": soc_start, "soc_end": pack.soc,
            "energy_left_start_Wh": af.battery_energy_below_Wh(soc_start), "energy_left_end_Wh": pack.energy_left_Wh,
            "energy_used_Wh": pack.energy_used_Wh, "hover_power_W": hover_W,
            "hover_cell_power_W": hover_W * start.ocv_V() / v0 if v0 > 0 else math.inf,
            "cell_to_terminal_end": st.ocv_V / st.voltage_V if st.voltage_V > 0 else math.inf}
