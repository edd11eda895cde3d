"""The fault detector's per-step arithmetic (autopilot.detector): a numba kernel and its numpy reference.

``detector_step(n, P, u_cmd, G, S, F, I, ring, gap) -> bits`` advances the detector's state arrays by
one paired sample (the power each motor delivered over a step and the speed it delivered it at, and the
command of that step): eq. (14)'s healthy input (``evtol.dynamics.motor_input_limit``), the power and
speed deficits (eq. 12 over a window), their filters, the suspect and clear debounces and the
estimator. ``FaultDetector`` keeps everything else (pairing, validation, probe clock, events, publishing)
and is given one of the two implementations, which have the same signature and the same results.

The state layout (rotor i in column i):
    G (G_ROWS,) float: parameters (written when the config changes) and the four max_* counters;
    S (S_ROWS,) int: speed-ring position and fill, "previous sample valid", debounce steps;
    F (F_ROWS, 6) float and I (I_ROWS, 6) int: per-rotor state; ring (W, 6): eq. (12) increments.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from evtol.dynamics import motor_input_limit
from evtol.messages import N_ROTORS

# The kernel's state lives in a few preallocated arrays (rotor i in column i):
#   G (G_ROWS,) float: parameters (written when the config changes) and the four max_* counters;
#   S (S_ROWS,) int: speed-ring position and fill, "previous sample valid", debounce steps;
#   F (F_ROWS, 6) float and I (I_ROWS, 6) int: per-rotor state; ring (W, 6): eq. (12) increments.
G_DT, G_IP, G_K, G_PH, G_PPEAK, G_UCAP = 0, 1, 2, 3, 4, 5
G_PWR_TOL, G_SPD_TOL, G_R_MAX, G_EST_TOL, G_ALPHA, G_EV_STEP, G_PUB_STEP = 6, 7, 8, 9, 10, 11, 12
G_MAX_PWR, G_MAX_SPD, G_MAX_GATED_PWR, G_MAX_GATED_SPD = 13, 14, 15, 16
G_ROWS = 17
S_RING_POS, S_RING_COUNT, S_HAS_PREV, S_DEBOUNCE = 0, 1, 2, 3
S_ROWS = 4
F_R_F, F_D_F, F_R_HAT, F_R_BASIS, F_R_EVENT, F_SUSPECT_R_SUM, F_PREV_N, F_PREV_U_EXP = range(8)
F_ROWS = 8
I_SUSPECT, I_SUSPECT_PWR, I_LATCHED, I_RAISE, I_EVENT = range(5)
I_ROWS = 5
# Per-rotor event codes the kernel leaves in I[I_EVENT] (at most one per rotor and step).
EV_NONE, EV_LOST, EV_ESTIMATE, EV_RESTORED = 0, 1, 2, 3
# Bits of the kernel's return value.
R_BAD = 1  # non-finite input: nothing was changed
R_CHANGED = 2  # a latch, a clear or a published-basis move: publish again
R_EVENTS = 4  # I[I_EVENT] holds at least one event
R_MAX = 8  # a max_* counter in G moved
R_LATCHED = 16  # at least one motor is latched after the step

# Compiled once, at import (explicit signature, cached on disk): never inside a 1 ms step. The inputs are
# typed as any float64 vector (read-only, strided or unaligned included), so whatever array telemetry
# comes in (after np.asarray(..., dtype=float)) matches without a copy or a new compile.
_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)
KERNEL_SIG = types.int64(_ANY_F64_VECTOR, _ANY_F64_VECTOR, _ANY_F64_VECTOR, types.float64[::1], types.int64[::1],
                          types.float64[:, ::1], types.int64[:, ::1], types.float64[:, ::1], types.boolean)


@njit(cache=True)
def _track(i, deficit, deficit_f, r_meas, N, a, est_tol, G, F, I, ring):  # noqa: E741
    """Estimator of latched motor i (set membership, module docstring); returns (event code, changed):
    changed when the motor was cleared or its published basis moved by FD_PUB_HYST.

    A step counts as saturated when both the step's power deficit and its low-passed value exceed
    FD_EST_TOL: the sample alone would pick steps with negative noise when the motor is asked just
    what it has (and bias the estimate low); the filter alone lags behind a restore.
    """
    if deficit_f > est_tol and deficit > est_tol:  # delivers less than asked: its power is r P_h
        r = F[F_R_HAT, i] + a * (r_meas - F[F_R_HAT, i])
        r = 0.0 if 0.0 > r else r  # min(max(r, 0.0), 1.0) with Python's semantics
        r = 1.0 if 1.0 < r else r
        F[F_R_HAT, i] = r
        I[I_RAISE, i] = 0
    elif F[F_R_F, i] > F[F_R_HAT, i] + est_tol:  # delivered more than a failed motor could
        I[I_RAISE, i] += 1
    else:
        I[I_RAISE, i] = 0
    if I[I_RAISE, i] >= N:
        # Proof of more power than believed (a motor at r delivers at most r P_h whatever it is asked):
        # clear it. If it is still limited at a new level, the next saturation re-detects it there.
        I[I_LATCHED, i] = 0
        F[F_R_HAT, i] = 1.0
        F[F_R_BASIS, i] = 1.0
        F[F_R_EVENT, i] = 1.0
        I[I_RAISE, i] = 0
        I[I_SUSPECT, i] = 0
        F[F_SUSPECT_R_SUM, i] = 0.0
        for k in range(ring.shape[0]):  # the window holds the failed period's deficit: forget it
            ring[k, i] = 0.0
        return EV_RESTORED, True
    ev = EV_NONE
    if abs(F[F_R_HAT, i] - F[F_R_EVENT, i]) >= G[G_EV_STEP]:
        F[F_R_EVENT, i] = F[F_R_HAT, i]
        ev = EV_ESTIMATE
    if abs(F[F_R_HAT, i] - F[F_R_BASIS, i]) >= G[G_PUB_STEP]:
        F[F_R_BASIS, i] = F[F_R_HAT, i]
        return ev, True
    return ev, False


@njit(KERNEL_SIG, cache=True)
def detector_step(n, P, u_cmd, G, S, F, I, ring, gap):  # noqa: E741 (I: the int state, as documented above)
    """One detector step over the state arrays (layout above); returns the _R_* bits.

    n, P, u_cmd (6,): reported speed rad/s, shaft power W, previous command rad/s^2. ``gap``: the step
    counter did not follow the previous one, so the speed window restarts first. Every operation
    mirrors the numpy formulation in order (see the module docstring), with numpy's results for
    equal operands (the comments say which numpy call a line stands for).
    """
    for i in range(6):
        if not (math.isfinite(n[i]) and math.isfinite(P[i]) and math.isfinite(u_cmd[i])):
            return R_BAD
    W = ring.shape[0]
    if gap:  # _restart_speed_window
        for k in range(W):
            for i in range(6):
                ring[k, i] = 0.0
        S[S_RING_POS] = 0
        S[S_RING_COUNT] = 0
        S[S_HAS_PREV] = 0
    dt = G[G_DT]
    Ip = G[G_IP]
    K = G[G_K]
    Ph = G[G_PH]
    P_peak = G[G_PPEAK]
    u_cap = G[G_UCAP]
    a = G[G_ALPHA]
    est_tol = G[G_EST_TOL]
    N = S[S_DEBOUNCE]
    has_prev = S[S_HAS_PREV] != 0
    deficit = np.empty(6)
    r_meas = np.empty(6)
    speed_def = np.zeros(6)
    for i in range(6):
        x = n[i]
        x = x if x > 0.0 else 0.0  # n_pos = np.maximum(n, 0.0) (0.0, not -0.0, for n = -0.0)
        u_max = motor_input_limit(x, P_peak, u_cap, Ip)  # eq. (14) with the healthy peak power
        ue = u_cmd[i]
        ue = 0.0 if ue < 0.0 else (u_max if ue > u_max else ue)  # np.clip
        deficit[i] = (Ip * ue * x - P[i]) / Ph  # power deficit, x P_h
        r_meas[i] = P[i] / Ph
        F[F_R_F, i] += a * (r_meas[i] - F[F_R_F, i])
        F[F_D_F, i] += a * (deficit[i] - F[F_D_F, i])
        if has_prev:  # eq. (12) one-step prediction from the previous sample
            pn = F[F_PREV_N, i]
            pred = pn + dt * ((-K) * (pn * pn) + F[F_PREV_U_EXP, i])
            pred = pred if pred > 0.0 else 0.0  # np.maximum(..., 0.0)
            ring[S[S_RING_POS], i] = x - pred
        F[F_PREV_N, i] = x
        F[F_PREV_U_EXP, i] = ue
    if has_prev:
        S[S_RING_POS] = (S[S_RING_POS] + 1) % W
        S[S_RING_COUNT] = min(S[S_RING_COUNT] + 1, W)
        for i in range(6):
            acc = ring[0, i]  # row by row, as numpy's ring.sum(axis=0)
            for k in range(1, W):
                acc += ring[k, i]
            speed_def[i] = -acc / (W * dt)
    S[S_HAS_PREV] = 1

    out = 0
    # Margins over the motors not latched (np.max propagates NaN, and max(old, nan) keeps old).
    m = np.full(4, -np.inf)  # over the free motors: power, speed; over the free and gated ones: power, speed
    seen = np.zeros(4, dtype=np.bool_)
    nan = np.zeros(4, dtype=np.bool_)
    for i in range(6):
        if I[I_LATCHED, i] != 0:
            continue
        gated = r_meas[i] < G[G_R_MAX]
        for j in range(4):
            if j >= 2 and not gated:
                break
            v = deficit[i] if j % 2 == 0 else speed_def[i]
            seen[j] = True
            if math.isnan(v):
                nan[j] = True
            elif v > m[j]:
                m[j] = v
    for j in range(4):
        if seen[j] and not nan[j] and m[j] > G[G_MAX_PWR + j]:
            G[G_MAX_PWR + j] = m[j]
            out |= R_MAX

    any_latched = False
    for i in range(6):
        I[I_EVENT, i] = EV_NONE
        if I[I_LATCHED, i] != 0:
            ev, chg = _track(i, deficit[i], F[F_D_F, i], r_meas[i], N, a, est_tol, G, F, I, ring)
            if chg:
                out |= R_CHANGED
            if ev != EV_NONE:
                I[I_EVENT, i] = ev
                out |= R_EVENTS
            any_latched |= I[I_LATCHED, i] != 0
            continue
        pwr_ev = deficit[i] > G[G_PWR_TOL]
        spd_ev = speed_def[i] > G[G_SPD_TOL]
        if (pwr_ev or spd_ev) and r_meas[i] < G[G_R_MAX]:
            I[I_SUSPECT, i] += 1
            F[F_SUSPECT_R_SUM, i] += r_meas[i]
            I[I_SUSPECT_PWR, i] = 1 if pwr_ev else 0
        else:
            I[I_SUSPECT, i] = 0
            F[F_SUSPECT_R_SUM, i] = 0.0
        if I[I_SUSPECT, i] >= N:
            r = F[F_SUSPECT_R_SUM, i] / I[I_SUSPECT, i]
            r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)  # np.clip
            I[I_LATCHED, i] = 1
            F[F_R_HAT, i] = r
            F[F_R_BASIS, i] = r
            F[F_R_EVENT, i] = r
            F[F_R_F, i] = r  # the filter still remembers the healthy power: restart it at the estimate
            I[I_RAISE, i] = 0
            I[I_SUSPECT, i] = 0
            F[F_SUSPECT_R_SUM, i] = 0.0
            I[I_EVENT, i] = EV_LOST
            out |= R_CHANGED | R_EVENTS
            any_latched = True
    if any_latched:
        out |= R_LATCHED
    return out


# ---- the numpy reference (same signature, same results) -------------------------------------------------
def _track_reference(i, deficit, deficit_f, r_meas, N, a, est_tol, G, F, I, ring):  # noqa: E741
    """``_track`` in Python (the detector's numpy formulation before the kernel)."""
    if deficit_f > est_tol and deficit > est_tol:
        F[F_R_HAT, i] = min(max(F[F_R_HAT, i] + a * (r_meas - F[F_R_HAT, i]), 0.0), 1.0)
        I[I_RAISE, i] = 0
    elif F[F_R_F, i] > F[F_R_HAT, i] + est_tol:
        I[I_RAISE, i] += 1
    else:
        I[I_RAISE, i] = 0
    if I[I_RAISE, i] >= N:
        I[I_LATCHED, i] = 0
        F[[F_R_HAT, F_R_BASIS, F_R_EVENT], i] = 1.0
        I[I_RAISE, i] = 0
        I[I_SUSPECT, i] = 0
        F[F_SUSPECT_R_SUM, i] = 0.0
        ring[:, i] = 0.0
        return EV_RESTORED, True
    ev = EV_NONE
    if abs(F[F_R_HAT, i] - F[F_R_EVENT, i]) >= G[G_EV_STEP]:
        F[F_R_EVENT, i] = F[F_R_HAT, i]
        ev = EV_ESTIMATE
    if abs(F[F_R_HAT, i] - F[F_R_BASIS, i]) >= G[G_PUB_STEP]:
        F[F_R_BASIS, i] = F[F_R_HAT, i]
        return ev, True
    return ev, False


def detector_step_reference(n, P, u_cmd, G, S, F, I, ring, gap) -> int:  # noqa: E741
    """``detector_step`` in numpy: whole-vector operations where the kernel loops (eq. 14 by ``np.where``,
    the window summed with ``ring.sum(axis=0)``), the per-motor latch logic in Python."""
    n = np.asarray(n, dtype=float)
    P = np.asarray(P, dtype=float)
    u = np.asarray(u_cmd, dtype=float)
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(P)) and np.all(np.isfinite(u))):
        return R_BAD
    W = ring.shape[0]
    if gap:
        ring[:] = 0.0
        S[S_RING_POS] = S[S_RING_COUNT] = S[S_HAS_PREV] = 0
    dt, Ip, K, Ph, P_peak, u_cap = (float(G[j]) for j in (G_DT, G_IP, G_K, G_PH, G_PPEAK, G_UCAP))
    a, est_tol, N = float(G[G_ALPHA]), float(G[G_EST_TOL]), int(S[S_DEBOUNCE])
    has_prev = S[S_HAS_PREV] != 0
    n_pos = np.maximum(n, 0.0)
    with np.errstate(divide="ignore"):
        u_max = np.where(n_pos * u_cap * Ip <= P_peak, u_cap, P_peak / (Ip * n_pos))  # eq. (14), healthy peak
    u_exp = np.clip(u, 0.0, u_max)
    deficit = (Ip * u_exp * n_pos - P) / Ph
    r_meas = P / Ph
    F[F_R_F] += a * (r_meas - F[F_R_F])
    F[F_D_F] += a * (deficit - F[F_D_F])
    speed_def = np.zeros(N_ROTORS)
    if has_prev:
        pn = F[F_PREV_N]
        pred = np.maximum(pn + dt * ((-K) * (pn * pn) + F[F_PREV_U_EXP]), 0.0)
        ring[S[S_RING_POS]] = n_pos - pred
    F[F_PREV_N] = n_pos
    F[F_PREV_U_EXP] = u_exp
    if has_prev:
        S[S_RING_POS] = (S[S_RING_POS] + 1) % W
        S[S_RING_COUNT] = min(S[S_RING_COUNT] + 1, W)
        speed_def = -ring.sum(axis=0) / (W * dt)
    S[S_HAS_PREV] = 1
    out = 0
    free = I[I_LATCHED] == 0
    fg = free & (r_meas < G[G_R_MAX])
    for j, (mask, v) in enumerate(((free, deficit), (free, speed_def), (fg, deficit), (fg, speed_def))):
        if np.any(mask):
            m = float(np.max(v[mask]))
            if m > G[G_MAX_PWR + j]:
                G[G_MAX_PWR + j] = m
                out |= R_MAX
    any_latched = False
    for i in range(N_ROTORS):
        I[I_EVENT, i] = EV_NONE
        if I[I_LATCHED, i] != 0:
            ev, chg = _track_reference(i, float(deficit[i]), float(F[F_D_F, i]), float(r_meas[i]), N, a, est_tol,
                                       G, F, I, ring)
            out |= R_CHANGED if chg else 0
            if ev != EV_NONE:
                I[I_EVENT, i] = ev
                out |= R_EVENTS
            any_latched |= I[I_LATCHED, i] != 0
            continue
        pwr_ev = deficit[i] > G[G_PWR_TOL]
        if (pwr_ev or speed_def[i] > G[G_SPD_TOL]) and r_meas[i] < G[G_R_MAX]:
            I[I_SUSPECT, i] += 1
            F[F_SUSPECT_R_SUM, i] += r_meas[i]
            I[I_SUSPECT_PWR, i] = 1 if pwr_ev else 0
        else:
            I[I_SUSPECT, i] = 0
            F[F_SUSPECT_R_SUM, i] = 0.0
        if I[I_SUSPECT, i] >= N:
            r = float(np.clip(F[F_SUSPECT_R_SUM, i] / I[I_SUSPECT, i], 0.0, 1.0))
            I[I_LATCHED, i] = 1
            F[[F_R_HAT, F_R_BASIS, F_R_EVENT, F_R_F], i] = r
            I[I_RAISE, i] = 0
            I[I_SUSPECT, i] = 0
            F[F_SUSPECT_R_SUM, i] = 0.0
            I[I_EVENT, i] = EV_LOST
            out |= R_CHANGED | R_EVENTS
            any_latched = True
    if any_latched:
        out |= R_LATCHED
    return out


def _warm_up() -> None:
    """One kernel call on scratch state, at import: numba matches plain (writable, contiguous) input arrays
    to the kernel's signature on their first call, about 0.3 ms that should not land in a 1 ms step."""
    v = np.zeros(N_ROTORS)
    S = np.zeros(S_ROWS, dtype=np.int64)
    S[S_DEBOUNCE] = 1
    detector_step(v, v, v, np.ones(G_ROWS), S, np.zeros((F_ROWS, N_ROTORS)),
                   np.zeros((I_ROWS, N_ROTORS), dtype=np.int64), np.zeros((1, N_ROTORS)), False)


_warm_up()


