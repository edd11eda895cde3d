"""The plant core's compiled step (sitl.plant_core) and, beside each kernel, its numpy reference.

``step_kernel(s, u_cmd, p_avail_W, p, dt) -> (s_new, u_max, u_applied, flags, specific_force_B)`` is one plant
step in one compiled call: what the ESCs do with the commands (``esc_limits``: eq. 14's u_max, the applied u,
the limit flags), the RK4 step of ``evtol.dynamics`` with the ESC limit inside every stage, and the specific
force at the new state. ``step_reference`` is the same step as the separate functions it fuses, with the
flags computed in numpy; the tests require the two to agree bit for bit.

Shapes: s (19,) plant state, u_cmd (6,) rad/s^2, p_avail_W (6,) W, p the packed parameters
(evtol.dynamics.pack_params), dt s; flags (6,) ints of ``evtol.messages.EscFlags``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from evtol.dynamics import P_G, P_UCAP, esc_apply, input_limit, plant_derivative, rk4_step
from evtol.frames import S_N1, quat_to_dcm
from evtol.messages import EscFlags

FLAG_POWER_LIMIT = int(EscFlags.POWER_LIMIT)  # module constants: numba reads them at compile time
FLAG_TORQUE_LIMIT = int(EscFlags.TORQUE_LIMIT)


@njit(cache=True)
def specific_force_B(s: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """What an accelerometer at the CG measures, body frame FRD, m/s^2: vdot_B + w x v_B - R^T g.

    s (19,) plant state, u (6,) applied inputs rad/s^2, p packed parameters. Shape (3,).
    """
    sd = plant_derivative(s, u, p)
    R = quat_to_dcm(s[6:10])
    vx, vy, vz = s[3], s[4], s[5]
    wx, wy, wz = s[10], s[11], s[12]
    g = p[P_G]
    out = np.empty(3)
    out[0] = sd[3] + (wy * vz - wz * vy) - R[2, 0] * g
    out[1] = sd[4] + (wz * vx - wx * vz) - R[2, 1] * g
    out[2] = sd[5] + (wx * vy - wy * vx) - R[2, 2] * g
    return out


@njit(cache=True)
def esc_limits(u_cmd, n, p_avail_W, p):
    """What the six ESCs do with commands u_cmd (6,) at rotor speeds n (6,): (u_max (6,) of eq. 14, the
    applied u (6,) = u_cmd clipped to [0, u_max], limit flags (6,): FLAG_POWER_LIMIT where the command
    exceeded a power-limited u_max, FLAG_TORQUE_LIMIT where it exceeded the torque cap)."""
    umax = input_limit(n, p_avail_W, p)
    u_applied = np.empty(6)
    flags = np.zeros(6, dtype=np.int64)
    ucap = p[P_UCAP]
    for i in range(6):
        u_applied[i] = min(max(u_cmd[i], 0.0), umax[i])
        if u_cmd[i] > umax[i]:
            flags[i] = FLAG_POWER_LIMIT if umax[i] < ucap else FLAG_TORQUE_LIMIT
    return umax, u_applied, flags


@njit(cache=True)
def step_kernel(s, u_cmd, p_avail_W, p, dt):
    """One plant step in one compiled call: (s after dt, u_max (6,) and applied u (6,) at the start of
    the step, limit flags (6,), specific force (3,) at the new state with the applied u)."""
    umax, u_applied, flags = esc_limits(u_cmd, s[S_N1:S_N1 + 6], p_avail_W, p)
    s_new = rk4_step(s, u_cmd, p_avail_W, p, dt)
    return s_new, umax, u_applied, flags, specific_force_B(s_new, u_applied, p)




# ---- the numpy references (same signatures, same results) ------------------------------------------------
def esc_limits_reference(u_cmd, n, p_avail_W, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``esc_limits`` from the separate functions: eq. (14) (``input_limit``), the clip (``esc_apply``), the
    flags in numpy."""
    umax = input_limit(n, p_avail_W, p)
    u_applied = esc_apply(u_cmd, n, p_avail_W, p)
    flags = np.zeros(6, dtype=np.int64)
    limited = u_cmd > umax
    flags[limited & (umax < p[P_UCAP])] |= FLAG_POWER_LIMIT
    flags[limited & (umax >= p[P_UCAP])] |= FLAG_TORQUE_LIMIT
    return umax, u_applied, flags


def step_reference(s, u_cmd, p_avail_W, p, dt):
    """``step_kernel`` as the separate calls it fuses."""
    umax, u_applied, flags = esc_limits_reference(u_cmd, s[S_N1:S_N1 + 6], p_avail_W, p)
    s_new = rk4_step(s, u_cmd, p_avail_W, p, dt)
    return s_new, umax, u_applied, flags, specific_force_B(s_new, u_applied, p)
