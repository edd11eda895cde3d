"""Airframe parameters: a validated, frozen dataclass loaded from a TOML file.

Every field carries its unit, allowed range and a one-line description in its dataclass metadata
(RotorPy's habit: every parameter has a unit and a source; the source lives in the TOML file).
Derived quantities (total mass, inertia, hover speed, hover power, hover input) are properties, so
they can never disagree with the primary numbers.

Frames: body FRD (x forward, y right, z down). Motor numbering is the paper's (Fig. 1):
1 front-right, 2 front-left, 3 mid-right, 4 mid-left, 5 rear-right, 6 rear-left.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from evtol.messages import N_ROTORS

N_GEAR_POINTS = 4
MOTOR_NAMES = ("front-right", "front-left", "mid-right", "mid-left", "rear-right", "rear-left")


class AirframeError(ValueError):
    """An airframe file or value is invalid; the message names the key."""


def _p(section: str, unit: str, lo: float, hi: float, doc: str, shape: tuple[int, ...] = ()) -> Any:
    return field(metadata={"section": section, "unit": unit, "min": lo, "max": hi, "doc": doc, "shape": shape})


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of the six-rotor aircraft (SI units; see the TOML file for sources)."""

    body_mass_kg: float = _p("mass", "kg", 1.0, 1e5, "rigid-body mass without rotors")
    rotor_mass_kg: float = _p("mass", "kg", 0.0, 1e3, "mass of one rotor assembly")
    gravity_m_s2: float = _p("mass", "m/s^2", 0.0, 30.0, "gravitational acceleration")
    body_roll_kg_m2: float = _p("inertia", "kg m^2", 1e-3, 1e7, "body inertia about x_B (roll)")
    body_pitch_kg_m2: float = _p("inertia", "kg m^2", 1e-3, 1e7, "body inertia about y_B (pitch)")
    body_yaw_kg_m2: float = _p("inertia", "kg m^2", 1e-3, 1e7, "body inertia about z_B (yaw)")
    rotor_inplane_kg_m2: float = _p("inertia", "kg m^2", 0.0, 1e4, "rotor inertia about a diameter")
    rotor_spin_kg_m2: float = _p("inertia", "kg m^2", 1e-6, 1e4, "rotor spin inertia I_p (eq. 11)")
    position_frd_m: tuple[tuple[float, float, float], ...] = _p(
        "rotors", "m", -100.0, 100.0, "rotor hub positions from the CG, FRD", (N_ROTORS, 3)
    )
    spin_direction: tuple[int, ...] = _p(
        "rotors", "1", -1, 1, "+1 clockwise from above (spin along +z_B), -1 counter-clockwise", (N_ROTORS,)
    )
    diameter_m: float = _p("rotors", "m", 0.01, 50.0, "rotor diameter D")
    thrust_coefficient_N_s2: float = _p("rotors", "N/(rad/s)^2", 1e-9, 1e3, "thrust T = k_T n^2")
    resistant_coefficient_1_rad: float = _p("rotors", "1/rad", 1e-9, 10.0, "K of eq. (12): ndot = -K n^2 + u")
    peak_power_ratio: float = _p("motors", "1", 0.1, 10.0, "healthy motor peak power / hover power")
    torque_cap_ratio: float = _p("motors", "1", 0.1, 10.0, "motor torque limit / hover torque")
    motor_efficiency: float = _p("motors", "1", 0.1, 1.0, "motor and ESC efficiency: shaft power / electrical power")
    battery_energy_Wh: float = _p("battery", "Wh", 1.0, 1e7, "pack energy from full to empty at open-circuit voltage")
    battery_cells_series: int = _p("battery", "1", 1, 2000, "cells in series")
    battery_cell_ocv_V: tuple[float, ...] = _p(
        "battery", "V", 1.0, 5.0, "cell open-circuit voltage at state of charge 0, 0.1, ..., 1", (11,)
    )
    battery_resistance_ohm: float = _p("battery", "ohm", 0.0, 100.0, "pack internal resistance")
    battery_soc_initial: float = _p("battery", "1", 0.0, 1.0, "state of charge at the start of a run")
    air_density_kg_m3: float = _p("aero", "kg/m^3", 0.0, 5.0, "air density")
    drag_area_frd_m2: tuple[float, float, float] = _p(
        "aero", "m^2", 0.0, 1e3, "drag coefficient x area per body axis", (3,)
    )
    rotor_inertia_in_body: int = _p("effects", "1", 0, 1, "rotor masses and inertias in the body inertia")
    gyroscopic_moments: int = _p("effects", "1", 0, 1, "rotor gyroscopic moments")
    torque_reaction: float = _p(
        "effects", "1", 0.0, 1.0,
        "yaw model: fraction f of the rotor spin-up reaction on the body (1 motor torque reaction, 0 drag torque)",
    )
    gear_contact_frd_m: tuple[tuple[float, float, float], ...] = _p(
        "gear", "m", -100.0, 100.0, "landing-gear contact points from the CG, FRD (a flat plane below the CG)",
        (N_GEAR_POINTS, 3),
    )
    gear_stiffness_N_m: float = _p("gear", "N/m", 1e2, 1e8, "normal spring stiffness of one contact point")
    gear_damping_N_s_m: float = _p("gear", "N s/m", 0.0, 1e7, "normal damping of one contact point")
    gear_friction_coefficient: float = _p("gear", "1", 0.0, 2.0, "ground friction coefficient mu (Coulomb)")
    gear_slip_speed_m_s: float = _p(
        "gear", "m/s", 1e-4, 1.0, "friction regularization: viscous below this sliding speed, Coulomb above"
    )
    body_drag: int = _p("effects", "1", 0, 1, "quadratic body drag")
    ground_contact: int = _p("effects", "1", 0, 1, "landing-gear ground contact (where the run has a ground)")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_value(f, getattr(self, f.name))
        if any(s not in (-1, 1) for s in self.spin_direction):
            raise AirframeError("spin_direction: every entry must be +1 or -1")
        if sum(self.spin_direction) != 0:
            raise AirframeError("spin_direction: as many clockwise as counter-clockwise rotors are needed")
        for name in _SWITCHES:
            if getattr(self, name) not in (0, 1):
                raise AirframeError(f"{name}: a model switch must be 0 (off) or 1 (on), got {getattr(self, name)!r}")
        if np.any(np.diff(np.asarray(self.battery_cell_ocv_V)) < 0):
            raise AirframeError("battery_cell_ocv_V: the open-circuit voltage must not fall as the charge rises")
        if self.battery_cells_series != int(self.battery_cells_series):
            raise AirframeError(f"battery_cells_series: must be an integer, got {self.battery_cells_series!r}")
        z = self.gear_points_m[:, 2]
        if np.any(z <= 0.0) or np.ptp(z) > 1e-9:
            raise AirframeError(
                f"gear_contact_frd_m: the contact points must lie in one plane below the CG (equal z > 0), got z = {z}"
            )

    # ---- derived quantities -------------------------------------------------------------
    @functools.cached_property
    def total_mass_kg(self) -> float:
        """Body plus six rotors, kg."""
        return self.body_mass_kg + N_ROTORS * self.rotor_mass_kg

    @property
    def rotor_positions_m(self) -> np.ndarray:
        """Hub positions, shape (6, 3), FRD, m."""
        return np.array(self.position_frd_m, dtype=float)

    @property
    def gear_points_m(self) -> np.ndarray:
        """Landing-gear contact points, shape (4, 3), FRD, m."""
        return np.array(self.gear_contact_frd_m, dtype=float)

    @property
    def gear_height_m(self) -> float:
        """Height of the CG above the gear's contact plane with the springs unloaded, m."""
        return float(self.gear_points_m[0, 2])

    @property
    def spin(self) -> np.ndarray:
        """Spin directions, shape (6,), +1 clockwise from above."""
        return np.array(self.spin_direction, dtype=float)

    @property
    def inertia_kg_m2(self) -> np.ndarray:
        """Inertia about the CG in FRD, shape (3, 3): body plus (optionally) the rotors as rigid bodies."""
        J = np.diag([self.body_roll_kg_m2, self.body_pitch_kg_m2, self.body_yaw_kg_m2]).astype(float)
        if self.rotor_inertia_in_body:
            Jr = np.diag([self.rotor_inplane_kg_m2, self.rotor_inplane_kg_m2, self.rotor_spin_kg_m2])
            for r in self.rotor_positions_m:
                J += Jr + self.rotor_mass_kg * (float(r @ r) * np.eye(3) - np.outer(r, r))
        return J

    @functools.cached_property
    def hover_speed_rad_s(self) -> float:
        """Healthy hover rotor speed n_h = sqrt(m g / (6 k_T)), rad/s (100.7 for the paper's aircraft)."""
        return math.sqrt(self.total_mass_kg * self.gravity_m_s2 / (N_ROTORS * self.thrust_coefficient_N_s2))

    @functools.cached_property
    def hover_input_rad_s2(self) -> float:
        """Hover propeller acceleration input u_h = K n_h^2, rad/s^2 (eq. 12 at equilibrium)."""
        return self.resistant_coefficient_1_rad * self.hover_speed_rad_s**2

    @functools.cached_property
    def hover_power_W(self) -> float:
        """Shaft power of one rotor in healthy hover, P_h = I_p K n_h^3, W (eq. 10-11)."""
        return self.rotor_spin_kg_m2 * self.resistant_coefficient_1_rad * self.hover_speed_rad_s**3

    @property
    def torque_cap_input_rad_s2(self) -> float:
        """Largest propeller acceleration input any motor can give (torque cap / I_p), rad/s^2."""
        return self.torque_cap_ratio * self.hover_input_rad_s2

    @functools.cached_property
    def battery_capacity_Ah(self) -> float:
        """Pack charge from full to empty, Ah: the energy divided by the mean open-circuit pack voltage over
        the state of charge (trapezoid rule on the 11-point curve), so that discharging it at open-circuit
        voltage delivers exactly ``battery_energy_Wh``."""
        ocv = np.asarray(self.battery_cell_ocv_V, dtype=float)
        mean_cell = float(np.sum(ocv[1:] + ocv[:-1]) / (2.0 * (ocv.size - 1)))
        return self.battery_energy_Wh / (self.battery_cells_series * mean_cell)

    def battery_energy_below_Wh(self, soc: float) -> float:
        """Energy the cells hold at state of charge ``soc`` (clamped to [0, 1]) down to empty, Wh: the capacity
        times the pack's open-circuit voltage integrated over the charge (exact on the piecewise-linear curve;
        ``battery_energy_Wh`` at soc 1)."""
        s = min(max(float(soc), 0.0), 1.0)
        ocv = [float(v) for v in self.battery_cell_ocv_V]
        n = len(ocv) - 1
        h = 1.0 / n
        k = min(int(s / h), n - 1)
        whole = sum(0.5 * (ocv[i] + ocv[i + 1]) * h for i in range(k))
        w = (s - k * h) / h
        v_s = (1.0 - w) * ocv[k] + w * ocv[k + 1]
        part = 0.5 * (ocv[k] + v_s) * (s - k * h)
        return self.battery_capacity_Ah * self.battery_cells_series * (whole + part)

    def replace(self, **changes: Any) -> Airframe:
        """A validated copy with some fields changed (for perturbed plants and studies)."""
        return dataclasses.replace(self, **changes)


