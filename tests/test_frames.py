"""Frames: plant state <-> Table 3 design vector, rotations, and Table 4's signs in our frame.

The reference-compensation tests use the real dynamics (evtol.dynamics.design_derivative), so a sign
error anywhere in the frame map, the Euler kinematics or the force model makes them fail.
"""

from __future__ import annotations

import numpy as np
import pytest

from evtol.dynamics import design_derivative, plant_derivative
from evtol.frames import (
    N_DESIGN_STATES,
    POS_N,
    QUAT_NB,
    RATE_B,
    ROTOR_SPEED,
    S_QW,
    VEL_B,
    X_DX,
    X_DY,
    X_DZ,
    X_PITCH,
    X_PITCH_RATE,
    X_ROLL,
    X_ROLL_RATE,
    X_ROTOR,
    X_VX,
    X_VY,
    X_VZ,
    X_YAW,
    X_YAW_RATE,
    design_to_plant,
    euler_to_quat,
    plant_rate_to_design,
    plant_to_design,
    quat_to_dcm,
    quat_to_euler,
)
from evtol.linearize import jacobians
from evtol.messages import N_ROTORS

SEED = 20240611

# Table 4, eq. (15): x3_ref = a16 x12, x4_ref = a22 x2 + a24 x8, x5_ref = a31 x1 + a33 x7, x6_ref = a45 x9.
A16, A22, A24, A31, A33, A45 = -0.3, 0.1, -1.5, -0.1, -1.5, -1.0


def _random_design_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """n design vectors (n, 18) away from the Euler singularity (|pitch| <= 1.4 rad)."""
    x = rng.normal(0.0, 3.0, size=(n, N_DESIGN_STATES))
    x[:, X_ROLL] = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, n)
    x[:, X_PITCH] = rng.uniform(-1.4, 1.4, n)
    x[:, X_YAW] = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, n)
    x[:, X_ROTOR] = rng.uniform(0.0, 150.0, size=(n, N_ROTORS))
    return x


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _quat(roll, pitch, yaw):
    q = np.empty(4)
    euler_to_quat(roll, pitch, yaw, q)
    return q


# ---- round trips ---------------------------------------------------------------------------------


def test_design_to_plant_to_design_round_trip_for_random_nonsingular_states():
    rng = np.random.default_rng(SEED)
    for x in _random_design_states(rng, 300):
        s = design_to_plant(x)
        assert s.shape == (19,)
        assert np.linalg.norm(s[QUAT_NB]) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(plant_to_design(s), x, rtol=0, atol=1e-12)


def test_plant_to_design_to_plant_round_trip_for_random_unit_quaternions():
    rng = np.random.default_rng(SEED + 1)
    for _ in range(300):
        s = rng.normal(0.0, 3.0, 19)
        q = rng.normal(size=4)
        s[QUAT_NB] = q / np.linalg.norm(q)
        qw, qx, qy, qz = s[QUAT_NB]
        if abs(2 * (qw * qy - qz * qx)) > np.sin(1.4):  # skip near gimbal lock
            continue
        back = design_to_plant(plant_to_design(s))
        sign = np.sign(back[QUAT_NB] @ s[QUAT_NB])  # q and -q are the same attitude
        np.testing.assert_allclose(back[QUAT_NB] * sign, s[QUAT_NB], atol=1e-12)
        np.testing.assert_allclose(np.delete(back, QUAT_NB), np.delete(s, QUAT_NB), atol=1e-12)


