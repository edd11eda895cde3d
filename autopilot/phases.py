"""The commander's vocabulary: flight phases, what ground stations see of them, the tunables, the per-step
output, and the vertical setpoint profile (docs/flight_phases.md). The state machine is autopilot.commander.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.control import HoldPoint
from autopilot.params import check_tunables, tunable
from autopilot.vehicle_api import FlightMode
from evtol.messages import FailureStatus, FlightEvent


class Phase(enum.Enum):
    """Commander phases. ``flight_mode`` / ``landed_state`` give what ground stations see."""

    DISARMED = "disarmed"  # motors off, u = 0
    ARMED_IDLE = "armed_idle"  # on the ground, rotors ramped to idle speed
    SPOOLUP = "spoolup"  # on the ground, rotors ramped to hover speed before the MPC takes over
    TAKEOFF = "takeoff"  # MPC; hold point climbing to the takeoff altitude
    HOVER_HOLD = "hover_hold"  # MPC; hold point fixed
    LAND = "land"  # MPC; hold point descending until touchdown
    FAILSAFE = "failsafe"  # no state measurement in flight: last good command held

    @property
    def flight_mode(self) -> FlightMode:
        """The FlightMode reported in HEARTBEAT. FAILSAFE reports LAND: its action once the state returns."""
        return _FLIGHT_MODE[self]

    @property
    def on_ground(self) -> bool:
        """True in the phases that assume the vehicle sits on its gear."""
        return self in (Phase.DISARMED, Phase.ARMED_IDLE, Phase.SPOOLUP)


_FLIGHT_MODE = {
    Phase.DISARMED: FlightMode.IDLE,
    Phase.ARMED_IDLE: FlightMode.IDLE,
    Phase.SPOOLUP: FlightMode.TAKEOFF,
    Phase.TAKEOFF: FlightMode.TAKEOFF,
    Phase.HOVER_HOLD: FlightMode.HOVER_HOLD,
    Phase.LAND: FlightMode.LAND,
    Phase.FAILSAFE: FlightMode.LAND,
}


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE values (EXTENDED_SYS_STATE.landed_state)."""

    UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
    ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
    IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
    TAKEOFF = mavlink.MAV_LANDED_STATE_TAKEOFF
    LANDING = mavlink.MAV_LANDED_STATE_LANDING


_LANDED = {
    Phase.ARMED_IDLE: LandedState.ON_GROUND,
    Phase.SPOOLUP: LandedState.TAKEOFF,
    Phase.TAKEOFF: LandedState.TAKEOFF,
    Phase.HOVER_HOLD: LandedState.IN_AIR,
    Phase.LAND: LandedState.LANDING,
    Phase.FAILSAFE: LandedState.IN_AIR,
}


def _positive(name: str, v: float, allow_zero: bool = False) -> None:
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"CommanderConfig.{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v!r}")