_SWITCHES = ("rotor_inertia_in_body", "gyroscopic_moments", "body_drag", "ground_contact")


def _check_value(f: dataclasses.Field, value: Any) -> None:
    meta = f.metadata
    shape = meta["shape"]
    try:
        arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    except (TypeError, ValueError):  # ragged nesting or non-numeric entries
        arr = None
    if arr is None or arr.shape != shape:
        raise AirframeError(f"{f.name}: expected numbers of shape {shape or 'scalar'}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise AirframeError(f"{f.name}: must be finite, got {value!r}")
    if np.any(arr < meta["min"]) or np.any(arr > meta["max"]):
        raise AirframeError(
            f"{f.name}: {value!r} outside [{meta['min']}, {meta['max']}] {meta['unit']} ({meta['doc']})"
        )


def _freeze(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_freeze(v) for v in value)
    return value


def airframe_from_dict(data: dict[str, Any], origin: str = "<dict>") -> Airframe:
    """Build an Airframe from the parsed TOML structure {section: {key: {value, unit, source}}}.

    Unknown sections or keys, keys in the wrong section, a missing key, a unit that differs from
    the one the field expects, or an out-of-range value raise AirframeError naming the key.
    """
    fields = {f.name: f for f in dataclasses.fields(Airframe)}
    values: dict[str, Any] = {}
    for section, entries in data.items():
        if not isinstance(entries, dict):
            raise AirframeError(f"{origin}: [{section}] must be a table")
        for key, entry in entries.items():
            name = f"{section}.{key}"
            if key not in fields or fields[key].metadata["section"] != section:
                raise AirframeError(f"{origin}: unknown key {name}")
            if not isinstance(entry, dict) or "value" not in entry:
                raise AirframeError(f"{origin}: {name} must be a table with value, unit and source")
            extra = set(entry) - {"value", "unit", "source"}
            if extra:
                raise AirframeError(f"{origin}: {name} has unknown fields {sorted(extra)}")
            unit = entry.get("unit")
            if unit is not None and unit != fields[key].metadata["unit"]:
                raise AirframeError(f"{origin}: {name} unit {unit!r}, expected {fields[key].metadata['unit']!r}")
            values[key] = _freeze(entry["value"])
    missing = sorted(set(fields) - set(values))
    if missing:
        raise AirframeError(f"{origin}: missing keys {missing}")
    try:
        return Airframe(**values)
    except AirframeError as exc:
        raise AirframeError(f"{origin}: {exc}") from None


#: The packaged airframe the loader gives for None.
DEFAULT_AIRFRAME = "hexa_evtol"


def airframe_names() -> list[str]:
    """Names of the packaged airframes (evtol/data/NAME.toml): ``hexa_evtol`` (the default, docs/model.md) and
    ``paper-fit`` (its unpublished parameters fitted to the paper's results by ``python -m sitl.fit``)."""
    return sorted(f.name[:-5] for f in resources.files("evtol.data").iterdir() if f.name.endswith(".toml"))


def load_airframe(path: str | Path | None = None) -> Airframe:
    """Load an airframe: None loads the packaged paper aircraft (hexa_evtol.toml), a packaged name
    (``airframe_names()``, e.g. "paper-fit") that packaged file, anything else a TOML file path."""
    if path is None:
        path = DEFAULT_AIRFRAME
    if isinstance(path, str) and path in airframe_names():
        text = resources.files("evtol.data").joinpath(f"{path}.toml").read_text()
        origin = f"{path}.toml"
    else:
        text = Path(path).read_text()
        origin = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{origin}: {exc}") from None
    return airframe_from_dict(data, origin)


def parameter_table() -> list[dict[str, Any]]:
    """Rows (name, section, unit, min, max, description) for docs generation."""
    return [
        {"name": f.name, **{k: f.metadata[k] for k in ("section", "unit", "min", "max", "doc")}}
        for f in dataclasses.fields(Airframe)
    ]
