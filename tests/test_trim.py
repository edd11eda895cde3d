"""Minimum-power hover trim at motor-failure conditions: paper Table 2 and the fixed-point property."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evtol.dynamics import design_derivative
from evtol.frames import X_ROTOR, X_YAW
from evtol.messages import N_ROTORS
from evtol.trim import TrimError, failed_rotor_speed, rho_of_speed, trim
from sitl import trim as trim_cli

PARTNER = {1: 6, 2: 5, 3: 4, 4: 3, 5: 2, 6: 1}  # central-symmetric, counter-rotating
TABLE2_TOL = 0.005  # 0.5 % on every rotor


def _trim_json(capsys, *argv: str) -> dict:
    assert trim_cli.main([*argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # one JSON object on one line
    return json.loads(out)


# ---- paper Table 2 -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("power", "table2_rad_s"),
    [
        (0.66, [87.7, 106.7, 106.7, 106.7, 106.7, 87.7]),  # Table 2, model 2
        (0.33, [69.6, 113.2, 113.2, 113.2, 113.2, 69.6]),  # Table 2, model 3
    ],
    ids=["66pct", "33pct"],
)
def test_sitl_trim_motor1_reproduces_paper_table2_within_half_a_percent(capsys, power, table2_rad_s):
    out = _trim_json(capsys, "--motor", "1", "--power", str(power))
    np.testing.assert_allclose(out["rotor_speeds_rad_s"], table2_rad_s, rtol=TABLE2_TOL)
    assert out["motor"] == 1
    assert out["power"] == power
    assert out["rho"] == pytest.approx(1.0 + 3.0 * (1.0 - power), rel=1e-12)


def test_sitl_trim_motor4_at_33pct_puts_rotors_3_and_4_at_the_failed_speed(capsys):
    out = _trim_json(capsys, "--motor", "4", "--power", "0.33")
    np.testing.assert_allclose(out["rotor_speeds_rad_s"], [113.2, 113.2, 69.6, 69.6, 113.2, 113.2], rtol=TABLE2_TOL)


def test_sitl_trim_json_carries_the_documented_keys_with_six_numbers_each(capsys, airframe):
    out = _trim_json(capsys, "--motor", "2", "--power", "0.5")
    for key in ("rotor_speeds_rad_s", "u0_rad_s2", "motor_power_pct"):
        assert len(out[key]) == N_ROTORS and all(isinstance(v, float) for v in out[key]), key
    assert {"motor", "power", "rho"} <= set(out)
    n = np.array(out["rotor_speeds_rad_s"])
    np.testing.assert_allclose(out["u0_rad_s2"], airframe.resistant_coefficient_1_rad * n**2, rtol=1e-12)
    np.testing.assert_allclose(out["motor_power_pct"], 100.0 * (n / airframe.hover_speed_rad_s) ** 3, rtol=1e-12)


def test_sitl_trim_human_output_lists_all_six_motors(capsys):
    assert trim_cli.main(["--motor", "1", "--power", "0.33"]) == 0
    out = capsys.readouterr().out
    for name in ("front-right", "front-left", "mid-right", "mid-left", "rear-right", "rear-left"):
        assert name in out


# ---- every trim is an equilibrium of the nonlinear model ---------------------------------------------


@pytest.mark.parametrize("motor", range(1, 7))
def test_every_trim_is_a_fixed_point_of_the_nonlinear_model(airframe, params, motor):
    for power in (0.0, 0.33, 0.66, 1.0):
        t = trim(airframe, motor, power)
        f = design_derivative(t.x0, t.u0, params)
        assert np.max(np.abs(f)) < 1e-8, (motor, power, f)
        assert t.residual < 1e-8
        assert t.x0.shape == (18,) and t.u0.shape == (6,)
        assert t.rotor_speeds_rad_s[motor - 1] == pytest.approx(failed_rotor_speed(airframe, power), abs=1e-12)
        assert t.motor_power_pct[motor - 1] == pytest.approx(100.0 * power, abs=1e-9)
        np.testing.assert_allclose(t.u0, airframe.resistant_coefficient_1_rad * t.rotor_speeds_rad_s**2)
        np.testing.assert_array_equal(t.x0[X_ROTOR], t.rotor_speeds_rad_s)
        # Hover: no speed, no rate, level within numerical noise.
        np.testing.assert_allclose(t.x0[:X_YAW + 1], 0.0, atol=1e-9)


@pytest.mark.parametrize("motor", range(1, 7))
def test_complete_loss_forces_the_central_symmetric_partner_to_zero_speed(airframe, motor):
    t = trim(airframe, motor, 0.0)
    assert t.rotor_speeds_rad_s[motor - 1] == 0.0
    # The optimizer stops within ~1e-5 rad/s of zero (thrust ~1e-11 N, power ~1e-19 of P_h): the
    # thrust derivative 2 k_T n vanishes there, so the last digits are flat. 1e-4 rad/s = 1e-6 n_h.
    assert t.rotor_speeds_rad_s[PARTNER[motor] - 1] == pytest.approx(0.0, abs=1e-4)
    assert t.motor_power_pct[PARTNER[motor] - 1] < 1e-12
    others = np.delete(t.rotor_speeds_rad_s, [motor - 1, PARTNER[motor] - 1])
    # Minimum power shares the load equally; the optimum is flat to second order (measured spread 1.5e-6).
    np.testing.assert_allclose(others, others[0], rtol=1e-5)
    # The four left carry the weight: k_T sum n^2 = m g.
    weight_N = airframe.total_mass_kg * airframe.gravity_m_s2
    assert airframe.thrust_coefficient_N_s2 * np.sum(others**2) == pytest.approx(weight_N, rel=1e-12)


def test_healthy_trim_has_every_rotor_at_hover_speed(airframe, healthy_trim):
    np.testing.assert_allclose(healthy_trim.rotor_speeds_rad_s, 100.7, rtol=1e-12)
    np.testing.assert_allclose(healthy_trim.motor_power_pct, 100.0, rtol=1e-10)
    assert healthy_trim.rho == 1.0
    t1 = trim(airframe, 3, 1.0)  # r = 1 on any motor is the healthy hover too
    np.testing.assert_allclose(t1.rotor_speeds_rad_s, healthy_trim.rotor_speeds_rad_s, rtol=1e-10)


def test_failed_rotor_speed_and_rho_follow_eq12_and_eq3(airframe):
    n_h = airframe.hover_speed_rad_s
    assert failed_rotor_speed(airframe, 0.66) == pytest.approx(87.7, abs=0.05)
    assert failed_rotor_speed(airframe, 0.33) == pytest.approx(69.6, abs=0.05)
    for r in (0.0, 0.33, 0.5, 0.66, 1.0):
        assert rho_of_speed(failed_rotor_speed(airframe, r), n_h) == pytest.approx(1.0 + 3.0 * (1.0 - r), abs=1e-12)


# ---- the trim is the minimum-power equilibrium ------------------------------------------------------


@pytest.mark.parametrize(("motor", "power"), [(1, 0.66), (1, 0.33), (4, 0.33), (2, 0.5)])
def test_trim_is_the_minimum_power_equilibrium_with_the_failed_rotor_held(airframe, motor, power):
    """Level hover: thrust, roll, pitch and yaw balances are linear in w = n^2 of the five free rotors.

    With one more unknown than equations, the equilibria form a line w* + t z (z in the null space);
    the shaft power sum w^1.5 must be smallest at the trim (t = 0).
    """
    t = trim(airframe, motor, power)
    r = airframe.rotor_positions_m
    kT, Ip, K = airframe.thrust_coefficient_N_s2, airframe.rotor_spin_kg_m2, airframe.resistant_coefficient_1_rad
    rows = np.vstack([kT * np.ones(6), -kT * r[:, 1], kT * r[:, 0], -Ip * K * airframe.spin])  # Fz, Mx, My, Mz
    free = [i for i in range(6) if i != motor - 1]
    w_star = t.rotor_speeds_rad_s[free] ** 2
    z = np.linalg.svd(rows[:, free])[2][-1]  # null-space direction
    np.testing.assert_allclose(rows[:, free] @ z, 0.0, atol=1e-9)

    def total_power(w):
        return float(np.sum(np.clip(w, 0.0, None) ** 1.5))

    p_star = total_power(w_star)
    for step in (-50.0, -5.0, 5.0, 50.0):
        assert total_power(w_star + step * z) > p_star


# ---- refusals ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("motor", "power"), [(0, 0.5), (7, 0.5), (1, -0.1), (1, 1.5), (1, float("nan")), (1.5, 0.5)])
def test_bad_trim_arguments_raise_trim_error(airframe, motor, power):
    with pytest.raises(TrimError):
        trim(airframe, motor, power)


def test_trim_beyond_the_healthy_motors_peak_power_is_refused(airframe):
    weak = airframe.replace(peak_power_ratio=1.2)  # r = 0 needs 184% on the four remaining motors
    with pytest.raises(TrimError, match="peak"):
        trim(weak, 1, 0.0)
