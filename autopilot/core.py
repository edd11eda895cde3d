"""The flight-software core: one object, one step, for every entry point.

``FlightCore`` owns the failure-status source (the fault detector, or the scenario's known failure), the
input limits of eq. (13)-(14), the controller (any ``autopilot.control.Controller``) and the commander,
and takes one step::

    step(t_s, x, esc) -> StepOutput

Inputs (every 1 ms step):
    t_s   simulated time, s (k * STEP_S)
    x     (18,) the measured Table 3 state (rotor speeds x13..x18 as the ESCs report them), or None
    esc   this step's ESC report (``evtol.messages.EscTelemetry``: speeds now, power and flags over the
          step that just ended), or None when none arrived
    electrical  the ESCs' supply report when one came with this step (``EscElectricalReport``, 10 Hz),
          else None: the battery monitor (autopilot.battery) counts charge and energy from it
Outputs (``StepOutput``):
    u (6,) the six commands to send, rad/s^2: finite, >= 0, a controller's inside [0, u_max];
    the published ``FailureStatus`` and the detector's estimate; u_max (6,); the controller's
    ``ControlOutput`` (None while the commander flies a ground phase); the commander's output (phase,
    mode, armed, landed state, hold point); the battery as last estimated; the step's ``FlightEvent``s with
    their severity. At the critical battery level (BAT_CRIT_THR) with COM_LOW_BAT_ACT 2 or 3 the core tells
    the commander to land, as PX4's commander does.
State: the components' own, plus the command sent last (the detector's and the commander's u_prev).

The order within a step is fixed: detector (this report, the previous command) -> commander (phase,
hold point) -> limits (eq. 14 for the published status at the measured speeds) -> controller -> the
command, clipped. The autopilot process (``autopilot.app``), the in-process harness (``sitl.harness``),
the campaigns and the tests all call this; nothing else assembles a step. Commands (arm, takeoff,
land, mode) go to ``core.commander`` with ``core.t_s``; parameter changes reach the components through
``autopilot.tunables.bind`` (or by assigning ``core.controller`` / the components' ``config``).

Time is passed in; nothing here reads a clock or draws a random number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numba import njit, types

from autopilot.battery import UNKNOWN, BatteryConfig, BatteryLevel, BatteryMonitor, BatteryStatus
from autopilot.commander import Commander, CommanderConfig, CommanderOutput, Phase
from autopilot.control import Controller, ControlOutput, HoldPoint
from autopilot.scheduler import InputLimits
from evtol.airframe import Airframe
from evtol.frames import X_DZ, X_ROTOR
from evtol.messages import HEALTHY, N_ROTORS, EscElectricalReport, EscTelemetry, FailureStatus, FlightEvent, Severity


@runtime_checkable
class StatusSource(Protocol):
    """Where the published ``FailureStatus`` comes from: the fault detector (``autopilot.detector``), or the
    scenario's known failure (the paper's assumption, ``sitl.harness.KnownFailure``).

    ``update`` is called once per step, first, with the simulated time, the command sent on the previous
    step (6,) and this step's ESC report (None when none arrived). ``last_events`` are the events of the
    last update (objects with ``t_s``, ``severity`` and ``text``); ``estimate`` is what to report to the
    ground; ``reset`` forgets everything (a new simulation).
    """

    last_events: tuple

    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry: EscTelemetry | None) -> FailureStatus: ...

    def reset(self) -> None: ...

    @property
    def estimate(self) -> FailureStatus: ...


@dataclass(frozen=True)
class StepOutput:
    """One step of the flight software (see the module docstring). Arrays have shape (6,) unless said.

    ``x`` (18,) and ``esc`` are the step's inputs, kept so that a view of the vehicle (the ground-station
    endpoint) renders from the step alone.
    """

    t_s: float
    u: np.ndarray
    status: FailureStatus
    estimate: FailureStatus
    u_max: np.ndarray | None
    control: ControlOutput | None
    commander: CommanderOutput
    events: tuple[FlightEvent, ...]
    x: np.ndarray | None
    esc: EscTelemetry | None
    battery: BatteryStatus = UNKNOWN


@dataclass
class CoreCounters:
    """What the core has done: steps, steps the controller flew, its fallbacks and failed solves, commands
    that had to be clipped or replaced (non-finite, negative, above the limit), resets."""

    steps: int = 0
    controller_steps: int = 0
    solves: int = 0
    qp_failures: int = 0
    fallback_steps: int = 0
    commands_clipped: int = 0
    resets: int = 0
    air_starts: int = 0
    battery_landings: int = 0


_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)


@njit(types.int64(_ANY_F64_VECTOR, _ANY_F64_VECTOR, types.float64[::1]), cache=True)
def clip_commands(u: np.ndarray, hi: np.ndarray, out: np.ndarray) -> int:
    """out = u clipped to [0, hi] with NaN, inf and negatives (and -0.0) sent as 0; returns how many entries
    changed. (The numpy reference: ``np.where((u > 0) & np.isfinite(u), np.minimum(u, hi), 0.0)``.)"""
    changed = 0
    for i in range(u.shape[0]):
        v = u[i]
        if 0.0 < v < math.inf:
            if v > hi[i]:
                out[i] = hi[i]
                changed += 1
            else:
                out[i] = v
        else:
            out[i] = 0.0
            if v != 0.0:
                changed += 1
    return changed


_new_object = object.__new__
_object_setattr = object.__setattr__


def _step_output(**fields) -> StepOutput:
    """StepOutput(...) without the frozen dataclass __init__ (one object.__setattr__ per field)."""
    out = _new_object(StepOutput)
    _object_setattr(out, "__dict__", fields)
    return out


class FlightCore:
    """The flight software's one step (module docstring).

    ``airframe`` is the autopilot's own copy; ``controller`` any ``Controller``; ``status_source`` the fault
    detector or a known-failure source; ``commander_config`` the flight phases' tunables (a new simulation
    gets a fresh commander with the current config); ``command_max_rad_s2`` the largest command the link
    can carry (the motor bus's range; inf in process).
    """

    def __init__(self, airframe: Airframe, controller: Controller, status_source: StatusSource,
                 commander_config: CommanderConfig | None = None, *, command_max_rad_s2: float = math.inf,
                 battery_config: BatteryConfig | None = None) -> None:
        if not isinstance(controller, Controller):
            raise TypeError(f"controller must implement autopilot.control.Controller, got {type(controller).__name__}")
        if not isinstance(status_source, StatusSource):
            raise TypeError(f"status_source must implement autopilot.core.StatusSource, got "
                            f"{type(status_source).__name__}")
        if not (command_max_rad_s2 > 0):
            raise ValueError(f"command_max_rad_s2 must be > 0, got {command_max_rad_s2!r}")
        self.airframe = airframe
        self.controller = controller
        self.status_source = status_source
        self.limits = InputLimits(airframe)
        #: The battery monitor (autopilot.battery), fed by the electrical reports.
        self.battery = BatteryMonitor(airframe, battery_config)
        self.counters = CoreCounters()
        self._commander_config = commander_config or CommanderConfig()
        self._command_max = np.full(N_ROTORS, float(command_max_rad_s2))
        self._wire_limited = math.isfinite(command_max_rad_s2)
        self._hover_speed = airframe.hover_speed_rad_s
        #: The home to keep if the first state is an air start (an autopilot restarted in flight: the shell
        #: restores the home it recorded, ``autopilot.persist``); None: an air start has no home.
        self.resume_home: HoldPoint | None = None
        self._start()

    def _start(self) -> None:
        self.commander = Commander(self.airframe, self._commander_config)
        self._u_prev = np.full(N_ROTORS, self.airframe.hover_input_rad_s2)
        self._first = True
        self.t_s = 0.0
        self.last: StepOutput | None = None

    @property
    def fresh(self) -> bool:
        """True until the first step of this simulation (the air-start decision is still to come)."""
        return self._first

    # ---- configuration ------------------------------------------------------------------------------
    @property
    def commander_config(self) -> CommanderConfig:
        return self._commander_config

    @commander_config.setter
    def commander_config(self, config: CommanderConfig) -> None:
        """New flight-phase tunables, in effect from the next step (and for the commander of a new simulation)."""
        if not isinstance(config, CommanderConfig):
            raise TypeError(f"commander_config must be a CommanderConfig, got {type(config).__name__}")
        self._commander_config = config
        self.commander.config = config

    def reset(self) -> None:
        """A new simulation (the plant's clock went back): fresh commander, controller and detector state."""
        self.counters.resets += 1
        self.controller.reset()
        self.status_source.reset()
        self.battery.reset()
        self._start()

    def link_lost(self, reason: str) -> tuple[FlightEvent, ...]:
        """The shell lost the plant link: the commander acts on it at once (FAILSAFE in flight, a disarm on
        the ground, ``Commander.link_lost``) and ``last`` shows it to the ground station. Returns the
        events (for STATUSTEXT). Time does not advance (no step)."""
        co = self.commander.link_lost(self.t_s, reason)
        if self.last is not None:
            fields = dict(vars(self.last))
            fields.update(commander=co, events=co.events)
            self.last = _step_output(**fields)
        return co.events

    # ---- the step -----------------------------------------------------------------------------------
    def step(self, t_s: float, x: np.ndarray | None, esc: EscTelemetry | None,
             electrical: EscElectricalReport | None = None) -> StepOutput:
        """One step: (time, measured state, ESC report[, supply report]) -> StepOutput (module docstring)."""
        counters = self.counters
        counters.steps += 1
        self.t_s = t_s
        source = self.status_source
        status = source.update(t_s, self._u_prev, esc)
        detected = source.last_events
        events = [FlightEvent(ev.t_s, "detector", ev.severity, ev.text) for ev in detected] if detected else None
        cmd = self.commander
        if self._first:
            self._first = False
            home, self.resume_home = self.resume_home, None  # one air start only: a new simulation has none
            if x is not None and not cmd.armed and float(np.mean(x[X_ROTOR])) > 0.7 * self._hover_speed:
                # The first state looks like steady flight (the paper's air start): armed, hover hold there.
                if cmd.start_in_air(t_s, x, None if home is None else home.up_m).accepted:
                    counters.air_starts += 1
                    if home is not None:
                        cmd.home = home
                        events = [*(events or ()), FlightEvent(
                            t_s, "core", Severity.WARNING,
                            f"restarted in flight: home kept from the last record, "
                            f"{float(x[X_DZ]) - home.up_m:.2f} m above it")]
        if electrical is not None:
            bat = self.battery
            before = bat.status.level
            bs = bat.update(t_s, electrical)
            if bat.last_events:
                events = [*(events or ()), *bat.last_events]
            if (bs.level is BatteryLevel.CRITICAL and before is not BatteryLevel.CRITICAL and bat.config.lands
                    and cmd.phase in (Phase.TAKEOFF, Phase.HOVER_HOLD)):
                if cmd.land(t_s).accepted:
                    counters.battery_landings += 1
        was_armed = cmd.armed
        co = cmd.update(t_s, x, status, self._u_prev)
        if co.events:
            events = [*(events or ()), *co.events]
        if was_armed and not cmd.armed:
            clear = getattr(source, "clear_on_disarm", None)  # the fault detector (not a known scenario status)
            cleared = clear() if clear is not None else ()
            if cleared:
                motors = ", ".join(str(m) for m in cleared)
                events = [*(events or ()), FlightEvent(
                    t_s, "core", Severity.INFO,
                    f"disarmed: motor {motors} failure cleared; re-checked when the rotors spool up")]
        u_out = np.empty(N_ROTORS)
        if co.u is not None:
            ctrl = None
            u_max = None
            clipped = clip_commands(co.u, self._command_max, u_out)
        else:
            ctl = self.controller
            if co.reset_controller:
                ctl.reset()
            ctl.set_hold(co.hold)
            u_max = self.limits.u_max(status, x)
            ctrl = ctl.update(t_s, x, status, u_max)
            counters.controller_steps += 1
            if ctrl.solved:
                counters.solves += 1
            if ctrl.solve_failed:
                counters.qp_failures += 1
            if ctrl.fallback:
                counters.fallback_steps += 1
            hi = np.minimum(u_max, self._command_max) if self._wire_limited else u_max
            clipped = clip_commands(np.asarray(ctrl.u, dtype=float), hi, u_out)
        if clipped:
            counters.commands_clipped += 1
        self._u_prev = u_out
        out = _step_output(t_s=t_s, u=u_out, status=status, estimate=source.estimate, u_max=u_max, control=ctrl,
                           commander=co, events=tuple(events) if events else (), x=x, esc=esc,
                           battery=self.battery.status)
        self.last = out
        return out


class KnownStatus:
    """A ``StatusSource`` that publishes a given status and has no events: tests and tools that set the
    failure status directly (``status`` may be reassigned between steps)."""

    def __init__(self, status: FailureStatus = HEALTHY) -> None:
        self.status = status
        self.last_events: tuple = ()

    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry: EscTelemetry | None) -> FailureStatus:
        return self.status

    def reset(self) -> None:
        pass

    @property
    def estimate(self) -> FailureStatus:
        return self.status


def _warm_up() -> None:
    """The compiled helper once at import, so that no step pays for loading it."""
    clip_commands(np.zeros(N_ROTORS), np.ones(N_ROTORS), np.empty(N_ROTORS))


_warm_up()
