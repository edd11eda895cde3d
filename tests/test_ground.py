"""Landing-gear ground contact (evtol.dynamics) and the plant's ground start (sitl.plant_core).

Numbers from the packaged airframe: four contact points 1.5 m below the CG, k = 1.4e5 N/m and
c = 1.2e4 N s/m each, mu = 0.5, v_slip = 0.01 m/s; static deflection m g / (4 k) = 3.97 cm, heave
natural frequency sqrt(4 k / m) = 15.7 rad/s, damping ratio 4 c / (2 sqrt(4 k m)) = 0.67.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evtol.dynamics import (
    N_GEAR,
    P_GROUND,
    gear_loads,
    ground_state,
    hover_state,
    pack_params,
    plant_derivative,
    simulate_hold,
    static_gear_deflection_m,
)
from evtol.frames import POS_N, QUAT_NB, RATE_B, VEL_B, euler_to_quat
from sitl.plant_core import LpvPlant, NonlinearPlant, PlantConfig

DT_S = 1e-3


@pytest.fixture(scope="module")
def ground_params(airframe):
    return pack_params(airframe, ground=True)


@pytest.fixture(scope="module")
def peak_power(airframe):
    return np.full(6, airframe.peak_power_ratio * airframe.hover_power_W)


def test_static_deflection_is_m_g_over_4k_and_the_gear_carries_the_weight(airframe, ground_params):
    s = ground_state(airframe)
    d_s = static_gear_deflection_m(airframe)
    weight_N = airframe.total_mass_kg * airframe.gravity_m_s2
    assert d_s == pytest.approx(weight_N / (4 * airframe.gear_stiffness_N_m), rel=1e-15)
    assert 0.02 < d_s < 0.06  # "a few cm" (3.97 cm)
    loads = gear_loads(s, ground_params)
    np.testing.assert_allclose(loads[:, 0], d_s, rtol=1e-12)
    assert loads[:, 1].sum() == pytest.approx(weight_N, rel=1e-12)
    # The CG sits gear height minus the deflection above the ground plane z_N = 0.
    assert -s[2] == pytest.approx(airframe.gear_height_m - d_s, rel=1e-15)
    sd = plant_derivative(s, np.zeros(6), ground_params)
    assert np.max(np.abs(sd)) < 1e-12


def test_gear_modes_are_slow_against_the_1ms_rk4_step_and_damped(airframe):
    m = airframe.total_mass_kg
    k = airframe.gear_stiffness_N_m
    c = airframe.gear_damping_N_s_m
    omega_heave = math.sqrt(N_GEAR * k / m)
    zeta = N_GEAR * c / (2 * math.sqrt(N_GEAR * k * m))
    assert omega_heave == pytest.approx(15.7, abs=0.05)
    assert 0.5 <= zeta <= 1.0
    # RK4 is stable for |lambda| dt < 2.78; the gear's fastest (friction) rate is mu g / v_slip
    # combined with the pitch lever of the contact points.
    J = airframe.inertia_kg_m2
    r = airframe.gear_points_m
    friction_rate = (airframe.gear_friction_coefficient * m * airframe.gravity_m_s2 / airframe.gear_slip_speed_m_s
                     * (1 / m + r[0, 2] ** 2 / min(J[0, 0], J[1, 1])))
    assert omega_heave * DT_S < 0.02 and friction_rate * DT_S < 1.0


def test_sitting_still_with_rotors_off_for_10s_does_not_drift(airframe, ground_params, peak_power):
    s0 = ground_state(airframe)
    traj = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S, 10_000)
    assert np.max(np.abs(traj[:, POS_N] - s0[POS_N])) < 1e-12
    assert np.max(np.abs(traj[:, VEL_B])) < 1e-12 and np.max(np.abs(traj[:, RATE_B])) < 1e-12
    np.testing.assert_array_equal(traj[-1, QUAT_NB], s0[QUAT_NB])


def test_drop_from_half_a_metre_settles_without_bouncing_off(airframe, ground_params, peak_power):
    s0 = ground_state(airframe)
    s0[2] -= 0.5  # gear 0.5 m above the ground
    traj = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S, 5_000)
    pen = np.array([gear_loads(s, ground_params)[:, 0].min() for s in traj])
    first = int(np.argmax(pen > 0))
    assert first > 0
    impact_m_s = traj[first, 5]
    assert impact_m_s == pytest.approx(math.sqrt(2 * airframe.gravity_m_s2 * 0.5), rel=0.06)  # 2.96 m/s (drag)
    # Once down it stays down: every contact point keeps penetrating (measured minimum 1.7 mm).
    assert pen[first:].min() > 0.0
    # Settled at the static equilibrium within 5 s.
    np.testing.assert_allclose(traj[-1, 2], ground_state(airframe)[2], atol=1e-6)
    assert np.max(np.abs(traj[-1, VEL_B])) < 1e-5


def test_drop_converges_with_the_step_size(airframe, ground_params, peak_power):
    s0 = ground_state(airframe)
    s0[2] -= 0.5
    coarse = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S, 1_000)
    fine = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S / 10, 10_000)[::10]
    # The contact onset is not smooth (one-sided force), so RK4 is first-order across it; still
    # within a few tenths of a millimetre of a 10x finer step over the whole impact.
    assert np.max(np.abs(coarse[:, 2] - fine[:, 2])) < 5e-4
    assert np.max(np.abs(coarse[:, 5] - fine[:, 5])) < 5e-2


def test_sliding_friction_is_coulomb_and_stops_the_vehicle(airframe, ground_params, peak_power):
    s0 = ground_state(airframe)
    s0[3] = 1.0  # sliding forward at 1 m/s on the static gear
    sd = plant_derivative(s0, np.zeros(6), ground_params)
    mu_g = airframe.gear_friction_coefficient * airframe.gravity_m_s2
    drag_m_s2 = 0.5 * airframe.air_density_kg_m3 * airframe.drag_area_frd_m2[0] / airframe.total_mass_kg
    assert sd[3] == pytest.approx(-mu_g - drag_m_s2, rel=1e-12)  # -mu (sum N) / m with sum N = m g
    assert sd[11] < 0  # friction below the CG pitches the nose down
    traj = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S, 2_000)
    # Stops within the rigid-body Coulomb distance v^2 / (2 mu g) = 0.102 m, a little short of it
    # (measured 0.091 m) because the nose-down rocking loads the front gear and takes energy.
    coulomb_m = 1.0 / (2 * mu_g)
    assert 0.8 * coulomb_m < traj[-1, 0] < coulomb_m
    assert np.max(np.abs(traj[-1, VEL_B])) < 1e-4 and np.max(np.abs(traj[-1, RATE_B])) < 1e-4


def test_tilted_drop_with_forward_speed_settles_level_and_keeps_its_heading(airframe, ground_params, peak_power):
    s0 = ground_state(airframe)
    s0[2] -= 0.5
    q = np.empty(4)
    euler_to_quat(0.05, 0.08, 0.3, q)
    s0[QUAT_NB] = q
    s0[3] = 0.5
    traj = simulate_hold(s0, np.zeros(6), peak_power, ground_params, DT_S, 10_000)
    end = traj[-1]
    np.testing.assert_allclose(end[2], ground_state(airframe)[2], atol=1e-6)
    qw, qx, qy, qz = end[QUAT_NB]
    assert abs(qx) < 1e-6 and abs(qy) < 1e-6  # level
    yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy ** 2 + qz ** 2))
    assert yaw == pytest.approx(0.3, abs=0.02)
    assert np.max(np.abs(end[VEL_B])) < 1e-6 and np.max(np.abs(end[RATE_B])) < 1e-6


def test_contact_forces_are_zero_above_the_ground_so_the_hover_model_is_unchanged(airframe, ground_params, params):
    assert params[P_GROUND] == 0.0 and ground_params[P_GROUND] == 1.0
    u = np.full(6, airframe.hover_input_rad_s2)
    for altitude_m in (airframe.gear_height_m + 1e-6, 10.0, 100.0):
        s = hover_state(airframe, altitude_m)
        s[VEL_B] = (0.3, -0.2, 0.5)
        s[RATE_B] = (0.01, -0.02, 0.03)
        np.testing.assert_array_equal(plant_derivative(s, u, ground_params), plant_derivative(s, u, params))
        assert np.all(gear_loads(s, ground_params)[:, 1] == 0.0)


def test_ground_contact_switch_off_lets_the_vehicle_fall_through(airframe, peak_power):
    p_off = pack_params(airframe.replace(ground_contact=0), ground=True)
    assert p_off[P_GROUND] == 0.0
    sd = plant_derivative(ground_state(airframe), np.zeros(6), p_off)
    assert sd[5] == pytest.approx(airframe.gravity_m_s2, rel=1e-12)


def test_contact_derivative_is_complex_step_exact(airframe, ground_params):
    s = ground_state(airframe)
    s[VEL_B] = (0.2, -0.1, 0.3)  # sliding and sinking: both friction branches' regions
    s[RATE_B] = (0.01, 0.02, -0.01)
    u = np.zeros(6)
    h = 1e-30
    for j in (2, 3, 5, 11):
        sc = s.astype(complex)
        sc[j] += 1j * h
        d_cs = plant_derivative(sc, u.astype(complex), ground_params).imag / h
        e = np.zeros(19)
        e[j] = 1e-7
        d_fd = (plant_derivative(s + e, u, ground_params) - plant_derivative(s - e, u, ground_params)) / 2e-7
        np.testing.assert_allclose(d_cs, d_fd, rtol=1e-5, atol=1e-3)


# ---- the plant's ground start --------------------------------------------------------------------


def test_ground_start_sits_on_the_gear_rotors_stopped_and_stays_there(airframe):
    pl = NonlinearPlant(PlantConfig(airframe=airframe, on_ground=True))
    assert pl.config.has_ground
    np.testing.assert_array_equal(pl.s, ground_state(airframe))
    np.testing.assert_array_equal(pl.rotor_speeds(), np.zeros(6))
    g = pl.gear_loads()
    assert g.weight_on_wheels
    assert g.normal_force_N.sum() == pytest.approx(airframe.total_mass_kg * airframe.gravity_m_s2, rel=1e-12)
    x0 = pl.design_state()
    for _ in range(2_000):
        pl.step(np.zeros(6))
    np.testing.assert_allclose(pl.design_state(), x0, atol=1e-12)
    t = pl.telemetry()
    np.testing.assert_array_equal(t.power_W, np.zeros(6))


def test_air_start_is_still_the_default_and_has_no_ground(airframe):
    pl = NonlinearPlant(PlantConfig(airframe=airframe))
    assert not pl.config.has_ground
    np.testing.assert_array_equal(pl.s, hover_state(airframe, 0.0))
    assert not pl.gear_loads().weight_on_wheels
    high = NonlinearPlant(PlantConfig(airframe=airframe, altitude_m=20.0, ground=True))
    assert high.config.has_ground and not high.gear_loads().weight_on_wheels
    np.testing.assert_array_equal(high.s, hover_state(airframe, 20.0))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"on_ground": True, "altitude_m": 5.0}, "air start"),
        ({"on_ground": True, "pitch_rate_rad_s": 0.01}, "air start"),
        ({"on_ground": True, "ground": False}, "ground"),
        ({"altitude_m": 1.0, "ground": True}, "under the ground"),
        ({"on_ground": 1}, "bool"),
    ],
)
def test_inconsistent_start_is_refused(airframe, kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlantConfig(airframe=airframe, **kwargs)


def test_lpv_plant_refuses_a_ground(airframe):
    with pytest.raises(ValueError, match="ground"):
        LpvPlant(PlantConfig(airframe=airframe, on_ground=True))
