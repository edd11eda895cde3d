"""Fault detector (autopilot/detector.py): finds the failed motor and its remaining power from ESC telemetry.

Two layers: synthetic telemetry (the plant core driven open loop, or a bare rotor model), fast; and the
in-process closed loop with the detector as the status source and the paper preset controller.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autopilot.controller import HoverController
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
from autopilot.scheduler import HEALTHY
from evtol.dynamics import esc_apply, pack_params
from sitl.esc import MotorFailure
from sitl.harness import make_plant, metrics, run_closed_loop
from sitl.plant_core import EscTelemetry, NonlinearPlant, PlantConfig
from sitl.run import build_controller
from sitl.scenario import Scenario, load_scenario

NOISE = {"esc_speed_noise_rad_s": 0.05, "esc_power_noise_W": 200.0, "seed": 1}
DT = 1e-3


# ---------------------------------------------------------------------------------------------- helpers
def open_loop(af, commands, failures=(), *, events=None, config=None, plant_extra=None):
    """Drive the plant core open loop: commands(k, plant) -> u (6,); returns (detector, plant, statuses).

    The same ordering as sitl.harness: at step k the detector sees the telemetry of step k - 1 and the
    command sent in it. ``events`` maps a step index to a callable(plant) run before that step.
    """
    plant = NonlinearPlant(PlantConfig(airframe=af, failures=tuple(failures), **(plant_extra or {})))
    det = FaultDetector(af, config)
    u_prev, tel, statuses = np.full(6, af.hover_input_rad_s2), None, []
    for k in range(len(commands) if not callable(commands) else commands.steps):
        if events and k in events:
            events[k](plant)
        statuses.append(det.update(k * DT, u_prev, tel))
        u = commands(k, plant) if callable(commands) else commands[k]
        plant.step(u)
        u_prev, tel = np.asarray(u, dtype=float), plant.telemetry()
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
    tel = None
    for k in range(100):
        det.update(k * DT, u_cmd, tel)
        u = esc_apply(u_cmd, n, p_avail, p)
        tel = EscTelemetry(k + 1, n.copy(), Ip * u * n, u, np.zeros(6, dtype=int))
        n = n + DT * (-K * n**2 + u)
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
    good = EscTelemetry(1, n, np.full(6, airframe.hover_power_W), u, np.zeros(6, dtype=int))
    assert det.update(0.0, u, None) == HEALTHY
    assert det.update(0.001, u, good) == HEALTHY
    bad = [dataclasses.replace(good, step=2, power_W=np.full(6, np.nan)),
           dataclasses.replace(good, step=2, rotor_speed_rad_s=np.zeros(5)),
           "not telemetry"]
    for b in bad:
        assert det.update(0.002, u, b) == HEALTHY
    assert det.update(0.002, np.array([np.inf] * 6), dataclasses.replace(good, step=2)) == HEALTHY
    assert det.update(0.003, u, dataclasses.replace(good, step=7)) == HEALTHY  # a gap: window restarts
    c = det.counters
    assert (c.no_telemetry, c.bad_telemetry, c.step_gaps, c.detections) == (1, 4, 1, 0)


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
    ctl, det = paper_controller(), FaultDetector(airframe, cfg)
    u_prev, tel = np.full(6, airframe.hover_input_rad_s2), None
    for k in range(1000):
        if k == 500:  # restore at 0.5 s; probe pulses at 0.705 s, 1.205 s, ...
            pl.restore(1)
        out = ctl.update(pl.design_state(), det.update(k * DT, u_prev, tel))
        pl.step(out.u)
        u_prev, tel = out.u, pl.telemetry()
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
