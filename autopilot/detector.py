"""Motor fault detector: which motor lost power and how much is left, from ESC telemetry alone.

The paper assumes the failure known; this core finds it. It implements the harness's
``StatusSource`` protocol and publishes the ``FailureStatus`` that the rho scheduler (eq. 3) and the
input limits (eq. 13-14) consume.

Inputs (every 1 ms step, ``update``):
    t_s          simulated time of the step about to be controlled, s
    u_cmd_prev   (6,) the propeller-acceleration commands the autopilot sent on the previous step, rad/s^2
    telemetry    the ESC reports of that previous step (``EscTelemetry``: step counter, rotor speed
                 (6,) rad/s, shaft power (6,) W), or None when none arrived
Outputs:
    ``FailureStatus`` (motor 1..6 or None, remaining fraction r of hover power), ``events`` (detection,
    estimate change, restore), ``counters``.
State:
    per motor: the debounce counter, a ring buffer of speed-prediction residuals, a low-passed power
    ratio, and for a latched motor its estimate r_hat; the previous sample (speed, expected input).

What it uses: only ``rotor_speed_rad_s`` and ``power_W`` of the telemetry (the two quantities a real
ESC measures and the CAN status frame carries), its own previous commands, and its own airframe copy
(P_h, I_p, K, peak power ratio, torque cap). It never reads the telemetry's ``u_applied_rad_s2`` or
``flags``, the injection command or the plant's failure list.

Model (eq. 12-14). A healthy ESC applies u_exp = clip(u_cmd, 0, u_max_h(n)), u_max_h(n) =
min(peak P_h / (I_p n), u_cap), and reports shaft power P = I_p u n. Two residuals per motor:

- power deficit  d = (I_p u_exp n - P) / P_h  (in units of P_h; exactly 0 for a healthy motor with
  a matching airframe, however hard it is driven into its power peak or torque cap);
- speed deficit  the input the rotor did not get, from eq. (12): over a window of W steps,
  u_def = -(1 / (W dt)) sum_k [n_k - (n_{k-1} + dt (-K n_{k-1}^2 + u_exp_{k-1}))]. The sum telescopes,
  so speed noise enters once per window, not once per step. This is what sees a dead motor at
  n ~ 0, where every power is 0.

A motor is *suspect* on a step when (d > FD_PWR_TOL or u_def > FD_SPD_TOL) and its reported power
is below FD_R_MAX x P_h (a motor delivering near or above hover power has not lost power in the
sense of eq. 13, whatever the residuals say). FD_DEBOUNCE_MS consecutive suspect steps latch it,
with r_hat = the mean of P / P_h over those steps (while saturated, a derated motor delivers exactly
r P_h). Once latched the estimate is a set-membership update. While the motor delivers clearly less
than asked (d above FD_EST_TOL, on the step and low-passed with FD_EST_TAU_MS) its power is r P_h, and r_hat
low-passes toward P / P_h (time constant FD_EST_TAU_MS): this follows a ramped failure down, or a
re-injection at a higher fraction up. A motor left with r delivers at most r P_h whatever it is
asked (eq. 14 caps u n at r P_h / I_p, in the torque-capped region too), so when it delivers what
it was asked and its low-passed power exceeds r_hat + FD_EST_TOL for FD_DEBOUNCE_MS, it has more
power than a motor at r_hat could have: it is cleared (``restored`` event, MAV_CMD_INJECT_FAILURE
type OK). If it is in fact still limited at a higher level, its next saturation re-detects it
there, with a new ``lost`` event, within FD_DEBOUNCE_MS.

Observability of a restore: the controller never commands a motor above the limit it is told, so a
motor published at exactly r_hat could never show that it has more. So the detector probes: every
FD_PROBE_S after the first latch, for FD_PROBE_MS, it publishes r_hat + FD_PROBE (capped at 1). The
controller may then ask a little more than the motor is believed to have; a still-failed motor
refuses it (and the estimate stays measured), a restored one delivers it and is cleared, so a
restore is found within about FD_PROBE_S. Pulses rather than a permanent margin keep the
controller's model right between them (a permanent +0.02 moved case 3's small vx RMSE by 19%;
pulses move every channel by under 1%). FD_PROBE = 0 never probes (no restore detection in closed
loop); FD_PROBE_S = 0 probes continuously. Outside pulses the published fraction is r_hat, and it
moves only in steps of at least FD_PUB_HYST, so the MPC (which re-solves on every status change)
is not disturbed by noise.

Several latched motors: ``FailureStatus`` holds one motor, so the one with the smallest r_hat (the
larger loss) is published; the others stay latched, reported in ``estimates`` and ``events``.

Implementation: the per-step arithmetic (eq. 14's healthy input, the deficits and filters, the eq. 12
window, the suspect and clear debounces, the estimator) runs in one numba kernel (``_detector_step``)
over preallocated state arrays, so a step costs a few microseconds instead of some sixty small numpy
calls. Python keeps what is rare or unbounded: input validation, the step counter (any int), the
probe clock, events, counters and the published status. The kernel reproduces the numpy formulation
operation by operation (same evaluation order, numpy's max/clip semantics for equal values, the ring
summed in row order as numpy's axis-0 sum does), so results are bit-identical to it; the test suite
keeps that numpy formulation as its reference and compares the two on random telemetry.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numba import njit, types

from evtol.airframe import Airframe
from evtol.messages import HEALTHY, N_ROTORS, FailureStatus

#: Event kinds.
EVENT_LOST = "lost"
EVENT_ESTIMATE = "estimate"
EVENT_RESTORED = "restored"
#: A latched motor's estimate change that produces an ``estimate`` event (fraction of P_h).
EVENT_ESTIMATE_STEP = 0.05


class DetectorConfigError(ValueError):
    """A detector parameter is out of range; the message names the parameter."""


def _p(param: str, unit: str, lo: float, hi: float, doc: str, kind: str = "float") -> dict:
    return {"param": param, "unit": unit, "min": lo, "max": hi, "doc": doc, "kind": kind}


@dataclass(frozen=True)
class DetectorConfig:
    """Detector thresholds. Every field but ``dt_s`` is a MAVLink parameter (``PARAMS`` lists them).

    Powers are in units of the hover power P_h (so the defaults carry over to another airframe).
    """

    enabled: bool = field(default=True, metadata=_p(
        "FD_EN", "bool", 0, 1, "Fault detector on (1); 0 publishes healthy, forgets every latch and never detects",
        "int"))
    power_tol: float = field(default=0.05, metadata=_p(
        "FD_PWR_TOL", "x P_h", 0.001, 1.0, "Power deficit (expected healthy shaft power minus reported) that "
        "makes a motor suspect"))
    speed_tol_rad_s2: float = field(default=25.0, metadata=_p(
        "FD_SPD_TOL", "rad/s^2", 0.1, 1000.0, "Mean input deficit over the speed window (eq. 12 residual) that "
        "makes a motor suspect"))
    speed_window_ms: int = field(default=40, metadata=_p(
        "FD_SPD_WIN_MS", "ms", 2, 500, "Length of the speed-residual window", "int"))
    debounce_ms: int = field(default=5, metadata=_p(
        "FD_DEBOUNCE_MS", "ms", 1, 1000, "Consecutive suspect steps before a motor is declared failed "
        "(also the persistence needed to clear one)", "int"))
    max_fraction: float = field(default=0.95, metadata=_p(
        "FD_R_MAX", "x P_h", 0.05, 1.0, "A motor is suspect only while it reports less than this power"))
    estimate_tol: float = field(default=0.01, metadata=_p(
        "FD_EST_TOL", "x P_h", 0.001, 0.5, "Latched motor: deficit above this = saturated (the estimate tracks its "
        "power); power above estimate + this while not saturated = it has more (cleared)"))
    estimate_tau_ms: float = field(default=10.0, metadata=_p(
        "FD_EST_TAU_MS", "ms", 1.0, 1000.0, "Time constant of the power-ratio low-pass used by the estimator"))
    probe: float = field(default=0.02, metadata=_p(
        "FD_PROBE", "x P_h", 0.0, 0.2, "During a probe pulse the published fraction is estimate + this, so that a "
        "restored motor can show it (0: never probe, no restore detection in closed loop)"))
    probe_period_s: float = field(default=1.0, metadata=_p(
        "FD_PROBE_S", "s", 0.0, 600.0, "Period of the probe pulses after a detection (0: probe continuously)"))
    probe_ms: float = field(default=30.0, metadata=_p(
        "FD_PROBE_MS", "ms", 1.0, 10000.0, "Length of one probe pulse"))
    publish_step: float = field(default=0.01, metadata=_p(
        "FD_PUB_HYST", "x P_h", 0.0, 0.2, "The published fraction changes only when the estimate moved this much"))
    #: Step of the telemetry / control loop, s (the loop rate; not a parameter).
    dt_s: float = 1e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "dt_s":
                if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 0.1):
                    raise DetectorConfigError(f"dt_s must be in (0, 0.1] s, got {v!r}")
                continue
            m = f.metadata
            if f.name == "enabled":
                if not isinstance(v, (bool, int)) or int(v) not in (0, 1):
                    raise DetectorConfigError(f"{m['param']} (enabled) must be 0 or 1, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise DetectorConfigError(f"{m['param']} ({f.name}) must be a finite number, got {v!r}")
            if m["kind"] == "int" and v != int(v):
                raise DetectorConfigError(f"{m['param']} ({f.name}) must be an integer, got {v!r}")
            if not m["min"] <= v <= m["max"]:
                raise DetectorConfigError(
                    f"{m['param']} ({f.name}) = {v!r} outside [{m['min']}, {m['max']}] {m['unit']}: {m['doc']}")
        if self.probe_period_s > 0 and self.probe_ms * 1e-3 >= self.probe_period_s:
            raise DetectorConfigError(f"FD_PROBE_MS ({self.probe_ms} ms) must be shorter than FD_PROBE_S "
                                      f"({self.probe_period_s} s), or set FD_PROBE_S = 0 to probe continuously")
        for name in ("speed_window_ms", "debounce_ms", "estimate_tau_ms", "probe_ms"):
            if getattr(self, name) * 1e-3 < self.dt_s * (1 - 1e-9):
                raise DetectorConfigError(f"{name} must be at least one step ({self.dt_s * 1e3:g} ms)")

    @property
    def debounce_steps(self) -> int:
        return max(1, int(round(self.debounce_ms * 1e-3 / self.dt_s)))

    @property
    def speed_window_steps(self) -> int:
        return max(1, int(round(self.speed_window_ms * 1e-3 / self.dt_s)))

    @classmethod
    def from_params(cls, values: Mapping[str, float], *, dt_s: float = 1e-3) -> DetectorConfig:
        """From MAVLink parameter values (name -> value); missing names keep the defaults.

        Unknown FD_* names raise DetectorConfigError; names of other groups are ignored.
        """
        by_param = {f.metadata["param"]: f for f in dataclasses.fields(cls) if "param" in f.metadata}
        unknown = sorted(k for k in values if k.startswith("FD_") and k not in by_param)
        if unknown:
            raise DetectorConfigError(f"unknown detector parameters {unknown}; valid: {sorted(by_param)}")
        kw: dict = {"dt_s": dt_s}
        for name, f in by_param.items():
            if name in values:
                v = float(values[name])
                if f.name == "enabled":
                    if v not in (0.0, 1.0):
                        raise DetectorConfigError(f"FD_EN must be 0 or 1, got {v!r}")
                    kw[f.name] = bool(v)
                elif f.metadata["kind"] == "int":
                    if not math.isfinite(v) or v != int(v):
                        raise DetectorConfigError(f"{name} must be an integer, got {v!r}")
                    kw[f.name] = int(v)
                else:
                    kw[f.name] = v
        return cls(**kw)


def check_params(values: Mapping[str, float]) -> str | None:
    """Cross-parameter rule for the parameter store (``autopilot.params.CrossCheck``): None when the FD_*
    values make a valid DetectorConfig, else the one-line reason (e.g. FD_PROBE_MS >= FD_PROBE_S), so
    that a PARAM_SET breaking a cross rule is refused instead of failing later in a subscriber."""
    try:
        DetectorConfig.from_params(values)
    except DetectorConfigError as exc:
        return str(exc)
    return None


def param_table() -> list[dict]:
    """The FD_* parameters: name, kind, default, min, max, unit, description (docs and registration)."""
    out = []
    for f in dataclasses.fields(DetectorConfig):
        m = f.metadata
        if "param" not in m:
            continue
        default = f.default
        out.append({"name": m["param"], "field": f.name, "kind": m["kind"],
                    "default": int(default) if m["kind"] == "int" else float(default),
                    "min": m["min"], "max": m["max"], "unit": m["unit"], "description": m["doc"]})
    return out


@dataclass(frozen=True)
class DetectionEvent:
    """A change the autopilot reports (STATUSTEXT): a motor lost power, its estimate moved, or it is back.

    ``power_fraction`` is the estimated remaining fraction of hover power r (eq. 13); ``channel`` says
    which residual latched a ``lost`` event ("power" or "speed").
    """

    t_s: float
    step: int
    motor: int
    kind: str
    power_fraction: float
    channel: str = ""

    @property
    def text(self) -> str:
        pct = int(round(100.0 * self.power_fraction))
        if self.kind == EVENT_LOST:
            return f"motor {self.motor} lost power: {pct}% left"
        if self.kind == EVENT_ESTIMATE:
            return f"motor {self.motor} power estimate: {pct}% left"
        return f"motor {self.motor} power restored"


@dataclass
class DetectorCounters:
    """What the detector has seen. ``bad_telemetry``: wrong shape or non-finite (dropped);
    ``step_gaps``: telemetry whose step counter did not follow the previous one (speed window reset)."""

    updates: int = 0
    no_telemetry: int = 0
    bad_telemetry: int = 0
    step_gaps: int = 0
    detections: int = 0
    clears: int = 0
    status_changes: int = 0
    #: Largest residuals seen on motors not latched, over the whole run (margins against the thresholds):
    #: power deficit (x P_h) and speed-window input deficit (rad/s^2), each over every sample and over the
    #: samples that passed the FD_R_MAX gate (the ones that could have made a motor suspect).
    max_power_deficit: float = 0.0
    max_speed_deficit_rad_s2: float = 0.0
    max_gated_power_deficit: float = 0.0
    max_gated_speed_deficit_rad_s2: float = 0.0


# ---- compiled per-step core ------------------------------------------------------------------
# The kernel's state lives in a few preallocated arrays (rotor i in column i):
#   G (_G_ROWS,) float: parameters (written when the config changes) and the four max_* counters;
#   S (_S_ROWS,) int: speed-ring position and fill, "previous sample valid", debounce steps;
#   F (_F_ROWS, 6) float and I (_I_ROWS, 6) int: per-rotor state; ring (W, 6): eq. (12) increments.
_G_DT, _G_IP, _G_K, _G_PH, _G_PPEAK, _G_UCAP = 0, 1, 2, 3, 4, 5
_G_PWR_TOL, _G_SPD_TOL, _G_R_MAX, _G_EST_TOL, _G_ALPHA, _G_EV_STEP, _G_PUB_STEP = 6, 7, 8, 9, 10, 11, 12
_G_MAX_PWR, _G_MAX_SPD, _G_MAX_GATED_PWR, _G_MAX_GATED_SPD = 13, 14, 15, 16
_G_ROWS = 17
_S_RING_POS, _S_RING_COUNT, _S_HAS_PREV, _S_DEBOUNCE = 0, 1, 2, 3
_S_ROWS = 4
_F_R_F, _F_D_F, _F_R_HAT, _F_R_BASIS, _F_R_EVENT, _F_SUSPECT_R_SUM, _F_PREV_N, _F_PREV_U_EXP = range(8)
_F_ROWS = 8
_I_SUSPECT, _I_SUSPECT_PWR, _I_LATCHED, _I_RAISE, _I_EVENT = range(5)
_I_ROWS = 5
# Per-rotor event codes the kernel leaves in I[_I_EVENT] (at most one per rotor and step).
_EV_NONE, _EV_LOST, _EV_ESTIMATE, _EV_RESTORED = 0, 1, 2, 3
# Bits of the kernel's return value.
_R_BAD = 1  # non-finite input: nothing was changed
_R_CHANGED = 2  # a latch, a clear or a published-basis move: publish again
_R_EVENTS = 4  # I[_I_EVENT] holds at least one event
_R_MAX = 8  # a max_* counter in G moved
_R_LATCHED = 16  # at least one motor is latched after the step

# Compiled once, at import (explicit signature, cached on disk): never inside a 1 ms step. The inputs are
# typed as any float64 vector (read-only, strided or unaligned included), so whatever array telemetry
# comes in (after np.asarray(..., dtype=float)) matches without a copy or a new compile.
_ANY_F64_VECTOR = types.Array(types.float64, 1, "A", readonly=True, aligned=False)
_KERNEL_SIG = types.int64(_ANY_F64_VECTOR, _ANY_F64_VECTOR, _ANY_F64_VECTOR, types.float64[::1], types.int64[::1],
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
        r = F[_F_R_HAT, i] + a * (r_meas - F[_F_R_HAT, i])
        r = 0.0 if 0.0 > r else r  # min(max(r, 0.0), 1.0) with Python's semantics
        r = 1.0 if 1.0 < r else r
        F[_F_R_HAT, i] = r
        I[_I_RAISE, i] = 0
    elif F[_F_R_F, i] > F[_F_R_HAT, i] + est_tol:  # delivered more than a failed motor could
        I[_I_RAISE, i] += 1
    else:
        I[_I_RAISE, i] = 0
    if I[_I_RAISE, i] >= N:
        # Proof of more power than believed (a motor at r delivers at most r P_h whatever it is asked):
        # clear it. If it is still limited at a new level, the next saturation re-detects it there.
        I[_I_LATCHED, i] = 0
        F[_F_R_HAT, i] = 1.0
        F[_F_R_BASIS, i] = 1.0
        F[_F_R_EVENT, i] = 1.0
        I[_I_RAISE, i] = 0
        I[_I_SUSPECT, i] = 0
        F[_F_SUSPECT_R_SUM, i] = 0.0
        for k in range(ring.shape[0]):  # the window holds the failed period's deficit: forget it
            ring[k, i] = 0.0
        return _EV_RESTORED, True
    ev = _EV_NONE
    if abs(F[_F_R_HAT, i] - F[_F_R_EVENT, i]) >= G[_G_EV_STEP]:
        F[_F_R_EVENT, i] = F[_F_R_HAT, i]
        ev = _EV_ESTIMATE
    if abs(F[_F_R_HAT, i] - F[_F_R_BASIS, i]) >= G[_G_PUB_STEP]:
        F[_F_R_BASIS, i] = F[_F_R_HAT, i]
        return ev, True
    return ev, False


@njit(_KERNEL_SIG, cache=True)
def _detector_step(n, P, u_cmd, G, S, F, I, ring, gap):  # noqa: E741 (I: the int state, as documented above)
    """One detector step over the state arrays (layout above); returns the _R_* bits.

    n, P, u_cmd (6,): reported speed rad/s, shaft power W, previous command rad/s^2. ``gap``: the step
    counter did not follow the previous one, so the speed window restarts first. Every operation
    mirrors the numpy formulation in order (see the module docstring), with numpy's results for
    equal operands (the comments say which numpy call a line stands for).
    """
    for i in range(6):
        if not (math.isfinite(n[i]) and math.isfinite(P[i]) and math.isfinite(u_cmd[i])):
            return _R_BAD
    W = ring.shape[0]
    if gap:  # _restart_speed_window
        for k in range(W):
            for i in range(6):
                ring[k, i] = 0.0
        S[_S_RING_POS] = 0
        S[_S_RING_COUNT] = 0
        S[_S_HAS_PREV] = 0
    dt = G[_G_DT]
    Ip = G[_G_IP]
    K = G[_G_K]
    Ph = G[_G_PH]
    P_peak = G[_G_PPEAK]
    u_cap = G[_G_UCAP]
    a = G[_G_ALPHA]
    est_tol = G[_G_EST_TOL]
    N = S[_S_DEBOUNCE]
    has_prev = S[_S_HAS_PREV] != 0
    deficit = np.empty(6)
    r_meas = np.empty(6)
    speed_def = np.zeros(6)
    for i in range(6):
        x = n[i]
        x = x if x > 0.0 else 0.0  # n_pos = np.maximum(n, 0.0) (0.0, not -0.0, for n = -0.0)
        # healthy_input, eq. (14) with the peak power: clip(u, 0, u_max_h(n))
        power_lim = P_peak / (Ip * (x if x > 1e-9 else 1e-9))  # np.maximum(n_pos, 1e-9)
        u_max = u_cap if x * Ip * u_cap <= P_peak else power_lim
        ue = u_cmd[i]
        ue = 0.0 if ue < 0.0 else (u_max if ue > u_max else ue)  # np.clip
        deficit[i] = (Ip * ue * x - P[i]) / Ph  # power deficit, x P_h
        r_meas[i] = P[i] / Ph
        F[_F_R_F, i] += a * (r_meas[i] - F[_F_R_F, i])
        F[_F_D_F, i] += a * (deficit[i] - F[_F_D_F, i])
        if has_prev:  # eq. (12) one-step prediction from the previous sample
            pn = F[_F_PREV_N, i]
            pred = pn + dt * ((-K) * (pn * pn) + F[_F_PREV_U_EXP, i])
            pred = pred if pred > 0.0 else 0.0  # np.maximum(..., 0.0)
            ring[S[_S_RING_POS], i] = x - pred
        F[_F_PREV_N, i] = x
        F[_F_PREV_U_EXP, i] = ue
    if has_prev:
        S[_S_RING_POS] = (S[_S_RING_POS] + 1) % W
        S[_S_RING_COUNT] = min(S[_S_RING_COUNT] + 1, W)
        for i in range(6):
            acc = ring[0, i]  # row by row, as numpy's ring.sum(axis=0)
            for k in range(1, W):
                acc += ring[k, i]
            speed_def[i] = -acc / (W * dt)
    S[_S_HAS_PREV] = 1

    out = 0
    # Margins over the motors not latched (np.max propagates NaN, and max(old, nan) keeps old).
    m = np.full(4, -np.inf)  # over the free motors: power, speed; over the free and gated ones: power, speed
    seen = np.zeros(4, dtype=np.bool_)
    nan = np.zeros(4, dtype=np.bool_)
    for i in range(6):
        if I[_I_LATCHED, i] != 0:
            continue
        gated = r_meas[i] < G[_G_R_MAX]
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
        if seen[j] and not nan[j] and m[j] > G[_G_MAX_PWR + j]:
            G[_G_MAX_PWR + j] = m[j]
            out |= _R_MAX

    any_latched = False
    for i in range(6):
        I[_I_EVENT, i] = _EV_NONE
        if I[_I_LATCHED, i] != 0:
            ev, chg = _track(i, deficit[i], F[_F_D_F, i], r_meas[i], N, a, est_tol, G, F, I, ring)
            if chg:
                out |= _R_CHANGED
            if ev != _EV_NONE:
                I[_I_EVENT, i] = ev
                out |= _R_EVENTS
            any_latched |= I[_I_LATCHED, i] != 0
            continue
        pwr_ev = deficit[i] > G[_G_PWR_TOL]
        spd_ev = speed_def[i] > G[_G_SPD_TOL]
        if (pwr_ev or spd_ev) and r_meas[i] < G[_G_R_MAX]:
            I[_I_SUSPECT, i] += 1
            F[_F_SUSPECT_R_SUM, i] += r_meas[i]
            I[_I_SUSPECT_PWR, i] = 1 if pwr_ev else 0
        else:
            I[_I_SUSPECT, i] = 0
            F[_F_SUSPECT_R_SUM, i] = 0.0
        if I[_I_SUSPECT, i] >= N:
            r = F[_F_SUSPECT_R_SUM, i] / I[_I_SUSPECT, i]
            r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)  # np.clip
            I[_I_LATCHED, i] = 1
            F[_F_R_HAT, i] = r
            F[_F_R_BASIS, i] = r
            F[_F_R_EVENT, i] = r
            F[_F_R_F, i] = r  # the filter still remembers the healthy power: restart it at the estimate
            I[_I_RAISE, i] = 0
            I[_I_SUSPECT, i] = 0
            F[_F_SUSPECT_R_SUM, i] = 0.0
            I[_I_EVENT, i] = _EV_LOST
            out |= _R_CHANGED | _R_EVENTS
            any_latched = True
    if any_latched:
        out |= _R_LATCHED
    return out


def _warm_up() -> None:
    """One kernel call on scratch state, at import: numba matches plain (writable, contiguous) input arrays
    to the kernel's signature on their first call, about 0.3 ms that should not land in a 1 ms step."""
    v = np.zeros(N_ROTORS)
    S = np.zeros(_S_ROWS, dtype=np.int64)
    S[_S_DEBOUNCE] = 1
    _detector_step(v, v, v, np.ones(_G_ROWS), S, np.zeros((_F_ROWS, N_ROTORS)),
                   np.zeros((_I_ROWS, N_ROTORS), dtype=np.int64), np.zeros((1, N_ROTORS)), False)


