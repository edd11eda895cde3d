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
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from autopilot.scheduler import HEALTHY, FailureStatus
from evtol.airframe import N_ROTORS, Airframe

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
        if resize:
            self._ring = np.zeros((config.speed_window_steps, N_ROTORS))
            self._restart_speed_window()

    # ---- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: all motors healthy (events and counters are kept)."""
        c = self.config
        W = c.speed_window_steps
        self._suspect = np.zeros(N_ROTORS, dtype=int)
        self._suspect_r_sum = np.zeros(N_ROTORS)
        self._suspect_pwr = np.zeros(N_ROTORS, dtype=bool)
        self._ring = np.zeros((W, N_ROTORS))
        self._ring_pos = 0
        self._ring_count = 0
        self._prev_n: np.ndarray | None = None
        self._prev_u_exp: np.ndarray | None = None
        self._last_step: int | None = None
        self._r_f = np.ones(N_ROTORS)
        self._d_f = np.zeros(N_ROTORS)
        self._latched = np.zeros(N_ROTORS, dtype=bool)
        self._r_hat = np.ones(N_ROTORS)
        self._r_basis = np.ones(N_ROTORS)
        self._r_event = np.ones(N_ROTORS)
        self._raise = np.zeros(N_ROTORS, dtype=int)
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
        return FailureStatus(self._status.motor, float(self._r_hat[self._status.motor - 1]))

    @property
    def estimates(self) -> dict[int, float]:
        """Latched motors (1..6) -> estimated remaining fraction r_hat of hover power."""
        return {i + 1: float(self._r_hat[i]) for i in range(N_ROTORS) if self._latched[i]}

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
        c = self.config
        if not c.enabled:  # FD_EN = 0: healthy, and a later FD_EN = 1 starts from scratch
            status = self._publish(HEALTHY)
            if self._last_step is not None or np.any(self._latched):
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
        if (n.shape != (N_ROTORS,) or P.shape != (N_ROTORS,) or u.shape != (N_ROTORS,)
                or not (np.all(np.isfinite(n)) and np.all(np.isfinite(P)) and np.all(np.isfinite(u)))):
            self.counters.bad_telemetry += 1
            return self._status
        if self._last_step is not None and step != self._last_step + 1:
            self.counters.step_gaps += 1
            self._restart_speed_window()
        self._last_step = step
        self._step(float(t_s), step, n, P, u)
        return self._status

    # ---- core ----------------------------------------------------------------------------
    def _restart_speed_window(self) -> None:
        self._ring[:] = 0.0
        self._ring_pos = 0
        self._ring_count = 0
        self._prev_n = None
        self._prev_u_exp = None

    def healthy_input(self, u_cmd: np.ndarray, n: np.ndarray) -> np.ndarray:
        """u_exp (6,) rad/s^2: what a healthy ESC applies for commands u_cmd at speeds n (eq. 14, r = peak)."""
        n_pos = np.maximum(n, 0.0)
        power_lim = self._P_peak / (self._Ip * np.maximum(n_pos, 1e-9))
        u_max = np.where(n_pos * self._Ip * self._u_cap <= self._P_peak, self._u_cap, power_lim)
        return np.clip(u_cmd, 0.0, u_max)

    def _step(self, t_s: float, step: int, n: np.ndarray, P: np.ndarray, u_cmd: np.ndarray) -> None:
        c = self.config
        dt = c.dt_s
        n_pos = np.maximum(n, 0.0)
        u_exp = self.healthy_input(u_cmd, n_pos)
        deficit = (self._Ip * u_exp * n_pos - P) / self._Ph
        r_meas = P / self._Ph
        a = dt / (c.estimate_tau_ms * 1e-3)
        self._r_f += a * (r_meas - self._r_f)
        self._d_f += a * (deficit - self._d_f)

        # Speed residual of eq. (12) over the window (telescoping sum).
        W = self._ring.shape[0]
        speed_def = np.zeros(N_ROTORS)
        if self._prev_n is not None:
            pred = np.maximum(self._prev_n + dt * (-self._K * self._prev_n**2 + self._prev_u_exp), 0.0)
            inc = n_pos - pred
            self._ring[self._ring_pos] = inc
            self._ring_pos = (self._ring_pos + 1) % W
            self._ring_count = min(self._ring_count + 1, W)
            # Divided by the full window even while it fills (after a start or a gap): conservative,
            # and the telescoped noise is the same, so no wait for the window to fill.
            speed_def = -self._ring.sum(axis=0) / (W * dt)
        self._prev_n = n_pos
        self._prev_u_exp = u_exp

        pwr_ev = deficit > c.power_tol
        spd_ev = speed_def > c.speed_tol_rad_s2
        gate = r_meas < c.max_fraction
        suspect = (pwr_ev | spd_ev) & gate
        free = ~self._latched
        if np.any(free):
            k = self.counters
            k.max_power_deficit = max(k.max_power_deficit, float(np.max(deficit[free])))
            k.max_speed_deficit_rad_s2 = max(k.max_speed_deficit_rad_s2, float(np.max(speed_def[free])))
            fg = free & gate
            if np.any(fg):
                k.max_gated_power_deficit = max(k.max_gated_power_deficit, float(np.max(deficit[fg])))
                k.max_gated_speed_deficit_rad_s2 = max(k.max_gated_speed_deficit_rad_s2,
                                                       float(np.max(speed_def[fg])))
        N = c.debounce_steps
        changed = False
        for i in range(N_ROTORS):
            if self._latched[i]:
                changed |= self._track(i, t_s, step, float(deficit[i]), float(self._d_f[i]), r_meas[i], N)
                continue
            if suspect[i]:
                self._suspect[i] += 1
                self._suspect_r_sum[i] += r_meas[i]
                self._suspect_pwr[i] = bool(pwr_ev[i])
            else:
                self._suspect[i] = 0
                self._suspect_r_sum[i] = 0.0
            if self._suspect[i] >= N:
                r = float(np.clip(self._suspect_r_sum[i] / self._suspect[i], 0.0, 1.0))
                self._latched[i] = True
                self._r_hat[i] = r
                self._r_basis[i] = r
                self._r_event[i] = r
                self._r_f[i] = r  # the filter still remembers the healthy power: restart it at the estimate
                self._raise[i] = 0
                self._suspect[i] = 0
                self._suspect_r_sum[i] = 0.0
                self.counters.detections += 1
                self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_LOST, r,
                                                  "power" if self._suspect_pwr[i] else "speed"))
                changed = True
        changed |= self._probe_clock(step)
        if changed:
            self._publish(self._choose())

    def _probe_clock(self, step: int) -> bool:
        """Probe pulses: FD_PROBE_MS long every FD_PROBE_S from the first latch on; True when it toggled."""
        c = self.config
        if not np.any(self._latched):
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
                period = max(1, int(round(c.probe_period_s / c.dt_s)))
                pulse = max(1, int(round(c.probe_ms * 1e-3 / c.dt_s)))
                since = step - self._probe_step0
                active = since >= period and since % period < pulse
        toggled = active != self._probing
        self._probing = active
        return toggled

    def _track(self, i: int, t_s: float, step: int, deficit: float, deficit_f: float, r_meas: float,
               N: int) -> bool:
        """Estimator of a latched motor; True when its published basis or latch changed.

        A step counts as saturated when both the step's power deficit and its low-passed value
        ``deficit_f`` exceed FD_EST_TOL: the sample alone would pick steps with negative noise when the
        motor is asked just what it has (and bias the estimate low); the filter alone lags behind a
        restore (and would make the estimate follow the power up instead of clearing).
        """
        c = self.config
        if deficit_f > c.estimate_tol and deficit > c.estimate_tol:  # delivers less than asked: power is r P_h
            self._r_hat[i] += (c.dt_s / (c.estimate_tau_ms * 1e-3)) * (r_meas - self._r_hat[i])
            self._r_hat[i] = min(max(self._r_hat[i], 0.0), 1.0)
            self._raise[i] = 0
        elif self._r_f[i] > self._r_hat[i] + c.estimate_tol:  # delivered more than a failed motor could
            self._raise[i] += 1
        else:
            self._raise[i] = 0
        if self._raise[i] >= N:
            # Proof of more power than believed (a motor at r delivers at most r P_h whatever it is asked):
            # clear it. If it is still limited at a new level, the next saturation re-detects it there.
            self._latched[i] = False
            self._r_hat[i] = 1.0
            self._r_basis[i] = 1.0
            self._r_event[i] = 1.0
            self._raise[i] = 0
            self._suspect[i] = 0
            self._suspect_r_sum[i] = 0.0
            self._ring[:, i] = 0.0  # the window holds the failed period's deficit: forget it
            self.counters.clears += 1
            self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_RESTORED, float(self._r_f[i])))
            return True
        if abs(self._r_hat[i] - self._r_event[i]) >= EVENT_ESTIMATE_STEP:
            self._r_event[i] = self._r_hat[i]
            self.events.append(DetectionEvent(t_s, step, i + 1, EVENT_ESTIMATE, float(self._r_hat[i])))
        if abs(self._r_hat[i] - self._r_basis[i]) >= max(c.publish_step, 1e-12):
            self._r_basis[i] = self._r_hat[i]
            return True
        return False

    def _choose(self) -> FailureStatus:
        if not np.any(self._latched):
            return HEALTHY
        idx = np.flatnonzero(self._latched)
        i = int(idx[np.argmin(self._r_basis[idx])])
        r_pub = min(1.0, max(0.0, float(self._r_basis[i]) + (self.config.probe if self._probing else 0.0)))
        return FailureStatus(i + 1, r_pub)

    def _publish(self, status: FailureStatus) -> FailureStatus:
        if status != self._status:
            self.counters.status_changes += 1
            self._status = status
        return self._status
