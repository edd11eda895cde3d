"""The autopilot process shell: wires the flight-software cores to the plant's links.

Inputs:  HIL link (MAVLink over TCP, client of the plant's 127.0.0.1:4560): ODOMETRY and HIL_SENSOR
         every step, COMMAND_ACK for relayed commands. CAN motor bus (``evtol_tcp`` client of the
         plant's hub 127.0.0.1:4561): ESCi_Status every step, ESCi_Electrical at 10 Hz.
Outputs: six ESCi_Command frames per step (u rad/s^2 and the step they are for); HEARTBEATs and
         relayed MAV_CMD_INJECT_FAILURE on the HIL link.
Core:    ``autopilot.core.FlightCore`` (fault detector, input limits, controller, commander): the shell
         turns a complete step of messages into (t, x, ESC report), calls ``core.step`` once, sends the
         commands it returns, and hands the step's events to ``on_event`` (the GCS endpoint's STATUSTEXT).

Step k is identified by ODOMETRY.time_usec = k * 1000 (1 ms steps, simulated time). The autopilot
acts when it has the ODOMETRY and the six ESC statuses of step k, and always answers the newest
complete step (stale steps are skipped and counted). Time inside the autopilot is the plant's
simulated time; wall time is used only for reconnect back-off.

Losing the plant link puts the autopilot in the FAILSAFE link state (reported, counted); it keeps
retrying and resumes when the plant comes back.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import selectors
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from autopilot import persist
from autopilot.core import FlightCore
from evtol.frames import plant_to_design
from evtol.messages import N_ROTORS, STEP_S, STEP_US, EscElectricalReport, EscTelemetry, FlightEvent, Severity
from evtol.realtime import DeferredGc, GcPauses, fine_selector, quiet_gc
from evtol.wire import hil
from evtol.wire.busy_poll import DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.busy_poll import ArrivalClock, BusyPoll
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT
from evtol.wire.can_tcp import TcpCanBus, TokenFileError, default_token_path, read_token_file
from evtol.wire.hil import mavlink
from evtol.wire.motor_bus import EscCommand, EscElectrical, EscStatus, MotorBusCodec, StatusFill, StepTracker

#: After a link loss, the next connection attempt waits this long, s; doubled (up to RECONNECT_MAX_S) while
#: connections fail within a second of being made (a full CAN hub, a plant that closes at once).
RECONNECT_MIN_S = 0.05
RECONNECT_MAX_S = 0.5
_ARMED = (True,) * N_ROTORS  # every ESC command armed, as always: the flight core's u says what each motor does


class LinkState(enum.Enum):
    CONNECTING = "connecting"
    CONNECTED = "connected"
    FAILSAFE = "failsafe"  # the plant link was lost; retrying


@dataclass
class AutopilotCounters:
    steps: int = 0
    stale_steps_skipped: int = 0
    repeated_steps: int = 0  # a step published again (plant resend): its commands re-sent, cores not re-run
    connects: int = 0
    link_losses: int = 0
    can_frames_rejected: int = 0
    status_lost: int = 0  # ESC statuses lost on the bus (the step's MARK came without them): previous one used
    status_late: int = 0  # statuses for a step already controlled (delayed on the bus)
    status_unfillable: int = 0  # a step with a lost status of an ESC that never reported: waited for a resend
    status_duplicate: int = 0
    hil_bad_data: int = 0
    last_step: int = -1
    restarts: int = 0
    core_errors: int = 0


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
    #: The plant's CAN commander token file (None: evtol.wire.can_tcp.default_token_path(can_port)).
    can_token_file: Path | None = None
    #: Where the home is kept for a restart in flight (``autopilot.persist``); None: not kept.
    state_file: Path | None = None


@dataclass(frozen=True)
class LinkStatus:
    """The shell's side of what a ground station sees: the plant link, the loop load, ESC electricals."""

    state: LinkState
    load_fraction: float
    electrical: dict[int, EscElectrical]


