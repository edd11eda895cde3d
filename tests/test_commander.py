"""Flight phases (autopilot.commander): refusals, failsafes, the vertical profile, and whole flights
in the in-process closed loop (nonlinear plant with ground contact + commander + adaptive MPC).

The mission test flies: ground start, disarmed -> arm (idle) -> takeoff to 10 m above home ->
hover hold -> motor 1 failure to 33% (the status set known, as the paper does) -> land -> disarm.
``python tests/test_commander.py`` prints its measured numbers (docs/flight_phases.md quotes them).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.commander import (
    Commander,
    CommanderConfig,
    LandedState,
    Phase,
    profile_step,
)
from autopilot.controller import HoverController
from autopilot.core import FlightCore, KnownStatus
from autopilot.vehicle_api import FlightMode
from evtol.airframe import load_airframe
from evtol.dynamics import ground_state, hover_state, static_gear_deflection_m
from evtol.frames import plant_to_design
from evtol.lpv import build_family
from evtol.messages import HEALTHY, FailureStatus, Severity
from sitl.esc import MotorFailure
from sitl.plant_core import NonlinearPlant, PlantConfig

DT_S = 1e-3
TAKEOFF_ALT_M = 10.0
FAILURE = FailureStatus(1, 0.33)


# ---- helpers -------------------------------------------------------------------------------------


def _x_ground(af) -> np.ndarray:
    return plant_to_design(ground_state(af))


def _x_hover(af, altitude_m: float = 20.0) -> np.ndarray:
    return plant_to_design(hover_state(af, altitude_m))


def _armed(af, config: CommanderConfig | None = None) -> Commander:
    c = Commander(af, config)
    c.update(0.0, _x_ground(af))
    assert c.arm(0.0).accepted
    return c


@dataclass
class Record:
    """A closed-loop run, one row per 1 ms step. x (K, 18), u (K, 6), normal_N (K,) total gear load."""

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    normal_N: np.ndarray
    phase: list[Phase]
    landed: list[LandedState]
    events: list[tuple[float, str]]
    results: dict[str, tuple[bool, str]]
    home_up_m: float


def _fly(af, plant: NonlinearPlant, commander: Commander, controller: HoverController, script, max_s: float,
         *, stop_after_disarm_s: float | None = None, status_at=None, measure=None) -> Record:
    """Run plant + commander + controller through the flight core (autopilot.core.FlightCore, a known
    failure status). ``script(t, phase, commander) -> name or None`` issues
    commands; ``status_at(t)`` gives the FailureStatus; ``measure(t, x) -> x or None`` can drop
    measurements. Stops at max_s, or stop_after_disarm_s after an auto-disarm."""
    n = int(round(max_s / DT_S))
    T, X, U, N, P, L, E, R = [], [], [], [], [], [], [], {}
    source = KnownStatus()
    core = FlightCore(af, controller, source, commander.config)
    core.commander = commander  # the test's own commander (some are started in the air before the run)
    stop_k = None
    phase = commander.phase
    for k in range(n):
        t = k * DT_S
        x = plant.design_state()
        name = script(t, phase, commander)
        if name is not None:
            R[name] = _COMMANDS[name](commander, t)
        status = status_at(t) if status_at else HEALTHY
        xm = measure(t, x) if measure else x
        source.status = status
        st = core.step(t, xm, plant.telemetry())
        out = st.commander
        phase = out.phase
        E += [(t, e.text) for e in out.events]
        T.append(t)
        X.append(x)
        U.append(st.u)
        N.append(plant.gear_loads().normal_force_N.sum())
        P.append(out.phase)
        L.append(out.landed_state)
        plant.step(st.u)
        if stop_after_disarm_s is not None and stop_k is None and k > 0 and out.phase is Phase.DISARMED \
                and P[-2] is not Phase.DISARMED:
            stop_k = k + int(round(stop_after_disarm_s / DT_S))
        if stop_k is not None and k >= stop_k:
            break
    home = commander.home.up_m if commander.home is not None else math.nan
    return Record(np.array(T), np.array(X), np.array(U), np.array(N), P, L, E, R, home)


_COMMANDS = {
    "arm": lambda c, t: c.arm(t),
    "takeoff": lambda c, t: c.takeoff(TAKEOFF_ALT_M, t),
    "land": lambda c, t: c.land(t),
    "disarm": lambda c, t: c.disarm(t),
}


class _MissionScript:
    """arm at 0.5 s, takeoff at 2.5 s, failure 2 s into hover hold, land 6 s after the failure."""

    def __init__(self) -> None:
        self.hover_t: float | None = None
        self.failure_t: float | None = None
        self.land_t: float | None = None
        self.done: set[str] = set()

    def __call__(self, t: float, phase: Phase, commander: Commander) -> str | None:
        if phase is Phase.HOVER_HOLD and self.hover_t is None:
            self.hover_t = t
            self.failure_t = t + 2.0
            self.land_t = self.failure_t + 6.0
        for name, at in (("arm", 0.5), ("takeoff", 2.5), ("land", self.land_t)):
            if name not in self.done and at is not None and t >= at:
                self.done.add(name)
                return name
        return None

    def status(self, t: float) -> FailureStatus:
        return FAILURE if self.failure_t is not None and t >= self.failure_t else HEALTHY


@functools.cache
def _airframe():
    return load_airframe()


@functools.cache
def _family():
    return build_family(_airframe(), 1)


def _controller():
    return HoverController(_airframe(), families={1: _family()})


@functools.cache
def mission() -> tuple[Record, _MissionScript]:
    af = _airframe()
    plant = NonlinearPlant(PlantConfig(airframe=af, on_ground=True))
    script = _MissionScript()

    injected: list[float] = []

    def status_at(t: float) -> FailureStatus:
        st = script.status(t)
        if st.failed and not injected:
            plant.inject(MotorFailure(1, 0.33, at_s=t))  # physical failure in the plant, status known
            injected.append(t)
        return st

    rec = _fly(af, plant, Commander(af), _controller(), script, 80.0, stop_after_disarm_s=1.0, status_at=status_at)
    return rec, script


def mission_numbers() -> dict:
    rec, script = mission()
    h = rec.x[:, 11] - rec.home_up_m
    ph = rec.phase
    i_takeoff = int(round(2.5 / DT_S))
    i_handover = ph.index(Phase.TAKEOFF)
    i_liftoff = i_takeoff + int(np.argmax(rec.normal_N[i_takeoff:] == 0.0))
    i_land = ph.index(Phase.LAND)
    in_band = np.abs(h[:i_land] - TAKEOFF_ALT_M) <= 0.3
    i_band = int(np.flatnonzero(~in_band)[-1]) + 1
    i_hover = ph.index(Phase.HOVER_HOLD)
    i_fail = int(round(script.failure_t / DT_S))
    i_td = i_land + int(np.argmax(rec.normal_N[i_land:] > 0.0))
    i_detect = i_land + ph[i_land:].index(Phase.ARMED_IDLE)
    i_disarm = i_land + ph[i_land:].index(Phase.DISARMED)
    return {
        "home_cg_altitude_m": rec.home_up_m,
        "handover_s_after_takeoff": rec.t[i_handover] - 2.5,
        "liftoff_s_after_takeoff": rec.t[i_liftoff] - 2.5,
        "within_0p3m_of_10m_s_after_takeoff": rec.t[i_band] - 2.5,
        "takeoff_complete_s_after_takeoff": rec.t[i_hover] - 2.5,
        "max_height_before_land_m": float(h[:i_land].max()),
        "max_climb_speed_m_s": float(rec.x[:i_land, 2].max()),
        "height_range_after_failure_m": [float(h[i_fail:i_land].min()), float(h[i_fail:i_land].max())],
        "max_abs_yaw_after_failure_deg": float(np.degrees(np.abs(rec.x[i_fail:i_land, 8]).max())),
        "touchdown_vertical_speed_m_s": float(rec.x[i_td, 2]),
        "max_descent_speed_m_s": float(-rec.x[i_land:i_td, 2].min()),
        "descent_s_land_to_touchdown": rec.t[i_td] - rec.t[i_land],
        "touchdown_detected_s_after_contact": rec.t[i_detect] - rec.t[i_td],
        "disarmed_s_after_detection": rec.t[i_disarm] - rec.t[i_detect],
        "peak_gear_load_g": float(rec.normal_N[i_land:].max() / (_airframe().total_mass_kg * 9.80665)),
        "rotor_speeds_1s_after_disarm_rad_s": rec.x[-1, 12:18].round(2).tolist(),
        "max_input_rad_s2": float(rec.u.max()),
        "sim_s": float(rec.t[-1]),
        "events": [f"{t:.3f} {e}" for t, e in rec.events],
    }


# ---- the profile ---------------------------------------------------------------------------------


def test_profile_climbs_at_the_speed_limit_with_limited_acceleration_and_stops_on_the_target():
    pos, vel, path = 0.0, 0.0, []
    for _ in range(20_000):
        pos, vel = profile_step(pos, vel, 10.0, 1.0, 0.5, 0.5, DT_S)
        path.append((pos, vel))
    p = np.array(path)
    assert p[-1, 0] == 10.0 and p[-1, 1] == 0.0
    assert p[:, 1].max() == pytest.approx(1.0, abs=1e-12) and p[:, 1].min() >= 0.0
    acc = np.diff(p[:, 1]) / DT_S
    assert np.max(np.abs(acc)) <= 0.5 + 1e-9
    assert np.max(p[:, 0]) <= 10.0 + 1e-9  # never overshoots
    t_arrive = DT_S * (1 + int(np.argmax(p[:, 0] == 10.0)))
    assert t_arrive == pytest.approx(10.0 / 1.0 + 1.0 / 0.5, abs=0.1)  # cruise + one accel/decel time


def test_profile_without_target_descends_at_the_landing_speed():
    pos, vel = 5.0, 0.0
    for _ in range(3_000):
        pos, vel = profile_step(pos, vel, None, 1.0, 0.5, 0.5, DT_S)
    assert vel == pytest.approx(-0.5)


# ---- refusals and phase logic (no plant) -------------------------------------------------------------


def test_disarmed_on_the_ground_sends_zero_and_reports_standby_idle_on_ground(airframe):
    c = Commander(airframe)
    out = c.update(0.0, _x_ground(airframe))
    np.testing.assert_array_equal(out.u, np.zeros(6))
    assert out.phase is Phase.DISARMED and not out.armed
    assert out.flight_mode is FlightMode.IDLE and out.landed_state is LandedState.ON_GROUND
    assert out.system_status == mavlink.MAV_STATE_STANDBY
    assert int(LandedState.ON_GROUND) == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_takeoff_is_refused_while_disarmed(airframe):
    c = Commander(airframe)
    c.update(0.0, _x_ground(airframe))
    ok, why = c.takeoff(10.0, 0.0)
    assert not ok and "arm first" in why
    assert c.phase is Phase.DISARMED and c.counters.refused_commands == 1


def test_arming_is_refused_without_a_state_measurement(airframe):
    c = Commander(airframe)
    ok, why = c.arm(0.0)
    assert not ok and "no state" in why
    c.update(0.0, _x_ground(airframe))
    c.update(0.5, None)  # measurement gone for 0.5 s > link timeout
    ok, why = c.arm(0.5)
    assert not ok and "no state" in why


def test_arming_is_refused_in_the_air_and_when_not_level(airframe):
    c = Commander(airframe)
    falling = _x_hover(airframe)
    falling[2] = -3.0  # sinking at 3 m/s: a disarmed vehicle in the air
    c.update(0.0, falling)
    ok, why = c.arm(0.0)
    assert not ok and "moving" in why
    assert c.landed_state() is LandedState.IN_AIR
    tilted = _x_ground(airframe)
    tilted[7] = 0.5
    c.update(0.1, tilted)
    ok, why = c.arm(0.1)
    assert not ok and "level" in why


def test_arming_is_refused_with_a_reported_motor_failure_unless_forced(airframe):
    c = Commander(airframe)
    c.update(0.0, _x_ground(airframe), FAILURE)
    ok, why = c.arm(0.0)
    assert not ok and "motor 1" in why
    ok, why = c.arm(0.0, force=True)
    assert ok and c.phase is Phase.ARMED_IDLE
    assert c.system_status() == mavlink.MAV_STATE_CRITICAL


def test_arm_is_idempotent_and_records_home(airframe):
    c = _armed(airframe)
    assert c.home.up_m == pytest.approx(_x_ground(airframe)[11])
    assert c.arm(0.1) == (True, "already armed")
    assert c.disarm(0.2).accepted and c.disarm(0.3) == (True, "already disarmed")


def test_land_and_hold_are_refused_on_the_ground(airframe):
    c = _armed(airframe)
    assert not c.land(0.1).accepted
    assert not c.hold(0.1).accepted
    assert c.phase is Phase.ARMED_IDLE


@pytest.mark.parametrize("alt", [math.nan, math.inf, 0.0, -5.0, 301.0, True, "10"])
def test_takeoff_altitude_out_of_range_is_refused(airframe, alt):
    c = _armed(airframe)
    ok, why = c.takeoff(alt, 0.1)
    assert not ok and "altitude" in why
    assert c.phase is Phase.ARMED_IDLE


def test_takeoff_is_refused_with_a_reported_motor_failure(airframe):
    c = _armed(airframe)
    c.update(0.01, _x_ground(airframe), FAILURE)
    ok, why = c.takeoff(10.0, 0.01)
    assert not ok and "motor 1" in why


def test_disarm_in_flight_is_refused_unless_forced_and_forced_cuts_the_motors(airframe):
    c = Commander(airframe)
    assert c.start_in_air(0.0, _x_hover(airframe)).accepted
    out = c.update(0.001, _x_hover(airframe))
    assert out.u is None and out.phase is Phase.HOVER_HOLD and out.reset_controller
    assert out.landed_state is LandedState.IN_AIR and out.system_status == mavlink.MAV_STATE_ACTIVE
    ok, why = c.disarm(0.002)
    assert not ok and "in flight" in why
    assert not c.arm(0.002, force=False).reason.startswith("arming refused")  # already armed
    assert not c.takeoff(10.0, 0.002).accepted  # already in the air
    ok, _ = c.disarm(0.003, force=True)
    assert ok
    out = c.update(0.004, _x_hover(airframe))
    np.testing.assert_array_equal(out.u, np.zeros(6))
    assert out.phase is Phase.DISARMED


def test_motor_failure_is_reported_and_does_not_change_the_phase(airframe):
    c = Commander(airframe)
    c.start_in_air(0.0, _x_hover(airframe))
    c.update(0.001, _x_hover(airframe))
    out = c.update(0.002, _x_hover(airframe), FAILURE)
    assert out.phase is Phase.HOVER_HOLD and out.u is None
    assert [e.text for e in out.events] == ["motor 1 failure reported: 33% left"]
    assert out.events[0].severity is Severity.WARNING and out.events[0].source == "commander"
    assert out.failure == FAILURE and out.system_status == mavlink.MAV_STATE_CRITICAL
    out = c.update(0.003, _x_hover(airframe), FailureStatus(1, 0.0))
    assert out.system_status == mavlink.MAV_STATE_EMERGENCY and out.phase is Phase.HOVER_HOLD
    assert [e.text for e in c.update(0.004, _x_hover(airframe)).events] == ["motor failure cleared"]


def test_preflight_auto_disarm_after_10s_armed_without_takeoff(airframe):
    c = _armed(airframe)
    x = _x_ground(airframe)
    phases = [c.update(k * 0.01, x).phase for k in range(1, 1_100)]
    assert phases[int(9.9 / 0.01)] is Phase.ARMED_IDLE
    assert phases[-1] is Phase.DISARMED


def test_state_measurement_lost_on_the_ground_disarms(airframe):
    c = _armed(airframe)
    c.update(0.001, _x_ground(airframe))
    out = None
    for k in range(2, 400):
        out = c.update(k * DT_S, None)
        if out.phase is Phase.DISARMED:
            break
    assert out.phase is Phase.DISARMED and "lost" in out.events[0].text
    assert 0.2 <= k * DT_S <= 0.21


def test_spoolup_timeout_aborts_the_takeoff_when_rotors_do_not_spin_up(airframe):
    c = _armed(airframe)
    assert c.takeoff(10.0, 0.001).accepted
    x = _x_ground(airframe)  # rotors never turn: a dead ESC bus
    events = []
    for k in range(2, 9_500):
        events += [e.text for e in c.update(k * DT_S, x).events]
    assert c.phase is Phase.ARMED_IDLE
    assert any("did not reach hover speed" in e for e in events)


def test_set_mode_maps_to_the_commands(airframe):
    c = _armed(airframe)
    assert c.set_mode(FlightMode.IDLE, 0.1).accepted
    assert c.set_mode(FlightMode.TAKEOFF, 0.1).accepted and c.phase is Phase.SPOOLUP
    assert c.set_mode(FlightMode.IDLE, 0.2).reason == "takeoff aborted" and c.phase is Phase.ARMED_IDLE
    air = Commander(airframe)
    air.start_in_air(0.0, _x_hover(airframe))
    assert not air.set_mode(FlightMode.IDLE, 0.1).accepted
    assert air.set_mode(FlightMode.LAND, 0.1).accepted and air.phase is Phase.LAND
    assert air.set_mode(FlightMode.HOVER_HOLD, 0.2).accepted and air.phase is Phase.HOVER_HOLD


def test_bad_inputs_raise_clear_errors(airframe):
    c = Commander(airframe)
    c.update(1.0, _x_ground(airframe))
    with pytest.raises(ValueError, match="backwards"):
        c.update(0.5, _x_ground(airframe))
    with pytest.raises(ValueError, match="shape"):
        c.update(1.1, np.zeros(12))
    with pytest.raises(ValueError, match="finite"):
        c.arm(math.nan)
    with pytest.raises(ValueError, match="u_prev"):
        c.update(1.2, _x_ground(airframe), HEALTHY, np.zeros(3))
    with pytest.raises(ValueError, match="idle_speed_fraction"):
        CommanderConfig(idle_speed_fraction=1.5)
    with pytest.raises(ValueError, match="land_speed_m_s"):
        CommanderConfig(land_speed_m_s=-1.0)
    bad = _x_ground(airframe)
    bad[3] = math.nan
    out = c.update(1.3, bad)  # a non-finite measurement is a missing one, counted
    assert c.counters.bad_measurements == 1 and out.phase is Phase.DISARMED


def _landing_from_air(airframe, home_up_m: float) -> Commander:
    c = Commander(airframe)
    assert c.start_in_air(0.0, _x_hover(airframe, 20.0), home_up_m=home_up_m).accepted
    assert c.land(0.0).accepted
    return c


@pytest.mark.parametrize(("rotor_fraction", "touchdown"), [(1.0, False), (0.5, True)])
def test_stopped_descent_far_above_home_is_touchdown_only_if_the_rotors_push_down(airframe, rotor_fraction,
                                                                                   touchdown):
    c = _landing_from_air(airframe, home_up_m=0.0)  # a roof 20 m above home
    x = _x_hover(airframe, 20.0)
    x[12:18] *= rotor_fraction  # 100%: hovering (thrust = weight); 50%: 25% thrust, the ground holds
    phases = [c.update(k * DT_S, x).phase for k in range(1, 5_000)]
    if touchdown:
        i = phases.index(Phase.ARMED_IDLE)
        # full descent speed commanded after 0.9 s, then land_detect_anywhere_s = 2 s
        assert i * DT_S == pytest.approx(0.9 + 2.0, abs=0.01)
    else:
        assert all(p is Phase.LAND for p in phases)


def test_stopped_descent_near_home_is_touchdown_after_half_a_second(airframe):
    x = _x_hover(airframe, 20.0)
    c = _landing_from_air(airframe, home_up_m=19.5)
    phases = [c.update(k * DT_S, x).phase for k in range(1, 3_000)]
    assert phases.index(Phase.ARMED_IDLE) * DT_S == pytest.approx(0.9 + 0.5, abs=0.01)


def test_hold_during_a_descent_brakes_to_a_stop_below(airframe):
    c = _landing_from_air(airframe, home_up_m=0.0)
    x = _x_hover(airframe, 20.0)
    for k in range(1, 2_000):
        out = c.update(k * DT_S, x)
    assert out.profile_vz_m_s == pytest.approx(-0.5)
    pos = out.profile_up_m
    assert c.hold(2.0).accepted and c.phase is Phase.HOVER_HOLD
    assert out.landed_state is LandedState.LANDING
    for k in range(2_000, 5_000):
        out = c.update(k * DT_S, x)
    assert out.profile_vz_m_s == 0.0
    assert out.profile_up_m == pytest.approx(pos - 0.5**2 / (2 * 0.5), abs=2e-3)
    assert out.hold.up_m == out.profile_up_m and out.landed_state is LandedState.IN_AIR


def test_idle_spins_the_rotors_to_30pct_of_hover_speed_on_the_ground(airframe):
    plant = NonlinearPlant(PlantConfig(airframe=airframe, on_ground=True))
    c = Commander(airframe)
    for k in range(3_000):
        t = k * DT_S
        x = plant.design_state()
        if k == 100:
            assert c.arm(t).accepted
        out = c.update(t, x)
        assert out.u is not None and np.all(out.u >= 0)
        plant.step(out.u)
    n = plant.rotor_speeds()
    np.testing.assert_allclose(n, 0.3 * airframe.hover_speed_rad_s, rtol=2e-3)
    assert plant.gear_loads().weight_on_wheels
    x = plant.design_state()
    np.testing.assert_array_equal(x[[0, 1, 3, 4, 5, 6, 7, 8, 9, 10]], 0.0)  # no sliding, rocking or yawing
    # Idle thrust (9% of the weight) lifts the CG by that share of the static deflection.
    rise_m = x[11] - _x_ground(airframe)[11]
    thrust_share = 6 * airframe.thrust_coefficient_N_s2 * n[0] ** 2 / (airframe.total_mass_kg * airframe.gravity_m_s2)
    assert rise_m == pytest.approx(thrust_share * static_gear_deflection_m(airframe), rel=0.02)


# ---- closed loop: the whole mission ---------------------------------------------------------------


def test_takeoff_from_the_ground_reaches_10m_within_0p3m_and_settles_in_hover_hold():
    rec, script = mission()
    m = mission_numbers()
    assert rec.results["arm"].accepted and rec.results["takeoff"].accepted
    assert rec.phase[int(round(2.0 / DT_S))] is Phase.ARMED_IDLE
    assert script.hover_t is not None
    i_fail = int(round(script.failure_t / DT_S))
    h = rec.x[:, 11] - rec.home_up_m
    assert abs(h[i_fail] - TAKEOFF_ALT_M) <= 0.05  # settled 2 s into hover hold
    assert m["max_height_before_land_m"] <= TAKEOFF_ALT_M + 0.3  # no overshoot beyond the band
    assert m["within_0p3m_of_10m_s_after_takeoff"] < 16.0  # measured 12.7 s
    assert m["max_climb_speed_m_s"] <= 1.1  # TKO_SPEED 1 m/s
    assert np.all(np.isfinite(rec.u)) and np.all(rec.u >= 0)
    # Landed states on the way up: ON_GROUND (idle), TAKEOFF (spool-up, climb), IN_AIR (hold).
    i_takeoff = int(round(2.5 / DT_S))
    assert rec.landed[i_takeoff - 10] is LandedState.ON_GROUND
    assert rec.landed[i_takeoff + 10] is LandedState.TAKEOFF
    assert rec.landed[i_fail] is LandedState.IN_AIR


def test_motor1_failure_to_33pct_in_hover_keeps_the_hold():
    rec, script = mission()
    m = mission_numbers()
    i_fail = int(round(script.failure_t / DT_S))
    i_land = rec.phase.index(Phase.LAND)
    assert all(p is Phase.HOVER_HOLD for p in rec.phase[i_fail:i_land])
    lo, hi = m["height_range_after_failure_m"]
    assert TAKEOFF_ALT_M - 0.3 <= lo and hi <= TAKEOFF_ALT_M + 0.3  # measured 9.99..10.01 m
    assert m["max_abs_yaw_after_failure_deg"] < 3.0
    n_end = rec.x[i_land - 1, 12:18]
    assert n_end[0] == pytest.approx(69.6, abs=3.0) and n_end[5] == pytest.approx(69.6, abs=3.0)  # Table 2
    assert any("motor 1 failure reported" in e for _, e in rec.events)


def test_landing_touches_down_below_1m_s_then_disarms_and_the_rotors_coast_down():
    rec, _ = mission()
    m = mission_numbers()
    assert rec.results["land"].accepted
    assert -1.0 < m["touchdown_vertical_speed_m_s"] < 0.0  # measured -0.50 m/s (LND_SPEED)
    assert m["touchdown_detected_s_after_contact"] < 1.5
    assert m["disarmed_s_after_detection"] == pytest.approx(2.0, abs=0.01)  # LND_DISARM_S
    assert rec.phase[-1] is Phase.DISARMED and rec.landed[-1] is LandedState.ON_GROUND
    i_land = rec.phase.index(Phase.LAND)
    i_dis = i_land + rec.phase[i_land:].index(Phase.DISARMED)
    np.testing.assert_array_equal(rec.u[i_dis:], 0.0)
    n = rec.x[i_dis:, 12:18]
    assert np.all(np.diff(n, axis=0) <= 0.0)  # no braking in the ESC model: aerodynamic drag only
    assert np.all(n[-1] < 0.3 * _airframe().hover_speed_rad_s)
    af = _airframe()
    thrust_N = af.thrust_coefficient_N_s2 * float(np.sum(n[-1] ** 2))
    assert rec.normal_N[-1] + thrust_N == pytest.approx(af.total_mass_kg * af.gravity_m_s2, rel=1e-3)  # at rest
    h = rec.x[-1, 11] - rec.home_up_m
    assert abs(h) < 0.02  # back on its gear where it started


# ---- closed loop: air start, link loss ------------------------------------------------------------


def test_air_start_with_a_ground_lands_and_disarms_without_knowing_home():
    af = _airframe()
    start_m = af.gear_height_m + 2.0
    plant = NonlinearPlant(PlantConfig(airframe=af, altitude_m=start_m, ground=True))
    c = Commander(af)
    assert c.start_in_air(0.0, plant.design_state()).accepted
    rec = _fly(af, plant, c, _controller(), lambda t, ph, cm: "land" if t == 0.5 else None, 15.0,
               stop_after_disarm_s=0.1)
    assert rec.results["land"].accepted
    assert rec.phase[-1] is Phase.DISARMED
    i_td = int(np.argmax(rec.normal_N > 0))
    assert -1.0 < rec.x[i_td, 2] < 0.0


def test_state_measurement_lost_in_flight_holds_the_last_command_then_lands_when_back():
    af = _airframe()
    plant = NonlinearPlant(PlantConfig(airframe=af, altitude_m=20.0, ground=True))
    c = Commander(af)
    c.start_in_air(0.0, plant.design_state())

    def measure(t, x):
        return None if 0.5 <= t < 1.2 else x

    rec = _fly(af, plant, c, _controller(), lambda *a: None, 1.6, measure=measure)
    ph = rec.phase
    i_fs = ph.index(Phase.FAILSAFE)
    assert rec.t[i_fs] == pytest.approx(0.5 + 0.2, abs=0.002)  # link timeout 0.2 s
    i_back = ph.index(Phase.LAND)
    assert rec.t[i_back] == pytest.approx(1.2 + 0.05, abs=0.002)  # 0.05 s of valid measurements
    held = rec.u[int(round(0.5 / DT_S)):i_back]
    np.testing.assert_array_equal(held, np.broadcast_to(held[0], held.shape))  # the last good command
    assert abs(rec.x[i_back, 11] - 20.0) < 0.1  # it was at hover: the held command keeps it there
    assert any("state measurement lost" in e for _, e in rec.events)
    assert rec.landed[i_fs] is LandedState.IN_AIR


if __name__ == "__main__":
    print(json.dumps(mission_numbers(), indent=2))
