"""Fault detector (autopilot/detector.py): finds the failed motor and its remaining power from ESC telemetry.

Two layers: synthetic telemetry (the plant core driven open loop, or a bare rotor model), fast; and the
in-process closed loop with the detector as the status source and the paper preset controller. The compiled
step (autopilot.detector_kernel.detector_step) is compared with its numpy reference step by step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autopilot.controller import HoverController
from autopilot.core import FlightCore
from autopilot.detector import (
    EVENT_ESTIMATE,
    EVENT_LOST,
    EVENT_RESTORED,
    DetectionEvent,
    DetectorConfig,
    DetectorConfigError,
    FaultDetector,
    check_params,
    param_table,
)
from autopilot.detector_kernel import detector_step, detector_step_reference
from evtol.airframe import Airframe
from evtol.dynamics import esc_apply, pack_params
from evtol.messages import HEALTHY, EscTelemetry
from sitl.esc import MotorFailure
from sitl.harness import make_plant, metrics, run_closed_loop
from sitl.plant_core import NonlinearPlant, PlantConfig
from sitl.run import build_controller
from sitl.scenario import Scenario, load_scenario

NOISE = {"esc_speed_noise_rad_s": 0.05, "esc_power_noise_W": 200.0, "seed": 1}
DT = 1e-3


# ---------------------------------------------------------------------------------------------- helpers
def open_loop(af, commands, failures=(), *, events=None, config=None, plant_extra=None):
    """Drive the plant core open loop: commands(k, plant) -> u (6,); returns (detector, plant, statuses).

    The same ordering as the flight core: at step k the detector sees the ESC report of step k (speeds now,
    power over step k - 1) and the command sent on step k - 1. ``events`` maps a step index to a
    callable(plant) run before that step.
    """
    plant = NonlinearPlant(PlantConfig(airframe=af, failures=tuple(failures), **(plant_extra or {})))
    det = FaultDetector(af, config)
    u_prev, statuses = np.full(6, af.hover_input_rad_s2), []
    for k in range(len(commands) if not callable(commands) else commands.steps):
        if events and k in events:
            events[k](plant)
        statuses.append(det.update(k * DT, u_prev, plant.telemetry()))
        u = commands(k, plant) if callable(commands) else commands[k]
        plant.step(u)
        u_prev = np.asarray(u, dtype=float)
    return det, plant, statuses


class Hover:
    """Hover commands on every motor for ``steps`` steps."""

    def __init__(self, af, steps):
        self.u = np.full(6, af.hover_input_rad_s2)
        self.steps = steps

    def __call__(self, k, plant):
        return self.u


def lost(det):
    return [e for e in det.events if e.kind == EVENT_LOST]


# ---------------------------------------------------------------------------------------------- config
def test_config_defaults_are_valid_and_every_parameter_is_a_px4_style_name():
    rows = param_table()
    names = [r["name"] for r in rows]
    assert len(names) == len(set(names))
    assert {"FD_EN", "FD_PWR_TOL", "FD_SPD_TOL", "FD_DEBOUNCE_MS"} <= set(names)
    for r in rows:
        assert r["name"].startswith("FD_") and len(r["name"]) <= 16
        assert r["min"] <= r["default"] <= r["max"], r
        assert r["unit"] and r["description"]
    cfg = DetectorConfig()
    assert cfg.debounce_steps == 5 and cfg.speed_window_steps == 40


def test_config_refuses_bad_values_and_names_the_parameter():
    with pytest.raises(DetectorConfigError, match="FD_PWR_TOL"):
        DetectorConfig(power_tol=-0.1)
    with pytest.raises(DetectorConfigError, match="FD_SPD_TOL"):
        DetectorConfig(speed_tol_rad_s2=float("nan"))
    with pytest.raises(DetectorConfigError, match="FD_DEBOUNCE_MS"):
        DetectorConfig(debounce_ms=2.5)
    with pytest.raises(DetectorConfigError, match="FD_EN"):
        DetectorConfig(enabled=3)
    with pytest.raises(DetectorConfigError, match="unknown detector parameters"):
        DetectorConfig.from_params({"FD_NOPE": 1.0})


def test_config_from_mavlink_params_maps_names_and_ignores_other_groups():
    cfg = DetectorConfig.from_params({"FD_EN": 0.0, "FD_DEBOUNCE_MS": 8.0, "FD_PWR_TOL": 0.1, "MPC_N": 20.0})
    assert cfg.enabled is False and cfg.debounce_ms == 8 and cfg.power_tol == 0.1
    assert DetectorConfig.from_params({}) == DetectorConfig()
    # The parameter store's cross-check: a set that breaks a cross rule is refused with the reason.
    assert check_params({"FD_PROBE_S": 1.0, "FD_PROBE_MS": 30.0, "MPC_N": 20.0}) is None
    assert "FD_PROBE_MS" in check_params({"FD_PROBE_S": 1.0, "FD_PROBE_MS": 2000.0})


# ---------------------------------------------------------------------------------------------- synthetic
def test_healthy_motors_driven_into_peak_power_and_torque_cap_are_not_failures(airframe):
    """Commands far above the limits (3x hover input), zero and negative: a healthy ESC clips them, the
    detector expects the same clip, so the power deficit stays zero and nothing is detected."""
    uh = airframe.hover_input_rad_s2
    pattern = np.array([3.0, 0.0, 2.5, -1.0, 1.0, 3.0])

    peak_power_W = []

    def cmd(k, plant):
        if k:
            peak_power_W.append(np.max(plant.telemetry().power_W))
        phase = (k // 60 + np.arange(6)) % 6  # each motor cycles through the pattern every 60 ms
        return uh * pattern[phase]

    cmd.steps = 800
    for extra in (None, NOISE):
        det, plant, statuses = open_loop(airframe, cmd, plant_extra=extra)
        assert det.events == [] and all(s == HEALTHY for s in statuses)
        assert det.counters.max_power_deficit < 0.02  # noise only (200 W = 0.003 P_h per sample)
    # It did reach the healthy power peak, 2 P_h (and the torque cap below n_h).
    assert max(peak_power_W) == pytest.approx(2.0 * airframe.hover_power_W, rel=0.01)


def test_step_failure_is_isolated_in_debounce_time_with_the_exact_remaining_fraction(airframe):
    det, _, statuses = open_loop(airframe, Hover(airframe, 200), [MotorFailure(3, 0.33, at_s=0.05)])
    (ev,) = lost(det)
    assert ev.motor == 3 and ev.channel == "power"
    assert ev.power_fraction == pytest.approx(0.33, abs=1e-6)
    assert ev.t_s - 0.05 == pytest.approx(DetectorConfig().debounce_ms * 1e-3)  # first report at +1 ms
    assert statuses[-1].motor == 3 and statuses[-1].power_fraction == pytest.approx(0.33)
    assert ev.text == "motor 3 lost power: 33% left"


def test_ramped_failure_is_detected_and_the_estimate_follows_it_down(airframe):
    det, _, _ = open_loop(airframe, Hover(airframe, 800), [MotorFailure(2, 0.33, at_s=0.05, ramp_s=0.5)])
    (ev,) = lost(det)
    assert ev.motor == 2
    # Hover needs P_h: the motor is short of power once the ramp passes FD_R_MAX x P_h (0.95).
    t_below = 0.05 + 0.5 * (2.0 - 0.95) / (2.0 - 0.33)
    assert t_below < ev.t_s < t_below + 0.03
    assert any(e.kind == EVENT_ESTIMATE for e in det.events)
    assert det.estimates[2] == pytest.approx(0.33, abs=0.01)


def test_restore_clears_the_motor(airframe):
    """MAV_CMD_INJECT_FAILURE type OK: the motor delivers more than a motor at r could; it is cleared."""
    det, _, statuses = open_loop(airframe, Hover(airframe, 600), [MotorFailure(5, 0.33, at_s=0.05)],
                                 events={300: lambda p: p.restore(5)})
    kinds = [(e.kind, e.motor) for e in det.events]
    assert kinds == [(EVENT_LOST, 5), (EVENT_RESTORED, 5)]
    assert 0.3 < det.events[1].t_s < 0.3 + 0.02
    assert statuses[-1] == HEALTHY and det.counters.clears == 1


def test_probe_pulses_publish_a_little_more_power_every_period(airframe):
    cfg = DetectorConfig(probe_period_s=0.2, probe_ms=20.0)
    det, _, statuses = open_loop(airframe, Hover(airframe, 700), [MotorFailure(2, 0.33, at_s=0.05)], config=cfg)
    k0 = 55  # the latch (failure at step 50, debounce 5)
    assert statuses[k0].motor == 2
    pulse = [k for k in range(k0, 700) if statuses[k].power_fraction > 0.34]
    expected = [k for k in range(k0, 700) if (k - k0) >= 200 and (k - k0) % 200 < 20]
    assert pulse == expected
    assert statuses[k0 + 200].power_fraction == pytest.approx(0.33 + cfg.probe)
    assert [e.kind for e in det.events] == [EVENT_LOST]  # a still-failed motor refuses the probe


def test_a_reinjection_at_a_higher_fraction_raises_the_estimate(airframe):
    det, _, _ = open_loop(airframe, Hover(airframe, 500),
                          [MotorFailure(1, 0.33, at_s=0.05), MotorFailure(1, 0.66, at_s=0.25)])
    assert [e.motor for e in lost(det)] == [1]
    assert det.estimates[1] == pytest.approx(0.66, abs=0.01)


def test_a_dead_motor_at_standstill_is_found_by_the_speed_residual(airframe):
    """Spin-up from n = 0 with motor 4 dead (r = 0): every power is 0 at first, so the power residual
    is blind; eq. (12) says the rotor should accelerate at u and it does not."""
    p = pack_params(airframe)
    K, Ip = airframe.resistant_coefficient_1_rad, airframe.rotor_spin_kg_m2
    p_avail = np.full(6, 2.0 * airframe.hover_power_W)
    p_avail[3] = 0.0
    det = FaultDetector(airframe)
    n = np.zeros(6)
    u_cmd = np.full(6, airframe.hover_input_rad_s2)
    tel = EscTelemetry(0, n.copy(), np.zeros(6), np.zeros(6, dtype=int))
    for k in range(100):
        det.update(k * DT, u_cmd, tel)
        u = esc_apply(u_cmd, n, p_avail, p)
        power = Ip * u * n
        n = n + DT * (-K * n**2 + u)
        tel = EscTelemetry(k + 1, n.copy(), power, np.zeros(6, dtype=int))
    (ev,) = lost(det)
    assert ev.motor == 4 and ev.channel == "speed" and ev.power_fraction == 0.0
    assert ev.t_s <= 0.020  # 12 steps for the window sum to pass FD_SPD_TOL, then the debounce


def test_sensor_noise_alone_never_makes_a_detection(airframe):
    det, _, _ = open_loop(airframe, Hover(airframe, 2000), plant_extra=NOISE)
    assert det.events == []
    cfg = DetectorConfig()
    assert det.counters.max_speed_deficit_rad_s2 < 0.8 * cfg.speed_tol_rad_s2
    assert det.counters.max_power_deficit < 0.5 * cfg.power_tol


def test_a_second_failure_publishes_the_larger_loss_and_keeps_both(airframe):
    det, _, statuses = open_loop(airframe, Hover(airframe, 300),
                                 [MotorFailure(1, 0.66, at_s=0.05), MotorFailure(4, 0.33, at_s=0.15)])
    assert [(e.motor, round(e.power_fraction, 2)) for e in lost(det)] == [(1, 0.66), (4, 0.33)]
    assert statuses[-1].motor == 4
    assert det.estimates == pytest.approx({1: 0.66, 4: 0.33}, abs=0.01)


def test_parameters_changed_in_flight_keep_the_latch_and_take_effect(airframe):
    det, plant, _ = open_loop(airframe, Hover(airframe, 100), [MotorFailure(2, 0.33, at_s=0.02)])
    assert det.status.motor == 2
    det.config = DetectorConfig(speed_window_ms=10, probe=0.0)  # FD_SPD_WIN_MS and FD_PROBE set over MAVLink
    u = np.full(6, airframe.hover_input_rad_s2)
    for k in range(100, 200):
        plant.step(u)
        det.update(k * DT, u, plant.telemetry())
    assert det.status.motor == 2 and det.estimates[2] == pytest.approx(0.33, abs=0.01)
    assert len(lost(det)) == 1
    with pytest.raises(TypeError):
        det.config = {"FD_EN": 0}
    det.config = DetectorConfig(enabled=False)
    assert det.update(0.2, u, plant.telemetry()) == HEALTHY and det.estimates == {}


def test_disabled_detector_publishes_healthy(airframe):
    det, _, statuses = open_loop(airframe, Hover(airframe, 100), [MotorFailure(1, 0.0, at_s=0.0)],
                                 config=DetectorConfig(enabled=False))
    assert det.events == [] and all(s == HEALTHY for s in statuses)


def test_missing_malformed_and_out_of_order_telemetry_is_counted_and_dropped(airframe):
    det = FaultDetector(airframe)
    u = np.full(6, airframe.hover_input_rad_s2)
    n = np.full(6, airframe.hover_speed_rad_s)
    good = EscTelemetry(1, n, np.full(6, airframe.hover_power_W), np.zeros(6, dtype=int))
    assert det.update(0.0, u, None) == HEALTHY  # none: counted
    assert det.update(0.001, u, good) == HEALTHY  # the first report only gives speeds
    assert det.update(0.002, u, dataclasses.replace(good, step=2)) == HEALTHY  # a paired sample
    bad = [dataclasses.replace(good, step=3, power_W=np.full(6, np.nan)),  # pairs, then the kernel refuses it
           dataclasses.replace(good, step=4, rotor_speed_rad_s=np.zeros(5)),  # wrong shape
           "not telemetry"]
    for b in bad:
        assert det.update(0.002, u, b) == HEALTHY
    assert det.update(0.003, u, dataclasses.replace(good, step=5)) == HEALTHY  # after a bad one: speeds only
    assert det.update(0.004, np.array([np.inf] * 6), dataclasses.replace(good, step=6)) == HEALTHY  # bad command
    assert det.update(0.005, u, dataclasses.replace(good, step=9)) == HEALTHY  # a gap: speeds only, window restarts
    assert det.update(0.006, u, dataclasses.replace(good, step=10)) == HEALTHY
    c = det.counters
    assert (c.no_telemetry, c.bad_telemetry, c.step_gaps, c.unpaired, c.detections) == (1, 4, 1, 3, 0)
    assert det.last_events == () and det.events == []


def test_event_texts_are_statustext_ready():
    assert DetectionEvent(1.0, 1000, 2, EVENT_LOST, 0.0).text == "motor 2 lost power: 0% left"
    assert DetectionEvent(1.0, 1000, 2, EVENT_ESTIMATE, 0.654).text == "motor 2 power estimate: 65% left"
    assert DetectionEvent(1.0, 1000, 2, EVENT_RESTORED, 1.0).text == "motor 2 power restored"
    assert all(len(DetectionEvent(0, 0, 6, k, 0.33).text) <= 50 for k in (EVENT_LOST, EVENT_ESTIMATE,
                                                                          EVENT_RESTORED))


# ---------------------------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def paper_controller(airframe):
    """The paper preset controller (sitl.run.build_controller); each run gets a fresh one sharing its
    LPV families (read-only), so the families are built once."""
    base = build_controller(airframe, "ampc", "paper")
    return lambda: HoverController(airframe, base.config, families=base.families)


@pytest.mark.parametrize("motor", [1, 4])
@pytest.mark.parametrize("power", [0.33, 0.0])
def test_closed_loop_isolates_the_motor_within_50_ms_with_the_estimate_within_5_points(
        airframe, paper_controller, motor, power):
    sc = Scenario("detect", "", 2.0, (MotorFailure(motor, power, at_s=0.5),))
    det = FaultDetector(airframe)
    res = run_closed_loop(sc, paper_controller(), airframe, status_source=det)
    (ev,) = lost(det)
    assert ev.motor == motor
    assert 0.0 < ev.t_s - 0.5 <= 0.050
    assert abs(ev.power_fraction - power) <= 0.05
    assert abs(det.estimates[motor] - power) <= 0.05
    assert [e for e in det.events if e.motor != motor] == []
    assert all(s.motor in (None, motor) for s in res.statuses)


def test_closed_loop_restore_is_found_by_the_next_probe_pulse(airframe, paper_controller):
    """MAV_CMD_INJECT_FAILURE type OK in closed loop: the controller never asks a motor for more than it
    is told, so only a probe pulse can show the restore; the controller then returns to healthy hover."""
    cfg = DetectorConfig(probe_period_s=0.5)
    sc = Scenario("restore", "", 1.0, (MotorFailure(1, 0.33, at_s=0.2),))
    pl = make_plant(sc, airframe)
    det = FaultDetector(airframe, cfg)
    core = FlightCore(airframe, paper_controller(), det)
    for k in range(1000):
        if k == 500:  # restore at 0.5 s; probe pulses at 0.705 s, 1.205 s, ...
            pl.restore(1)
        out = core.step(k * DT, pl.design_state(), pl.telemetry())
        pl.step(out.u)
    assert [(e.kind, e.motor) for e in det.events] == [(EVENT_LOST, 1), (EVENT_RESTORED, 1)]
    latch, restored = det.events[0].t_s, det.events[1].t_s
    assert latch + 0.5 <= restored <= latch + 0.5 + 0.03  # the first pulse after the restore at 0.5 s
    assert det.status == HEALTHY


@pytest.mark.parametrize("case", ["case5", "case6"])
def test_closed_loop_healthy_gusts_with_sensor_noise_make_no_detection(airframe, paper_controller, case):
    sc = dataclasses.replace(load_scenario(case), failures=())
    det = FaultDetector(airframe)
    res = run_closed_loop(sc, paper_controller(), airframe, status_source=det, duration_s=4.0, plant_config=NOISE)
    assert det.events == [] and all(s == HEALTHY for s in res.statuses)
    assert metrics(res)["peak_motor_power_pct"] > 150.0  # the transient really drove motors to the peak


def test_closed_loop_case3_with_the_detector_recovers_like_the_known_failure(airframe, paper_controller):
    sc = load_scenario("case3")
    det = FaultDetector(airframe)
    m_det = metrics(run_closed_loop(sc, paper_controller(), airframe, status_source=det))
    m_known = metrics(run_closed_loop(sc, paper_controller(), airframe))
    assert m_det["recovered"] and m_known["recovered"]
    assert [(e.motor, round(e.power_fraction, 2)) for e in lost(det)] == [(1, 0.33)]
    assert m_det["rmse"]["sum"] == pytest.approx(m_known["rmse"]["sum"], rel=0.05)


# ---------------------------------------------------------------------------------------------- the compiled core
# against the numpy formulation it replaced
def reference_detector(airframe: Airframe, config: DetectorConfig | None = None) -> FaultDetector:
    """The same FaultDetector with the numpy reference of the kernel (autopilot.detector_kernel): everything
    around the kernel (pairing, validation, probe clock, events, publishing) is the one shared code."""
    return FaultDetector(airframe, config, kernel=detector_step_reference)


EQUIVALENCE_CONFIGS = (
    DetectorConfig(),
    DetectorConfig(probe_period_s=0.2, probe_ms=20.0),
    DetectorConfig(probe_period_s=0.0),  # probes continuously
    DetectorConfig(probe=0.0, publish_step=0.0, debounce_ms=1, speed_window_ms=2, estimate_tau_ms=1.0),
    DetectorConfig(speed_window_ms=100, debounce_ms=20, estimate_tau_ms=50.0, power_tol=0.02, speed_tol_rad_s2=5.0),
    DetectorConfig(speed_window_ms=10, probe_period_s=0.1, max_fraction=1.0),
)


def random_session(af, rng: np.random.Generator, steps: int):
    """Random telemetry from a bare rotor model (eq. 12 with the ESC limit of eq. 14) and what an autopilot may
    do around it; yields ("update", t_s, u_cmd_prev, telemetry), ("config", DetectorConfig) or ("reset",).

    Failures (step and ramped, r from 0 to 1.5), restores, spin-down to rest and spin-up (the speed channel),
    commands beyond the limits and negative, speed and power noise, a controller that respects the published
    status (so probes and restores happen) or not, no / malformed / non-finite telemetry, step gaps,
    repeats and jumps back, FD_EN toggles and other in-flight parameter changes, resets.
    """
    p = pack_params(af)
    K, Ip, Ph, uh = af.resistant_coefficient_1_rad, af.rotor_spin_kg_m2, af.hover_power_W, af.hover_input_rad_s2
    n = np.full(6, af.hover_speed_rad_s) if rng.random() < 0.7 else np.zeros(6)
    p_full = 2.0 * Ph
    p_avail = np.full(6, p_full)
    ramps: dict[int, tuple[float, float]] = {}  # motor index -> (target W, W per step)
    speed_noise = float(rng.choice([0.0, 0.05, 0.3]))
    power_noise = float(rng.choice([0.0, 200.0, 2000.0]))
    obey = rng.random() < 0.6
    step = int(rng.choice([0, 1000, 2**70]))
    bias = np.zeros(6)
    u_prev, tel = np.full(6, uh), EscTelemetry(step, n.copy(), np.full(6, Ph), np.zeros(6, dtype=int))
    status_ref = [HEALTHY]  # the caller writes the published status here
    for k in range(steps):
        yield ("update", k * DT, u_prev, tel)
        # ---- the world changes
        e = rng.random()
        if e < 0.004:
            i = int(rng.integers(6))
            r = float(rng.choice([0.0, 0.33, 0.66, rng.uniform(0.0, 1.5)]))
            if rng.random() < 0.3:
                ramps[i] = (r * Ph, (p_avail[i] - r * Ph) / rng.integers(50, 500))
            else:
                p_avail[i] = r * Ph
                ramps.pop(i, None)
        elif e < 0.007:
            i = int(rng.integers(6))
            p_avail[i] = p_full
            ramps.pop(i, None)
        elif e < 0.008:
            bias = rng.choice([0.0, -1.0, 2.0]) * uh * (rng.random(6) < 0.5)  # spin-down (-u_h) or overdrive
        elif e < 0.011:
            bias = np.zeros(6)
        for i, (target, rate) in list(ramps.items()):
            p_avail[i] = max(target, p_avail[i] - rate) if rate > 0 else min(target, p_avail[i] - rate)
            if p_avail[i] == target:
                del ramps[i]
        u = uh + bias + rng.normal(0.0, 0.05 * uh, 6)
        if rng.random() < 0.02:
            u[int(rng.integers(6))] = float(rng.choice([-uh, 0.0, 3.0 * uh, 10.0 * uh]))
        st = status_ref[0]
        if obey and st.motor is not None:
            i = st.motor - 1
            u[i] = min(u[i], st.power_fraction * Ph / (Ip * max(n[i], 1e-3)))
        ua = esc_apply(u, n, p_avail, p)
        power = Ip * ua * n + power_noise * rng.standard_normal(6)
        n = np.maximum(n + DT * (-K * n**2 + ua), 0.0)
        n_meas = n + speed_noise * rng.standard_normal(6)  # the report of the next step: speeds now
        # ---- the link
        step += 1
        f = rng.random()
        tel = EscTelemetry(step, n_meas, power, np.zeros(6, dtype=int))
        u_prev = u
        if f < 0.003:
            tel = None
        elif f < 0.005:
            tel = dataclasses.replace(tel, power_W=np.where(rng.random(6) < 0.5, np.nan, power))
        elif f < 0.006:
            tel = dataclasses.replace(tel, rotor_speed_rad_s=n_meas[:5])
        elif f < 0.007:
            u_prev = np.full(6, np.inf)
        elif f < 0.008:
            tel = "not telemetry"
        elif f < 0.011:
            step += int(rng.choice([1, 5, -3, -1]))  # a gap, a jump back, a repeat
            tel = dataclasses.replace(tel, step=step)
        elif f < 0.012:
            tel = dataclasses.replace(tel, rotor_speed_rad_s=-np.abs(n_meas), power_W=-power)  # nonsense, finite
        elif f < 0.013:  # a strided view, a read-only array and a list: any array-like of 6 numbers is telemetry
            frozen = power.copy()
            frozen.setflags(write=False)
            tel = dataclasses.replace(tel, rotor_speed_rad_s=np.stack([n_meas, n_meas], axis=1)[:, 0], power_W=frozen)
            u_prev = u.tolist()
        # ---- the operator
        g = rng.random()
        if g < 0.0005:
            yield ("config", DetectorConfig(enabled=False))
        elif g < 0.0015:
            yield ("config", EQUIVALENCE_CONFIGS[int(rng.integers(len(EQUIVALENCE_CONFIGS)))])
        elif g < 0.0018:
            yield ("reset",)
        yield ("status", status_ref)


def assert_same_outputs(det, ref, what, events_from=0):
    """Exactly the same outputs: status, estimates, counters (the max_* margins included) and the events
    from index ``events_from`` on (times, steps, motors, kinds, fractions, channels)."""
    assert det.status == ref.status, what
    assert det.estimate == ref.estimate, what
    assert det.estimates == ref.estimates, what
    assert det.counters == ref.counters, what
    assert det.events[events_from:] == ref.events[events_from:], what


@pytest.mark.parametrize("seed", range(6))
def test_compiled_core_gives_exactly_the_numpy_reference_outputs_on_random_telemetry(airframe, seed):
    rng = np.random.default_rng(seed)
    cfg = EQUIVALENCE_CONFIGS[seed % len(EQUIVALENCE_CONFIGS)]
    det, ref = FaultDetector(airframe, cfg), reference_detector(airframe, cfg)
    for k, item in enumerate(random_session(airframe, rng, 3000)):
        if item[0] == "update":
            _, t_s, u_prev, tel = item
            assert det.update(t_s, u_prev, tel) == ref.update(t_s, u_prev, tel)
        elif item[0] == "config":
            det.config = ref.config = item[1]
        elif item[0] == "reset":
            det.reset()
            ref.reset()
        else:
            item[1][0] = det.status
            continue
        assert_same_outputs(det, ref, (seed, k, item[0]), events_from=max(0, len(ref.events) - 6))
    assert_same_outputs(det, ref, seed)
    assert ref.counters.updates > 2500 and ref.counters.bad_telemetry > 0


def test_the_random_sessions_cover_every_event_kind_and_channel(airframe):
    """A guard for the equivalence test above: its sessions really detect, estimate, restore and use both
    residuals (otherwise equality would prove little)."""
    seen = set()
    for seed in range(6):
        ref = reference_detector(airframe, EQUIVALENCE_CONFIGS[seed % len(EQUIVALENCE_CONFIGS)])
        for item in random_session(airframe, np.random.default_rng(seed), 3000):
            if item[0] == "update":
                ref.update(*item[1:])
            elif item[0] == "config":
                ref.config = item[1]
            elif item[0] == "reset":
                ref.reset()
            else:
                item[1][0] = ref.status
        seen.update((e.kind, e.channel) for e in ref.events)
    assert {(EVENT_LOST, "power"), (EVENT_LOST, "speed"), (EVENT_ESTIMATE, ""), (EVENT_RESTORED, "")} <= seen


def test_a_healthy_motor_driven_beyond_every_limit_has_exactly_zero_power_deficit(airframe):
    """Eq. (14) is one function (evtol.dynamics.motor_input_limit): the detector expects exactly what the
    plant's ESC applies to a healthy motor, from rest through the torque-capped region to above hover and
    for commands beyond both limits, so the power residual of a healthy motor is exactly 0, not small."""
    rng = np.random.default_rng(3)
    p = pack_params(airframe)
    Ip = airframe.rotor_spin_kg_m2
    p_peak = np.full(6, airframe.peak_power_ratio * airframe.hover_power_W)
    for kernel in (detector_step, detector_step_reference):
        det = FaultDetector(airframe, DetectorConfig(max_fraction=1.0), kernel=kernel)
        n = rng.uniform(0.0, 160.0, 6)
        det.update(0.0, np.zeros(6), EscTelemetry(0, n, np.zeros(6), np.zeros(6, dtype=int)))
        for k in range(1, 200):
            u = rng.uniform(-100.0, 600.0, 6)
            power = Ip * esc_apply(u, n, p_peak, p) * n
            n = rng.uniform(0.0, 160.0, 6)
            det.update(k * DT, u, EscTelemetry(k, n, power, np.zeros(6, dtype=int)))
        # (The speed residual sees these random speed jumps; only the power residual is under test.)
        assert det.counters.max_power_deficit == 0.0 and det.counters.updates == 200


def test_odd_input_arrays_never_recompile_the_kernel_mid_flight(airframe):
    """The kernel is compiled once, at import, for any float64 vector: read-only, strided, float32 and
    integer inputs (made float64 by the validation) match it, never a multi-second compile inside a 1 ms step."""
    det = FaultDetector(airframe)
    ref = reference_detector(airframe)
    n = np.full(6, airframe.hover_speed_rad_s)
    power = np.full(6, 0.5 * airframe.hover_power_W)  # a loss on every motor: it latches
    frozen = power.copy()
    frozen.setflags(write=False)
    u = [int(round(airframe.hover_input_rad_s2))] * 6
    inputs = [(np.stack([n, n], axis=1)[:, 1], power, u), (n, frozen, np.asarray(u)), (n.astype(np.float32), power, u)]
    for k in range(30):
        nk, pk, uk = inputs[k % 3]
        tel = EscTelemetry(k + 1, nk, pk, np.zeros(6, dtype=int))
        assert det.update(k * DT, uk, tel) == ref.update(k * DT, uk, tel)
    assert_same_outputs(det, ref, "odd inputs")
    assert det.status.motor == 1 and det.counters.bad_telemetry == 0
    assert len(detector_step.signatures) == 1