class Autopilot:
    """Links + the flight core. ``run()`` loops until the plant is gone for longer than the reconnect timeout.

    ``on_event(FlightEvent)`` receives every event of every step (the ground-station endpoint's STATUSTEXT);
    ``on_poll(clock_s)`` is called between steps (the endpoint's poll).
    """

    def __init__(self, core: FlightCore, opts: AutopilotOptions,
                 on_poll: Callable[[float], None] | None = None,
                 on_event: Callable[[FlightEvent], None] | None = None) -> None:
        self.core = core
        self.on_event = on_event
        self.opts = opts
        self.on_poll = on_poll
        self.codec = MotorBusCodec()
        self.tracker = StepTracker()
        self.counters = AutopilotCounters()
        self.link_state = LinkState.CONNECTING
        self.hil: hil.MavStream | None = None
        self.can: TcpCanBus | None = None
        self._odom: dict[int, object] = {}
        self._status: dict[int, dict[int, EscStatus]] = {}
        self._elec: dict[int, dict[int, EscElectrical]] = {}  # step -> ESC -> its supply frame (every 100 steps)
        self.now_s = 0.0
        self.electrical: dict[int, EscElectrical] = {}
        self.load_fraction = 0.0  # flight-core wall time per step / step period (an EMA)
        self._relay: dict[int, Callable[[int], None]] = {}
        self._lost_since: float | None = None
        self._sel: tuple[selectors.BaseSelector, selectors.BaseSelector] | None = None  # (HIL, CAN)
        self.busy_poll = BusyPoll(opts.busy_poll_s)
        #: Paced steps: block until just before the next is due, then poll (evtol.wire.busy_poll.ArrivalClock).
        self.arrival = ArrivalClock()
        self._woke_at = 0.0  # perf_counter when the last wait returned
        self._u_sent: np.ndarray | None = None  # the commands of the last step, for a repeated step
        self._last_poll_wall = 0.0
        self._gcs_clock = 0.0
        self._gcs_sim_ref = 0.0
        self._connect_after = 0.0  # monotonic time of the next connection attempt (back-off)
        self._backoff_s = RECONNECT_MIN_S
        self._connected_at = 0.0
        self._attempts = 0  # connection attempts since the link was lost
        self._home_written: tuple[object, float] | None = None  # (home, simulated time) last recorded
        self._resume_checked = False
        self._gc = GcPauses()  # every garbage collection in the loop, timed (evtol.realtime)
        self._deferred_gc = DeferredGc()

    def link_status(self) -> LinkStatus:
        """The plant link's state, the loop load and the latest ESC electricals (for the ground station)."""
        return LinkStatus(self.link_state, float(min(1.0, max(0.0, self.load_fraction))), dict(self.electrical))

    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[autopilot t={self.now_s:8.3f}] {text}", file=sys.stderr, flush=True)

    # ---- links ---------------------------------------------------------------------------------
    def _connect(self) -> bool:
        self._attempts += 1
        try:
            self.hil = hil.connect(self.opts.host, self.opts.hil_port, 1, hil.AUTOPILOT_COMPID)
        except OSError:
            return False
        try:
            self.can = self._open_can()
        except can.CanError:
            self.hil.close()
            self.hil = None
            return False
        self.counters.connects += 1
        self.tracker.reset()
        self._odom.clear()
        self._status.clear()
        self._elec.clear()
        if self.link_state is LinkState.FAILSAFE and self._lost_since is not None:
            self._emit(FlightEvent(self.now_s, "link", Severity.NOTICE,
                                   f"plant link back after {time.monotonic() - self._lost_since:.2f} s "
                                   f"({self._attempts} attempts)"))
        self.link_state = LinkState.CONNECTED
        self._lost_since = None
        self._attempts = 0
        self._connected_at = time.monotonic()
        self._resume_checked = False
        self.log("connected to the plant")
        return True

    def _emit(self, ev: FlightEvent) -> None:
        self.log(ev.text)
        if self.on_event is not None:
            self.on_event(ev)

    def _lose(self, why: str) -> None:
        now = time.monotonic()
        if self.link_state is LinkState.CONNECTED:
            self.counters.link_losses += 1
            self.log(f"plant link lost ({why}): FAILSAFE, retrying")
            for ev in self.core.link_lost(f"plant link lost ({why})"):
                self._emit(ev)
        # Back off before the next attempt, longer while connections die at once (never a busy loop:
        # the ground-station endpoint is polled while waiting).
        quick = now - self._connected_at < 1.0
        self._backoff_s = min(2 * self._backoff_s, RECONNECT_MAX_S) if quick else RECONNECT_MIN_S
        self._connect_after = now + self._backoff_s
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
            self._sel = (fine_selector(), fine_selector())  # sub-millisecond timeouts (evtol.realtime)
            self._sel[0].register(self.hil.fileno(), selectors.EVENT_READ)
            self._sel[1].register(self.can.fileno(), selectors.EVENT_READ)
        sel = self._sel[1 if self._odom else 0]
        pre = self.arrival.block_for(time.perf_counter())
        if not (pre > 0.0 and sel.select(min(pre, timeout_s))):  # (data that came early ends the wait)
            self.busy_poll.wait(lambda: sel.select(0.0), sel.select, timeout_s)
        self._woke_at = time.perf_counter()

    #: (the bus it belongs to, each ESC's newest status): a stand-in for a status lost on the bus
    _can_fill: tuple[TcpCanBus, StatusFill] | None = None
    _can_note: str | None = None  # the last CAN refusal logged (each distinct one once)
    _can_report_s = 0.0  # simulated time of the last CAN loss report

    def _open_can(self) -> TcpCanBus:
        """The motor-bus connection, authenticated as the commander with the plant's token (read afresh
        on every connection: a new plant run has a new one). Without a readable token file the AUTH is
        empty: an open hub (a test's) accepts it, the plant's refuses it, and the reason is logged once."""
        path = self.opts.can_token_file or default_token_path(self.opts.can_port)
        problem = None
        try:
            token = read_token_file(path)
        except TokenFileError as exc:
            token, problem = b"", str(exc)
        try:
            bus = TcpCanBus(f"{self.opts.host}:{self.opts.can_port}", token=token)
        except can.CanInitializationError as exc:
            note = f"CAN motor bus: {exc}" + (f" ({problem})" if problem else "")
            if note != self._can_note:
                self._can_note = note
                self.log(note)
            raise
        self._can_note = None
        return bus

    def _ingest(self) -> None:
        assert self.hil is not None and self.can is not None
        for m in self.hil.poll(0.0):
            t = m.get_type()
            if t == "ODOMETRY":
                self._odom[int(m.time_usec) // STEP_US] = m
            elif t == "COMMAND_ACK":
                cb = self._relay.pop(m.command, None)
                if cb is not None:
                    cb(int(m.result))
        if self._can_fill is None or self._can_fill[0] is not self.can:
            self._can_fill = (self.can, StatusFill())
        fill = self._can_fill[1]
        for f in self.can.recv_batch(0.0):
            d = self.codec.decode(f)
            if d is None:
                self.counters.can_frames_rejected += 1
                continue
            if isinstance(d, EscStatus):
                ev = self.tracker.observe(d.esc, d.step)
                if ev.name == "DUPLICATE":
                    self.counters.status_duplicate += 1
                elif ev.name == "OUT_OF_ORDER":
                    self.counters.status_late += 1
                fill.observe(d)
                self._status.setdefault(d.step, {})[d.esc] = d
            elif isinstance(d, EscElectrical):
                self.electrical[d.esc] = d
                self._elec.setdefault(d.step, {})[d.esc] = d

    def _ready_step(self) -> tuple[int, object, dict[int, EscStatus]] | None:
        """The newest step with its ODOMETRY and all six statuses; older entries are dropped.

        A step whose end-of-step MARK came (the plant sent all it will send of it) with statuses missing
        had them lost on the bus: each missing ESC's previous status stands in (``status_lost``), so a
        lost frame neither stalls the loop nor looks like a failed motor (the detector sees a speed one
        step old, and power paired as usual). An ESC that never reported cannot be filled: the step
        waits for the plant's resend (``status_unfillable``)."""
        mark = self.can.mark if self.can is not None else None
        ready = [k for k in self._odom if len(self._status.get(k, ())) == 6 or (mark is not None and k <= mark)]
        if not ready:
            return None
        k = max(ready)
        odom, statuses = self._odom[k], self._status.get(k, {})
        if len(statuses) < N_ROTORS:
            fill = self._can_fill[1] if self._can_fill is not None else StatusFill()
            done = fill.fill(statuses)
            if done is None:
                self.counters.status_unfillable += 1
                return None
            statuses, missing = done
            self.counters.status_lost += len(missing)
            if self.counters.status_lost == len(missing) or self.now_s - self._can_report_s >= 10.0:
                self._can_report_s = self.now_s
                c = self.counters
                self.log(f"CAN: {c.status_lost} ESC status(es) lost so far (each ESC's previous report used), "
                         f"{c.status_late} late, {c.status_duplicate} duplicate; step {k} lacked ESC(s) "
                         f"{list(missing)}")
        self.counters.stale_steps_skipped += sum(1 for j in self._odom if self.counters.last_step < j < k)
        for j in [j for j in self._odom if j <= k]:
            del self._odom[j]
        for j in [j for j in self._status if j <= k]:
            del self._status[j]
        return k, odom, statuses

    def _restart(self) -> None:
        """The plant's clock went back: a new simulation. Start the flight core afresh."""
        self._emit(FlightEvent(self.now_s, "link", Severity.WARNING,
                               f"simulation restarted (plant time went back from {self.now_s:.3f} s): "
                               f"flight software reset"))
        self.counters.restarts += 1
        self.core.reset()
        self._resume_checked = True  # a new simulation: no home from the old one
        self.counters.last_step = -1
        self._gcs_sim_ref = 0.0

    def _control(self, k: int, odom, statuses: dict[int, EscStatus]) -> None:
        t0 = time.perf_counter()
        if k == self.counters.last_step and self._u_sent is not None:
            # The plant published step k again (its resend after RESEND_AFTER_S without our commands,
            # e.g. while this process was busy): answer with the same commands. Stepping the flight
            # core twice for one step would advance its clocks and break lockstep determinism.
            self.counters.repeated_steps += 1
            self._send(k, self._u_sent)
            return
        t_s = k * STEP_S
        if t_s < self.now_s:
            self._restart()
        esc = [statuses[i] for i in range(1, N_ROTORS + 1)]
        n = np.array([e.rotor_speed_rad_s for e in esc])
        report = EscTelemetry(k, n, np.array([e.power_W for e in esc]), np.array([e.flags for e in esc]))
        self.now_s = t_s
        x = plant_to_design(hil.plant_state_from_odometry(odom, n))
        electrical = None
        if self._elec:
            frames = self._elec.pop(k, None)
            for j in [j for j in self._elec if j < k]:  # incomplete or older sets are dropped
                del self._elec[j]
            if frames is not None and len(frames) == N_ROTORS:
                el = [frames[i] for i in range(1, N_ROTORS + 1)]
                electrical = EscElectricalReport(k, np.array([e.voltage_V for e in el]),
                                                 np.array([e.current_A for e in el]),
                                                 np.array([e.temperature_C for e in el]))
        out = self.core.step(t_s, x, report, electrical)
        self._send(k, out.u)
        self._u_sent = out.u
        for ev in out.events:
            self.log(ev.text)
            if self.on_event is not None:
                self.on_event(ev)
        self.counters.steps += 1
        self.counters.last_step = k
        self.load_fraction = 0.99 * self.load_fraction + 0.01 * (time.perf_counter() - t0) / STEP_S

    def _resume_home(self, t_s: float) -> None:
        """Before a fresh flight core's first step: the home recorded by the process before this one, if
        it describes this simulation (``autopilot.persist``), so that an air start keeps the reference."""
        self._resume_checked = True
        if self.opts.state_file is None or not self.core.fresh:
            return
        rec = persist.read(self.opts.state_file)
        if rec is not None and rec.applies(t_s, time.time()):
            self.core.resume_home = rec.home
            self.log(f"home record of this flight found (written at t={rec.sim_t_s:.3f} s): keeping it")

    def _keep_home(self) -> None:
        """Record the commander's home when it changes and every persist.REFRESH_S of simulated time."""
        home = self.core.commander.home
        if home is None:
            return
        last = self._home_written
        if last is not None and last[0] == home and self.now_s - last[1] < persist.REFRESH_S:
            return
        try:
            persist.write(self.opts.state_file, persist.HomeRecord(home, float(self.now_s), time.time()))
        except (OSError, ValueError) as exc:
            self.log(f"cannot record the home in {self.opts.state_file}: {exc}; not kept across a restart")
            self.opts = dataclasses.replace(self.opts, state_file=None)
            return
        self._home_written = (home, self.now_s)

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

    def _send(self, k: int, u: np.ndarray) -> None:
        """The six ESC commands of step k: ``u`` (6,) as the flight core made them (finite, >= 0, inside the
        wire range, which ``python -m autopilot`` gives the core as its ``command_max_rad_s2``)."""
        self.can.send_records(self.codec.pack_step(EscCommand, k, u.tolist(), _ARMED), N_ROTORS)

    def stats(self) -> dict:
        """The loop's counters, busy polling and garbage-collection pauses (``--stats-json``)."""
        bp = self.busy_poll
        return {**dataclasses.asdict(self.counters), "load_fraction": self.load_fraction,
                "busy_poll": {"budget_us": round(bp.budget_s * 1e6), "hits": bp.stats.hits,
                              "misses": bp.stats.misses, "blocked": bp.stats.blocked},
                "gc": self._gc.stats.as_dict()}

    def run(self, max_wall_s: float = math.inf) -> int:
        quiet_gc()  # start-up's objects out of the collector's way (evtol.realtime)
        self._gc.start()
        self._deferred_gc.start()  # collections run after a step's commands are sent, not inside a step
        try:
            return self._run(max_wall_s)
        finally:
            self._deferred_gc.stop()
            self._gc.stop()

    def _run(self, max_wall_s: float) -> int:
        wall0 = time.monotonic()
        last_hb = -1.0
        while time.monotonic() - wall0 < max_wall_s:
            if self.hil is None:
                self._deferred_gc.collect_if_due()  # no plant: nothing to be late for
                if time.monotonic() < self._connect_after:
                    if self.on_poll is not None:
                        self._poll_gcs()
                    time.sleep(0.01)
                    continue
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
                if ready is not None and self.busy_poll.budget_s > 0.0:
                    self.arrival.arrived(self._woke_at)
                if ready is None:
                    self._deferred_gc.collect_if_due()  # nothing to answer yet (also while no plant steps)
                    if self.on_poll is not None and time.monotonic() - self._last_poll_wall > 0.02:
                        self._poll_gcs()
                else:
                    try:
                        if not self._resume_checked:
                            self._resume_home(ready[0] * STEP_S)
                        self._control(*ready)
                        if self.opts.state_file is not None:
                            self._keep_home()
                    except (hil.LinkClosedError, can.CanError):
                        raise
                    except Exception as exc:  # a bug in a core must not take the vehicle down
                        self.counters.core_errors += 1
                        self.log(f"flight-core error at step {ready[0]}: {exc!r}; holding the last command")
                        if self.counters.core_errors == 1:
                            traceback.print_exc(file=sys.stderr)
                        held = self._u_sent if self._u_sent is not None else np.zeros(N_ROTORS)
                        self._send(ready[0], held)
                    self._deferred_gc.collect_if_due()  # the commands are out: the plant steps meanwhile
                    if self.on_poll is not None and self.counters.steps % self.opts.gcs_poll_every == 0:
                        self._poll_gcs()
                    if self.now_s - last_hb >= 1.0:
                        self.hil.send(hil.heartbeat_message())
                        last_hb = self.now_s
            except (hil.LinkClosedError, can.CanError) as exc:
                self._lose(str(exc))
        return 0
