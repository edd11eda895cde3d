"""Physics invariants of the nonlinear six-rotor model and the ESC power limit (eq. 12-14)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from evtol.dynamics import (
    P_GYRO,
    P_K,
    P_KT,
    design_derivative,
    esc_apply,
    hover_state,
    input_limit,
    pack_params,
    plant_derivative,
    rk4_step,
    simulate_hold,
)
from evtol.frames import QUAT_NB, RATE_B, ROTOR_SPEED, S_N1, S_QW, VEL_B, X_ROTOR, design_to_plant, quat_to_dcm
from evtol.messages import N_ROTORS
from evtol.trim import trim
from sitl.esc import MotorFailure, available_power_W, healthy_power_W

DT_S = 1e-3
SEED = 20240612


def _torque_free_invariants(s: np.ndarray, J: np.ndarray, h_r_B: np.ndarray) -> tuple[np.ndarray, float]:
    """World-frame angular momentum R_NB (J w + h_r) and rotational kinetic energy 0.5 w' J w."""
    w = s[RATE_B]
    return quat_to_dcm(s[QUAT_NB]) @ (J @ w + h_r_B), 0.5 * float(w @ J @ w)


def _run_rk4(s: np.ndarray, p: np.ndarray, p_avail_W: np.ndarray, n_steps: int, J, h_r_B):
    u = np.zeros(6)
    H0, E0 = _torque_free_invariants(s, J, h_r_B)
    err_H = err_E = 0.0
    for _ in range(n_steps):
        s = rk4_step(s, u, p_avail_W, p, DT_S)
        H, E = _torque_free_invariants(s, J, h_r_B)
        err_H = max(err_H, float(np.linalg.norm(H - H0) / np.linalg.norm(H0)))
        err_E = max(err_E, abs(E - E0) / E0)
    return s, err_H, err_E


# ---- torque-free body ----------------------------------------------------------------------------

# Measured on this machine (RK4, 1 ms, 10 s, seeds 0..4 of the rates): relative angular-momentum
# error <= 2.1e-14 and energy error <= 1.1e-14 (round-off level: the RK4 truncation error at
# |w| ~ 0.5 rad/s and 1 ms is below 1e-16 per step). The tolerance is 1e-13, about 5x that.
CONSERVATION_RTOL = 1e-13


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tumbling_body_with_rotors_stopped_keeps_angular_momentum_and_energy(airframe, seed):
    p = pack_params(airframe, gravity=False, drag=False)
    J = airframe.inertia_kg_m2
    rng = np.random.default_rng(seed)
    s = hover_state(airframe)
    s[ROTOR_SPEED] = 0.0
    s[RATE_B] = rng.normal(0.0, 0.5, 3)
    s_end, err_H, err_E = _run_rk4(s, p, healthy_power_W(airframe), 10_000, J, np.zeros(3))
    assert err_H < CONSERVATION_RTOL
    assert err_E < CONSERVATION_RTOL
    np.testing.assert_array_equal(s_end[ROTOR_SPEED], 0.0)  # rotors stay stopped
    np.testing.assert_allclose(s_end[VEL_B], 0.0, atol=1e-12)  # no force: no linear velocity appears
    # The body did tumble: its attitude moved far from the start.
    assert abs(s_end[S_QW]) < 0.99


def test_gyrostat_with_free_spinning_unbalanced_rotors_keeps_total_angular_momentum(airframe):
    """Gyroscopic term sign check: thrust and rotor drag zeroed, rotors spin freely at unequal speeds.

    The system is a gyrostat: R_NB (J w + h_r) and 0.5 w' J w are both conserved only if the body
    equation is J wdot = -w x (J w + h_r) with h_r = I_p sum s_i n_i e_z.
    """
    p = pack_params(airframe, gravity=False, drag=False)
    p[P_KT] = 0.0
    p[P_K] = 0.0
    J = airframe.inertia_kg_m2
    rng = np.random.default_rng(SEED)
    s = hover_state(airframe)
    s[ROTOR_SPEED] = rng.uniform(50.0, 120.0, N_ROTORS)
    s[RATE_B] = rng.normal(0.0, 0.5, 3)
    h_r_B = np.array([0.0, 0.0, airframe.rotor_spin_kg_m2 * float(airframe.spin @ s[ROTOR_SPEED])])
    assert abs(h_r_B[2]) > 50.0  # really unbalanced
    s_end, err_H, err_E = _run_rk4(s, p, healthy_power_W(airframe), 10_000, J, h_r_B)
    assert err_H < CONSERVATION_RTOL
    assert err_E < CONSERVATION_RTOL
    # Without the gyroscopic term the same run would not conserve R (J w + h_r).
    p_no_gyro = p.copy()
    p_no_gyro[P_GYRO] = 0.0
    _, err_H_no_gyro, _ = _run_rk4(s, p_no_gyro, healthy_power_W(airframe), 2_000, J, h_r_B)
    assert err_H_no_gyro > 1e-3


