"""The flight core (autopilot.core.FlightCore): one step for every entry point, commands that are always safe
to send, typed events with their severity, the air start, a new simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.commander import Phase
from autopilot.control import ControlOutput, HoldPoint
from autopilot.core import FlightCore, KnownStatus, StepOutput, clip_commands
from autopilot.detector import FaultDetector
from evtol.dynamics import hover_state
from evtol.frames import plant_to_design
from evtol.messages import HEALTHY, EscTelemetry, FailureStatus, FlightEvent, Severity
from evtol.wire.motor_bus import EscCommand, MotorBusCodec
from sitl.plant_core import NonlinearPlant, PlantConfig


class FixedController:
    """A controller that returns whatever it is told to (to test what the core does with it)."""

    def __init__(self, u):
        self.u = np.asarray(u, dtype=float)
        self.calls: list = []
        self.holds: list = []
        self.resets = 0

    def update(self, t_s, x, status, u_max):
        self.calls.append((t_s, status, np.array(u_max)))
        return ControlOutput(u=self.u.copy())

    def reset(self):
        self.resets += 1

    def set_hold(self, hold):
        self.holds.append(hold)


def _hover_x(af) -> np.ndarray:
    return plant_to_design(hover_state(af, 20.0))


def _report(af, k: int = 0) -> EscTelemetry:
    n = np.full(6, af.hover_speed_rad_s)
    return EscTelemetry(k, n, np.full(6, af.hover_power_W), np.zeros(6, dtype=int))


def test_commands_are_finite_non_negative_inside_u_max_and_the_wire_range_whatever_the_controller_returns(airframe):
    wire_max = MotorBusCodec().signal_range(EscCommand, "u_rad_s2")[1]
    ctl = FixedController([math.nan, math.inf, -math.inf, -3.0, 87.5, 1e9])
    core = FlightCore(airframe, ctl, KnownStatus(), command_max_rad_s2=wire_max)
    out = core.step(0.0, _hover_x(airframe), _report(airframe))
    assert out.control is not None  # air start: the controller flies
    u_max = out.u_max
    assert np.array_equal(out.u, [0.0, 0.0, 0.0, 0.0, min(87.5, u_max[4]), min(wire_max, u_max[5])])
    assert core.counters.commands_clipped == 1 and np.all(np.isfinite(out.u))
    # What was sent is what the detector and the commander are told was sent on the next step.
    assert np.array_equal(core._u_prev, out.u)


def test_clip_commands_matches_its_numpy_reference_on_random_and_odd_values():
    rng = np.random.default_rng(1)
    for _ in range(200):
        u = rng.normal(50.0, 80.0, 6)
        u[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e12])
        hi = rng.uniform(0.0, 200.0, 6)
        out = np.empty(6)
        changed = clip_commands(u, hi, out)
        ref = np.where((u > 0) & np.isfinite(u), np.minimum(u, hi), 0.0)
        assert np.array_equal(out, ref) and not np.any(np.signbit(out))
        assert changed == int(np.sum(out != u) - np.sum((u == 0) & (out == 0) & (out != u)))


def test_one_step_runs_detector_commander_limits_and_controller_in_that_order(airframe):
    """The first state is steady hover: an air start (HOVER_HOLD at the measured point); the controller gets
    the published status and eq. (14)'s limits for it, after the commander set its hold point."""
    ctl = FixedController(np.full(6, airframe.hover_input_rad_s2))
    source = KnownStatus(FailureStatus(2, 0.33))
    core = FlightCore(airframe, ctl, source)
    x = _hover_x(airframe)
    out = core.step(0.0, x, _report(airframe))
    assert isinstance(out, StepOutput) and out.commander.phase is Phase.HOVER_HOLD and core.counters.air_starts == 1
    assert out.status == FailureStatus(2, 0.33) and ctl.calls[0][1] == FailureStatus(2, 0.33)
    assert np.array_equal(ctl.calls[0][2], core.limits.u_max(FailureStatus(2, 0.33), x))
    assert ctl.holds == [HoldPoint(float(x[9]), float(x[10]), float(x[11]), float(x[8]))] and ctl.resets == 1
    assert out.u_max[1] < out.u_max[0]  # motor 2's limit is its remaining power's
    texts = [(e.source, e.severity, e.text) for e in out.events]
    assert ("commander", Severity.WARNING, "motor 2 failure reported: 33% left") in texts
    assert all(isinstance(e, FlightEvent) for e in out.events)


def test_detector_events_come_out_of_the_step_with_their_severity(airframe):
    """A motor that lost power, found from ESC telemetry alone: the step that latches it returns a CRITICAL
    event from the detector, and from then on the published status is the detector's."""
    pl = NonlinearPlant(PlantConfig(airframe=airframe, altitude_m=20.0, ground=True))
    core = FlightCore(airframe, FixedController(np.full(6, airframe.hover_input_rad_s2)), FaultDetector(airframe))
    events = []
    for k in range(100):
        if k == 20:
            from sitl.esc import MotorFailure

            pl.inject(MotorFailure(3, 0.33, at_s=pl.t_s))
        out = core.step(k * 1e-3, pl.design_state(), pl.telemetry())
        events += out.events
        pl.step(out.u)
    lost = [e for e in events if e.source == "detector"]
    assert lost and lost[0].severity is Severity.CRITICAL and lost[0].text.startswith("motor 3 lost power")
    assert out.status.motor == 3 and out.estimate.motor == 3


