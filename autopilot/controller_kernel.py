"""The hover controller's per-step arithmetic (autopilot.controller): numba kernels and their numpy reference.

Two functions make a control step up to the QP solve and after it:

``control_step(x, u_max, sv, cv, filt, plan, nxt, solve_due, out) -> (code, rho, rho_clamped)``
    the finite check; rho of eq. (3) capped at the failure's equilibrium (``autopilot.scheduler.scheduled_rho``);
    x0(rho) and u0(rho) of eq. (4); the hold point; dx = x - x0; eq. (15) with its saturations and its
    filter (``filt`` (4,) advanced in place); the QP box -u0 <= du <= u_max - u0 of eq. (14); and, on a
    step that applies the plan, u = u0 + plan[nxt] clipped to [0, u_max].
``command(plan, nxt, out) -> code``
    u = u0 + plan[nxt] (du = 0 past the plan's end), or u0 if that is not finite, clipped to [0, u_max].

Inputs: x (18,) Table 3 state; u_max (6,) eq. (14) limits (the flight core's, ``InputLimits.u_max``); sv the
per-status vector (S_* layout), cv the constants (C_* layout); plan (N, 6) du moves; out (O_SIZE,) receives
the results (O_* layout). ``COMPILED`` are numba kernels (explicit signatures, cached on disk, warmed up at
import so no control step compiles); ``REFERENCE`` is the numpy formulation of the same arithmetic
(``LPVFamily``-style interpolation, the ``ReferenceCompensator`` formulas), which the tests compare the
kernels with step by step. ``HoverController(..., kernels=...)`` takes either and has one code path.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit, types

from autopilot.scheduler import scheduled_rho
from evtol.frames import N_DESIGN_STATES, N_INPUTS, X_DX, X_DY, X_DZ, X_N1, X_ROTOR, X_YAW
from evtol.lpv import rho_from_speed, rho_of_power_fraction

# Layout of the output buffer (one fresh float64 array per step; ControlOutput holds slices).
O_U, O_UMAX, O_U0, O_REF, O_DX, O_LB, O_UB = 0, 6, 12, 18, 36, 54, 60
O_SIZE = 66
# Layout of the constants vector: hover speed, the eq. (15) constants (Table 4), the hold point.
C_NH, C_A16, C_A22, C_A24, C_A31, C_A33, C_A45, C_ALPHA, C_SPEED, C_ANGLE, C_RATE, C_VZ, C_HOLD = range(13)
C_SIZE = C_HOLD + 4
# Layout of the per-status vector: failed motor index (-1 healthy), its r, the grid size G, then the family's
# rho grid (G,), x0 (G, 18) and u0 (G, 6), row-major.
S_MOTOR, S_R, S_G, S_GRID = 0, 1, 2, 3
# Return codes.
STEP_PLAN = 0  # u = u0 + plan[nxt] clipped is in the buffer
STEP_PLAN_NONFINITE = 1  # u0 + plan[nxt] was not finite: u = u0 clipped is in the buffer (a fallback step)
STEP_BAD_MEASUREMENT = 2  # x not finite: u = u0 clipped, dx_ref = 0; nothing else was computed or advanced
STEP_SOLVE = 3  # a solve is due: dx, dx_ref, u0, u_max and the QP bounds are in the buffer, u is not

_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)
_ANY_F64_MATRIX = types.Array(types.float64, 2, "A", readonly=True, aligned=False)
_F64_VECTOR = types.float64[::1]
_STEP_SIG = types.Tuple((types.int64, types.float64, types.boolean))(
    _ANY_F64_VECTOR, _ANY_F64_VECTOR, _F64_VECTOR, _F64_VECTOR, _F64_VECTOR, _ANY_F64_MATRIX, types.int64,
    types.boolean, _F64_VECTOR)
_COMMAND_SIG = types.int64(_ANY_F64_MATRIX, types.int64, _F64_VECTOR)


@njit(cache=True)
def _clip(v, lo, hi):
    """np.clip for one float: numpy's minimum(maximum(v, lo), hi), ties and NaN included."""
    v = v if (v >= lo or v != v) else lo
    return v if (v <= hi or v != v) else hi


@njit(_COMMAND_SIG, cache=True)
def command(plan, nxt, out):
    """u = u0 + plan[nxt] (du = 0 past the plan's end), or u0 if that is not finite; clipped to [0, u_max].

    Reads u0 and u_max from ``out``, writes u; returns STEP_PLAN or STEP_PLAN_NONFINITE."""
    finite = True
    for j in range(6):
        du = plan[nxt, j] if nxt < plan.shape[0] else 0.0
        u = out[O_U0 + j] + du
        out[O_U + j] = u
        if not math.isfinite(u):
            finite = False
    if not finite:
        for j in range(6):
            out[O_U + j] = out[O_U0 + j]
    for j in range(6):
        out[O_U + j] = _clip(out[O_U + j], 0.0, out[O_UMAX + j])
    return STEP_PLAN if finite else STEP_PLAN_NONFINITE


