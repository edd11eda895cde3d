"""Hover controller pieces: scheduler (eq. 3, 14), reference compensation (eq. 15), safe fallbacks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.config import PresetError, controller_config, load_preset
from autopilot.controller import ControllerConfig, HoverController
from autopilot.mpc import MpcConfig
from autopilot.reference import ReferenceCompensator, ReferenceConfig
from autopilot.scheduler import FailureStatus, RhoScheduler
from evtol.lpv import build_all_families
from evtol.trim import trim


@pytest.fixture(scope="module")
def families(airframe):
    return build_all_families(airframe)


def test_scheduler_rho_follows_eq3_and_is_capped_at_the_failure_equilibrium(airframe):
    s = RhoScheduler(airframe)
    n_h = airframe.hover_speed_rad_s
    status = FailureStatus(1, 0.33)
    n = np.full(6, n_h)
    n[0] = 90.0
    sch = s.schedule(status, n)
    assert sch.rho == pytest.approx(1 + 3 * (1 - (90.0 / n_h) ** 3))
    assert not sch.rho_clamped
    n[0] = 40.0  # slower than the 33% equilibrium (69.6 rad/s): capped at rho(r) = 3.01
    sch = s.schedule(status, n)
    assert sch.rho == pytest.approx(1 + 3 * 0.67) and sch.rho_clamped
    assert s.schedule(FailureStatus(), n).rho == 1.0


def test_input_limits_are_eq14_for_the_failed_motor_and_peak_power_for_the_others(airframe):
    s = RhoScheduler(airframe)
    n = np.full(6, 110.0)
    sch = s.schedule(FailureStatus(4, 0.33), n)
    Ph, Ip = airframe.hover_power_W, airframe.rotor_spin_kg_m2
    assert sch.u_max[3] == pytest.approx(0.33 * Ph / (Ip * 110.0))
    assert sch.u_max[0] == pytest.approx(min(2.0 * Ph / (Ip * 110.0), airframe.torque_cap_input_rad_s2))
    assert s.schedule(FailureStatus(2, 0.0), n).u_max[1] == 0.0


def test_failure_status_refuses_bad_values():
    with pytest.raises(ValueError):
        FailureStatus(7, 0.5)
    with pytest.raises(ValueError):
        FailureStatus(1, math.nan)
    with pytest.raises(ValueError):
        FailureStatus(1, 1.5)


def test_reference_compensation_is_eq15_with_table4_saturations():
    ref = ReferenceCompensator(ReferenceConfig(), 1e-3)
    dx = np.zeros(18)
    dx[0], dx[1], dx[6], dx[7], dx[8], dx[11] = 0.01, 0.02, 0.003, -0.004, 0.005, 0.1
    r = ref.raw(dx)
    np.testing.assert_allclose(r, [-0.3 * 0.1, 0.1 * 0.02 - 1.5 * -0.004, -0.1 * 0.01 - 1.5 * 0.003, -1.0 * 0.005])
    dx[7] = 2.0  # pitch beyond the 0.5 rad saturation; rate reference saturates at 0.03 rad/s
    dx[1] = 10.0
    r = ref.raw(dx)
    assert r[1] == pytest.approx(-0.03)
    dx[7] = 0.0  # forward speed saturates at 5 m/s before the gain: 0.1 * 5 = 0.5 -> 0.03 rad/s
    assert ref.raw(dx)[1] == pytest.approx(0.03)


def test_reference_filter_is_first_order_with_a_0p2_s_time_constant():
    ref = ReferenceCompensator(ReferenceConfig(), 1e-3)
    dx = np.zeros(18)
    dx[11] = 0.1  # vz reference target -0.03 m/s
    out = None
    for _ in range(200):  # one time constant
        out = ref.step(dx)
    assert out[2] == pytest.approx(-0.03 * (1 - math.exp(-1.0)), rel=1e-6)
    assert np.all(out[[0, 1, 6, 7, 8, 9, 10, 11]] == 0.0)


def test_controller_holds_healthy_trim_exactly_at_equilibrium(airframe, families):
    ctl = HoverController(airframe, ControllerConfig(), families)
    t = trim(airframe, None, 1.0)
    for _ in range(10):
        out = ctl.update(t.x0)
        np.testing.assert_allclose(out.u, t.u0, atol=1e-6)
    assert ctl.counters.solves == 3  # Nc = 4: solves at steps 0, 4, 8


def test_nan_measurement_gives_the_clipped_trim_input_and_is_counted(airframe, families):
    ctl = HoverController(airframe, ControllerConfig(), families)
    x = trim(airframe, 1, 0.33).x0.copy()
    x[3] = np.nan
    out = ctl.update(x, FailureStatus(1, 0.33))
    assert np.all(np.isfinite(out.u)) and out.fallback
    assert np.all(out.u >= 0) and np.all(out.u <= out.u_max)
    assert ctl.counters.bad_measurements == 1


def test_failed_qp_falls_back_to_a_finite_command_within_limits(airframe, families):
    cfg = ControllerConfig(mpc=MpcConfig(solver="piqp", max_iter=1))
    ctl = HoverController(airframe, cfg, families)
    x = trim(airframe, None, 1.0).x0.copy()
    x[3] = math.radians(-2.9)
    outs = [ctl.update(x) for _ in range(8)]
    assert ctl.counters.qp_failures >= 1
    assert any(o.fallback for o in outs)
    for o in outs:
        assert np.all(np.isfinite(o.u)) and np.all(o.u >= 0) and np.all(o.u <= o.u_max + 1e-12)


def test_status_change_forces_an_immediate_resolve(airframe, families):
    ctl = HoverController(airframe, ControllerConfig(), families)
    x = trim(airframe, None, 1.0).x0
    ctl.update(x)
    out = ctl.update(x, FailureStatus(1, 0.33))
    assert out.solved


def test_presets_load_and_unknown_preset_is_refused():
    paper = load_preset("paper")
    cfg = controller_config(paper)
    assert cfg.mpc.q_diag[3] == 20000.0**2 and cfg.mpc.r_diag[0] == pytest.approx(0.01)
    assert cfg.mpc.horizon == 20 and cfg.mpc.control_horizon == 4
    assert controller_config({**paper, "MPC_MODE": 1}).mpc.adaptive is False
    with pytest.raises(PresetError):
        load_preset("nope")