_warm_up()


class FaultDetector:
    """ESC-telemetry fault detector (see the module docstring). Implements ``StatusSource``."""

    def __init__(self, airframe: Airframe, config: DetectorConfig | None = None) -> None:
        self._config = config or DetectorConfig()
        if not isinstance(self._config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(self._config).__name__}")
        self.airframe = airframe
        self._Ip = airframe.rotor_spin_kg_m2
        self._K = airframe.resistant_coefficient_1_rad
        self._Ph = airframe.hover_power_W
        self._P_peak = airframe.peak_power_ratio * airframe.hover_power_W
        self._u_cap = airframe.torque_cap_input_rad_s2
        self.events: list[DetectionEvent] = []
        self.counters = DetectorCounters()
        self._G = np.zeros(_G_ROWS)
        self._S = np.zeros(_S_ROWS, dtype=np.int64)
        self._margins: tuple = ()  # the max_* counters as last copied to or from G (never equal at first)
        self._set_params()
        self.reset()

    @property
    def config(self) -> DetectorConfig:
        return self._config

    @config.setter
    def config(self, config: DetectorConfig) -> None:
        """Change the parameters in flight (FD_* set over MAVLink): latched motors and their estimates
        are kept; a new speed-window length restarts the speed window; FD_EN = 0 publishes healthy at
        the next update and forgets every latch."""
        if not isinstance(config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        resize = config.speed_window_steps != self._config.speed_window_steps
        self._config = config
        self._set_params()
        if resize:
            self._ring = np.zeros((config.speed_window_steps, N_ROTORS))
            self._restart_speed_window()

    def _set_params(self) -> None:
        """The kernel's parameters from the config and the airframe copy (G rows, S debounce)."""
        c = self._config
        G = self._G
        G[_G_DT] = c.dt_s
        G[_G_IP] = self._Ip
        G[_G_K] = self._K
        G[_G_PH] = self._Ph
        G[_G_PPEAK] = self._P_peak
        G[_G_UCAP] = self._u_cap
        G[_G_PWR_TOL] = c.power_tol
        G[_G_SPD_TOL] = c.speed_tol_rad_s2
        G[_G_R_MAX] = c.max_fraction
        G[_G_EST_TOL] = c.estimate_tol
        G[_G_ALPHA] = c.dt_s / (c.estimate_tau_ms * 1e-3)
        G[_G_EV_STEP] = EVENT_ESTIMATE_STEP
        G[_G_PUB_STEP] = max(c.publish_step, 1e-12)
        self._S[_S_DEBOUNCE] = c.debounce_steps
        self._probe_period = max(1, int(round(c.probe_period_s / c.dt_s)))
        self._probe_pulse = max(1, int(round(c.probe_ms * 1e-3 / c.dt_s)))

    # ---- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: all motors healthy (events and counters are kept)."""
        W = self.config.speed_window_steps
        F = np.zeros((_F_ROWS, N_ROTORS))
        F[_F_R_F] = 1.0
        F[_F_R_HAT] = 1.0
        F[_F_R_BASIS] = 1.0
        F[_F_R_EVENT] = 1.0
        self._F = F
        self._I = np.zeros((_I_ROWS, N_ROTORS), dtype=np.int64)
        self._ring = np.zeros((W, N_ROTORS))
        self._S[_S_RING_POS] = 0
        self._S[_S_RING_COUNT] = 0
        self._S[_S_HAS_PREV] = 0
        self._last_step: int | None = None
        self._any_latched = False
        self._probe_step0: int | None = None  # step of the latch that started the probe clock
        self._probing = False
        self._status = HEALTHY

    @property
    def status(self) -> FailureStatus:
        """The published status (what the controller is given)."""
        return self._status

    @property
    def estimate(self) -> FailureStatus:
        """The published motor with its estimated fraction r_hat (without FD_PROBE): what to report to
        the ground (e.g. NAMED_VALUE FD_PWR), while ``status`` is what the controller is given."""
        if self._status.motor is None:
            return HEALTHY
        return FailureStatus(self._status.motor, float(self._F[_F_R_HAT, self._status.motor - 1]))

    @property
    def estimates(self) -> dict[int, float]:
        """Latched motors (1..6) -> estimated remaining fraction r_hat of hover power."""
        latched, r_hat = self._I[_I_LATCHED].tolist(), self._F[_F_R_HAT].tolist()
        return {i + 1: r_hat[i] for i in range(N_ROTORS) if latched[i]}

    @property
    def first_detection(self) -> DetectionEvent | None:
        return next((e for e in self.events if e.kind == EVENT_LOST), None)

    # ---- the StatusSource protocol ------------------------------------------------------
    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry) -> FailureStatus:
        """One step: telemetry of the previous step and the command sent in it -> status.

        ``telemetry`` None (none arrived) or malformed (wrong shapes, non-finite) is counted and
        changes nothing; a step counter that does not follow the previous one restarts the speed
        window (a difference across a gap would be meaningless).
        """
        self.counters.updates += 1
        c = self._config
        if not c.enabled:  # FD_EN = 0: healthy, and a later FD_EN = 1 starts from scratch
            status = self._publish(HEALTHY)
            if self._last_step is not None or self._any_latched:
                self.reset()
            return status
        if telemetry is None:
            self.counters.no_telemetry += 1
            return self._status
        try:
            n = np.asarray(telemetry.rotor_speed_rad_s, dtype=float)
            P = np.asarray(telemetry.power_W, dtype=float)
            u = np.asarray(u_cmd_prev, dtype=float)
            step = int(telemetry.step)
        except (AttributeError, TypeError, ValueError):
            self.counters.bad_telemetry += 1
            return self._status
        if n.shape != (N_ROTORS,) or P.shape != (N_ROTORS,) or u.shape != (N_ROTORS,):
            self.counters.bad_telemetry += 1
            return self._status
        # The finite check is the kernel's first act (it returns _R_BAD before changing anything).
        self._step(float(t_s), step, n, P, u)
        return self._status

    # ---- core ----------------------------------------------------------------------------
    def _restart_speed_window(self) -> None:
        self._ring[:] = 0.0
        self._S[_S_RING_POS] = 0
        self._S[_S_RING_COUNT] = 0
        self._S[_S_HAS_PREV] = 0

    def healthy_input(self, u_cmd: np.ndarray, n: np.ndarray) -> np.ndarray:
        """u_exp (6,) rad/s^2: what a healthy ESC applies for commands u_cmd at speeds n (eq. 14, r = peak).

        The numpy form of what the kernel computes on every step (kept for callers and tests)."""
        n_pos = np.maximum(n, 0.0)
        power_lim = self._P_peak / (self._Ip * np.maximum(n_pos, 1e-9))
        u_max = np.where(n_pos * self._Ip * self._u_cap <= self._P_peak, self._u_cap, power_lim)
        return np.clip(u_cmd, 0.0, u_max)

    def _step(self, t_s: float, step: int, n: np.ndarray, P: np.ndarray, u_cmd: np.ndarray) -> None:
        """The kernel, then the rare parts: bad input, gap count, counters, events, probe clock, publish."""
        gap = self._last_step is not None and step != self._last_step + 1
        k = self.counters
        G = self._G
        if (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
                k.max_gated_speed_deficit_rad_s2) != self._margins:
            self._seed_margins()  # first step, or the counters were replaced or edited
        out = _detector_step(n, P, u_cmd, G, self._S, self._F, self._I, self._ring, gap)
        if out & _R_BAD:
            k.bad_telemetry += 1
            return
        if gap:
            k.step_gaps += 1
        self._last_step = step
        if out & _R_MAX:
            m = self._margins = tuple(G[_G_MAX_PWR:_G_MAX_GATED_SPD + 1].tolist())
            (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
             k.max_gated_speed_deficit_rad_s2) = m
        if out & _R_EVENTS:
            self._record_events(t_s, step)
        changed = bool(out & _R_CHANGED)
        self._any_latched = bool(out & _R_LATCHED)
        if self._any_latched or self._probing or self._probe_step0 is not None:
            changed |= self._probe_clock(step)
        if changed:
            self._publish(self._choose())

    def _seed_margins(self) -> None:
        """Copy the max_* counters into the kernel's state (the kernel only raises them)."""
        k = self.counters
        m = self._margins = (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
                             k.max_gated_speed_deficit_rad_s2)
        self._G[_G_MAX_PWR:_G_MAX_GATED_SPD + 1] = m

    def _record_events(self, t_s: float, step: int) -> None:
        """The kernel's per-rotor event codes of this step -> DetectionEvents, in motor order."""
        codes = self._I[_I_EVENT].tolist()
        for i, code in enumerate(codes):
            if code == _EV_NONE:
                continue
            if code == _EV_LOST:
                self.counters.detections += 1
                r = float(self._F[_F_R_HAT, i])
                channel = "power" if self._I[_I_SUSPECT_PWR, i] else "speed"
                self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_LOST, r, channel))
            elif code == _EV_RESTORED:
                self.counters.clears += 1
                self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_RESTORED, float(self._F[_F_R_F, i])))
            else:
                self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_ESTIMATE, float(self._F[_F_R_HAT, i])))

    def _probe_clock(self, step: int) -> bool:
        """Probe pulses: FD_PROBE_MS long every FD_PROBE_S from the first latch on; True when it toggled."""
        c = self._config
        if not self._any_latched:
            self._probe_step0 = None
            active = False
        else:
            if self._probe_step0 is None:
                self._probe_step0 = step
            if c.probe <= 0.0:
                active = False
            elif c.probe_period_s <= 0.0:
                active = True
            else:
                period = self._probe_period
                since = step - self._probe_step0
                active = since >= period and since % period < self._probe_pulse
        toggled = active != self._probing
        self._probing = active
        return toggled

    def _choose(self) -> FailureStatus:
        if not self._any_latched:
            return HEALTHY
        latched, r_basis = self._I[_I_LATCHED].tolist(), self._F[_F_R_BASIS].tolist()
        i = min((j for j in range(N_ROTORS) if latched[j]), key=r_basis.__getitem__)  # first of the smallest
        r_pub = min(1.0, max(0.0, r_basis[i] + (self.config.probe if self._probing else 0.0)))
        return FailureStatus(i + 1, r_pub)

    def _publish(self, status: FailureStatus) -> FailureStatus:
        if status != self._status:
            self.counters.status_changes += 1
            self._status = status
        return self._status
