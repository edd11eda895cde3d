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
    EVENT_ESTIMATE_STEP,
    EVENT_LOST,
    EVENT_RESTORED,
    DetectionEvent,
    DetectorConfig,
    DetectorConfigError,
    DetectorCounters,
    FaultDetector,
    check_params,
    param_table,
)
from evtol.airframe import Airframe
from evtol.dynamics import esc_apply, pack_params
from evtol.messages import HEALTHY, N_ROTORS, FailureStatus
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


# ---------------------------------------------------------------------------------------------- the compiled core
# against the numpy formulation it replaced
class NumpyReferenceDetector:
    """The detector's numpy formulation before the numba kernel, verbatim: the reference that
    ``FaultDetector`` must reproduce (statuses, events, counters, estimates)."""

    def __init__(self, airframe: Airframe, config: DetectorConfig | None = None) -> None:
        self._config = config or DetectorConfig()
        if not isinstance(self._config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(self._config).__name__}")
        self.airframe = airframe
        self._Ip = airframe.rotor_spin_kg_m2
        self._K = airframe.resistant_coefficient_1_rad
        self._Ph = airframe.hover_power_W
        self._P_peak = airframe.peak_power_ratio * airframe.hover_power_W
        self._u_cap = airframe.torque_cap_input_rad_s2
        self.events: list[DetectionEvent] = []
        self.counters = DetectorCounters()
        self.reset()

    @property
    def config(self) -> DetectorConfig:
        return self._config

    @config.setter
    def config(self, config: DetectorConfig) -> None:
        """Change the parameters in flight (FD_* set over MAVLink): latched motors and their estimates
        are kept; a new speed-window length restarts the speed window; FD_EN = 0 publishes healthy at
        the next update and forgets every latch."""
        if not isinstance(config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        resize = config.speed_window_steps != self._config.speed_window_steps
        self._config = config
        if resize:
            self._ring = np.zeros((config.speed_window_steps, N_ROTORS))
            self._restart_speed_window()

    # ---- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: all motors healthy (events and counters are kept)."""
        c = self.config
        W = c.speed_window_steps
        self._suspect = np.zeros(N_ROTORS, dtype=int)
        self._suspect_r_sum = np.zeros(N_ROTORS)
        self._suspect_pwr = np.zeros(N_ROTORS, dtype=bool)
        self._ring = np.zeros((W, N_ROTORS))
        self._ring_pos = 0
        self._ring_count = 0
        self._prev_n: np.ndarray | None = None
        self._prev_u_exp: np.ndarray | None = None
        self._last_step: int | None = None
        self._r_f = np.ones(N_ROTORS)
        self._d_f = np.zeros(N_ROTORS)
        self._latched = np.zeros(N_ROTORS, dtype=bool)
        self._r_hat = np.ones(N_ROTORS)
        self._r_basis = np.ones(N_ROTORS)
        self._r_event = np.ones(N_ROTORS)
        self._raise = np.zeros(N_ROTORS, dtype=int)
        self._probe_step0: int | None = None  # step of the latch that started the probe clock
        self._probing = False
        self._status = HEALTHY

    @property
    def status(self) -> FailureStatus:
        """The published status (what the controller is given)."""
        return self._status

    @property
    def estimate(self) -> FailureStatus:
        """The published motor with its estimated fraction r_hat (without FD_PROBE): what to report to
        the ground (e.g. NAMED_VALUE FD_PWR), while ``status`` is what the controller is given."""
        if self._status.motor is None:
            return HEALTHY
        return FailureStatus(self._status.motor, float(self._r_hat[self._status.motor - 1]))

    @property
    def estimates(self) -> dict[int, float]:
        """Latched motors (1..6) -> estimated remaining fraction r_hat of hover power."""
        return {i + 1: float(self._r_hat[i]) for i in range(N_ROTORS) if self._latched[i]}

    @property
    def first_detection(self) -> DetectionEvent | None:
        return next((e for e in self.events if e.kind == EVENT_LOST), None)

    # ---- the StatusSource protocol ------------------------------------------------------
    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry) -> FailureStatus:
        """One step: telemetry of the previous step and the command sent in it -> status.

        ``telemetry`` None (none arrived) or malformed (wrong shapes, non-finite) is counted and
        changes nothing; a step counter that does not follow the previous one restarts the speed
        window (a difference across a gap would be meaningless).
        """
        self.counters.updates += 1
        c = self.config
        if not c.enabled:  # FD_EN = 0: healthy, and a later FD_EN = 1 starts from scratch
            status = self._publish(HEALTHY)
            if self._last_step is not None or np.any(self._latched):
                self.reset()
            return status
        if telemetry is None:
            self.counters.no_telemetry += 1
            return self._status
        try:
            n = np.asarray(telemetry.rotor_speed_rad_s, dtype=float)
            P = np.asarray(telemetry.power_W, dtype=float)
            u = np.asarray(u_cmd_prev, dtype=float)
            step = int(telemetry.step)
        except (AttributeError, TypeError, ValueError):
            self.counters.bad_telemetry += 1
            return self._status
        if (n.shape != (N_ROTORS,) or P.shape != (N_ROTORS,) or u.shape != (N_ROTORS,)
                or not (np.all(np.isfinite(n)) and np.all(np.isfinite(P)) and np.all(np.isfinite(u)))):
            self.counters.bad_telemetry += 1
            return self._status
        if self._last_step is not None and step != self._last_step + 1:
            self.counters.step_gaps += 1
            self._restart_speed_window()
        self._last_step = step
        self._step(float(t_s), step, n, P, u)
        return self._status

    # ---- core ----------------------------------------------------------------------------
    def _restart_speed_window(self) -> None:
        self._ring[:] = 0.0
        self._ring_pos = 0
        self._ring_count = 0
        self._prev_n = None
        self._prev_u_exp = None

    def healthy_input(self, u_cmd: np.ndarray, n: np.ndarray) -> np.ndarray:
        """u_exp (6,) rad/s^2: what a healthy ESC applies for commands u_cmd at speeds n (eq. 14, r = peak)."""
        n_pos = np.maximum(n, 0.0)
        power_lim = self._P_peak / (self._Ip * np.maximum(n_pos, 1e-9))
        u_max = np.where(n_pos * self._Ip * self._u_cap <= self._P_peak, self._u_cap, power_lim)
        return np.clip(u_cmd, 0.0, u_max)

    def _step(self, t_s: float, step: int, n: np.ndarray, P: np.ndarray, u_cmd: np.ndarray) -> None:
        c = self.config
        dt = c.dt_s
        n_pos = np.maximum(n, 0.0)
        u_exp = self.healthy_input(u_cmd, n_pos)
        deficit = (self._Ip * u_exp * n_pos - P) / self._Ph
        r_meas = P / self._Ph
        a = dt / (c.estimate_tau_ms * 1e-3)
        self._r_f += a * (r_meas - self._r_f)
        self._d_f += a * (deficit - self._d_f)

        # Speed residual of eq. (12) over the window (telescoping sum).
        W = self._ring.shape[0]
        speed_def = np.zeros(N_ROTORS)
        if self._prev_n is not None:
            pred = np.maximum(self._prev_n + dt * (-self._K * self._prev_n**2 + self._prev_u_exp), 0.0)
            inc = n_pos - pred
            self._ring[self._ring_pos] = inc
            self._ring_pos = (self._ring_pos + 1) % W
            self._ring_count = min(self._ring_count + 1, W)
            # Divided by the full window even while it fills (after a start or a gap): conservative,
            # and the telescoped noise is the same, so no wait for the window to fill.
            speed_def = -self._ring.sum(axis=0) / (W * dt)
        self._prev_n = n_pos
        self._prev_u_exp = u_exp

        pwr_ev = deficit > c.power_tol
        spd_ev = speed_def > c.speed_tol_rad_s2
        gate = r_meas < c.max_fraction
        suspect = (pwr_ev | spd_ev) & gate
        free = ~self._latched
        if np.any(free):
            k = self.counters
            k.max_power_deficit = max(k.max_power_deficit, float(np.max(deficit[free])))
            k.max_speed_deficit_rad_s2 = max(k.max_speed_deficit_rad_s2, float(np.max(speed_def[free])))
            fg = free & gate
            if np.any(fg):
                k.max_gated_power_deficit = max(k.max_gated_power_deficit, float(np.max(deficit[fg])))
                k.max_gated_speed_deficit_rad_s2 = max(k.max_gated_speed_deficit_rad_s2,
                                                       float(np.max(speed_def[fg])))
        N = c.debounce_steps
        changed = False
        for i in range(N_ROTORS):
            if self._latched[i]:
                changed |= self._track(i, t_s, step, float(deficit[i]), float(self._d_f[i]), r_meas[i], N)
                continue
            if suspect[i]:
                self._suspect[i] += 1
                self._suspect_r_sum[i] += r_meas[i]
                self._suspect_pwr[i] = bool(pwr_ev[i])
            else:
                self._suspect[i] = 0
                self._suspect_r_sum[i] = 0.0
            if self._suspect[i] >= N:
                r = float(np.clip(self._suspect_r_sum[i] / self._suspect[i], 0.0, 1.0))
                self._latched[i] = True
                self._r_hat[i] = r
                self._r_basis[i] = r
                self._r_event[i] = r
                self._r_f[i] = r  # the filter still remembers the healthy power: restart it at the estimate
                self._raise[i] = 0
                self._suspect[i] = 0
                self._suspect_r_sum[i] = 0.0
                self.counters.detections += 1
                self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_LOST, r,
                                                  "power" if self._suspect_pwr[i] else "speed"))
                changed = True
        changed |= self._probe_clock(step)
        if changed:
            self._publish(self._choose())

    def _probe_clock(self, step: int) -> bool:
        """Probe pulses: FD_PROBE_MS long every FD_PROBE_S from the first latch on; True when it toggled."""
        c = self.config
        if not np.any(self._latched):
            self._probe_step0 = None
            active = False
        else:
            if self._probe_step0 is None:
                self._probe_step0 = step
            if c.probe <= 0.0:
                active = False
            elif c.probe_period_s <= 0.0:
                active = True
            else:
                period = max(1, int(round(c.probe_period_s / c.dt_s)))
                pulse = max(1, int(round(c.probe_ms * 1e-3 / c.dt_s)))
                since = step - self._probe_step0
                active = since >= period and since % period < pulse
        toggled = active != self._probing
        self._probing = active
        return toggled

    def _track(self, i: int, t_s: float, step: int, deficit: float, deficit_f: float, r_meas: float,
               N: int) -> bool:
        """Estimator of a latched motor; True when its published basis or latch changed.

        A step counts as saturated when both the step's power deficit and its low-passed value
        ``deficit_f`` exceed FD_EST_TOL: the sample alone would pick steps with negative noise when the
        motor is asked just what it has (and bias the estimate low); the filter alone lags behind a
        restore (and would make the estimate follow the power up instead of clearing).
        """
        c = self.config
        if deficit_f > c.estimate_tol and deficit > c.estimate_tol:  # delivers less than asked: power is r P_h
            self._r_hat[i] += (c.dt_s / (c.estimate_tau_ms * 1e-3)) * (r_meas - self._r_hat[i])
            self._r_hat[i] = min(max(self._r_hat[i], 0.0), 1.0)
            self._raise[i] = 0
        elif self._r_f[i] > self._r_hat[i] + c.estimate_tol:  # delivered more than a failed motor could
            self._raise[i] += 1
        else:
            self._raise[i] = 0
        if self._raise[i] >= N:
            # Proof of more power than believed (a motor at r delivers at most r P_h whatever it is asked):
            # clear it. If it is still limited at a new level, the next saturation re-detects it there.
            self._latched[i] = False
            self._r_hat[i] = 1.0
            self._r_basis[i] = 1.0
            self._r_event[i] = 1.0
            self._raise[i] = 0
            self._suspect[i] = 0
            self._suspect_r_sum[i] = 0.0
            self._ring[:, i] = 0.0  # the window holds the failed period's deficit: forget it
            self.counters.clears += 1
            self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_RESTORED, float(self._r_f[i])))
            return True
        if abs(self._r_hat[i] - self._r_event[i]) >= EVENT_ESTIMATE_STEP:
            self._r_event[i] = self._r_hat[i]
            self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_ESTIMATE, float(self._r_hat[i])))
        if abs(self._r_hat[i] - self._r_basis[i]) >= max(c.publish_step, 1e-12):
            self._r_basis[i] = self._r_hat[i]
            return True
        return False

    def _choose(self) -> FailureStatus:
        if not np.any(self._latched):
            return HEALTHY
        idx = np.flatnonzero(self._latched)
        i = int(idx[np.argmin(self._r_basis[idx])])
        r_pub = min(1.0, max(0.0, float(self._r_basis[i]) + (self.config.probe if self._probing else 0.0)))
        return FailureStatus(i + 1, r_pub)

    def _publish(self, status: FailureStatus) -> FailureStatus:
        if status != self._status:
            self.counters.status_changes += 1
            self._status = status
        return self._status