@dataclass(frozen=True)
class CommanderConfig:
    """Tunables of the flight phases. Names carry units; four are MAVLink parameters (``tunable``), and
    ``vz_gain_1_s`` / ``reference_tau_s`` mirror the controller's RC_A16 / RC_TAU (the flight core sets them).

    Defaults are chosen for the 2268 kg aircraft (docs/flight_phases.md says why).
    """

    takeoff_speed_m_s: float = tunable(1.0, "TKO_SPEED_M_S", "m/s", 0.1, 5.0, "Climb speed during takeoff")
    land_speed_m_s: float = tunable(0.5, "LND_SPEED_M_S", "m/s", 0.1, 3.0, "Descent speed during landing")
    land_disarm_s: float = tunable(2.0, "LND_DISARM_S", "s", 0.0, 60.0,
                                   "Disarm this long after touchdown is detected (0 disables auto-disarm)")
    default_takeoff_altitude_m: float = tunable(
        10.0, "MIS_TAKEOFF_ALT", "m", 0.5, 300.0,
        "Takeoff altitude above home when MAV_CMD_NAV_TAKEOFF gives none (PX4 name; MAVSDK reads it)")
    max_takeoff_altitude_m: float = 300.0
    #: Acceleration limit of the vertical profile, m/s^2 (0.05 g: gentle for passengers).
    vertical_accel_m_s2: float = 0.5
    #: |a16| of eq. (15) (RC_A16), 1/s: the hold point leads the profile by (v + tau a) / |a16|. 0 = no lead.
    vz_gain_1_s: float = 0.3
    #: Time constant of eq. (15)'s reference filter (RC_TAU), s: the tau a term undoes its lag.
    reference_tau_s: float = 0.2
    #: Idle rotor speed / hover speed after arming (30%: 9% of hover thrust, the gear stays loaded).
    idle_speed_fraction: float = 0.3
    #: Ramp rate of the ground phases' rotor-speed reference, rad/s^2 (idle to hover in 1.8 s).
    spool_rate_rad_s2: float = 40.0
    #: Rotor-speed loop gain k_n, 1/s (with eq. 12's -2 K n: time constant 0.15 s at hover speed).
    speed_loop_gain_1_s: float = 5.0
    #: The MPC takes over when every rotor is at least this fraction of the hover speed ...
    handover_speed_fraction: float = 0.97
    #: ... or as soon as the vehicle climbs faster than this (a lighter plant lifts off earlier).
    liftoff_speed_m_s: float = 0.15
    #: Takeoff is aborted (back to idle) if the rotors do not reach the hand-over speed in this time.
    spoolup_timeout_s: float = 8.0
    #: Armed on the ground without taking off this long -> disarm (PX4 COM_DISARM_PRFLT). 0 = never.
    preflight_disarm_s: float = 10.0
    #: Touchdown: |vertical speed| below this ...
    land_detect_speed_m_s: float = 0.15
    #: ... for this long, with the full descent speed commanded ...
    land_detect_s: float = 0.5
    #: ... and the CG within this height of home's (when home is known) ...
    land_detect_height_m: float = 1.0
    #: ... or, wherever it is (ground higher than home), for this long with the rotors' thrust
    #: (k_T sum n^2, from the measured speeds) below ``land_detect_thrust_fraction`` of the weight:
    #: pushing down and not moving means the ground holds it.
    land_detect_anywhere_s: float = 2.0
    land_detect_thrust_fraction: float = 0.8
    #: No valid state measurement this long -> FAILSAFE in flight, disarm on the ground.
    link_timeout_s: float = 0.2
    #: A failsafe ends (-> LAND) after valid measurements for this long.
    link_recover_s: float = 0.05
    #: Arming checks: vehicle at rest and level.
    arm_max_speed_m_s: float = 0.3
    arm_max_rate_rad_s: float = 0.1
    arm_max_tilt_rad: float = 0.35
    #: Largest time step the profile integrates in one update (a pause does not jump the setpoint).
    max_dt_s: float = 0.05

    def __post_init__(self) -> None:
        check_tunables(self)
        for name in (
            "takeoff_speed_m_s", "land_speed_m_s", "default_takeoff_altitude_m", "max_takeoff_altitude_m",
            "vertical_accel_m_s2", "spool_rate_rad_s2", "speed_loop_gain_1_s", "spoolup_timeout_s",
            "liftoff_speed_m_s", "land_detect_speed_m_s", "land_detect_s", "land_detect_height_m",
            "land_detect_anywhere_s", "link_timeout_s", "link_recover_s",
            "arm_max_speed_m_s", "arm_max_rate_rad_s", "arm_max_tilt_rad", "max_dt_s",
        ):
            _positive(name, getattr(self, name))
        for name in ("land_disarm_s", "vz_gain_1_s", "reference_tau_s", "preflight_disarm_s"):
            _positive(name, getattr(self, name), allow_zero=True)
        if not 0.0 < self.idle_speed_fraction < 1.0:
            raise ValueError(f"CommanderConfig.idle_speed_fraction must be in (0, 1), got {self.idle_speed_fraction!r}")
        if not 0.0 < self.land_detect_thrust_fraction < 1.0:
            raise ValueError(f"CommanderConfig.land_detect_thrust_fraction must be in (0, 1), got "
                             f"{self.land_detect_thrust_fraction!r}")
        if not 0.5 <= self.handover_speed_fraction <= 1.0:
            raise ValueError(
                f"CommanderConfig.handover_speed_fraction must be in [0.5, 1], got {self.handover_speed_fraction!r}"
            )
        if self.default_takeoff_altitude_m > self.max_takeoff_altitude_m:
            raise ValueError("CommanderConfig.default_takeoff_altitude_m must not exceed max_takeoff_altitude_m")


class CommandResult(NamedTuple):
    """Answer to a command: ``accepted`` and a one-line ``reason`` (why refused, or what happened)."""

    accepted: bool
    reason: str


@dataclass(frozen=True)
class CommanderOutput:
    """One step's decision. ``u`` (6,) rad/s^2 to send, or None: run the controller at ``hold``.

    ``profile_up_m`` / ``profile_vz_m_s``: the vertical setpoint profile (NaN when not flying);
    ``target_up_m``: where it is going (NaN while descending to touchdown or not flying).
    ``events``: FlightEvents for STATUSTEXT (phase changes, failures reported; refusals are not here).
    """

    u: np.ndarray | None
    hold: HoldPoint | None
    reset_controller: bool
    phase: Phase
    flight_mode: FlightMode
    landed_state: LandedState
    armed: bool
    system_status: int
    failure: FailureStatus
    profile_up_m: float
    profile_vz_m_s: float
    target_up_m: float
    events: tuple[FlightEvent, ...] = ()


@dataclass
class CommanderCounters:
    updates: int = 0
    bad_measurements: int = 0
    refused_commands: int = 0
    link_losses: int = 0
    touchdowns: int = 0


def profile_step(
    pos_m: float, vel_m_s: float, target_m: float | None, v_up_m_s: float, v_down_m_s: float, a_m_s2: float,
    dt_s: float,
) -> tuple[float, float]:
    """One step of the vertical setpoint profile: (position m, speed m/s up) after dt_s.

    Toward ``target_m`` at no more than ``v_up_m_s`` up / ``v_down_m_s`` down and ``a_m_s2``,
    braking so as to stop at the target (speed <= ~sqrt(2 a |error|)); ``target_m`` None descends at
    ``v_down_m_s`` forever. Within 1 mm of the target at a speed <= a dt_s it snaps onto it.
    """
    if target_m is not None and abs(target_m - pos_m) < 1e-3 and abs(vel_m_s) <= a_m_s2 * dt_s:
        return target_m, 0.0
    if target_m is None:
        v_des = -v_down_m_s
    else:
        e = target_m - pos_m
        # Fastest speed that can still stop on the target in steps of a dt (v^2 / 2a + v dt / 2 = |e|).
        h = 0.5 * a_m_s2 * dt_s
        v_stop = math.sqrt(h * h + 2.0 * a_m_s2 * abs(e)) - h
        v_des = math.copysign(min(v_up_m_s if e > 0 else v_down_m_s, v_stop), e)
    dv = min(max(v_des - vel_m_s, -a_m_s2 * dt_s), a_m_s2 * dt_s)
    vel = vel_m_s + dv
    return pos_m + vel * dt_s, vel