def test_free_fall_with_rotors_stopped_accelerates_down_at_g(airframe):
    p = pack_params(airframe, drag=False)
    s = hover_state(airframe)
    s[ROTOR_SPEED] = 0.0
    sd = plant_derivative(s, np.zeros(6), p)
    np.testing.assert_allclose(sd[VEL_B], [0.0, 0.0, airframe.gravity_m_s2], atol=1e-15)


def test_body_drag_opposes_velocity_on_every_axis(airframe, params):
    s = hover_state(airframe)
    u = np.full(6, airframe.hover_input_rad_s2)
    for axis in range(3):
        for v in (-3.0, 3.0):
            s1 = s.copy()
            s1[VEL_B.start + axis] = v
            acc = plant_derivative(s1, u, params)[VEL_B.start + axis]
            expected = -0.5 * airframe.air_density_kg_m3 * airframe.drag_area_frd_m2[axis] * v * abs(v)
            assert acc == pytest.approx(expected / airframe.total_mass_kg, rel=1e-9, abs=1e-12)


# ---- rotors -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rotor", range(6))
def test_spun_up_rotor_yaws_the_body_opposite_to_its_spin(airframe, params, rotor):
    """Spin +1 = clockwise from above = along +z_B; the reaction yaws the body about -s_i z_B."""
    s = hover_state(airframe)
    u = np.full(6, airframe.hover_input_rad_s2)
    extra = 20.0  # rad/s^2 above K n^2, within the torque cap and the power limit at n_h
    u[rotor] += extra
    spin = airframe.spin[rotor]
    sd = plant_derivative(s, u, params)
    assert sd[S_N1 + rotor] == pytest.approx(extra)  # the rotor spins up
    J_zz = airframe.inertia_kg_m2[2, 2]
    assert sd[12] == pytest.approx(-spin * airframe.rotor_spin_kg_m2 * extra / J_zz, rel=1e-12)
    traj = simulate_hold(s, u, healthy_power_W(airframe), params, DT_S, 500)
    assert np.sign(traj[-1, 12]) == -spin  # body yaw rate after 0.5 s
    assert traj[-1, S_N1 + rotor] > airframe.hover_speed_rad_s