EQUIVALENCE_CONFIGS = (
    DetectorConfig(),
    DetectorConfig(probe_period_s=0.2, probe_ms=20.0),
    DetectorConfig(probe_period_s=0.0),  # probes continuously
    DetectorConfig(probe=0.0, publish_step=0.0, debounce_ms=1, speed_window_ms=2, estimate_tau_ms=1.0),
    DetectorConfig(speed_window_ms=100, debounce_ms=20, estimate_tau_ms=50.0, power_tol=0.02, speed_tol_rad_s2=5.0),
    DetectorConfig(dt_s=2e-3, speed_window_ms=10, probe_period_s=0.1, max_fraction=1.0),  # another loop rate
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
    u_prev, tel = np.full(6, uh), None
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
        n_meas = n + speed_noise * rng.standard_normal(6)
        power = Ip * ua * n + power_noise * rng.standard_normal(6)
        n = np.maximum(n + DT * (-K * n**2 + ua), 0.0)
        # ---- the link
        step += 1
        f = rng.random()
        tel = EscTelemetry(step, n_meas, power, ua, np.zeros(6, dtype=int))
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
    det, ref = FaultDetector(airframe, cfg), NumpyReferenceDetector(airframe, cfg)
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
        ref = NumpyReferenceDetector(airframe, EQUIVALENCE_CONFIGS[seed % len(EQUIVALENCE_CONFIGS)])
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


def test_healthy_input_is_the_healthy_escs_clip(airframe):
    """Eq. (14) at the peak power: the detector expects exactly what the plant's ESC applies to a healthy motor,
    over speeds from rest through the torque-capped region to above hover and commands beyond both limits."""
    rng = np.random.default_rng(3)
    det, p = FaultDetector(airframe), pack_params(airframe)
    p_peak = np.full(6, airframe.peak_power_ratio * airframe.hover_power_W)
    for _ in range(200):
        n = rng.uniform(-5.0, 160.0, 6)
        u = rng.uniform(-100.0, 600.0, 6)
        expected = esc_apply(u, np.maximum(n, 0.0), p_peak, p)
        np.testing.assert_allclose(det.healthy_input(u, n), expected, rtol=1e-15, atol=0.0)


def test_odd_input_arrays_never_recompile_the_kernel_mid_flight(airframe):
    """The kernel is compiled once, at import, for any float64 vector: read-only, strided, float32 and
    integer inputs (made float64 by the validation) match it, never a multi-second compile inside a 1 ms step."""
    from autopilot.detector import _detector_step

    det = FaultDetector(airframe)
    ref = NumpyReferenceDetector(airframe)
    n = np.full(6, airframe.hover_speed_rad_s)
    power = np.full(6, 0.5 * airframe.hover_power_W)  # a loss on every motor: it latches
    frozen = power.copy()
    frozen.setflags(write=False)
    u = [int(round(airframe.hover_input_rad_s2))] * 6
    inputs = [(np.stack([n, n], axis=1)[:, 1], power, u), (n, frozen, np.asarray(u)), (n.astype(np.float32), power, u)]
    for k in range(30):
        nk, pk, uk = inputs[k % 3]
        tel = EscTelemetry(k + 1, nk, pk, np.zeros(6), np.zeros(6, dtype=int))
        assert det.update(k * DT, uk, tel) == ref.update(k * DT, uk, tel)
    assert_same_outputs(det, ref, "odd inputs")
    assert det.status.motor == 1 and det.counters.bad_telemetry == 0
    assert len(_detector_step.signatures) == 1