@njit(_STEP_SIG, cache=True)
def control_step(x, u_max, sv, cv, filt, plan, nxt, solve_due, out):
    """One control step up to the command (module docstring); returns (code, rho, rho_clamped)."""
    finite = True
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            finite = False
    motor = int(sv[S_MOTOR])
    rho = 1.0
    clamped = False
    if motor >= 0:
        rho, clamped = scheduled_rho(x[X_N1 + motor], cv[C_NH], sv[S_R])
    for i in range(6):
        out[O_UMAX + i] = u_max[i]
    # x0(rho), u0(rho), eq. (4) (LPVFamily._weight and operating_point).
    G = int(sv[S_G])
    ox = S_GRID + G
    ou = ox + G * N_DESIGN_STATES
    grid = sv[S_GRID:S_GRID + G]
    r = rho
    if not math.isfinite(r) or r < grid[0]:
        r = grid[0]
    elif r > grid[G - 1]:
        r = grid[G - 1]
    k = 0
    while k < G and grid[k] <= r:  # np.searchsorted(grid, r, side="right")
        k += 1
    k = min(max(k - 1, 0), G - 2)
    w = (r - grid[k]) / (grid[k + 1] - grid[k])
    for j in range(6):
        out[O_U0 + j] = (1.0 - w) * sv[ou + k * 6 + j] + w * sv[ou + (k + 1) * 6 + j]
    if not finite:
        for j in range(6):
            out[O_U + j] = _clip(out[O_U0 + j], 0.0, out[O_UMAX + j])
        for j in range(N_DESIGN_STATES):
            out[O_REF + j] = 0.0
        return STEP_BAD_MEASUREMENT, rho, clamped
    for j in range(N_DESIGN_STATES):
        if j == X_DX:
            x0j = cv[C_HOLD]
        elif j == X_DY:
            x0j = cv[C_HOLD + 1]
        elif j == X_DZ:
            x0j = cv[C_HOLD + 2]
        elif j == X_YAW:
            x0j = cv[C_HOLD + 3]
        else:
            x0j = (1.0 - w) * sv[ox + k * N_DESIGN_STATES + j] + w * sv[ox + (k + 1) * N_DESIGN_STATES + j]
        out[O_DX + j] = x[j] - x0j
    # Eq. (15) with the Table 4 saturations (ReferenceCompensator.raw), then the filter (.step).
    dx = out[O_DX:O_DX + N_DESIGN_STATES]
    sm, am, rm, vm = cv[C_SPEED], cv[C_ANGLE], cv[C_RATE], cv[C_VZ]
    v1 = min(max(dx[0], -sm), sm)
    v2 = min(max(dx[1], -sm), sm)
    a7 = min(max(dx[6], -am), am)
    a8 = min(max(dx[7], -am), am)
    r0 = cv[C_A16] * dx[11]
    r1 = cv[C_A22] * v2 + cv[C_A24] * a8
    r2 = cv[C_A31] * v1 + cv[C_A33] * a7
    r3 = cv[C_A45] * dx[8]
    r0 = min(max(r0, -vm), vm)
    r1 = _clip(r1, -rm, rm)
    r2 = _clip(r2, -rm, rm)
    r3 = _clip(r3, -rm, rm)
    alpha = cv[C_ALPHA]
    beta = 1.0 - alpha
    filt[0] = alpha * filt[0] + beta * r0
    filt[1] = alpha * filt[1] + beta * r1
    filt[2] = alpha * filt[2] + beta * r2
    filt[3] = alpha * filt[3] + beta * r3
    for j in range(N_DESIGN_STATES):
        out[O_REF + j] = 0.0
    for j in range(4):
        out[O_REF + 2 + j] = filt[j]
    # The QP's box, -u0 <= du <= u_max - u0 (eq. 14).
    for j in range(6):
        out[O_LB + j] = -out[O_U0 + j]
        out[O_UB + j] = out[O_UMAX + j] - out[O_U0 + j]
    if solve_due:
        return STEP_SOLVE, rho, clamped
    return command(plan, nxt, out), rho, clamped


# ---- the numpy reference (same signatures, same results) ---------------------------------------------
def command_reference(plan: np.ndarray, nxt: int, out: np.ndarray) -> int:
    """``command`` in numpy."""
    du = plan[nxt] if nxt < plan.shape[0] else np.zeros(N_INPUTS)
    u = out[O_U0:O_U0 + 6] + du
    finite = bool(np.all(np.isfinite(u)))
    if not finite:
        u = out[O_U0:O_U0 + 6].copy()
    out[O_U:O_U + 6] = np.clip(u, 0.0, out[O_UMAX:O_UMAX + 6])
    return STEP_PLAN if finite else STEP_PLAN_NONFINITE


