"""Motor fault detector: which motor lost power and how much is left, from ESC telemetry alone.

The paper assumes the failure known; this core finds it. It is the flight core's ``StatusSource``
(autopilot.core) and publishes the ``FailureStatus`` that the rho scheduler (eq. 3), the input limits
(eq. 13-14) and the controller consume.

Inputs (every 1 ms step, ``update``):
    t_s          simulated time of the step about to be controlled, s
    u_cmd_prev   (6,) the propeller-acceleration commands the autopilot sent on the previous step, rad/s^2
    telemetry    the ESC report of this step (``evtol.messages.EscTelemetry``: step counter k, rotor speeds
                 (6,) rad/s at step k, shaft power (6,) W over the step k - 1 -> k), or None when none arrived
Outputs:
    ``FailureStatus`` (motor 1..6 or None, remaining fraction r of hover power); ``last_events``, the
    events of this update (detection, estimate change, restore; ``events`` keeps them all), ``estimate``,
    ``estimates``, ``counters``.
State:
    the previous report's speeds (power pairs with the speed it was delivered at, which is the previous
    report's); per motor: the debounce counter, a ring buffer of speed-prediction residuals, a low-passed
    power ratio, and for a latched motor its estimate r_hat; the previous sample (speed, expected input).

What it uses: only ``rotor_speed_rad_s`` and ``power_W`` of the telemetry (the two quantities a real
ESC measures and the CAN status frame carries), its own previous commands, and its own airframe copy
(P_h, I_p, K, peak power ratio, torque cap). It never reads the telemetry's ``flags``, the injection
command or the plant's failure list.

Pairing: a report's power was delivered over the previous step at the previous report's speed, so the
detector's sample at step k is (speed of report k - 1, power of report k, command of step k - 1). The
first report, and the first after a missing, malformed or out-of-sequence one, only provides speeds
(counted as ``unpaired``); a break in the sequence also restarts the speed window (``step_gaps``).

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
window, the suspect and clear debounces, the estimator) is one function over preallocated state arrays,
in ``autopilot.detector_kernel``: a numba kernel (the default; a step costs a few microseconds) and its
numpy reference of the same signature, given to ``FaultDetector(..., kernel=...)``. Python keeps what
is rare or unbounded and is the same for both: input validation and pairing, the step counter (any
int), the probe clock, events, counters and the published status. The tests run both implementations
side by side on random telemetry and require identical outputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from autopilot import detector_kernel as dk
from autopilot.params import check_tunables, config_from_values, tunable, tunable_defs
from evtol.airframe import Airframe
from evtol.messages import HEALTHY, N_ROTORS, STEP_S, FailureStatus, Severity

#: Event kinds.
EVENT_LOST = "lost"
EVENT_ESTIMATE = "estimate"
EVENT_RESTORED = "restored"
#: A latched motor's estimate change that produces an ``estimate`` event (fraction of P_h).
EVENT_ESTIMATE_STEP = 0.05
#: MAV_SEVERITY of each event kind (a lost motor is critical).
EVENT_SEVERITY = {EVENT_LOST: Severity.CRITICAL, EVENT_ESTIMATE: Severity.WARNING, EVENT_RESTORED: Severity.WARNING}


class DetectorConfigError(ValueError):
    """A detector parameter is out of range; the message names the parameter."""


@dataclass(frozen=True)
class DetectorConfig:
    """Detector thresholds, each a MAVLink parameter (FD_*), declared here once (``tunable``).

    Powers are in units of the hover power P_h (so the defaults carry over to another airframe). The
    detector runs at the loop step ``evtol.messages.STEP_S``.
    """

    enabled: bool = tunable(True, "FD_EN", "bool", 0, 1, "Fault detector on (1); 0 publishes healthy, forgets "
                            "every latch and never detects", choices=(False, True))
    power_tol: float = tunable(0.05, "FD_PWR_TOL", "x P_h", 0.001, 1.0, "Power deficit (expected healthy shaft "
                               "power minus reported) that makes a motor suspect")
    speed_tol_rad_s2: float = tunable(25.0, "FD_SPD_TOL", "rad/s^2", 0.1, 1000.0, "Mean input deficit over the "
                                      "speed window (eq. 12 residual) that makes a motor suspect")
    speed_window_ms: int = tunable(40, "FD_SPD_WIN_MS", "ms", 2, 500, "Length of the speed-residual window",
                                   kind="int")
    debounce_ms: int = tunable(5, "FD_DEBOUNCE_MS", "ms", 1, 1000, "Consecutive suspect steps before a motor is "
                               "declared failed (also the persistence needed to clear one)", kind="int")
    max_fraction: float = tunable(0.95, "FD_R_MAX", "x P_h", 0.05, 1.0, "A motor is suspect only while it reports "
                                  "less than this power")
    estimate_tol: float = tunable(0.01, "FD_EST_TOL", "x P_h", 0.001, 0.5, "Latched motor: deficit above this = "
                                  "saturated (the estimate tracks its power); power above estimate + this while not "
                                  "saturated = it has more (cleared)")
    estimate_tau_ms: float = tunable(10.0, "FD_EST_TAU_MS", "ms", 1.0, 1000.0, "Time constant of the power-ratio "
                                     "low-pass used by the estimator")
    probe: float = tunable(0.02, "FD_PROBE", "x P_h", 0.0, 0.2, "During a probe pulse the published fraction is "
                           "estimate + this, so that a restored motor can show it (0: never probe, no restore "
                           "detection in closed loop)")
    probe_period_s: float = tunable(1.0, "FD_PROBE_S", "s", 0.0, 600.0, "Period of the probe pulses after a "
                                    "detection (0: probe continuously)")
    probe_ms: float = tunable(30.0, "FD_PROBE_MS", "ms", 1.0, 10000.0, "Length of one probe pulse")
    publish_step: float = tunable(0.01, "FD_PUB_HYST", "x P_h", 0.0, 0.2, "The published fraction changes only "
                                  "when the estimate moved this much")

    def __post_init__(self) -> None:
        check_tunables(self, DetectorConfigError)
        if self.probe_period_s > 0 and self.probe_ms * 1e-3 >= self.probe_period_s:
            raise DetectorConfigError(f"FD_PROBE_MS ({self.probe_ms} ms) must be shorter than FD_PROBE_S "
                                      f"({self.probe_period_s} s), or set FD_PROBE_S = 0 to probe continuously")
        for name in ("speed_window_ms", "debounce_ms", "estimate_tau_ms", "probe_ms"):
            if getattr(self, name) * 1e-3 < STEP_S * (1 - 1e-9):
                raise DetectorConfigError(f"{name} must be at least one step ({STEP_S * 1e3:g} ms)")

    @property
    def debounce_steps(self) -> int:
        return max(1, int(round(self.debounce_ms * 1e-3 / STEP_S)))

    @property
    def speed_window_steps(self) -> int:
        return max(1, int(round(self.speed_window_ms * 1e-3 / STEP_S)))

    @classmethod
    def from_params(cls, values: Mapping[str, float]) -> DetectorConfig:
        """From MAVLink parameter values (name -> value); missing names keep the defaults.

        Unknown FD_* names raise DetectorConfigError; names of other groups are ignored.
        """
        known = {d.name for d in PARAMS}
        unknown = sorted(k for k in values if k.startswith("FD_") and k not in known)
        if unknown:
            raise DetectorConfigError(f"unknown detector parameters {unknown}; valid: {sorted(known)}")
        return config_from_values(cls, values)


#: The FD_* parameters (MAVLink), from DetectorConfig's declarations.
PARAMS = tunable_defs(DetectorConfig, "FD")


def check_params(values: Mapping[str, float]) -> str | None:
    """FD_PROBE_MS must be shorter than FD_PROBE_S (unless FD_PROBE_S is 0), with every FD_* value valid.

    The parameter store's cross-check (``autopilot.params.CrossCheck``): None when the FD_* values make a
    valid DetectorConfig, else the one-line reason, so that a PARAM_SET breaking a cross rule is refused
    instead of failing later in a subscriber."""
    try:
        DetectorConfig.from_params(values)
    except DetectorConfigError as exc:
        return str(exc)
    return None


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
    def severity(self) -> Severity:
        return EVENT_SEVERITY[self.kind]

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
    ``step_gaps``: telemetry whose step counter did not follow the previous one (speed window reset);
    ``unpaired``: reports that only gave speeds (the first, or the first after a break in the sequence)."""

    updates: int = 0
    no_telemetry: int = 0
    unpaired: int = 0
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


