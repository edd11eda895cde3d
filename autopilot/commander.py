"""Flight phases: a pure state machine from the ground to hover and back (no I/O, no clock).

Inputs (every control step, in this order):
    now_s          simulated time, s (non-decreasing; commands carry it too)
    x (18,)        the measured Table 3 state, or None / non-finite when no fresh measurement came
    status         FailureStatus (fault detector, or scenario-given): reported, never changes the phase
    u_prev (6,)    the command actually sent on the previous step, rad/s^2 (held by the link failsafe)
Commands (MAVLink handlers call these; each returns CommandResult(accepted, reason) at once):
    arm, disarm, takeoff, land, hold, set_mode, start_in_air
Outputs (``update``): CommanderOutput
    u (6,) rad/s^2 to send as is, or None = "run the hover controller": then ``hold`` is the point
    to give ``HoverController.set_hold`` and ``reset_controller`` says to call ``reset()`` first;
    phase, FlightMode, MAV landed state, armed, MAV system state, and the events of this step
    (one-line texts for STATUSTEXT).
State: phase, home, the vertical setpoint profile (position, speed, target), the rotor-speed
    reference of the ground phases, timers, the last good command, counters.

Phases (docs/flight_phases.md has the transition table):

    DISARMED --arm--> ARMED_IDLE --takeoff--> SPOOLUP --rotors at hover speed--> TAKEOFF
    TAKEOFF --profile at the target--> HOVER_HOLD --land--> LAND --touchdown--> ARMED_IDLE
    ARMED_IDLE --LND_DISARM_S after touchdown / preflight timeout / disarm--> DISARMED
    TAKEOFF, HOVER_HOLD, LAND --no state measurement for link_timeout_s--> FAILSAFE --back--> LAND

- On the ground (ARMED_IDLE, SPOOLUP) the MPC cannot be used as designed (the gear holds the
  vehicle, its model is the hover): the commander itself commands the rotors through a rotor-speed
  loop u_i = K n_ref^2 + k_n (n_ref - n_i) (eq. 12 feedforward plus a proportional term) with n_ref
  ramped at ``spool_rate_rad_s2``: to idle after arming, to the hover speed for takeoff. When every
  rotor is within ``handover_speed_fraction`` of the hover speed (thrust ~94% of the weight, the
  gear nearly unloaded), or the vehicle already climbs faster than ``liftoff_speed_m_s`` (a plant
  lighter than the autopilot believes), the MPC takes over.
- In the air (TAKEOFF, HOVER_HOLD, LAND) the adaptive MPC flies; the commander moves its hold
  point vertically along a speed- and acceleration-limited profile. Eq. (15) turns the altitude
  error into the vertical-speed reference dx3_ref = a16 dx12; the hold point is placed
  v_profile / |a16| ahead of the profile position, so the reference equals the profile speed plus
  |a16| times the tracking error (a velocity feedforward through the only interface the controller
  has). Horizontal position is not fed back by eq. (15) (only speeds and angles), so "hold" holds
  speed zero, altitude and heading.
- Touchdown: in LAND, with the full descent speed commanded, the measured vertical speed stays
  below ``land_detect_speed_m_s`` (the ground stops the commanded descent) for ``land_detect_s``
  with the CG within ``land_detect_height_m`` of home (when home is known), or for
  ``land_detect_anywhere_s`` wherever it is if the rotors' thrust is below
  ``land_detect_thrust_fraction`` of the weight (the MPC pushes down, the ground holds). Then the
  rotors ramp down to idle and the vehicle disarms ``land_disarm_s`` later (LND_DISARM_S; 0 keeps
  it armed).

Time is passed in; nothing here reads a clock. Randomness: none.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.control import HoldPoint
from autopilot.phases import (
    _LANDED,
    CommanderConfig,
    CommanderCounters,
    CommanderOutput,
    CommandResult,
    LandedState,
    Phase,
    profile_step,
)
from autopilot.vehicle_api import FlightMode
from evtol.airframe import Airframe
from evtol.frames import N_DESIGN_STATES, X_DX, X_DY, X_DZ, X_ROTOR, X_VZ, X_YAW, all_finite, all_finite2
from evtol.messages import HEALTHY, N_ROTORS, FailureStatus, FlightEvent, Severity

# The vocabulary (phases, config, outputs, the profile) is autopilot.phases; re-exported here.
__all__ = [
    "Phase",
    "LandedState",
    "CommanderConfig",
    "CommandResult",
    "CommanderOutput",
    "CommanderCounters",
    "Commander",
    "profile_step",
]

_new_object = object.__new__
_object_setattr = object.__setattr__


class Commander:
    """The flight-phase state machine. See the module docstring for inputs, outputs and phases.

    ``airframe`` is the autopilot's own copy (hover speed, K of eq. 12, torque cap).
    """

    def __init__(self, airframe: Airframe, config: CommanderConfig | None = None) -> None:
        self.config = config or CommanderConfig()
        self.af = airframe
        self._n_h = airframe.hover_speed_rad_s
        self._K = airframe.resistant_coefficient_1_rad
        self._u_cap = airframe.torque_cap_input_rad_s2
        self.counters = CommanderCounters()
        self.phase = Phase.DISARMED
        self._now: float | None = None
        self._last_update: float | None = None
        self._x: np.ndarray | None = None  # last valid measurement
        self._x_time: float = -math.inf
        self._valid_since: float | None = None
        self._prev_valid = False
        self._last_good_u = np.zeros(N_ROTORS)
        self._last_u: np.ndarray | None = None
        self._status: FailureStatus = HEALTHY
        self.home: HoldPoint | None = None
        self._hold = HoldPoint(0.0, 0.0, 0.0, 0.0)
        self._pos = math.nan
        self._vel = 0.0
        self._acc = 0.0
        self._target: float | None = None
        self._takeoff_target = math.nan
        self._n_ref = np.zeros(N_ROTORS)
        self._n_goal = 0.0
        self._phase_since = 0.0
        self._disarm_at: float | None = None
        self._land_since: float | None = None
        self._reset_pending = False
        self._events: list[FlightEvent] = []
        #: The last output while holding steadily (see ``update``); any command or phase change drops it.
        self._holding_out: CommanderOutput | None = None

    # ---- read-only views ------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._phase is not Phase.DISARMED

    @property
    def status(self) -> FailureStatus:
        return self._status

    def landed_state(self) -> LandedState:
        """MAV landed state: from the phase; when disarmed, IN_AIR if the vehicle is moving (> 1 m/s)."""
        if self._phase is Phase.DISARMED:
            if self._x is not None and float(np.linalg.norm(self._x[0:3])) > 1.0:
                return LandedState.IN_AIR
            return LandedState.ON_GROUND
        return self._landed_phase

    def system_status(self) -> int:
        """MAV_STATE: STANDBY disarmed, ACTIVE armed, CRITICAL with a reported motor failure,
        EMERGENCY in FAILSAFE or after a complete motor loss (r = 0)."""
        if self.phase is Phase.FAILSAFE or (self._status.failed and self._status.power_fraction == 0.0):
            return mavlink.MAV_STATE_EMERGENCY
        if self._status.failed:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    # ---- commands -------------------------------------------------------------------------------
    def arm(self, now_s: float, force: bool = False) -> CommandResult:
        """Arm on the ground: rotors ramp to idle. ``force`` (MAVLink 21196) skips the checks."""
        self._time(now_s)
        if self.armed:
            return CommandResult(True, "already armed")
        if not force:
            why = self._arm_check(now_s)
            if why:
                return self._refuse(f"arming refused: {why}")
        x = self._x
        self.home = None if x is None else HoldPoint(float(x[X_DX]), float(x[X_DY]), float(x[X_DZ]), float(x[X_YAW]))
        self._n_ref = np.zeros(N_ROTORS) if x is None else np.maximum(x[X_ROTOR], 0.0).copy()
        self._enter(Phase.ARMED_IDLE, now_s, "armed")
        self._n_goal = self.config.idle_speed_fraction * self._n_h
        p = self.config.preflight_disarm_s
        self._disarm_at = now_s + p if p > 0 else None
        return CommandResult(True, "armed" + (" (forced)" if force else ""))

    def disarm(self, now_s: float, force: bool = False) -> CommandResult:
        """Disarm: motors off (u = 0). In flight only with ``force`` (the vehicle then falls)."""
        self._time(now_s)
        if not self.armed:
            return CommandResult(True, "already disarmed")
        if not self.phase.on_ground and not force:
            return self._refuse(f"disarm refused: in flight ({self.phase.value}); land first or force")
        self._disarm(now_s, "disarmed" + (" (forced)" if force else ""))
        return CommandResult(True, "disarmed")

    def takeoff(self, altitude_m: float, now_s: float) -> CommandResult:
        """Take off from ARMED_IDLE and climb to ``altitude_m`` above home, then hover hold.

        During SPOOLUP / TAKEOFF a new altitude retargets the climb.
        """
        self._time(now_s)
        c = self.config
        number = isinstance(altitude_m, numbers.Real) and not isinstance(altitude_m, bool)
        if not (number and math.isfinite(altitude_m) and 0.0 < altitude_m <= c.max_takeoff_altitude_m):
            return self._refuse(f"takeoff refused: altitude must be in (0, {c.max_takeoff_altitude_m:g}] m above home, "
                                f"got {altitude_m!r}")
        if self.phase is Phase.DISARMED:
            return self._refuse("takeoff refused: disarmed, arm first")
        if self.phase in (Phase.HOVER_HOLD, Phase.LAND, Phase.FAILSAFE):
            return self._refuse(f"takeoff refused: already in the air ({self.phase.value})")
        home_up = self.home.up_m if self.home is not None else 0.0
        self._takeoff_target = home_up + float(altitude_m)
        if self.phase in (Phase.SPOOLUP, Phase.TAKEOFF):
            if self.phase is Phase.TAKEOFF:
                self._target = self._takeoff_target
            return CommandResult(True, f"takeoff retargeted to {altitude_m:g} m")
        # ARMED_IDLE
        if self._stale(now_s):
            return self._refuse("takeoff refused: no state measurement")
        if self._status.failed:
            return self._refuse(f"takeoff refused: motor {self._status.motor} failure reported")
        self._enter(Phase.SPOOLUP, now_s, f"takeoff to {altitude_m:g} m: spooling up")
        self._n_goal = self._n_h
        self._disarm_at = None
        return CommandResult(True, f"taking off to {altitude_m:g} m")

    def land(self, now_s: float) -> CommandResult:
        """Land in place: the hold point descends at LND_SPEED until touchdown, then disarm.

        During SPOOLUP it aborts the takeoff (rotors back to idle, auto-disarm as after a landing).
        """
        self._time(now_s)
        if self.phase in (Phase.DISARMED, Phase.ARMED_IDLE):
            return self._refuse("land refused: on the ground")
        if self.phase is Phase.LAND:
            return CommandResult(True, "already landing")
        if self.phase is Phase.FAILSAFE:
            return CommandResult(True, "failsafe: landing as soon as the state measurement returns")
        if self.phase is Phase.SPOOLUP:
            self._to_ground_idle(now_s, "takeoff aborted")
            return CommandResult(True, "takeoff aborted")
        self._start_land(now_s, "landing")
        return CommandResult(True, "landing")

    def hold(self, now_s: float) -> CommandResult:
        """Stop climbing / descending and hover hold where the profile can stop."""
        self._time(now_s)
        if self.phase is Phase.HOVER_HOLD:
            return CommandResult(True, "already holding")
        if self.phase.on_ground:
            return self._refuse("hold refused: on the ground, take off first")
        if self.phase is Phase.FAILSAFE:
            return self._refuse("hold refused: no state measurement (failsafe)")
        # TAKEOFF or LAND: brake to a stop.
        a = self.config.vertical_accel_m_s2
        self._target = self._pos + self._vel * abs(self._vel) / (2.0 * a)
        self._enter(Phase.HOVER_HOLD, now_s, f"hover hold at {self._height(self._target)}")
        return CommandResult(True, "holding")

    def set_mode(self, mode: FlightMode, now_s: float) -> CommandResult:
        """DO_SET_MODE: TAKEOFF (to the default altitude), HOVER_HOLD, LAND; IDLE only on the ground."""
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(self.config.default_takeoff_altitude_m, now_s)
        if mode is FlightMode.HOVER_HOLD:
            return self.hold(now_s)
        if mode is FlightMode.LAND:
            return self.land(now_s)
        if mode is FlightMode.IDLE:
            self._time(now_s)
            if self.phase in (Phase.DISARMED, Phase.ARMED_IDLE):
                return CommandResult(True, "idle")
            if self.phase is Phase.SPOOLUP:
                self._to_ground_idle(now_s, "takeoff aborted")
                return CommandResult(True, "takeoff aborted")
            return self._refuse("mode refused: IDLE is a ground mode, land first")
        return self._refuse(f"mode refused: {mode!r} not supported")

    def start_in_air(self, now_s: float, x: np.ndarray, home_up_m: float | None = None) -> CommandResult:
        """Air start (the paper's): armed, HOVER_HOLD at the measured position and heading.

        ``home_up_m``: the CG altitude when landed, if known (touchdown detection then also checks
        the height; otherwise it relies on the stopped descent alone).
        """
        self._time(now_s)
        if self.armed:
            return self._refuse("air start refused: already armed")
        x = self._check_x(x)
        if x is None:
            return self._refuse("air start refused: no valid state measurement")
        self._accept_x(now_s, x)
        if home_up_m is not None:
            if not math.isfinite(home_up_m):
                raise ValueError(f"home_up_m must be finite, got {home_up_m!r}")
            self.home = HoldPoint(float(x[X_DX]), float(x[X_DY]), float(home_up_m), float(x[X_YAW]))
        self._capture_hold(x)
        self._pos, self._vel, self._acc = float(x[X_DZ]), 0.0, 0.0
        self._target = self._pos
        self._disarm_at = None
        self._last_good_u = np.full(N_ROTORS, self.af.hover_input_rad_s2)
        self._enter(Phase.HOVER_HOLD, now_s, "air start: hover hold")
        self._reset_pending = True
        return CommandResult(True, "hover hold")

    def link_lost(self, now_s: float, reason: str) -> CommanderOutput:
        """The shell lost the plant link (no measurement will come until it is back): act on it now, not
        link_timeout_s later (no update runs while the link is down).

        In flight: FAILSAFE (the last good command is what the plant holds; LAND once measurements
        return for link_recover_s, as for any measurement loss). Armed on the ground: disarmed. The
        event says ``reason``. Returns the commander's output as it stands now (u: the held command in
        FAILSAFE, else None), with the events.
        """
        self._time(now_s)
        self._x = None
        self._valid_since = None
        self._prev_valid = False
        self._reset_pending = False
        if self._phase in (Phase.TAKEOFF, Phase.HOVER_HOLD, Phase.LAND):
            self.counters.link_losses += 1
            self._enter(Phase.FAILSAFE, now_s, f"failsafe: {reason}; landing when it is back", Severity.CRITICAL)
        elif self._phase in (Phase.ARMED_IDLE, Phase.SPOOLUP):
            self._disarm(now_s, f"{reason} on the ground: disarmed")
        else:
            self._event(now_s, reason, Severity.CRITICAL if self._phase is Phase.FAILSAFE else Severity.WARNING)
        events = tuple(self._events)
        self._events.clear()
        flying = self._flying
        return CommanderOutput(
            u=self._last_good_u.copy() if self._phase is Phase.FAILSAFE else None, hold=None, reset_controller=False,
            phase=self._phase, flight_mode=self._flight_mode, landed_state=self.landed_state(), armed=self.armed,
            system_status=self.system_status(), failure=self._status,
            profile_up_m=self._pos if flying else math.nan, profile_vz_m_s=self._vel if flying else math.nan,
            target_up_m=self._target if (flying and self._target is not None) else math.nan, events=events)

    # ---- the step -------------------------------------------------------------------------------
    def update(
        self, now_s: float, x: np.ndarray | None, status: FailureStatus = HEALTHY, u_prev: np.ndarray | None = None
    ) -> CommanderOutput:
        """One step; see the module docstring. Raises ValueError on a wrong shape or time going back."""
        held = self._holding_out
        dt = self._step_dt(now_s)  # (clears the steady-hold output: read above)
        self.counters.updates += 1
        if (held is not None and status is self._status and self._prev_valid and type(x) is np.ndarray
                and type(u_prev) is np.ndarray and x.shape == (N_DESIGN_STATES,) and u_prev.shape == (N_ROTORS,)
                and x.dtype == np.float64 and u_prev.dtype == np.float64 and all_finite2(x, u_prev)):
            # Steady hover hold (the same phase, status and hold point as on the last step, the profile at
            # rest on its target): everything the full path below would do comes down to remembering the
            # measurement and the command, and its output equals the last one.
            self._last_good_u = u_prev.copy()
            self._x = x.copy()
            self._x_time = now_s
            self._holding_out = held
            return held
        c = self.config
        if not isinstance(status, FailureStatus):
            raise ValueError(f"status must be a FailureStatus, got {status!r}")
        if u_prev is not None:
            u_prev = np.asarray(u_prev, dtype=float)
            if u_prev.shape != (N_ROTORS,):
                raise ValueError(f"u_prev must have shape ({N_ROTORS},), got {u_prev.shape}")
        if self._prev_valid:
            if u_prev is not None and all_finite(u_prev):
                self._last_good_u = u_prev.copy()
            elif self._last_u is not None:
                self._last_good_u = self._last_u.copy()
        xv = self._check_x(x)
        valid = xv is not None
        if valid:
            self._accept_x(now_s, xv)
        else:
            self.counters.bad_measurements += 1
            self._valid_since = None
        self._prev_valid = valid
        if status is not self._status and status != self._status:
            # Report a new failed motor or a clear; small moves of the fraction (the detector's probe
            # pulses, estimate refinements) are the detector's to report, not a phase event.
            if status.failed and status.motor != self._status.motor:
                self._event(now_s, f"motor {status.motor} failure reported: {100 * status.power_fraction:.0f}% left",
                            Severity.WARNING)
                if self.phase is Phase.SPOOLUP:  # the spool-up check: never lift off on a failed motor
                    self._to_ground_idle(now_s, f"takeoff aborted: motor {status.motor} failed at spool-up "
                                                f"({100 * status.power_fraction:.0f}% left); disarm and fix it")
            elif not status.failed and self._status.failed:
                self._event(now_s, "motor failure cleared", Severity.WARNING)
            self._status = status

        # Timers and link supervision.
        if self.phase in (Phase.ARMED_IDLE, Phase.SPOOLUP) and self._stale(now_s):
            self._disarm(now_s, "state measurement lost on the ground: disarmed")
        elif self.phase in (Phase.TAKEOFF, Phase.HOVER_HOLD, Phase.LAND) and self._stale(now_s):
            self.counters.link_losses += 1
            self._enter(Phase.FAILSAFE, now_s, "failsafe: state measurement lost, holding the last command")
        elif self.phase is Phase.FAILSAFE and valid and now_s - self._valid_since >= c.link_recover_s:
            self._start_land(now_s, "failsafe: state measurement back, landing")
        if self.phase is Phase.ARMED_IDLE and self._disarm_at is not None and now_s >= self._disarm_at:
            self._disarm(now_s, "auto-disarmed")

        u: np.ndarray | None = None
        if self.phase is Phase.DISARMED:
            u = np.zeros(N_ROTORS)
        elif self.phase in (Phase.ARMED_IDLE, Phase.SPOOLUP):
            u = self._ground_step(now_s, dt, valid)
        elif self.phase is Phase.FAILSAFE or not valid:
            u = self._last_good_u.copy()  # no measurement: the controller cannot run
        else:
            self._air_step(now_s, dt, xv)
            if self.phase is Phase.ARMED_IDLE:  # touched down this step
                u = self._ground_step(now_s, 0.0, valid)
        self._last_u = None if u is None else u.copy()
        reset = self._reset_pending and u is None
        if reset:
            self._reset_pending = False
        flying = self._flying
        hold = None
        if u is None:
            lead = (self._vel + c.reference_tau_s * self._acc) / c.vz_gain_1_s if c.vz_gain_1_s > 0 else 0.0
            hold = HoldPoint(self._hold.east_m, self._hold.north_m, self._pos + lead, self._hold.yaw_rad)
        if self._events:
            events = tuple(self._events)
            self._events.clear()
        else:
            events = ()
        # CommanderOutput(...) without the frozen dataclass __init__ (one object.__setattr__ per field, about
        # 5 us a step): the same instance, its __dict__ set in one call (CommanderOutput has no __post_init__).
        out = _new_object(CommanderOutput)
        # The fast path above may return this output again while nothing changes: hover hold, a valid
        # measurement, no event, the controller not to be reset, the profile at rest on its target.
        if (self._phase is Phase.HOVER_HOLD and valid and not events and not reset and self._vel == 0.0
                and self._acc == 0.0 and self._target is not None and self._pos == self._target):
            self._holding_out = out
        _object_setattr(out, "__dict__", {
            "u": u, "hold": hold, "reset_controller": reset, "phase": self._phase,
            "flight_mode": self._flight_mode, "landed_state": self.landed_state(), "armed": self.armed,
            "system_status": self.system_status(), "failure": self._status,
            "profile_up_m": self._pos if flying else math.nan, "profile_vz_m_s": self._vel if flying else math.nan,
            "target_up_m": self._target if (flying and self._target is not None) else math.nan, "events": events})
        return out

    # ---- internals ------------------------------------------------------------------------------
    def _time(self, now_s: float) -> None:
        """Check that time is finite and does not go back (commands and updates share one clock). Every
        command passes here first, so this is also where a command ends the steady-hold fast path."""
        self._holding_out = None
        if type(now_s) is not float and (isinstance(now_s, bool) or not isinstance(now_s, numbers.Real)):
            raise ValueError(f"now_s must be a finite number of seconds, got {now_s!r}")
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be a finite number of seconds, got {now_s!r}")
        if self._now is not None and now_s < self._now:
            raise ValueError(f"time went backwards: {now_s} s after {self._now} s")
        self._now = float(now_s)

    def _step_dt(self, now_s: float) -> float:
        """Time since the previous update (not since a command), capped at max_dt_s."""
        self._time(now_s)
        dt = 0.0 if self._last_update is None else min(now_s - self._last_update, self.config.max_dt_s)
        self._last_update = float(now_s)
        return dt

    def _check_x(self, x: np.ndarray | None) -> np.ndarray | None:
        if x is None:
            return None
        xa = np.asarray(x, dtype=float)
        if xa.shape != (N_DESIGN_STATES,):
            raise ValueError(f"x must have shape ({N_DESIGN_STATES},), got {xa.shape}")
        return xa if all_finite(xa) else None

    def _accept_x(self, now_s: float, x: np.ndarray) -> None:
        self._x = x.copy()
        self._x_time = now_s
        if self._valid_since is None:
            self._valid_since = now_s

    def _stale(self, now_s: float) -> bool:
        return self._x is None or now_s - self._x_time > self.config.link_timeout_s

    def _refuse(self, reason: str) -> CommandResult:
        self.counters.refused_commands += 1
        return CommandResult(False, reason)

    def _arm_check(self, now_s: float) -> str:
        c = self.config
        if self._stale(now_s):
            return "no state measurement"
        x = self._x
        if self._status.failed:
            return f"motor {self._status.motor} failure reported"
        if float(np.linalg.norm(x[0:3])) > c.arm_max_speed_m_s:
            return "vehicle moving (in the air?)"
        if float(np.max(np.abs(x[3:6]))) > c.arm_max_rate_rad_s:
            return "vehicle rotating"
        if max(abs(float(x[6])), abs(float(x[7]))) > c.arm_max_tilt_rad:
            return "vehicle not level"
        return ""

    def _event(self, now_s: float, text: str, severity: Severity = Severity.INFO) -> None:
        self._events.append(FlightEvent(float(now_s), "commander", severity, text))

    @property
    def phase(self) -> Phase:
        return self._phase

    @phase.setter
    def phase(self, phase: Phase) -> None:
        # What the ground station sees follows from the phase: looked up once per change, not per step (an
        # enum's hash is a Python call).
        self._phase = phase
        self._flight_mode = phase.flight_mode
        self._landed_phase = _LANDED.get(phase)
        self._flying = phase in (Phase.TAKEOFF, Phase.HOVER_HOLD, Phase.LAND, Phase.FAILSAFE)

    def _enter(self, phase: Phase, now_s: float, event: str, severity: Severity = Severity.INFO) -> None:
        self.phase = phase
        self._phase_since = now_s
        self._land_since = None
        self._event(now_s, event, severity)

    def _disarm(self, now_s: float, event: str) -> None:
        self._enter(Phase.DISARMED, now_s, event)
        self._disarm_at = None
        self._pos, self._vel, self._acc, self._target = math.nan, 0.0, 0.0, None

    def _to_ground_idle(self, now_s: float, event: str) -> None:
        """ARMED_IDLE from wherever the rotors are: ramp down to idle, auto-disarm after LND_DISARM_S."""
        x = self._x
        if x is not None:
            self._n_ref = np.maximum(x[X_ROTOR], 0.0).copy()
        self._n_goal = self.config.idle_speed_fraction * self._n_h
        self._enter(Phase.ARMED_IDLE, now_s, event)
        d = self.config.land_disarm_s
        self._disarm_at = now_s + d if d > 0 else None
        self._pos, self._vel, self._acc, self._target = math.nan, 0.0, 0.0, None

    def _height(self, up_m: float) -> str:
        if self.home is None:
            return f"{up_m:.1f} m"
        return f"{up_m - self.home.up_m:.1f} m above home"

    def _capture_hold(self, x: np.ndarray) -> None:
        self._hold = HoldPoint(float(x[X_DX]), float(x[X_DY]), float(x[X_DZ]), float(x[X_YAW]))

    def _start_land(self, now_s: float, event: str) -> None:
        x = self._x
        if self.phase is Phase.FAILSAFE:
            # Restart from the measurement: the profile stood still while the state was missing.
            self._capture_hold(x)
            self._pos = float(x[X_DZ])
            self._vel = min(max(float(x[X_VZ]), -self.config.land_speed_m_s), self.config.takeoff_speed_m_s)
            self._acc = 0.0
            self._reset_pending = True
        else:
            self._hold = HoldPoint(float(x[X_DX]), float(x[X_DY]), self._hold.up_m, self._hold.yaw_rad)
        self._target = None
        self._enter(Phase.LAND, now_s, event)

    def _ground_step(self, now_s: float, dt: float, valid: bool) -> np.ndarray | None:
        """Rotor-speed loop of the ground phases; SPOOLUP hands over to the MPC (returns None) when
        every rotor is at the hand-over speed."""
        c = self.config
        step = c.spool_rate_rad_s2 * dt
        self._n_ref = np.clip(self._n_goal, self._n_ref - step, self._n_ref + step)
        n = self._x[X_ROTOR] if self._x is not None else self._n_ref
        if self.phase is Phase.SPOOLUP:
            at_speed = bool(np.all(n >= c.handover_speed_fraction * self._n_h))
            if valid and (at_speed or float(self._x[X_VZ]) > c.liftoff_speed_m_s):
                x = self._x
                self._capture_hold(x)
                self._pos, self._vel, self._acc = float(x[X_DZ]), 0.0, 0.0
                self._target = self._takeoff_target
                self._reset_pending = True
                why = "rotors at hover speed" if at_speed else "lifting off"
                self._enter(Phase.TAKEOFF, now_s, f"{why}: climbing")
                return None
            if now_s - self._phase_since > c.spoolup_timeout_s:
                self._to_ground_idle(now_s, "takeoff aborted: rotors did not reach hover speed")
        u = self._K * self._n_ref**2 + c.speed_loop_gain_1_s * (self._n_ref - n)
        return np.clip(u, 0.0, self._u_cap)

    def _air_step(self, now_s: float, dt: float, x: np.ndarray) -> None:
        """Advance the vertical profile; TAKEOFF -> HOVER_HOLD at the target; touchdown in LAND."""
        c = self.config
        v0 = self._vel
        self._pos, self._vel = profile_step(
            self._pos, self._vel, self._target, c.takeoff_speed_m_s, c.land_speed_m_s, c.vertical_accel_m_s2, dt
        )
        self._acc = (self._vel - v0) / dt if dt > 0 else 0.0
        if self.phase is Phase.TAKEOFF and self._pos == self._target and self._vel == 0.0:
            self._enter(Phase.HOVER_HOLD, now_s, f"takeoff complete: hover hold at {self._height(self._pos)}")
        elif self.phase is Phase.LAND:
            descending = self._vel <= -0.9 * c.land_speed_m_s
            slow = abs(float(x[X_VZ])) < c.land_detect_speed_m_s
            low = self.home is None or float(x[X_DZ]) - self.home.up_m < c.land_detect_height_m
            if descending and slow:
                if self._land_since is None:
                    self._land_since = now_s
                held_s = now_s - self._land_since
                thrust_share = float(np.sum(x[X_ROTOR] ** 2)) / (N_ROTORS * self._n_h**2)
                pushing = thrust_share < c.land_detect_thrust_fraction
                if (low and held_s >= c.land_detect_s) or (pushing and held_s >= c.land_detect_anywhere_s):
                    self.counters.touchdowns += 1
                    self._to_ground_idle(now_s, "touchdown: motors to idle")
            else:
                self._land_since = None
