"""Linearization (complex step vs finite differences), exact ZOH, and the LPV family (eq. 1-5)."""

from __future__ import annotations

import numpy as np
import pytest

from evtol.dynamics import rk4_step
from evtol.frames import X_N1, X_ROTOR, X_VZ, design_to_plant, plant_to_design
from evtol.linearize import LinearModel, discretize_zoh, jacobians, jacobians_fd
from evtol.lpv import RHO_GRID, build_family, power_of_rho, rho_from_speed
from evtol.messages import N_ROTORS
from evtol.trim import trim

DT_S = 1e-3


@pytest.fixture(scope="module")
def trims(airframe):
    return {
        "healthy": trim(airframe, None, 1.0),
        "motor1_33": trim(airframe, 1, 0.33),
        "motor1_0": trim(airframe, 1, 0.0),
        "motor4_66": trim(airframe, 4, 0.66),
    }


# ---- Jacobians and ZOH --------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["healthy", "motor1_33", "motor1_0", "motor4_66"])
def test_complex_step_jacobians_agree_with_central_finite_differences(params, trims, case):
    t = trims[case]
    Ac, Bc = jacobians(t.x0, t.u0, params)
    Af, Bf = jacobians_fd(t.x0, t.u0, params)
    assert Ac.shape == (18, 18) and Bc.shape == (18, 6)
    # Largest entries are O(10) (g, rotor terms); FD truncation and round-off measured <= 1.6e-9.
    np.testing.assert_allclose(Ac, Af, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(Bc, Bf, rtol=1e-6, atol=1e-8)
    assert np.count_nonzero(Ac) > 20  # not trivially zero


def test_jacobians_have_the_expected_physical_entries_at_hover(airframe, params, trims):
    Ac, Bc = jacobians(trims["healthy"].x0, trims["healthy"].u0, params)
    K, n_h = airframe.resistant_coefficient_1_rad, airframe.hover_speed_rad_s
    np.testing.assert_allclose(np.diag(Ac)[X_ROTOR], -2 * K * n_h, rtol=1e-12)  # d(ndot)/dn of eq. (12)
    np.testing.assert_allclose(Bc[X_ROTOR], np.eye(N_ROTORS), atol=1e-15)  # d(ndot)/du = 1
    # Thrust: d(Vz up)/dn_i = 2 k_T n_h / m for every rotor.
    np.testing.assert_allclose(
        Ac[X_VZ, X_ROTOR], 2 * airframe.thrust_coefficient_N_s2 * n_h / airframe.total_mass_kg, rtol=1e-12
    )


def _fine_step_zoh(Ac: np.ndarray, Bc: np.ndarray, dt_s: float, n_sub: int = 200):
    """Integrate Phi' = Ac Phi, Gamma' = Ac Gamma + Bc from (I, 0) over dt_s with RK4 substeps."""
    n = Ac.shape[0]
    Phi, Gam = np.eye(n), np.zeros_like(Bc)
    h = dt_s / n_sub
    for _ in range(n_sub):

        def f(P, G):
            return Ac @ P, Ac @ G + Bc

        k1 = f(Phi, Gam)
        k2 = f(Phi + 0.5 * h * k1[0], Gam + 0.5 * h * k1[1])
        k3 = f(Phi + 0.5 * h * k2[0], Gam + 0.5 * h * k2[1])
        k4 = f(Phi + h * k3[0], Gam + h * k3[1])
        Phi = Phi + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        Gam = Gam + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return Phi, Gam


@pytest.mark.parametrize("case", ["healthy", "motor1_33"])
def test_zoh_discretization_matches_fine_step_integration_of_the_linear_ode(params, trims, case):
    t = trims[case]
    Ac, Bc = jacobians(t.x0, t.u0, params)
    A, B = discretize_zoh(Ac, Bc, DT_S)
    Phi, Gam = _fine_step_zoh(Ac, Bc, DT_S)
    np.testing.assert_allclose(A, Phi, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(B, Gam, rtol=1e-12, atol=1e-16)
    # And it is not Euler: B differs from Bc dt at second order.
    assert np.max(np.abs(B - Bc * DT_S)) > 1e-9


def test_discrete_model_predicts_the_nonlinear_plant_for_a_small_input_step(airframe, params, family_motor1):
    """100 steps (0.1 s) of du = 1 rad/s^2 on rotor 2 at the rho = 3 trim: linear vs nonlinear RK4."""
    i = 2  # rho = 3
    A, B, x0, u0 = family_motor1.A[i], family_motor1.B[i], family_motor1.x0[i], family_motor1.u0[i]
    du = np.zeros(6)
    du[1] = 1.0
    p_avail = np.full(6, 1e9)  # no ESC limit: compare the models, not the constraint
    s = design_to_plant(x0)
    dx = np.zeros(18)
    for _ in range(100):
        s = rk4_step(s, u0 + du, p_avail, params, DT_S)
        dx = A @ dx + B @ du
    dx_nl = plant_to_design(s) - x0
    scale = np.maximum(np.abs(dx_nl), 1e-9)
    assert np.max(np.abs(dx - dx_nl) / scale) < 0.01
    assert abs(dx_nl[X_N1 + 1]) > 0.05  # rotor 2 really moved (~0.1 rad/s)


# ---- the family -----------------------------------------------------------------------------------------


def test_family_has_four_models_at_rho_1_to_4_with_the_documented_shapes(family_motor1):
    f = family_motor1
    np.testing.assert_array_equal(f.rho_grid, RHO_GRID)
    assert f.A.shape == (4, 18, 18) and f.B.shape == (4, 18, 6)
    assert f.x0.shape == (4, 18) and f.u0.shape == (4, 6)
    assert f.motor == 1 and f.dt_s == DT_S
    assert isinstance(LinearModel(f.A[0], f.B[0], f.x0[0], f.u0[0], f.dt_s).C, np.ndarray)


def test_grid_point_rho_i_is_the_trim_whose_failed_rotor_speed_maps_to_rho_i(airframe, params, family_motor1):
    n_h = airframe.hover_speed_rad_s
    for i, rho in enumerate(RHO_GRID):
        r = power_of_rho(rho)
        n_fail = family_motor1.x0[i, X_N1]
        assert n_fail == pytest.approx(n_h * r ** (1.0 / 3.0), abs=1e-12)
        assert rho_from_speed(n_fail, n_h) == (pytest.approx(rho, abs=1e-12), False)
        t = trim(airframe, 1, r)
        A, B = discretize_zoh(*jacobians(t.x0, t.u0, params), DT_S)
        np.testing.assert_array_equal(family_motor1.A[i], A)
        np.testing.assert_array_equal(family_motor1.B[i], B)
    # Grid points 2 and 3 are r = 2/3 and 1/3: failed rotor at 88.0 and 69.8 rad/s (Table 2: 87.7, 69.6
    # at r = 0.66, 0.33, i.e. rho = 2.02 and 3.01).
    assert family_motor1.x0[1, X_N1] == pytest.approx(87.97, abs=0.01)
    assert family_motor1.x0[2, X_N1] == pytest.approx(69.82, abs=0.01)


def test_healthy_grid_point_is_the_same_model_for_every_failed_motor(family_motor1, family_motor4):
    np.testing.assert_allclose(family_motor1.A[0], family_motor4.A[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(family_motor1.x0[0], family_motor4.x0[0], rtol=1e-9, atol=1e-9)


def test_interpolated_model_equals_the_grid_model_exactly_at_rho_i(family_motor1):
    f = family_motor1
    for i, rho in enumerate(RHO_GRID):
        m = f.evaluate(rho)
        assert m.rho == rho and not m.clamped
        np.testing.assert_array_equal(m.A, f.A[i])
        np.testing.assert_array_equal(m.B, f.B[i])
        np.testing.assert_array_equal(m.x0, f.x0[i])
        np.testing.assert_array_equal(m.u0, f.u0[i])


@pytest.mark.parametrize("rho", [2.0, 3.0])
def test_interpolated_model_is_continuous_at_interior_grid_points(family_motor1, rho):
    f = family_motor1
    eps = 1e-9
    at, left, right = f.evaluate(rho), f.evaluate(rho - eps), f.evaluate(rho + eps)
    for name in ("A", "B", "x0", "u0"):
        grid = getattr(f, name)
        slope = np.max(np.abs(np.diff(grid, axis=0)))  # largest change per unit rho
        tol = 2 * eps * slope + 1e-14 * np.max(np.abs(grid))
        np.testing.assert_allclose(getattr(left, name), getattr(at, name), rtol=0, atol=tol)
        np.testing.assert_allclose(getattr(right, name), getattr(at, name), rtol=0, atol=tol)


@pytest.mark.parametrize("i", [0, 1, 2])
def test_interpolated_model_is_affine_in_rho_between_neighbours(family_motor1, i):
    """Eq. (4): M(rho) = M_i + (rho - rho_i)(M_{i+1} - M_i) for rho in [rho_i, rho_{i+1}]."""
    f = family_motor1
    for w in (0.1, 0.25, 0.5, 0.9):
        m = f.evaluate(RHO_GRID[i] + w)
        for name in ("A", "B", "x0", "u0"):
            grid = getattr(f, name)
            expected = grid[i] + w * (grid[i + 1] - grid[i])
            np.testing.assert_allclose(getattr(m, name), expected, rtol=1e-13, atol=1e-13 * np.max(np.abs(grid)))
    # Midpoint is the average of two symmetric points: linear, not just interpolating.
    lo, mid, hi = (f.evaluate(RHO_GRID[i] + w) for w in (0.25, 0.5, 0.75))
    np.testing.assert_allclose(mid.A, 0.5 * (lo.A + hi.A), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(mid.u0, 0.5 * (lo.u0 + hi.u0), rtol=1e-13)


@pytest.mark.parametrize(
    ("rho", "expected_rho", "grid_index"),
    # Non-finite rho (nan, +-inf) falls back to the healthy model, as rho_from_speed does.
    [(0.5, 1.0, 0), (-10.0, 1.0, 0), (4.2, 4.0, 3), (100.0, 4.0, 3), (float("nan"), 1.0, 0), (float("inf"), 1.0, 0)],
)
def test_rho_outside_1_to_4_is_clamped_and_reported(family_motor1, rho, expected_rho, grid_index):
    m = family_motor1.evaluate(rho)
    assert m.clamped is True
    assert m.rho == expected_rho
    np.testing.assert_array_equal(m.A, family_motor1.A[grid_index])
    np.testing.assert_array_equal(m.u0, family_motor1.u0[grid_index])


def test_rho_inside_the_grid_is_not_reported_as_clamped(family_motor1):
    for rho in (1.0, 1.5, 2.02, 3.01, 4.0):
        assert family_motor1.evaluate(rho).clamped is False


@pytest.mark.parametrize("r", [1.0, 0.66, 0.5, 0.33, 0.1, 0.0])
def test_rho_from_speed_at_the_power_limited_speed_is_1_plus_3_times_1_minus_r(airframe, r):
    n_h = airframe.hover_speed_rad_s
    rho, clamped = rho_from_speed(n_h * r ** (1.0 / 3.0), n_h)
    assert rho == pytest.approx(1.0 + 3.0 * (1.0 - r), abs=1e-12)
    assert clamped is False
    assert power_of_rho(rho) == pytest.approx(r, abs=1e-12)


def test_rho_from_speed_clamps_overspeed_and_nonsense(airframe):
    n_h = airframe.hover_speed_rad_s
    assert rho_from_speed(1.1 * n_h, n_h) == (1.0, True)  # rotor above hover speed (healthy transient)
    assert rho_from_speed(-5.0, n_h) == (4.0, True)
    assert rho_from_speed(float("nan"), n_h) == (1.0, True)


def test_build_family_refuses_a_bad_motor(airframe):
    with pytest.raises(ValueError, match="motor"):
        build_family(airframe, 7)
