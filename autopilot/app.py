"""The autopilot process shell: wires the flight-software cores to the plant's links.

Inputs:  HIL link (MAVLink over TCP, client of the plant's 127.0.0.1:4560): ODOMETRY and HIL_SENSOR
         every step, COMMAND_ACK for relayed commands. CAN motor bus (``evtol_tcp`` client of the
         plant's hub 127.0.0.1:4561): ESCi_Status every step, ESCi_Electrical at 10 Hz.
Outputs: six ESCi_Command frames per step (u rad/s^2 and the step they are for); HEARTBEATs and
         relayed MAV_CMD_INJECT_FAILURE on the HIL link.
Cores:   FaultDetector (ESC telemetry + own commands -> FailureStatus), HoverController (rho
         scheduler, LPV model, reference compensation, MPC), and, once a ground station is
         attached, the commander and the GCS endpoint.

Step k is identified by ODOMETRY.time_usec = k * 1000 (1 ms steps, simulated time). The autopilot
acts when it has the ODOMETRY and the six ESC statuses of step k, and always answers the newest
complete step (stale steps are skipped and counted). Time inside the autopilot is the plant's
simulated time; wall time is used only for reconnect back-off.

Losing the plant link puts the autopilot in the FAILSAFE link state (reported, counted); it keeps
retrying and resumes when the plant comes back.
"""

from __future__ import annotations

import enum
import math
import selectors
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from autopilot.commander import Commander, CommanderOutput, flight_step
from autopilot.controller import ControlOutput, HoverController
from evtol.frames import plant_to_design
from evtol.messages import FailureStatus
from evtol.wire import hil
from evtol.wire.busy_poll import DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.busy_poll import BusyPoll
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT
from evtol.wire.can_tcp import TcpCanBus
from evtol.wire.hil import mavlink
from evtol.wire.motor_bus import EscCommand, EscElectrical, EscStatus, MotorBusCodec, StepTracker

DT_US = 1000
_NO_TORQUE = np.full(6, np.nan)  # the applied torque is not in ESC telemetry (EscReport.u_applied_rad_s2)
_NO_TORQUE.flags.writeable = False


class LinkState(enum.Enum):
    CONNECTING = "connecting"
    CONNECTED = "connected"
    FAILSAFE = "failsafe"  # the plant link was lost; retrying


@dataclass(frozen=True)
class EscReport:
    """ESC telemetry as the detector sees it (the EscTelemetry protocol of sitl.plant_core).

    rotor_speed_rad_s is the speed the ESC reported one step earlier, i.e. while it applied the
    torque whose power it reports now (so power = I_p u n holds within one report). u_applied is
    unknown to the autopilot (NaN): an ESC reports speed and power, not the torque it applied.
    """

    step: int
    rotor_speed_rad_s: np.ndarray
    power_W: np.ndarray
    u_applied_rad_s2: np.ndarray
    flags: np.ndarray


@dataclass
class AutopilotCounters:
    steps: int = 0
    stale_steps_skipped: int = 0
    repeated_steps: int = 0  # a step published again (plant resend): its commands re-sent, cores not re-run
    connects: int = 0
    link_losses: int = 0
    can_frames_rejected: int = 0
    status_lost: int = 0
    status_duplicate: int = 0
    hil_bad_data: int = 0
    last_step: int = -1
    restarts: int = 0
    core_errors: int = 0
    events: list = field(default_factory=list)


@dataclass(frozen=True)
class AutopilotOptions:
    host: str = "127.0.0.1"
    hil_port: int = hil.HIL_PORT
    can_port: int = CAN_PORT
    reconnect_timeout_s: float = math.inf  # give up after this long without the plant (scripted runs)
    quiet: bool = False
    #: The ground-station endpoint is polled every this many control steps (and while waiting).
    gcs_poll_every: int = 5
    #: Busy-poll budget before blocking on the plant's links, s (0: always block; evtol.wire.busy_poll).
    busy_poll_s: float = DEFAULT_BUSY_POLL_S


def _flying(x: np.ndarray, controller: HoverController) -> bool:
    """The first state looks like steady flight (air start): rotors near hover speed, not on a gear."""
    n_h = controller.airframe.hover_speed_rad_s
    return bool(np.mean(x[12:18]) > 0.7 * n_h)


class StatusSource:
    """Protocol of the fault detector: update(t_s, u_cmd_prev (6,), telemetry) -> FailureStatus."""

    def update(self, t_s: float, u_cmd_prev: np.ndarray, telemetry) -> FailureStatus:  # pragma: no cover
        raise NotImplementedError