def test_euler_to_quaternion_to_euler_round_trip():
    rng = np.random.default_rng(SEED + 2)
    for _ in range(500):
        roll, yaw = rng.uniform(-np.pi + 1e-6, np.pi - 1e-6, 2)
        pitch = rng.uniform(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
        back = quat_to_euler(_quat(roll, pitch, yaw))
        np.testing.assert_allclose(back, (roll, pitch, yaw), atol=1e-9)


def test_quaternion_is_hamilton_body_to_ned_with_zyx_euler_angles():
    rng = np.random.default_rng(SEED + 3)
    for _ in range(100):
        roll, pitch, yaw = rng.uniform(-1.5, 1.5, 3)
        R = quat_to_dcm(_quat(roll, pitch, yaw))
        np.testing.assert_allclose(R, _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll), atol=1e-14)
    # Pure yaw of +90 deg: body x (forward) points east.
    R = quat_to_dcm(_quat(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


# ---- the Table 3 map, element by element -----------------------------------------------------------


def test_table3_map_places_each_plant_quantity_at_the_paper_index():
    s = np.zeros(19)
    s[S_QW] = 1.0
    s[POS_N] = (10.0, 20.0, -30.0)  # 10 m north, 20 m east, 30 m up
    s[VEL_B] = (1.0, 2.0, 3.0)  # forward, right, down (m/s)
    s[RATE_B] = (0.1, 0.2, 0.3)  # p (roll), q (pitch), r (yaw) rad/s
    s[ROTOR_SPEED] = np.arange(1.0, 7.0)
    x = plant_to_design(s)
    assert x[X_VX] == 2.0  # lateral (right)
    assert x[X_VY] == 1.0  # longitudinal (forward)
    assert x[X_VZ] == -3.0  # vertical (up)
    assert x[X_PITCH_RATE] == 0.2
    assert x[X_ROLL_RATE] == 0.1
    assert x[X_YAW_RATE] == 0.3  # minus the paper's theta_z rate: nose right positive
    assert (x[X_DX], x[X_DY], x[X_DZ]) == (20.0, 10.0, 30.0)
    np.testing.assert_array_equal(x[X_ROTOR], np.arange(1.0, 7.0))


def test_plant_rate_to_design_is_the_time_derivative_of_plant_to_design(params):
    """xdot from plant_rate_to_design equals d/dt plant_to_design(s(t)) (central difference)."""
    rng = np.random.default_rng(SEED + 4)
    h = 1e-6
    for x in _random_design_states(rng, 20):
        x[X_PITCH] = np.clip(x[X_PITCH], -1.0, 1.0)
        s = design_to_plant(x)
        u = rng.uniform(0.0, 150.0, 6)
        sdot = plant_derivative(s, u, params)
        xd = plant_rate_to_design(x, sdot)
        fd = (plant_to_design(s + h * sdot) - plant_to_design(s - h * sdot)) / (2 * h)
        np.testing.assert_allclose(xd, fd, rtol=1e-6, atol=1e-6)


# ---- Table 4 / eq. (15) signs are stabilizing in our frame ---------------------------------------


def _perturbed(trim_x0: np.ndarray, index: int, value: float) -> np.ndarray:
    x = trim_x0.copy()
    x[index] = value
    return x


def test_nose_up_pitch_decelerates_forward_motion_and_right_roll_pushes_right(params, healthy_trim):
    x0, u0 = healthy_trim.x0, healthy_trim.u0
    # Pitch > 0 (nose up) at hover thrust: d(Vy)/dt < 0, about -g sin(theta).
    xd = design_derivative(_perturbed(x0, X_PITCH, 0.05), u0, params)
    assert xd[X_VY] == pytest.approx(-9.80665 * np.sin(0.05), rel=1e-6)
    # Roll > 0 (right wing down): d(Vx)/dt > 0 (drifts right), about +g sin(phi).
    xd = design_derivative(_perturbed(x0, X_ROLL, 0.05), u0, params)
    assert xd[X_VX] == pytest.approx(9.80665 * np.sin(0.05), rel=1e-6)
    # Each rate integrates into its own angle with a + sign, speeds into displacements.
    for rate, angle in ((X_PITCH_RATE, X_PITCH), (X_ROLL_RATE, X_ROLL), (X_YAW_RATE, X_YAW)):
        assert design_derivative(_perturbed(x0, rate, 0.01), u0, params)[angle] == pytest.approx(0.01)
    for speed, disp in ((X_VX, X_DX), (X_VY, X_DY), (X_VZ, X_DZ)):
        assert design_derivative(_perturbed(x0, speed, 0.5), u0, params)[disp] == pytest.approx(0.5)


def test_table4_pitch_channel_signs_positive_angle_gives_negative_rate_reference():
    # a24 = -1.5: a nose-up pitch asks for a nose-down pitch rate; a22 = +0.1: forward speed asks
    # for nose-up (decelerating) pitch rate.
    assert A24 * 0.05 < 0
    assert A22 * 1.0 > 0
    assert A33 * 0.05 < 0  # roll right -> roll-left rate reference
    assert A31 * 1.0 < 0  # moving right -> roll-left (decelerating) rate reference
    assert A45 * 0.1 < 0  # yawed right -> yaw-left rate reference
    assert A16 * 1.0 < 0  # above the reference altitude -> downward speed reference


def _reduced_closed_loop(Ac: np.ndarray) -> dict[str, np.ndarray]:
    """Linear closed loops with eq. (15) as an ideal rate/speed follower (x3..x6 = their references)."""
    longitudinal = np.array(
        [
            [0.0, Ac[X_VY, X_PITCH]],  # d(Vy)/dt from pitch, from the real dynamics
            [Ac[X_PITCH, X_PITCH_RATE] * A22, Ac[X_PITCH, X_PITCH_RATE] * A24],  # pitch' = q_ref
        ]
    )
    lateral = np.array(
        [
            [0.0, Ac[X_VX, X_ROLL]],
            [Ac[X_ROLL, X_ROLL_RATE] * A31, Ac[X_ROLL, X_ROLL_RATE] * A33],
        ]
    )
    yaw = np.array([[Ac[X_YAW, X_YAW_RATE] * A45]])
    vertical = np.array([[Ac[X_DZ, X_VZ] * A16]])
    return {"longitudinal": longitudinal, "lateral": lateral, "yaw": yaw, "vertical": vertical}


def test_table4_reference_compensation_is_stabilizing_on_the_linearized_model(params, healthy_trim):
    Ac, _ = jacobians(healthy_trim.x0, healthy_trim.u0, params)
    assert Ac[X_VY, X_PITCH] == pytest.approx(-9.80665, rel=1e-9)
    assert Ac[X_VX, X_ROLL] == pytest.approx(9.80665, rel=1e-9)
    for name, M in _reduced_closed_loop(Ac).items():
        eig = np.linalg.eigvals(M)
        assert np.all(eig.real < -0.25), (name, eig)
    # With the frame's pitch sign flipped the same gains would be unstable: the test can fail.
    flipped = Ac.copy()
    flipped[X_VY, X_PITCH] *= -1
    assert np.max(np.linalg.eigvals(_reduced_closed_loop(flipped)["longitudinal"]).real) > 0


def _follow_references(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[X_VZ] = A16 * x[X_DZ]
    x[X_PITCH_RATE] = A22 * x[X_VY] + A24 * x[X_PITCH]
    x[X_ROLL_RATE] = A31 * x[X_VX] + A33 * x[X_ROLL]
    x[X_YAW_RATE] = A45 * x[X_YAW]
    return x


def _simulate_ideal_rate_follower(x_init, u0, params, duration_s=30.0, dt_s=0.01) -> np.ndarray:
    """Nonlinear design model with x3..x6 slaved to eq. (15); RK4 on the remaining states."""
    free = [X_VX, X_VY, X_ROLL, X_PITCH, X_YAW, X_DX, X_DY, X_DZ]

    def f(x):
        xd = design_derivative(_follow_references(x), u0, params)
        out = np.zeros_like(x)
        out[free] = xd[free]
        return out

    x = x_init.copy()
    for _ in range(int(round(duration_s / dt_s))):
        k1 = f(x)
        k2 = f(x + 0.5 * dt_s * k1)
        k3 = f(x + 0.5 * dt_s * k2)
        k4 = f(x + dt_s * k3)
        x = x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return _follow_references(x)


@pytest.mark.parametrize(
    ("index", "value", "name"),
    [
        (X_VY, 1.0, "forward speed 1 m/s"),
        (X_PITCH, 0.05, "pitch 0.05 rad"),
        (X_VX, 1.0, "lateral speed 1 m/s"),
        (X_ROLL, 0.05, "roll 0.05 rad"),
        (X_YAW, 0.1, "yaw 0.1 rad"),
        (X_DZ, 1.0, "altitude +1 m"),
    ],
    ids=["forward_speed", "pitch", "lateral_speed", "roll", "yaw", "altitude"],
)
def test_initial_offset_decays_under_table4_compensation_with_an_ideal_rate_follower(
    params, healthy_trim, index, value, name
):
    x0, u0 = healthy_trim.x0, healthy_trim.u0
    x_end = _simulate_ideal_rate_follower(_perturbed(x0, index, value), u0, params)
    dx = x_end - x0
    # Speeds and attitude return to zero; the slowest mode (altitude, a16 = -0.3 1/s) decays as
    # exp(-9) in 30 s. Horizontal displacement is not fed back by eq. (15) and is not checked.
    for i in (X_VX, X_VY, X_VZ, X_ROLL, X_PITCH, X_YAW, X_PITCH_RATE, X_ROLL_RATE, X_YAW_RATE):
        assert abs(dx[i]) < 1e-3 * max(abs(value), 1.0), (name, i, dx[i])
    assert abs(dx[X_DZ]) < 1e-3, name
