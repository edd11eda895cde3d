"""Nonlinear six-rotor dynamics f(s, u, p) and the plant's fixed-step integrator.

Equations (docs/model.md has them written out with sources):

- Rotor spin, eq. (12): ndot_i = -K n_i^2 + u_i, u_i = motor torque / I_p (rad/s^2).
- Thrust T_i = k_T n_i^2 along -z_B at the hub r_i; body moment r_i x (0, 0, -T_i).
- Yaw about z_B (s_i = +1 clockwise from above), the model choice ``effects.torque_reaction`` = f in [0, 1]:
  M_z = -I_p sum_i s_i (f u_i + (1 - f) K n_i^2) = -sum_i s_i I_p (K n_i^2 + f ndot_i). f = 1 is the motor
  torque reaction -I_p s_i u_i (the stator pushes on the body: exact for a motor fixed to the airframe);
  f = 0 the quasi-steady propeller drag torque -I_p K s_i n_i^2 (the paper's "unbalanced air drag from
  propellers", which leaves out the reaction to the rotor's own spin-up); between, both (a share f of the
  spin-up reaction reaches the body). The two agree in every trim (u_i = K n_i^2).
- Rotor angular momentum h_r = I_p sum_i s_i n_i e_z; gyroscopic moment -w x h_r.
- Rigid body (FRD): m (vdot + w x v) = F, J wdot + w x (J w + h_r) = M; gravity m R_NB^T g e_z.
- Quadratic body drag per body axis: -0.5 rho CdA_j v_j |v_j|.
- Kinematics: pdot_N = R_NB v_B, qdot = 0.5 q (x) (0, w).
- Ground contact (``effects.ground_contact``, only in a parameter vector packed with ``ground=True``):
  ground plane z_N = 0; each of the four gear contact points r_c (FRD) below the ground,
  d = z_N(r_c) > 0, gets a one-sided spring-damper normal force N = max(0, k d + c d'), upward
  (-z_N), and a regularized Coulomb friction -mu N v_t / max(|v_t|, v_slip) against its in-plane
  velocity v_t, both applied at r_c (so they make moments). Zero above the ground.

The rotor spin equation is the paper's eq. (12) exactly: the small coupling of body yaw
acceleration into the rotor's relative speed (I_p / J_zz ~ 4e-4) is neglected, as the paper does.

Motor / ESC power limit, eq. (13)-(14): u_i in [0, u_max_i], u_max_i = min(P_avail_i / (I_p n_i),
u_cap). The limit is applied inside every integrator stage, so a power-limited rotor decays
exactly along eq. (12) toward n_f = n_h r^(1/3).

Parameters are packed once into a float64 vector (``pack_params``) so the compiled code takes
plain arrays. Shapes: s (19,), x (18,), u (6,), p (N_PARAMS,).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from evtol.airframe import Airframe
from evtol.frames import (
    N_PLANT_STATES,
    ROTOR_SPEED,
    S_N1,
    S_QW,
    design_to_plant,
    plant_rate_to_design,
    quat_to_dcm,
)
from evtol.messages import N_ROTORS

# Parameter-vector layout.
P_MASS = 0
P_G = 1
P_J = 2  # 9 entries, row-major
P_JINV = 11  # 9 entries
P_KT = 20
P_K = 21
P_IP = 22
P_R = 23  # 18 entries, rotor i at P_R + 3 i
P_SPIN = 41  # 6 entries
P_DRAG = 47  # 3 entries: 0.5 rho CdA per body axis (0 when drag is off)
P_GYRO = 50
P_REACTION = 51
P_UCAP = 52
P_PHOVER = 53
P_GROUND = 54  # 1: ground plane z_N = 0 present and the contact model on
P_GEAR = 55  # 12 entries: contact point j (FRD, m) at P_GEAR + 3 j
P_GEAR_K = 67  # stiffness per contact point, N/m
P_GEAR_C = 68  # damping per contact point, N s/m
P_GEAR_MU = 69  # friction coefficient
P_GEAR_VSLIP = 70  # friction regularization speed, m/s
N_PARAMS = 71
N_GEAR = 4


def pack_params(
    af: Airframe, *, gravity: bool = True, drag: bool | None = None, ground: bool = False
) -> np.ndarray:
    """Parameter vector (N_PARAMS,) for the compiled dynamics.

    ``gravity=False`` and ``drag=False`` exist for invariant tests (a torque-free tumbling body).
    ``ground=True`` puts the ground plane z_N = 0 into the model (contact forces act only if the
    airframe's ``ground_contact`` switch is 1). The default has no ground, so trim, linearization and
    the LPV family (computed at altitude 0) are the free-flight model.
    """
    p = np.zeros(N_PARAMS)
    J = af.inertia_kg_m2
    p[P_MASS] = af.total_mass_kg
    p[P_G] = af.gravity_m_s2 if gravity else 0.0
    p[P_J : P_J + 9] = J.ravel()
    p[P_JINV : P_JINV + 9] = np.linalg.inv(J).ravel()
    p[P_KT] = af.thrust_coefficient_N_s2
    p[P_K] = af.resistant_coefficient_1_rad
    p[P_IP] = af.rotor_spin_kg_m2
    p[P_R : P_R + 18] = af.rotor_positions_m.ravel()
    p[P_SPIN : P_SPIN + 6] = af.spin
    use_drag = bool(af.body_drag) if drag is None else drag
    if use_drag:
        p[P_DRAG : P_DRAG + 3] = 0.5 * af.air_density_kg_m3 * np.asarray(af.drag_area_frd_m2)
    p[P_GYRO] = float(af.gyroscopic_moments)
    p[P_REACTION] = float(af.torque_reaction)
    p[P_UCAP] = af.torque_cap_input_rad_s2
    p[P_PHOVER] = af.hover_power_W
    p[P_GROUND] = float(bool(ground) and bool(af.ground_contact))
    p[P_GEAR : P_GEAR + 3 * N_GEAR] = af.gear_points_m.ravel()
    p[P_GEAR_K] = af.gear_stiffness_N_m
    p[P_GEAR_C] = af.gear_damping_N_s_m
    p[P_GEAR_MU] = af.gear_friction_coefficient
    p[P_GEAR_VSLIP] = af.gear_slip_speed_m_s
    return p


@njit(cache=True)
def _gear_contact(s, R, p, j):
    """Contact point j: (penetration d m, normal force N, body force fx, fy, fz N) in that order.

    d = z_N of the point (> 0 below the ground plane z_N = 0); N = max(0, k d + c d') when d > 0;
    friction -mu N v_t / max(|v_t|, v_slip) in the ground plane; the force is returned in FRD.
    Complex-step safe (branches on real parts only).
    """
    rx = p[P_GEAR + 3 * j]
    ry = p[P_GEAR + 3 * j + 1]
    rz = p[P_GEAR + 3 * j + 2]
    d = s[2] + R[2, 0] * rx + R[2, 1] * ry + R[2, 2] * rz
    zero = 0.0 * d
    if d.real <= 0.0:
        return d, zero, zero, zero, zero
    vx, vy, vz = s[3], s[4], s[5]
    wx, wy, wz = s[10], s[11], s[12]
    # Velocity of the contact point: v_B + w x r, then into NED.
    cx = vx + wy * rz - wz * ry
    cy = vy + wz * rx - wx * rz
    cz = vz + wx * ry - wy * rx
    vnx = R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz
    vny = R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz
    vnz = R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz
    normal = p[P_GEAR_K] * d + p[P_GEAR_C] * vnz
    if normal.real <= 0.0:
        return d, zero, zero, zero, zero
    vs = p[P_GEAR_VSLIP]
    sp2 = vnx * vnx + vny * vny
    if sp2.real > vs * vs:
        f = p[P_GEAR_MU] * normal / np.sqrt(sp2)
    else:
        f = p[P_GEAR_MU] * normal / vs
    fnx = -f * vnx
    fny = -f * vny
    fnz = -normal
    # NED -> FRD: R^T F.
    fbx = R[0, 0] * fnx + R[1, 0] * fny + R[2, 0] * fnz
    fby = R[0, 1] * fnx + R[1, 1] * fny + R[2, 1] * fnz
    fbz = R[0, 2] * fnx + R[1, 2] * fny + R[2, 2] * fnz
    return d, normal, fbx, fby, fbz


@njit(cache=True)
def gear_loads(s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Per contact point (4, 2): [penetration below the ground plane m (< 0 above), normal force N].

    Normal forces are 0 when the parameter vector has no ground (``pack_params(ground=False)``).
    """
    out = np.zeros((N_GEAR, 2))
    q = s[S_QW:S_QW + 4]
    R = quat_to_dcm(q / np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2))
    for j in range(N_GEAR):
        d, normal, _, _, _ = _gear_contact(s, R, p, j)
        out[j, 0] = d
        if p[P_GROUND] > 0.5:
            out[j, 1] = normal
    return out


@njit(cache=True)
def plant_derivative(s: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """sdot (19,) = f(s, u, p): plant state s (19,), applied propeller accelerations u (6,) rad/s^2.

    Complex-step safe (no abs on differentiated quantities): complex128 s or u give complex sdot.
    """
    sd = np.empty(N_PLANT_STATES, dtype=s.dtype)
    vx, vy, vz = s[3], s[4], s[5]
    q = s[S_QW:S_QW + 4]
    wx, wy, wz = s[10], s[11], s[12]
    R = quat_to_dcm(q)
    m = p[P_MASS]
    g = p[P_G]
    kT = p[P_KT]
    K = p[P_K]
    Ip = p[P_IP]
    f_react = p[P_REACTION]

    # Rotors: thrust, moments, angular momentum, spin dynamics.
    Fz = 0.0 * vx
    Mx = 0.0 * vx
    My = 0.0 * vx
    Mz = 0.0 * vx
    hz = 0.0 * vx
    for i in range(N_ROTORS):
        n = s[S_N1 + i]
        T = kT * n * n
        rx = p[P_R + 3 * i]
        ry = p[P_R + 3 * i + 1]
        Fz = Fz - T
        # r x (0, 0, -T) = (-ry T, rx T, 0)
        Mx = Mx - ry * T
        My = My + rx * T
        spin = p[P_SPIN + i]
        # f u + (1 - f) K n^2: exactly u at f = 1 and K n^2 at f = 0 (0 x finite = 0).
        Mz = Mz - Ip * spin * (f_react * u[i] + (1.0 - f_react) * K * n * n)
        hz = hz + Ip * spin * n
        sd[S_N1 + i] = -K * n * n + u[i]
    if p[P_GYRO] < 0.5:
        hz = 0.0 * hz

    # Body drag, quadratic per axis: -c v |v| written as -c v^2 sign(Re v) (complex-step safe).
    cx, cy, cz = p[P_DRAG], p[P_DRAG + 1], p[P_DRAG + 2]
    Fx = -cx * vx * vx * (1.0 if vx.real >= 0 else -1.0)
    Fy = -cy * vy * vy * (1.0 if vy.real >= 0 else -1.0)
    Fz = Fz - cz * vz * vz * (1.0 if vz.real >= 0 else -1.0)

    # Gravity in the body frame: R^T (0, 0, m g).
    Fx = Fx + m * g * R[2, 0]
    Fy = Fy + m * g * R[2, 1]
    Fz = Fz + m * g * R[2, 2]

    # Ground contact at the gear points (zero above the ground, absent unless packed with ground=True).
    if p[P_GROUND] > 0.5:
        for j in range(N_GEAR):
            _, _, fbx, fby, fbz = _gear_contact(s, R, p, j)
            rx = p[P_GEAR + 3 * j]
            ry = p[P_GEAR + 3 * j + 1]
            rz = p[P_GEAR + 3 * j + 2]
            Fx = Fx + fbx
            Fy = Fy + fby
            Fz = Fz + fbz
            Mx = Mx + ry * fbz - rz * fby
            My = My + rz * fbx - rx * fbz
            Mz = Mz + rx * fby - ry * fbx

    # Translational: vdot = F/m - w x v.
    sd[3] = Fx / m - (wy * vz - wz * vy)
    sd[4] = Fy / m - (wz * vx - wx * vz)
    sd[5] = Fz / m - (wx * vy - wy * vx)

    # Rotational: J wdot = M - w x (J w + h_r).
    Hx = p[P_J + 0] * wx + p[P_J + 1] * wy + p[P_J + 2] * wz
    Hy = p[P_J + 3] * wx + p[P_J + 4] * wy + p[P_J + 5] * wz
    Hz = p[P_J + 6] * wx + p[P_J + 7] * wy + p[P_J + 8] * wz + hz
    tx = Mx - (wy * Hz - wz * Hy)
    ty = My - (wz * Hx - wx * Hz)
    tz = Mz - (wx * Hy - wy * Hx)
    sd[10] = p[P_JINV + 0] * tx + p[P_JINV + 1] * ty + p[P_JINV + 2] * tz
    sd[11] = p[P_JINV + 3] * tx + p[P_JINV + 4] * ty + p[P_JINV + 5] * tz
    sd[12] = p[P_JINV + 6] * tx + p[P_JINV + 7] * ty + p[P_JINV + 8] * tz

    # Kinematics.
    sd[0] = R[0, 0] * vx + R[0, 1] * vy + R[0, 2] * vz
    sd[1] = R[1, 0] * vx + R[1, 1] * vy + R[1, 2] * vz
    sd[2] = R[2, 0] * vx + R[2, 1] * vy + R[2, 2] * vz
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    sd[6] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    sd[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    sd[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    sd[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    return sd


@njit(cache=True)
def design_derivative(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """xdot (18,) of the Table 3 design vector x (18,) under applied inputs u (6,) (Euler kinematics).

    The same physics as ``plant_derivative``; used by trim and linearization.
    """
    s = design_to_plant(x)
    return plant_rate_to_design(x, plant_derivative(s, u, p))


@njit(cache=True)
def motor_input_limit(n_rad_s: float, p_avail_W: float, u_cap_rad_s2: float, spin_inertia_kg_m2: float) -> float:
    """Eq. (14) for one motor: u_max = min(P_avail / (I_p n), u_cap) rad/s^2, the one implementation.

    Power-limited above the corner speed, torque-limited below it (finite as n -> 0); zero available
    power gives 0. The plant's ESCs (``input_limit``), the controller's limits and the fault detector's
    healthy-motor model all call this.
    """
    if p_avail_W <= 0.0:
        return 0.0
    if n_rad_s * u_cap_rad_s2 * spin_inertia_kg_m2 <= p_avail_W:
        return u_cap_rad_s2
    return p_avail_W / (spin_inertia_kg_m2 * n_rad_s)


@njit(cache=True)
def input_limit(n: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray) -> np.ndarray:
    """u_max (6,) rad/s^2 from rotor speeds n (6,) and available motor powers (6,) W, eq. (14).

    u_max_i = min(P_avail_i / (I_p n_i), u_cap): power-limited above the corner speed,
    torque-limited below it (finite as n -> 0). Zero available power gives u_max = 0.
    """
    out = np.empty(N_ROTORS)
    ucap = p[P_UCAP]
    Ip = p[P_IP]
    for i in range(N_ROTORS):
        out[i] = motor_input_limit(n[i], p_avail_W[i], ucap, Ip)
    return out


@njit(cache=True)
def esc_apply(u_cmd: np.ndarray, n: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Applied inputs (6,): the commanded u clipped to [0, u_max(n, P_avail)]."""
    umax = input_limit(n, p_avail_W, p)
    out = np.empty(N_ROTORS)
    for i in range(N_ROTORS):
        out[i] = min(max(u_cmd[i], 0.0), umax[i])
    return out


@njit(cache=True)
def _stage(s, u_cmd, p_avail_W, p):
    u = esc_apply(u_cmd, s[S_N1:S_N1 + N_ROTORS], p_avail_W, p)
    return plant_derivative(s, u, p)


@njit(cache=True)
def rk4_step(s: np.ndarray, u_cmd: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray:
    """One classical Runge-Kutta step of dt seconds; ESC limits applied in every stage.

    Rotor speeds are kept non-negative and the quaternion is renormalized after the step.
    """
    k1 = _stage(s, u_cmd, p_avail_W, p)
    k2 = _stage(s + 0.5 * dt * k1, u_cmd, p_avail_W, p)
    k3 = _stage(s + 0.5 * dt * k2, u_cmd, p_avail_W, p)
    k4 = _stage(s + dt * k3, u_cmd, p_avail_W, p)
    out = s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    nq = np.sqrt(out[S_QW] ** 2 + out[S_QW + 1] ** 2 + out[S_QW + 2] ** 2 + out[S_QW + 3] ** 2)
    out[S_QW:S_QW + 4] = out[S_QW:S_QW + 4] / nq
    for i in range(S_N1, S_N1 + N_ROTORS):
        if out[i] < 0.0:
            out[i] = 0.0
    return out


@njit(cache=True)
def euler_step(s: np.ndarray, u_cmd: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray:
    """Explicit Euler step (for the integrator comparison in bench/integrators.py only)."""
    out = s + dt * _stage(s, u_cmd, p_avail_W, p)
    nq = np.sqrt(out[S_QW] ** 2 + out[S_QW + 1] ** 2 + out[S_QW + 2] ** 2 + out[S_QW + 3] ** 2)
    out[S_QW:S_QW + 4] = out[S_QW:S_QW + 4] / nq
    for i in range(S_N1, S_N1 + N_ROTORS):
        if out[i] < 0.0:
            out[i] = 0.0
    return out


@njit(cache=True)
def simulate_hold(
    s0: np.ndarray, u_cmd: np.ndarray, p_avail_W: np.ndarray, p: np.ndarray, dt: float, n_steps: int
) -> np.ndarray:
    """Open-loop run with constant commands: states (n_steps + 1, 19), row 0 = s0."""
    out = np.empty((n_steps + 1, N_PLANT_STATES))
    out[0] = s0
    s = s0.copy()
    for k in range(n_steps):
        s = rk4_step(s, u_cmd, p_avail_W, p, dt)
        out[k + 1] = s
    return out


def static_gear_deflection_m(af: Airframe) -> float:
    """Static deflection of each gear spring with the aircraft at rest, level, rotors stopped, m.

    d_s = m g / (4 k): exact when the contact points' centroid is under the CG (as in the packaged
    airframe), since then all four carry the same load.
    """
    return af.total_mass_kg * af.gravity_m_s2 / (N_GEAR * af.gear_stiffness_N_m)


def ground_state(af: Airframe) -> np.ndarray:
    """Plant state (19,) at rest on the gear: level, heading north, rotors stopped, springs at d_s.

    The contact points sit d_s below the ground plane z_N = 0, so the CG is at
    z_N = -(gear height below the CG - d_s), i.e. altitude gear_height - d_s above the ground.
    """
    s = np.zeros(N_PLANT_STATES)
    s[2] = -(af.gear_height_m - static_gear_deflection_m(af))
    s[S_QW] = 1.0
    return s


def hover_state(af: Airframe, altitude_m: float = 0.0) -> np.ndarray:
    """Plant state (19,) of steady healthy hover, level, heading north, at altitude_m above origin."""
    s = np.zeros(N_PLANT_STATES)
    s[2] = -altitude_m
    s[S_QW] = 1.0
    s[ROTOR_SPEED] = af.hover_speed_rad_s
    return s