class Autopilot:
    """Links + cores. ``run()`` loops until the plant is gone for longer than the reconnect timeout."""

    def __init__(self, controller: HoverController, detector: StatusSource, opts: AutopilotOptions,
                 on_step: Callable[[float, np.ndarray, FailureStatus, ControlOutput], np.ndarray | None] | None = None,
                 on_poll: Callable[[float], None] | None = None, commander: Commander | None = None,
                 on_event: Callable[[str, int], None] | None = None) -> None:
        self.controller = controller
        self.commander = commander
        #: Builds a fresh commander when the plant restarts its simulation (None: keep the same one).
        self.make_commander: Callable[[], Commander] | None = None
        self.on_event = on_event
        self.last_commander: CommanderOutput | None = None
        self.detector = detector
        self.opts = opts
        self.on_step = on_step
        self.on_poll = on_poll
        self.codec = MotorBusCodec()
        self.tracker = StepTracker()
        self.counters = AutopilotCounters()
        self.link_state = LinkState.CONNECTING
        self.hil: hil.MavStream | None = None
        self.can: TcpCanBus | None = None
        self._odom: dict[int, object] = {}
        self._status: dict[int, dict[int, EscStatus]] = {}
        self._n_prev: np.ndarray | None = None
        self._u_prev = np.full(6, controller.airframe.hover_input_rad_s2)
        self.status = FailureStatus()
        self.now_s = 0.0
        self.electrical: dict[int, EscElectrical] = {}
        self.last_output: ControlOutput | None = None
        self.last_x: np.ndarray | None = None
        self.last_power: np.ndarray | None = None
        self.last_flags: np.ndarray | None = None
        self.load_fraction = 0.0  # controller wall time per step / step period (an EMA)
        self._relay: dict[int, Callable[[int], None]] = {}
        self._lost_since: float | None = None
        self._sel: tuple[selectors.BaseSelector, selectors.BaseSelector] | None = None  # (HIL, CAN)
        self.busy_poll = BusyPoll(opts.busy_poll_s)
        self._u_wire_max = self.codec.signal_range(EscCommand, "u_rad_s2")[1]
        self._last_poll_wall = 0.0
        self._gcs_clock = 0.0
        self._gcs_sim_ref = 0.0
        self._first_state_seen = False
        self._n_detector_events = 0

    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[autopilot t={self.now_s:8.3f}] {text}", file=sys.stderr, flush=True)

    # ---- links ---------------------------------------------------------------------------------
    def _connect(self) -> bool:
        try:
            self.hil = hil.connect(self.opts.host, self.opts.hil_port, 1, hil.AUTOPILOT_COMPID)
        except OSError:
            return False
        try:
            self.can = TcpCanBus(f"{self.opts.host}:{self.opts.can_port}")
        except can.CanError:
            self.hil.close()
            self.hil = None
            return False
        self.counters.connects += 1
        self.tracker.reset()
        self._odom.clear()
        self._status.clear()
        self._n_prev = None
        self.link_state = LinkState.CONNECTED
        self._lost_since = None
        self.log("connected to the plant")
        return True

    def _lose(self, why: str) -> None:
        if self.link_state is LinkState.CONNECTED:
            self.counters.link_losses += 1
            self.log(f"plant link lost ({why}): FAILSAFE, retrying")
        self.link_state = LinkState.FAILSAFE if self.counters.connects else LinkState.CONNECTING
        if self.hil is not None:
            self.counters.hil_bad_data += self.hil.stats.bad_data
            self.hil.close()
        if self.can is not None:
            try:
                self.can.shutdown()
            except Exception:
                pass
        self.hil = None
        self.can = None
        if self._sel is not None:
            for sel in self._sel:
                sel.close()
            self._sel = None
        if self._lost_since is None:
            self._lost_since = time.monotonic()

    def relay_failure(self, motor: int, failure_type: int, power: float | None,
                      done: Callable[[int], None]) -> bool:
        """Relay MAV_CMD_INJECT_FAILURE to the plant; ``done(result)`` is called with its ACK result."""
        if self.hil is None:
            return False
        try:
            self.hil.send(hil.inject_failure_command(hil.PLANT_SYSID, hil.PLANT_COMPID, motor, failure_type, power))
        except hil.LinkClosedError as exc:
            self._lose(str(exc))
            return False
        self._relay[mavlink.MAV_CMD_INJECT_FAILURE] = done
        return True

    # ---- the loop -------------------------------------------------------------------------------
    def _wait(self, timeout_s: float) -> None:
        """Block until the link that the next step still lacks is readable (or timeout_s).

        The plant sends a step's ESC statuses before its HIL messages, so the HIL socket becoming
        readable means the whole step is in: waiting on it alone wakes this process once per step
        instead of once per link (each wake-up costs a context switch with cold caches). When an
        ODOMETRY is already here and its statuses are not, the wait is on the CAN socket. A COMMAND_ACK
        or anything else on the HIL link wakes the HIL wait too; timeout_s bounds both. The wait
        busy-polls first while that pays off (``busy_poll``, see evtol.wire.busy_poll).
        """
        if self._sel is None:
            self._sel = (selectors.DefaultSelector(), selectors.DefaultSelector())
            self._sel[0].register(self.hil.fileno(), selectors.EVENT_READ)
            self._sel[1].register(self.can.fileno(), selectors.EVENT_READ)
        sel = self._sel[1 if self._odom else 0]
        self.busy_poll.wait(lambda: sel.select(0.0), sel.select, timeout_s)

    def _ingest(self) -> None:
        assert self.hil is not None and self.can is not None
        for m in self.hil.poll(0.0):
            t = m.get_type()
            if t == "ODOMETRY":
                self._odom[int(m.time_usec) // DT_US] = m
            elif t == "COMMAND_ACK":
                cb = self._relay.pop(m.command, None)
                if cb is not None:
                    cb(int(m.result))
        for f in self.can.recv_batch(0.0):
            d = self.codec.decode(f)
            if d is None:
                self.counters.can_frames_rejected += 1
                continue
            if isinstance(d, EscStatus):
                ev = self.tracker.observe(d.esc, d.step)
                if ev.name == "DUPLICATE":
                    self.counters.status_duplicate += 1
                self._status.setdefault(d.step, {})[d.esc] = d
            elif isinstance(d, EscElectrical):
                self.electrical[d.esc] = d

    def _ready_step(self) -> tuple[int, object, dict[int, EscStatus]] | None:
        """The newest step with its ODOMETRY and all six statuses; older entries are dropped."""
        ready = [k for k in self._odom if len(self._status.get(k, ())) == 6]
        if not ready:
            return None
        k = max(ready)
        odom, statuses = self._odom[k], self._status[k]
        self.counters.stale_steps_skipped += sum(1 for j in self._odom if self.counters.last_step < j < k)
        for j in [j for j in self._odom if j <= k]:
            del self._odom[j]
        for j in [j for j in self._status if j <= k]:
            del self._status[j]
        return k, odom, statuses

    def _restart(self) -> None:
        """The plant's clock went back: a new simulation. Start the flight cores afresh."""
        self.log("plant time went back: a new simulation; resetting commander, controller and detector")
        self.counters.restarts += 1
        if self.make_commander is not None:
            self.commander = self.make_commander()
        self.controller.reset()
        if hasattr(self.detector, "reset"):
            self.detector.reset()
        self._n_detector_events = len(getattr(self.detector, "events", ()))
        self._first_state_seen = False
        self._u_prev = np.full(6, self.controller.airframe.hover_input_rad_s2)
        self.counters.last_step = -1
        self._gcs_sim_ref = 0.0

    def _control(self, k: int, odom, statuses: dict[int, EscStatus]) -> None:
        t0 = time.perf_counter()
        if k == self.counters.last_step:
            # The plant published step k again (its resend after RESEND_AFTER_S without our commands,
            # e.g. while this process was busy): answer with the same commands. Stepping the flight
            # cores twice for one step would advance their clocks and break lockstep determinism.
            self.counters.repeated_steps += 1
            self._send(k, self._u_prev)
            return
        if k * DT_US * 1e-6 < self.now_s:
            self._restart()
        esc = [statuses[i] for i in range(1, 7)]
        n = np.array([e.rotor_speed_rad_s for e in esc])
        power = np.array([e.power_W for e in esc])
        flags = np.array([e.flags for e in esc])
        self.now_s = k * DT_US * 1e-6
        x = plant_to_design(hil.plant_state_from_odometry(odom, n))
        report = EscReport(k, self._n_prev if self._n_prev is not None else n, power, _NO_TORQUE, flags)
        self._n_prev = n
        self.status = self.detector.update(self.now_s, self._u_prev, report if k > 0 else None)
        events = getattr(self.detector, "events", None)
        if events is not None and len(events) > self._n_detector_events:
            for ev in events[self._n_detector_events :]:
                self.log(ev.text)
                if self.on_event is not None:
                    self.on_event(ev.text, mavlink.MAV_SEVERITY_CRITICAL if ev.kind == "lost" else
                                  mavlink.MAV_SEVERITY_WARNING)
            self._n_detector_events = len(events)
        if self.commander is None:
            out = self.controller.update(x, self.status)
            u = out.u
        else:
            if not self._first_state_seen:
                self._first_state_seen = True
                if not self.commander.armed and _flying(x, self.controller):
                    res = self.commander.start_in_air(self.now_s, x)
                    self.log(f"air start: {res.reason}")
            fs = flight_step(self.commander, self.controller, self.now_s, x, self.status, self._u_prev)
            self.last_commander = fs.commander
            for ev in fs.commander.events:
                self.log(ev)
                if self.on_event is not None:
                    self.on_event(ev, mavlink.MAV_SEVERITY_WARNING if "failure" in ev else mavlink.MAV_SEVERITY_INFO)
            out = fs.control if fs.control is not None else self.last_output
            u = fs.u
        if self.on_step is not None and out is not None:
            override = self.on_step(self.now_s, x, self.status, out)
            if override is not None:
                u = override
        if out is not None:
            self.last_output = out
        self.last_x = x
        self.last_power = power
        self.last_flags = flags
        self._u_prev = self._send(k, u)
        self.counters.steps += 1
        self.counters.last_step = k
        self.load_fraction = 0.99 * self.load_fraction + 0.01 * (time.perf_counter() - t0) / (DT_US * 1e-6)

    def _poll_gcs(self) -> None:
        """Poll the ground-station endpoint on a monotonic clock that follows simulated time while the
        plant steps and wall time while it does not (no plant, a paused or lost link), so heartbeats
        and telemetry keep going when the ground station needs them most."""
        wall = time.monotonic()
        d_sim = self.now_s - self._gcs_sim_ref
        d_wall = wall - self._last_poll_wall if self._last_poll_wall else 0.0
        self._gcs_clock += d_sim if d_sim > 0 else d_wall
        self._gcs_sim_ref = self.now_s
        self._last_poll_wall = wall
        self.on_poll(self._gcs_clock)

    def _send(self, k: int, u: np.ndarray) -> np.ndarray:
        """The six ESC commands of step k (finite, never negative: NaN, inf and negatives go out as 0,
        values above the wire range as its maximum); returns what was sent (6,)."""
        hi = self._u_wire_max
        sent = [(v if v < hi else hi) if 0.0 < v < math.inf else 0.0 for v in np.asarray(u, dtype=float).tolist()]
        enc = self.codec.encode
        self.can.send_batch([enc(EscCommand(i, v, k)) for i, v in enumerate(sent, 1)])
        return np.array(sent)

    def run(self, max_wall_s: float = math.inf) -> int:
        wall0 = time.monotonic()
        last_hb = -1.0
        while time.monotonic() - wall0 < max_wall_s:
            if self.hil is None:
                if not self._connect():
                    if self._lost_since is None:
                        self._lost_since = time.monotonic()
                    if time.monotonic() - self._lost_since > self.opts.reconnect_timeout_s:
                        self.log("plant not reachable; exiting")
                        return 0
                    if self.on_poll is not None:
                        self._poll_gcs()
                    time.sleep(0.1)
                    continue
            try:
                # Nothing is left buffered in this process after an _ingest, so wait first: the select
                # returns at once when the kernel already holds data (one _ingest per step, not two).
                self._wait(0.05)
                self._ingest()
                ready = self._ready_step()
                if ready is None:
                    if self.on_poll is not None and time.monotonic() - self._last_poll_wall > 0.02:
                        self._poll_gcs()
                else:
                    try:
                        self._control(*ready)
                    except (hil.LinkClosedError, can.CanError):
                        raise
                    except Exception as exc:  # a bug in a core must not take the vehicle down
                        self.counters.core_errors += 1
                        self.log(f"flight-core error at step {ready[0]}: {exc!r}; holding the last command")
                        if self.counters.core_errors == 1:
                            traceback.print_exc(file=sys.stderr)
                        self._send(ready[0], self._u_prev)
                    if self.on_poll is not None and self.counters.steps % self.opts.gcs_poll_every == 0:
                        self._poll_gcs()
                    if self.now_s - last_hb >= 1.0:
                        self.hil.send(mavlink.MAVLink_heartbeat_message(
                            mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
                        last_hb = self.now_s
            except (hil.LinkClosedError, can.CanError) as exc:
                self._lose(str(exc))
        return 0