#: A detector step implementation: ``detector_kernel.detector_step`` (compiled) or ``detector_step_reference``.
DetectorKernel = Callable[..., int]


class FaultDetector:
    """ESC-telemetry fault detector (see the module docstring); the flight core's ``StatusSource``.

    ``kernel``: the per-step arithmetic, ``autopilot.detector_kernel.detector_step`` (compiled, the default)
    or its numpy reference ``detector_step_reference``; everything else is this class, the same for both.
    """

    def __init__(self, airframe: Airframe, config: DetectorConfig | None = None, *,
                 kernel: DetectorKernel = dk.detector_step) -> None:
        self._config = config or DetectorConfig()
        if not isinstance(self._config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(self._config).__name__}")
        self.airframe = airframe
        self._kernel = kernel
        self._Ip = airframe.rotor_spin_kg_m2
        self._K = airframe.resistant_coefficient_1_rad
        self._Ph = airframe.hover_power_W
        self._P_peak = airframe.peak_power_ratio * airframe.hover_power_W
        self._u_cap = airframe.torque_cap_input_rad_s2
        self.events: list[DetectionEvent] = []
        #: The events of the last ``update`` (a tuple; empty on most steps).
        self.last_events: tuple[DetectionEvent, ...] = ()
        self.counters = DetectorCounters()
        self._G = np.zeros(dk.G_ROWS)
        self._S = np.zeros(dk.S_ROWS, dtype=np.int64)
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
        G[dk.G_DT] = STEP_S
        G[dk.G_IP] = self._Ip
        G[dk.G_K] = self._K
        G[dk.G_PH] = self._Ph
        G[dk.G_PPEAK] = self._P_peak
        G[dk.G_UCAP] = self._u_cap
        G[dk.G_PWR_TOL] = c.power_tol
        G[dk.G_SPD_TOL] = c.speed_tol_rad_s2
        G[dk.G_R_MAX] = c.max_fraction
        G[dk.G_EST_TOL] = c.estimate_tol
        G[dk.G_ALPHA] = STEP_S / (c.estimate_tau_ms * 1e-3)
        G[dk.G_EV_STEP] = EVENT_ESTIMATE_STEP
        G[dk.G_PUB_STEP] = max(c.publish_step, 1e-12)
        self._S[dk.S_DEBOUNCE] = c.debounce_steps
        self._probe_period = max(1, int(round(c.probe_period_s / STEP_S)))
        self._probe_pulse = max(1, int(round(c.probe_ms * 1e-3 / STEP_S)))

    # ---- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: all motors healthy, no previous report (events and counters are kept)."""
        W = self.config.speed_window_steps
        F = np.zeros((dk.F_ROWS, N_ROTORS))
        F[dk.F_R_F] = 1.0
        F[dk.F_R_HAT] = 1.0
        F[dk.F_R_BASIS] = 1.0
        F[dk.F_R_EVENT] = 1.0
        self._F = F
        self._I = np.zeros((dk.I_ROWS, N_ROTORS), dtype=np.int64)
        self._ring = np.zeros((W, N_ROTORS))
        self._S[dk.S_RING_POS] = 0
        self._S[dk.S_RING_COUNT] = 0
        self._S[dk.S_HAS_PREV] = 0
        self._prev: tuple[int, np.ndarray] | None = None  # (step, speeds) of the last good report
        self._gap = False  # the report sequence broke: the next paired sample restarts the speed window
        self._any_latched = False
        self._probe_step0: int | None = None  # step of the latch that started the probe clock
        self._probing = False
        self._status = HEALTHY

    def clear_on_disarm(self) -> tuple[int, ...]:
        """The vehicle disarmed: forget the latched motors, as PX4's failure detector clears its motor flags on
        disarm; a motor still failed is found again when the rotors spool up (the commander then aborts the
        takeoff). Returns the motors cleared (1..6; empty when none was latched, and nothing changes)."""
        cleared = tuple(self.estimates)
        if cleared:
            self.reset()
        return cleared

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
        return FailureStatus(self._status.motor, float(self._F[dk.F_R_HAT, self._status.motor - 1]))

    @property
    def estimates(self) -> dict[int, float]:
        """Latched motors (1..6) -> estimated remaining fraction r_hat of hover power."""
        latched, r_hat = self._I[dk.I_LATCHED].tolist(), self._F[dk.F_R_HAT].tolist()
        return {i + 1: r_hat[i] for i in range(N_ROTORS) if latched[i]}

    @property
    def first_detection(self) -> DetectionEvent | None:
        return next((e for e in self.events if e.kind == EVENT_LOST), None)

    # ---- the StatusSource protocol ------------------------------------------------------
    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry) -> FailureStatus:
        """One step: this step's ESC report and the command sent on the previous step -> status.

        ``telemetry`` None (none arrived) or malformed (wrong shapes, non-finite) is counted and changes
        nothing but the pairing: the next report then only provides speeds, and a break in the step
        sequence restarts the speed window (a difference across a gap would be meaningless).
        """
        self.counters.updates += 1
        if self.last_events:
            self.last_events = ()
        sample = self._pair(telemetry, u_cmd_prev)
        if not self._config.enabled:  # FD_EN = 0: healthy, and a later FD_EN = 1 starts from scratch
            status = self._publish(HEALTHY)
            if self._S[dk.S_HAS_PREV] or self._any_latched:
                prev = self._prev
                self.reset()
                self._prev = prev  # keep pairing: a later FD_EN = 1 starts from the next report
            return status
        if sample is not None:
            step, n, P, u = sample
            self._step(float(t_s), step, n, P, u)
        return self._status

    def _pair(self, telemetry, u_cmd_prev) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
        """The sample this report completes: (step, speed at which the power was delivered, power, command),
        or None (counted: no report, malformed, first of a sequence). Remembers the report's speeds."""
        k = self.counters
        if telemetry is None:
            k.no_telemetry += 1
            self._prev = None
            return None
        try:
            n = np.array(telemetry.rotor_speed_rad_s, dtype=float)
            P = np.asarray(telemetry.power_W, dtype=float)
            u = np.asarray(u_cmd_prev, dtype=float)
            step = int(telemetry.step)
        except (AttributeError, TypeError, ValueError, OverflowError):
            k.bad_telemetry += 1
            self._prev = None
            return None
        if n.shape != (N_ROTORS,) or P.shape != (N_ROTORS,) or u.shape != (N_ROTORS,):
            k.bad_telemetry += 1
            self._prev = None
            return None
        prev = self._prev
        if not np.isfinite(n).all():  # speeds the next report's power could not pair with
            k.bad_telemetry += 1
            self._prev = None
            return None
        self._prev = (step, n)
        if prev is None:
            k.unpaired += 1
            return None
        if step != prev[0] + 1:
            k.step_gaps += 1
            k.unpaired += 1
            self._gap = True
            return None
        return step, prev[1], P, u

    # ---- core ----------------------------------------------------------------------------
    def _restart_speed_window(self) -> None:
        self._ring[:] = 0.0
        self._S[dk.S_RING_POS] = 0
        self._S[dk.S_RING_COUNT] = 0
        self._S[dk.S_HAS_PREV] = 0

    def _step(self, t_s: float, step: int, n: np.ndarray, P: np.ndarray, u_cmd: np.ndarray) -> None:
        """The kernel, then the rare parts: bad input, counters, events, probe clock, publish."""
        k = self.counters
        G = self._G
        if (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
                k.max_gated_speed_deficit_rad_s2) != self._margins:
            self._seed_margins()  # first step, or the counters were replaced or edited
        out = self._kernel(n, P, u_cmd, G, self._S, self._F, self._I, self._ring, self._gap)
        if out & dk.R_BAD:  # a non-finite power or command: dropped, and the speed window restarts after it
            k.bad_telemetry += 1
            self._gap = True
            return
        self._gap = False
        if out & dk.R_MAX:
            m = self._margins = tuple(G[dk.G_MAX_PWR:dk.G_MAX_GATED_SPD + 1].tolist())
            (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
             k.max_gated_speed_deficit_rad_s2) = m
        if out & dk.R_EVENTS:
            self._record_events(t_s, step)
        changed = bool(out & dk.R_CHANGED)
        self._any_latched = bool(out & dk.R_LATCHED)
        if self._any_latched or self._probing or self._probe_step0 is not None:
            changed |= self._probe_clock(step)
        if changed:
            self._publish(self._choose())

    def _seed_margins(self) -> None:
        """Copy the max_* counters into the kernel's state (the kernel only raises them)."""
        k = self.counters
        m = self._margins = (k.max_power_deficit, k.max_speed_deficit_rad_s2, k.max_gated_power_deficit,
                             k.max_gated_speed_deficit_rad_s2)
        self._G[dk.G_MAX_PWR:dk.G_MAX_GATED_SPD + 1] = m

    def _record_events(self, t_s: float, step: int) -> None:
        """The kernel's per-rotor event codes of this step -> DetectionEvents, in motor order."""
        codes = self._I[dk.I_EVENT].tolist()
        new = []
        for i, code in enumerate(codes):
            if code == dk.EV_NONE:
                continue
            if code == dk.EV_LOST:
                self.counters.detections += 1
                r = float(self._F[dk.F_R_HAT, i])
                channel = "power" if self._I[dk.I_SUSPECT_PWR, i] else "speed"
                new.append(DetectionEvent(t_s, step, i + 1, EVENT_LOST, r, channel))
            elif code == dk.EV_RESTORED:
                self.counters.clears += 1
                new.append(DetectionEvent(t_s, step, i + 1, EVENT_RESTORED, float(self._F[dk.F_R_F, i])))
            else:
                new.append(DetectionEvent(t_s, step, i + 1, EVENT_ESTIMATE, float(self._F[dk.F_R_HAT, i])))
        self.events.extend(new)
        self.last_events = tuple(new)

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
        latched, r_basis = self._I[dk.I_LATCHED].tolist(), self._F[dk.F_R_BASIS].tolist()
        i = min((j for j in range(N_ROTORS) if latched[j]), key=r_basis.__getitem__)  # first of the smallest
        r_pub = min(1.0, max(0.0, r_basis[i] + (self.config.probe if self._probing else 0.0)))
        return FailureStatus(i + 1, r_pub)

    def _publish(self, status: FailureStatus) -> FailureStatus:
        if status != self._status:
            self.counters.status_changes += 1
            self._status = status
        return self._status


def param_table() -> list[dict]:
    """The FD_* parameters as rows (name, kind, default, min, max, unit, description) for docs and tests."""
    return [dataclasses.asdict(d) for d in PARAMS]