def control_step_reference(x, u_max, sv, cv, filt, plan, nxt, solve_due, out) -> tuple[int, float, bool]:
    """``control_step`` in numpy: eq. (3) through ``evtol.lpv.rho_from_speed`` and ``rho_of_power_fraction``,
    eq. (4) as ``LPVFamily.operating_point``, eq. (15) as ``ReferenceCompensator``."""
    x = np.asarray(x, dtype=float)
    finite = bool(np.all(np.isfinite(x)))
    n = np.where(np.isfinite(x[X_ROTOR]), x[X_ROTOR], 0.0)
    motor = int(sv[S_MOTOR])
    rho, clamped = 1.0, False
    if motor >= 0:
        rho, clamped = rho_from_speed(float(n[motor]), float(cv[C_NH]))
        rho_eq = rho_of_power_fraction(float(sv[S_R]))
        if rho > rho_eq:
            rho, clamped = rho_eq, True
    out[O_UMAX:O_UMAX + 6] = u_max
    G = int(sv[S_G])
    grid = sv[S_GRID:S_GRID + G]
    x0s = sv[S_GRID + G:S_GRID + G + G * N_DESIGN_STATES].reshape(G, N_DESIGN_STATES)
    u0s = sv[S_GRID + G + G * N_DESIGN_STATES:].reshape(G, N_INPUTS)
    r = float(grid[0]) if (not np.isfinite(rho) or rho < grid[0]) else min(rho, float(grid[-1]))
    i = min(max(int(np.searchsorted(grid, r, side="right") - 1), 0), G - 2)
    w = (r - grid[i]) / (grid[i + 1] - grid[i])
    x0 = (1.0 - w) * x0s[i] + w * x0s[i + 1]
    out[O_U0:O_U0 + 6] = (1.0 - w) * u0s[i] + w * u0s[i + 1]
    if not finite:
        out[O_U:O_U + 6] = np.clip(out[O_U0:O_U0 + 6], 0.0, out[O_UMAX:O_UMAX + 6])
        out[O_REF:O_REF + N_DESIGN_STATES] = 0.0
        return STEP_BAD_MEASUREMENT, rho, clamped
    x0[X_DX], x0[X_DY], x0[X_DZ], x0[X_YAW] = cv[C_HOLD:C_HOLD + 4]
    dx = x - x0
    out[O_DX:O_DX + N_DESIGN_STATES] = dx
    sm, am, rm, vm = cv[C_SPEED], cv[C_ANGLE], cv[C_RATE], cv[C_VZ]
    v1 = min(max(dx[0], -sm), sm)
    v2 = min(max(dx[1], -sm), sm)
    a7 = min(max(dx[6], -am), am)
    a8 = min(max(dx[7], -am), am)
    raw = np.array([cv[C_A16] * dx[11], cv[C_A22] * v2 + cv[C_A24] * a8, cv[C_A31] * v1 + cv[C_A33] * a7,
                    cv[C_A45] * dx[8]])
    raw[0] = min(max(raw[0], -vm), vm)
    raw[1:] = np.clip(raw[1:], -rm, rm)
    alpha = cv[C_ALPHA]
    filt[:] = alpha * filt + (1.0 - alpha) * raw
    out[O_REF:O_REF + N_DESIGN_STATES] = 0.0
    out[O_REF + 2:O_REF + 6] = filt
    out[O_LB:O_LB + 6] = -out[O_U0:O_U0 + 6]
    out[O_UB:O_UB + 6] = out[O_UMAX:O_UMAX + 6] - out[O_U0:O_U0 + 6]
    if solve_due:
        return STEP_SOLVE, rho, clamped
    return command_reference(plan, nxt, out), rho, clamped


@dataclass(frozen=True)
class ControllerKernels:
    """One implementation of the two step functions (``COMPILED`` or ``REFERENCE``)."""

    name: str
    control_step: Callable[..., tuple[int, float, bool]]
    command: Callable[..., int]


COMPILED = ControllerKernels("compiled", control_step, command)
REFERENCE = ControllerKernels("reference", control_step_reference, command_reference)

def _warm_up() -> None:
    """Both kernels once, at import: loads them from the cache (or compiles them) and lets numba match
    plain writable arrays to their signatures, so that no control step pays for it."""
    G = 2
    sv = np.zeros(S_GRID + G * (1 + N_DESIGN_STATES + N_INPUTS))
    sv[S_MOTOR], sv[S_G], sv[S_GRID:S_GRID + G] = 0.0, G, (1.0, 2.0)
    cv = np.ones(C_SIZE)
    plan = np.zeros((2, N_INPUTS))
    for due in (False, True):
        control_step(np.zeros(N_DESIGN_STATES), np.ones(N_INPUTS), sv, cv, np.zeros(4), plan, 0, due,
                     np.empty(O_SIZE))
    command(plan, 0, np.zeros(O_SIZE))


_warm_up()