def _moments_from_first_principles(airframe, n: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Sum of r_i x (0, 0, -k_T n_i^2) plus the torque reactions -I_p s_i u_i e_z, N m (FRD)."""
    M = np.zeros(3)
    for r, ni, ui, si in zip(airframe.rotor_positions_m, n, u, airframe.spin, strict=True):
        M += np.cross(r, [0.0, 0.0, -airframe.thrust_coefficient_N_s2 * ni**2])
        M[2] -= airframe.rotor_spin_kg_m2 * si * ui
    return M


def test_at_the_healthy_trim_all_moments_vanish_and_f_is_zero(airframe, params, healthy_trim):
    n = healthy_trim.rotor_speeds_rad_s
    M = _moments_from_first_principles(airframe, n, healthy_trim.u0)
    np.testing.assert_allclose(M, 0.0, atol=1e-9)
    thrust_N = airframe.thrust_coefficient_N_s2 * np.sum(n**2)
    assert thrust_N == pytest.approx(airframe.total_mass_kg * airframe.gravity_m_s2, rel=1e-14)
    sd = plant_derivative(hover_state(airframe), healthy_trim.u0, params)
    assert np.max(np.abs(sd)) < 1e-12
    assert np.max(np.abs(design_derivative(healthy_trim.x0, healthy_trim.u0, params))) < 1e-12


@pytest.mark.parametrize(("motor", "power"), [(1, 0.33), (4, 0.33), (2, 0.66)])
def test_at_a_failure_trim_all_moments_vanish(airframe, params, motor, power):
    t = trim(airframe, motor, power)
    M = _moments_from_first_principles(airframe, t.rotor_speeds_rad_s, t.u0)
    np.testing.assert_allclose(M, 0.0, atol=1e-6)  # N m, against moments of order 1e4 N m per rotor
    s = design_to_plant(t.x0)
    assert np.max(np.abs(plant_derivative(s, t.u0, params)[VEL_B.start:])) < 1e-8


# ---- ESC limit, eq. (13)-(14) ---------------------------------------------------------------------------


def test_input_limit_is_power_limited_above_the_corner_speed_and_torque_capped_below(airframe, params):
    Ip = airframe.rotor_spin_kg_m2
    u_cap = airframe.torque_cap_input_rad_s2
    for p_avail in (2.0 * airframe.hover_power_W, 0.33 * airframe.hover_power_W):
        corner = p_avail / (Ip * u_cap)
        n = np.array([0.0, 0.5 * corner, 0.999 * corner, 1.001 * corner, 1.5 * corner, 3.0 * corner])
        umax = input_limit(n, np.full(6, p_avail), params)
        np.testing.assert_array_equal(umax[:3], u_cap)
        np.testing.assert_allclose(umax[3:], p_avail / (Ip * n[3:]), rtol=1e-15)
        # Eq. (14) is continuous at the corner.
        assert umax[3] == pytest.approx(u_cap, rel=2e-3)
    # Healthy motors (2 P_h, cap 2 u_h): the corner is exactly the hover speed.
    corner_healthy = 2.0 * airframe.hover_power_W / (Ip * u_cap)
    assert corner_healthy == pytest.approx(airframe.hover_speed_rad_s, rel=1e-12)


def test_input_limit_is_zero_with_zero_available_power_at_any_speed(params):
    umax = input_limit(np.array([0.0, 1.0, 50.0, 100.7, 150.0, 300.0]), np.zeros(6), params)
    np.testing.assert_array_equal(umax, 0.0)


def test_esc_clips_commands_to_zero_and_to_u_max(airframe, params):
    n = np.full(6, airframe.hover_speed_rad_s)
    p_avail = healthy_power_W(airframe)
    p_avail[0] = 0.33 * airframe.hover_power_W
    umax = input_limit(n, p_avail, params)
    cmd = np.array([500.0, -5.0, 50.0, 1e6, 0.0, 87.0])
    applied = esc_apply(cmd, n, p_avail, params)
    np.testing.assert_array_equal(applied, [umax[0], 0.0, 50.0, umax[3], 0.0, 87.0])
    assert umax[0] == pytest.approx(0.33 * airframe.hover_input_rad_s2, rel=1e-12)  # r u_h at n_h


def test_failure_drops_available_power_instantly_or_along_a_ramp(airframe):
    P_h = airframe.hover_power_W
    peak = airframe.peak_power_ratio * P_h
    step = (MotorFailure(motor=2, power=0.33, at_s=1.0),)
    np.testing.assert_array_equal(available_power_W(airframe, step, 0.999), np.full(6, peak))
    after = available_power_W(airframe, step, 1.0)
    assert after[1] == pytest.approx(0.33 * P_h)
    np.testing.assert_array_equal(np.delete(after, 1), peak)
    ramp = (MotorFailure(motor=2, power=0.33, at_s=1.0, ramp_s=0.5),)
    assert available_power_W(airframe, ramp, 1.25)[1] == pytest.approx(0.5 * (peak + 0.33 * P_h))
    assert available_power_W(airframe, ramp, 2.0)[1] == pytest.approx(0.33 * P_h)


@pytest.mark.parametrize("power", [0.66, 0.33])
def test_power_limited_rotor_decays_along_eq12_to_n_h_times_cube_root_of_r(airframe, params, power):
    """Inputs held at u_h, motor 1 left with r P_h: n -> n_h r^(1/3) (eq. 12 meets eq. 14)."""
    n_h = airframe.hover_speed_rad_s
    K = airframe.resistant_coefficient_1_rad
    Ip = airframe.rotor_spin_kg_m2
    p_avail = available_power_W(airframe, (MotorFailure(1, power),), 0.0)
    u_hold = np.full(6, airframe.hover_input_rad_s2)
    traj = simulate_hold(hover_state(airframe), u_hold, p_avail, params, DT_S, 10_000)
    n_fail = traj[:, S_N1]
    # Linearized about n_f the decay rate is 3 K n_f (1.8 1/s at r = 0.33): after 10 s the remaining
    # gap is about 30 rad/s x exp(-18) = 5e-7 rad/s.
    assert n_fail[-1] == pytest.approx(n_h * power ** (1.0 / 3.0), rel=1e-7)
    assert np.all(np.diff(n_fail) <= 0.0)  # monotone decay

    # The path is eq. (12) with u = min(u_h, r P_h / (I_p n)), solved independently.
    def ndot(_t, n):
        return [-K * n[0] ** 2 + min(airframe.hover_input_rad_s2, power * airframe.hover_power_W / (Ip * n[0]))]

    times_s = np.array([0.1, 0.5, 1.0, 2.0, 5.0])
    ref = solve_ivp(ndot, (0.0, 5.0), [n_h], t_eval=times_s, rtol=1e-12, atol=1e-10, method="DOP853")
    np.testing.assert_allclose(n_fail[np.round(times_s / DT_S).astype(int)], ref.y[0], rtol=1e-9)


# ---- complex-step support ----------------------------------------------------------------------------


def test_complex_and_float_design_derivative_agree(params):
    rng = np.random.default_rng(SEED + 1)
    for _ in range(50):
        x = rng.normal(0.0, 1.0, 18)
        x[X_ROTOR] = rng.uniform(0.0, 150.0, N_ROTORS)
        u = rng.uniform(0.0, 150.0, 6)
        f_real = design_derivative(x, u, params)
        f_cplx = design_derivative(x.astype(complex), u.astype(complex), params)
        assert f_cplx.dtype == np.complex128
        np.testing.assert_allclose(f_cplx.real, f_real, rtol=1e-14, atol=1e-14)
        np.testing.assert_array_equal(f_cplx.imag, 0.0)
        # One complex-step directional derivative against a central difference.
        d = rng.normal(size=18)
        h = 1e-30
        cs = design_derivative(x + 1j * h * d, u.astype(complex), params).imag / h
        eps = 1e-6
        fd = (design_derivative(x + eps * d, u, params) - design_derivative(x - eps * d, u, params)) / (2 * eps)
        np.testing.assert_allclose(cs, fd, rtol=1e-5, atol=1e-6)
