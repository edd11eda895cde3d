"""Frames, rotations and the one map between the plant state and the paper's Table 3 vector.

Conventions (said once here and in docs/model.md):

- World frame NED (x north, y east, z down); body frame FRD (x forward, y right, z down).
- Attitude: Hamilton unit quaternion q_NB = (w, x, y, z) rotating body vectors into NED
  (PX4's convention; MAVLink ODOMETRY uses it). R_NB = R(q_NB). Euler angles are ZYX
  (yaw psi, pitch theta, roll phi): R_NB = Rz(psi) Ry(theta) Rx(phi).
- Plant state, shape (19,): s = [p_N (3, m), v_B (3, m/s), q_NB (4), w_B (3, rad/s), n (6, rad/s)].
- Control-design vector, shape (18,), the paper's Table 3 order. The paper's body axes are
  x lateral (right), y longitudinal (forward), z vertical (up), so:

  ====  ==========================  ==============================
  x     paper                       plant
  ====  ==========================  ==============================
  x1    lateral speed V_x           v_B[1]   (right, m/s)
  x2    longitudinal speed V_y      v_B[0]   (forward, m/s)
  x3    vertical speed V_z          -v_B[2]  (up, m/s)
  x4    pitch rate                  w_B[1] = q (nose up +, rad/s)
  x5    roll rate                   w_B[0] = p (right wing down +, rad/s)
  x6    minus yaw rate (-theta_z')  w_B[2] = r (nose right +, rad/s)
  x7    roll angle theta_y          phi (rad)
  x8    pitch angle theta_x         theta (rad)
  x9    minus yaw angle (-theta_z)  psi (rad)
  x10   lateral displacement D_x    p_N[1]  (east, m)
  x11   longitudinal displ. D_y     p_N[0]  (north, m)
  x12   vertical displacement D_z   -p_N[2] (up, m)
  x13..x18  rotor speeds n1..n6     n (rad/s)
  ====  ==========================  ==============================

  The paper's gust "pitch rate -2.9 deg/s, nose dipping" is x4 = q < 0, consistent with this map;
  Table 4's reference-compensation signs are stabilizing in it (tests/test_frames.py shows it).
  Positions are world-fixed (north/east/up); at the paper's near-zero yaw they coincide with the
  body-aligned longitudinal/lateral displacements.

All functions here are numba-compiled so the plant's integrator can call them; they accept float64
or complex128 arrays (complex-step differentiation of the design model uses the latter).
"""

from __future__ import annotations

import numpy as np
from numba import njit

N_PLANT_STATES = 19
N_DESIGN_STATES = 18
N_INPUTS = 6

# Plant-state slices (s, shape (19,)).
POS_N = slice(0, 3)
VEL_B = slice(3, 6)
S_QW = 6  # s[6] = q_w; s[6:10] = q_NB (integer form for the compiled code)
QUAT_NB = slice(S_QW, S_QW + 4)
RATE_B = slice(10, 13)
S_N1 = 13  # s[13] = n1
ROTOR_SPEED = slice(S_N1, S_N1 + N_INPUTS)

# Table 3 indices (0-based) into the design vector x, shape (18,).
X_VX, X_VY, X_VZ = 0, 1, 2
X_PITCH_RATE, X_ROLL_RATE, X_YAW_RATE = 3, 4, 5
X_ROLL, X_PITCH, X_YAW = 6, 7, 8
X_DX, X_DY, X_DZ = 9, 10, 11
X_N1 = 12  # x13 = n1; x13..x18 = n1..n6
X_ROTOR = slice(X_N1, X_N1 + N_INPUTS)

DESIGN_STATE_NAMES = (
    "vx_m_s", "vy_m_s", "vz_m_s", "pitch_rate_rad_s", "roll_rate_rad_s", "yaw_rate_rad_s",
    "roll_rad", "pitch_rad", "yaw_rad", "dx_m", "dy_m", "dz_m",
    "n1_rad_s", "n2_rad_s", "n3_rad_s", "n4_rad_s", "n5_rad_s", "n6_rad_s",
)


@njit(cache=True)
def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """R_NB (3, 3) from a Hamilton quaternion q_NB = (w, x, y, z) (normalized by the caller)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3), dtype=q.dtype)
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True)
def euler_to_quat(roll, pitch, yaw, out: np.ndarray) -> None:
    """q_NB (w, x, y, z) into out[0:4] from ZYX Euler angles (rad)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy


@njit(cache=True)
def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) in rad from q_NB; pitch in [-pi/2, pi/2]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sp = 2 * (w * y - z * x)
    sp = min(1.0, max(-1.0, sp))
    pitch = np.arcsin(sp)
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


@njit(cache=True)
def design_to_plant(x: np.ndarray) -> np.ndarray:
    """Plant state s (19,) from the Table 3 design vector x (18,)."""
    s = np.empty(N_PLANT_STATES, dtype=x.dtype)
    s[0] = x[X_DY]
    s[1] = x[X_DX]
    s[2] = -x[X_DZ]
    s[3] = x[X_VY]
    s[4] = x[X_VX]
    s[5] = -x[X_VZ]
    q = np.empty(4, dtype=x.dtype)
    euler_to_quat(x[X_ROLL], x[X_PITCH], x[X_YAW], q)
    s[S_QW:S_QW + 4] = q
    s[10] = x[X_ROLL_RATE]
    s[11] = x[X_PITCH_RATE]
    s[12] = x[X_YAW_RATE]
    s[S_N1:S_N1 + N_INPUTS] = x[X_N1:X_N1 + N_INPUTS]
    return s


@njit(cache=True)
def plant_to_design(s: np.ndarray) -> np.ndarray:
    """Table 3 design vector x (18,) from the plant state s (19,) (real-valued)."""
    x = np.empty(N_DESIGN_STATES)
    x[X_VX] = s[4]
    x[X_VY] = s[3]
    x[X_VZ] = -s[5]
    x[X_PITCH_RATE] = s[11]
    x[X_ROLL_RATE] = s[10]
    x[X_YAW_RATE] = s[12]
    q = s[S_QW:S_QW + 4] / np.sqrt(np.sum(s[S_QW:S_QW + 4] ** 2))
    roll, pitch, yaw = quat_to_euler(q)
    x[X_ROLL] = roll
    x[X_PITCH] = pitch
    x[X_YAW] = yaw
    x[X_DX] = s[1]
    x[X_DY] = s[0]
    x[X_DZ] = -s[2]
    x[X_N1:X_N1 + N_INPUTS] = s[S_N1:S_N1 + N_INPUTS]
    return x


@njit(cache=True)
def plant_rate_to_design(x: np.ndarray, sdot: np.ndarray) -> np.ndarray:
    """xdot (18,) from the plant derivative sdot (19,) at design point x (Euler-angle kinematics)."""
    xd = np.empty(N_DESIGN_STATES, dtype=sdot.dtype)
    xd[X_VX] = sdot[4]
    xd[X_VY] = sdot[3]
    xd[X_VZ] = -sdot[5]
    xd[X_PITCH_RATE] = sdot[11]
    xd[X_ROLL_RATE] = sdot[10]
    xd[X_YAW_RATE] = sdot[12]
    phi, theta = x[X_ROLL], x[X_PITCH]
    p, q, r = x[X_ROLL_RATE], x[X_PITCH_RATE], x[X_YAW_RATE]
    sphi, cphi = np.sin(phi), np.cos(phi)
    ctheta, ttheta = np.cos(theta), np.tan(theta)
    xd[X_ROLL] = p + sphi * ttheta * q + cphi * ttheta * r
    xd[X_PITCH] = cphi * q - sphi * r
    xd[X_YAW] = (sphi * q + cphi * r) / ctheta
    xd[X_DX] = sdot[1]
    xd[X_DY] = sdot[0]
    xd[X_DZ] = -sdot[2]
    xd[X_N1:X_N1 + N_INPUTS] = sdot[S_N1:S_N1 + N_INPUTS]
    return xd


@njit(cache=True)
def all_finite(a: np.ndarray) -> bool:
    """True if every entry of the float vector ``a`` is finite (one compiled pass; np.all(np.isfinite(a))
    costs several microseconds of small-array overhead, this well under one)."""
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


@njit(cache=True)
def all_finite2(a: np.ndarray, b: np.ndarray) -> bool:
    """``all_finite(a) and all_finite(b)`` in one compiled call (each call from Python costs its dispatch)."""
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    for i in range(b.shape[0]):
        if not np.isfinite(b[i]):
            return False
    return True
