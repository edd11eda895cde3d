"""Messages and constants shared by the plant, the autopilot and the tools (as PX4 keeps its msg/ folder).

Every process and tool imports these from here; nothing else defines them:

- ``N_ROTORS``: six rotors, numbered as the paper does (1 front-right, 2 front-left, 3 mid-right,
  4 mid-left, 5 rear-right, 6 rear-left).
- ``STEP_S`` / ``STEP_US``: the 1 ms step of the physics, the motor bus, the fault detector and the
  controller (simulated time of step k is k * STEP_S; ODOMETRY.time_usec is k * STEP_US).
- ``EscFlags``: the status bits an ESC reports (motor-bus frame ``EscStatus.flags``).
- ``EscTelemetry``: what the six ESCs report at step k (rotor speeds now, the shaft power and the
  flags of the step that just ended), as the plant core produces it and the CAN bus carries it.
- ``FailureStatus``: which motor has lost power and how much is left (eq. 13's r): what the fault
  detector publishes and the rho scheduler (eq. 3), the input limits (eq. 14) and every controller
  consume.
- ``Severity``: MAV_SEVERITY levels of the flight software's events (STATUSTEXT).
- The state layouts (plant state s (19,), the paper's Table 3 vector x (18,)) with their named
  indices and slices are ``evtol.frames``' (the one map between them); they are re-exported here.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from evtol.frames import (  # noqa: F401  (re-exported: the state layouts)
    N_DESIGN_STATES,
    N_INPUTS,
    N_PLANT_STATES,
    POS_N,
    QUAT_NB,
    RATE_B,
    ROTOR_SPEED,
    S_N1,
    VEL_B,
    X_DX,
    X_DY,
    X_DZ,
    X_N1,
    X_PITCH,
    X_PITCH_RATE,
    X_ROLL,
    X_ROLL_RATE,
    X_ROTOR,
    X_VX,
    X_VY,
    X_VZ,
    X_YAW,
    X_YAW_RATE,
)

N_ROTORS: Final = 6
STEP_US: Final = 1000
STEP_S: Final = STEP_US * 1e-6
#: Steps between two ESC supply reports (``EscElectricalReport``; the DBC's 100 ms EscElectrical cycle).
ELECTRICAL_EVERY: Final = 100

assert N_INPUTS == N_ROTORS


class EscFlags(enum.IntFlag):
    """Status flag bits an ESC reports (DBC signals PowerLimit .. CommandTimeout of ``EscStatus``)."""

    POWER_LIMIT = 1  # bit 0: command limited by the available power (eq. 13-14)
    TORQUE_LIMIT = 2  # bit 1: command limited by the motor torque cap
    OVER_TEMPERATURE = 4  # bit 2: motor over temperature
    COMMAND_TIMEOUT = 8  # bit 3: no valid command in time; the ESC holds zero torque


ESC_FLAGS_ALL: Final = int(
    EscFlags.POWER_LIMIT | EscFlags.TORQUE_LIMIT | EscFlags.OVER_TEMPERATURE | EscFlags.COMMAND_TIMEOUT
)


class Severity(enum.IntEnum):
    """MAV_SEVERITY of an event (the MAVLink enum's values)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class EscTelemetry:
    """What the six ESCs report at step k. Arrays have shape (6,), motor i in entry i - 1.

    step               the step counter k the report belongs to
    rotor_speed_rad_s  rotor speeds measured at step k, rad/s
    power_W            shaft power I_p u n each motor delivered over the step that just ended
                       (k - 1 -> k), W: u the applied input, n the speed at that step's start
    flags              ``EscFlags`` bits of that step (ints)

    Power therefore pairs with the speed of the previous report: a consumer that needs
    power = I_p u n within one sample (the fault detector) keeps the previous speeds.
    """

    step: int
    rotor_speed_rad_s: np.ndarray
    power_W: np.ndarray
    flags: np.ndarray


@dataclass(frozen=True)
class EscElectricalReport:
    """What the six ESCs report of their supply (every 100 steps, motor-bus frames ``EscElectrical``).

    step            the step counter k of the report
    voltage_V       (6,) bus (pack terminal) voltage each ESC measures, V
    current_A       (6,) current each ESC draws from the bus, A
    temperature_C   (6,) motor temperature, degC
    """

    step: int
    voltage_V: np.ndarray
    current_A: np.ndarray
    temperature_C: np.ndarray


@dataclass(frozen=True)
class FailureStatus:
    """Which motor has lost power (1..6, None = healthy) and the remaining fraction of hover power.

    ``power_fraction`` is r of eq. (13): the failed motor can deliver r x P_h.
    """

    motor: int | None = None
    power_fraction: float = 1.0

    def __post_init__(self) -> None:
        if self.motor is not None and not (isinstance(self.motor, int) and 1 <= self.motor <= N_ROTORS):
            raise ValueError(f"FailureStatus.motor must be 1..{N_ROTORS} or None, got {self.motor!r}")
        if not math.isfinite(self.power_fraction) or not 0.0 <= self.power_fraction <= 1.0:
            raise ValueError(f"FailureStatus.power_fraction must be in [0, 1], got {self.power_fraction!r}")

    @property
    def failed(self) -> bool:
        return self.motor is not None


HEALTHY: Final = FailureStatus()


@dataclass(frozen=True)
class FlightEvent:
    """Something the flight software tells the pilot (a STATUSTEXT): when, who, how severe, what.

    ``source`` names the component ("detector", "commander", "core"); ``text`` is one line.
    """

    t_s: float
    source: str
    severity: Severity
    text: str