def test_a_ground_start_flies_no_controller_until_the_commander_hands_over(airframe):
    from evtol.dynamics import ground_state

    ctl = FixedController(np.full(6, 50.0))
    core = FlightCore(airframe, ctl, KnownStatus())
    out = core.step(0.0, plant_to_design(ground_state(airframe)), None)
    assert out.commander.phase is Phase.DISARMED and out.control is None and out.u_max is None
    assert np.array_equal(out.u, np.zeros(6)) and ctl.calls == []


def test_reset_starts_a_new_simulation_with_a_fresh_commander(airframe):
    ctl = FixedController(np.full(6, airframe.hover_input_rad_s2))
    core = FlightCore(airframe, ctl, KnownStatus())
    core.step(0.0, _hover_x(airframe), None)
    first = core.commander
    assert first.armed
    core.reset()
    assert core.commander is not first and not core.commander.armed and core.last is None
    out = core.step(0.0, _hover_x(airframe), None)
    assert out.commander.phase is Phase.HOVER_HOLD and core.counters.resets == 1 and core.counters.air_starts == 2


def test_the_core_refuses_objects_that_are_not_controllers_or_status_sources(airframe):
    with pytest.raises(TypeError, match="Controller"):
        FlightCore(airframe, object(), KnownStatus())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="StatusSource"):
        FlightCore(airframe, FixedController(np.zeros(6)), object())  # type: ignore[arg-type]
    assert KnownStatus().update(0.0, np.zeros(6), None) == HEALTHY


def test_a_motor_failure_is_cleared_on_disarm_and_rechecked_at_spool_up(airframe):
    """Issue 13, item 7 (as PX4: the failure detector's motor flags clear on disarm). Motor 1 fails in a hover
    and the vehicle lands and disarms: the failure is cleared, so arming is allowed; with the motor still at
    33% the spool-up finds it again and the takeoff is aborted on the ground; restored, the next takeoff climbs."""
    from sitl.esc import MotorFailure
    from sitl.plant_core import NonlinearPlant, PlantConfig
    from sitl.run import build_controller

    pl = NonlinearPlant(PlantConfig(airframe=airframe, altitude_m=airframe.gear_height_m + 3.0, ground=True))
    core = FlightCore(airframe, build_controller(airframe, "ampc", "paper"), FaultDetector(airframe))
    cmd, texts, k = core.commander, [], 0

    def run_until(pred, max_s: float) -> None:
        nonlocal k
        for _ in range(int(max_s / 1e-3)):
            out = core.step(k * 1e-3, pl.design_state(), pl.telemetry())
            texts.extend(e.text for e in out.events)
            pl.step(out.u)
            k += 1
            if pred():
                return
        raise AssertionError(f"not within {max_s} s: phase {cmd.phase}, texts {texts[-6:]}")

    run_until(lambda: k > 1000, 2.0)  # air start, hover hold
    pl.inject(MotorFailure(1, 0.33, at_s=pl.t_s))
    run_until(lambda: core.status_source.status.motor == 1, 2.0)
    assert cmd.land(k * 1e-3).accepted
    run_until(lambda: not cmd.armed, 30.0)  # touchdown, auto-disarm
    assert any(t == "disarmed: motor 1 failure cleared; re-checked when the rotors spool up" for t in texts)
    assert core.status_source.estimates == {}
    run_until(lambda: not cmd.status.failed, 0.1)
    assert cmd.arm(k * 1e-3).accepted, "arming after the clear"
    assert cmd.takeoff(3.0, k * 1e-3).accepted
    run_until(lambda: cmd.phase is Phase.ARMED_IDLE, 10.0)  # still at 33%: found at spool-up
    assert any(t.startswith("takeoff aborted: motor 1 failed at spool-up") for t in texts), texts[-5:]
    assert pl.gear_loads().weight_on_wheels
    pl.restore(1)
    run_until(lambda: not cmd.armed, 10.0)  # auto-disarm clears it again
    run_until(lambda: not cmd.status.failed, 0.1)
    assert cmd.arm(k * 1e-3).accepted and cmd.takeoff(3.0, k * 1e-3).accepted
    n_aborts = sum(t.startswith("takeoff aborted") for t in texts)
    run_until(lambda: cmd.phase is Phase.TAKEOFF, 15.0)  # restored: the spool-up passes, the climb starts
    up0 = float(pl.design_state()[11])
    run_until(lambda: float(pl.design_state()[11]) > up0 + 0.5, 5.0)  # climbing
    assert sum(t.startswith("takeoff aborted") for t in texts) == n_aborts and not cmd.status.failed
