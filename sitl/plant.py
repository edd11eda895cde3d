"""python -m sitl.plant — the plant process: nonlinear six-rotor aircraft, ESCs, failures, links.

Links (loopback only):
  MAVLink 2 HIL, TCP server 127.0.0.1:4560 (PX4's simulator convention): sends ODOMETRY every step with
  time_usec = simulated time (the state the autopilot flies on), and HIL_SENSOR (accelerometer, gyro,
  barometer) only to a client that asks for it with MAV_CMD_SET_MESSAGE_INTERVAL (our autopilot does not
  read it); receives MAV_CMD_INJECT_FAILURE (relayed by the autopilot) and answers COMMAND_ACK.
  CAN motor bus, hub on 127.0.0.1:4561 (python-can interface ``evtol_tcp``): six ESC nodes receive
  ESCi_Command (u, step) and send ESCi_Status (speed, power, flags, step) every step and
  ESCi_Electrical every 100 steps. Frames are defined in evtol/wire/motor_bus.dbc. Only the autopilot
  commands the ESCs: the plant writes a fresh commander token per run to a file only its user can read
  (``--can-token-file``, default evtol.wire.can_tcp.default_token_path(port)); the autopilot presents it,
  every other client is read-only (its frames counted and refused). ``--can-loss/--can-dup/--can-delay``
  lose, duplicate and delay that fraction of frames both ways (seeded, ``--can-seed``); a lost command
  leaves the ESC on its previous one, as a real ESC holds its last command.

Timing (as PX4 SITL): lockstep by default — sensors for step k go out, the plant waits for the six
command frames of step k, then steps 1 ms. ``--speed-factor F`` paces simulated time at F x wall
clock (``max``: as fast as the processes go). ``--no-lockstep`` free-runs at 1 kHz of wall clock and
counts every late command.

Failures happen here, physically: ``--fail motor=1,power=0.33,at=0.0`` (repeatable) or a relayed
MAV_CMD_INJECT_FAILURE (FAILURE_UNIT_SYSTEM_MOTOR; type OK restores, OFF = 0% power, WRONG with
param4 = remaining power fraction; instance = motor 1..6, 0 = all).

This module is the process (PlantProcess and its options); its command line (the options above, parsed
and checked, and the run started from them) is sitl.plant_cli, which ``python -m sitl.plant`` runs.
"""

from __future__ import annotations

import os

# One BLAS thread: the matrices are small, and a spinning BLAS worker steals the core the other
# process of the lockstep pair needs (measured: 0.23x -> 0.56x real time on case 3).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import dataclasses  # noqa: E402
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from evtol.cli import CliError, run_cli
from evtol.messages import ELECTRICAL_EVERY, N_ROTORS, STEP_S, STEP_US
from evtol.realtime import DeferredGc, GcPauses, Pacer, quiet_gc
from evtol.wire import hil
from evtol.wire.busy_poll import PLANT_DEFAULT_BUDGET_S as DEFAULT_BUSY_POLL_S
from evtol.wire.busy_poll import BusyPoll
from evtol.wire.can_tcp import DEFAULT_PORT as CAN_PORT
from evtol.wire.can_tcp import TcpCanHub, default_token_path, new_token, remove_token_file, write_token_file
from evtol.wire.hil import mavlink
from evtol.wire.motor_bus import COMMAND_ID_BASE, EscCommand, EscElectrical, EscStatus, MotorBusCodec, StepTracker
from evtol.wire.motor_bus.impairment import DOWN, UP, BusImpairment, Fate, FateDrawer, ImpairmentCounts
from sitl.battery import run_summary
from sitl.esc import MotorFailure
from sitl.plant_core import NonlinearPlant

HEARTBEAT_EVERY = 1000
RESEND_AFTER_S = 0.5
#: A command for up to this many steps ahead is kept for its step; one further ahead is refused (counted).
MAX_EARLY_STEPS = 10


@dataclass
class PlantCounters:
    steps: int = 0
    commands_received: int = 0
    commands_late: int = 0
    commands_lost: int = 0
    commands_duplicate: int = 0
    commands_out_of_order: int = 0
    commands_refused_future: int = 0  # for a step more than MAX_EARLY_STEPS ahead: counted, not stored
    commands_held: int = 0  # an ESC kept its previous command: its frame for the step was lost or delayed
    frames_rejected: int = 0
    deadline_misses: int = 0
    hil_bad_data: int = 0
    autopilot_disconnects: int = 0
    resends: int = 0
    injections: int = 0
    injection_log: list = field(default_factory=list)  # (t_s, motor, power or None for restore)
    jitter_us: list = field(default_factory=list)
    response_us: list = field(default_factory=list)  # publish -> the step's six commands in (steps that had them)


@dataclass(frozen=True)
class PlantOptions:
    host: str = "127.0.0.1"
    hil_port: int = hil.HIL_PORT
    can_port: int = CAN_PORT
    lockstep: bool = True
    speed_factor: float = 1.0  # math.inf = max
    duration_s: float = math.inf
    connect_timeout_s: float = math.inf
    metrics_json: Path | None = None
    record: Path | None = None
    quiet: bool = False
    #: Busy-poll budget before blocking on the command frames, s (0: always block; evtol.wire.busy_poll).
    busy_poll_s: float = DEFAULT_BUSY_POLL_S
    #: The commander token's file (None: evtol.wire.can_tcp.default_token_path(can_port)).
    can_token_file: Path | None = None
    #: Loss, duplication and delay of motor-bus frames (default: none).
    can_impairment: BusImpairment = field(default_factory=BusImpairment)
    #: Paced runs: the last this-many seconds before each step's start are spun on the clock, not slept
    #: (evtol.realtime.Pacer; a sleep overshoots by up to ~0.2 ms on this machine).
    spin_s: float = 300e-6


class PlantProcess:
    """The shell around NonlinearPlant: HIL link, CAN hub with six ESC nodes, pacing, recording."""

    def __init__(self, plant: NonlinearPlant, opts: PlantOptions) -> None:
        self.plant = plant
        self.opts = opts
        self.af = plant.af
        self.codec = MotorBusCodec()
        # Busy polling only where it buys speed: lockstep as fast as possible. Paced, the plant has slack
        # every step and polling would only burn a core (measured: +26% of a core at --speed-factor 1).
        as_fast_as_possible = opts.lockstep and math.isinf(opts.speed_factor)
        self.busy_poll = BusyPoll(opts.busy_poll_s if as_fast_as_possible else 0.0)
        self.tracker = StepTracker()
        self.counters = PlantCounters()
        self._can_token = new_token()
        self.hub = TcpCanHub(opts.host, opts.can_port, commander_token=self._can_token,
                             command_ids=[COMMAND_ID_BASE + i for i in range(1, N_ROTORS + 1)], on_event=self.log)
        self.bus = self.hub.local_bus()
        self.token_path = opts.can_token_file or default_token_path(self.hub.address[1])
        try:
            write_token_file(self.token_path, self._can_token)
        except BaseException:
            self.hub.close()
            raise
        self.log(f"CAN commander token in {self.token_path} (mode 0600); other CAN clients are read-only")
        imp = opts.can_impairment
        self._drawer = FateDrawer(imp) if imp.active else None
        self.can_down = ImpairmentCounts()  # ESC statuses / electricals to the autopilot
        self.can_up = ImpairmentCounts()  # commands from the autopilot
        self._delay_down: list[tuple[int, object]] = []  # (release step, frame)
        self._delay_up: list[tuple[int, object]] = []
        self._up_fates: dict[int, tuple[list[int], list[int]]] = {}  # step -> (fate, delay) per ESC
        self._pub = (-1, 0)  # (step, attempt) of the last publish
        if imp.active:
            self.log(f"CAN impairment: loss {imp.loss:g}, duplicate {imp.duplicate:g}, delay {imp.delay:g} "
                     f"(1..{imp.max_delay_steps} steps), seed {imp.seed}, both directions")
        self.server = hil.MavServer(opts.host, opts.hil_port)
        self.link: hil.MavStream | None = None
        self._u_last = np.full(6, self.af.hover_input_rad_s2)
        self._pending: dict[int, dict[int, float]] = {}
        self._rec: dict[str, list] = {"t_s": [], "x": [], "u": [], "u_max": [], "power_pct": [], "elec_W": []}
        self._soc_start = plant.battery.soc
        self._ph = self.af.hover_power_W
        self._hil_sensor_every = 0  # HIL_SENSOR every this many steps (0: not requested)
        self._gc = GcPauses()  # every garbage collection in the loop, timed (evtol.realtime)
        self._deferred_gc = DeferredGc()

    # ---- logging -------------------------------------------------------------------------------
    def log(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"[plant t={self.plant.t_s:8.3f}] {text}", file=sys.stderr, flush=True)

    # ---- links ---------------------------------------------------------------------------------
    def wait_for_autopilot(self, timeout_s: float) -> bool:
        """Accept the autopilot's HIL connection and its CAN connection (bounded wait)."""
        deadline = time.monotonic() + timeout_s
        refused = self.server.stats.handshake_timeouts
        while self.link is None and time.monotonic() < deadline:
            self.link = self.server.accept(0.05, hil.PLANT_SYSID, hil.PLANT_COMPID)
            self.hub.poll(0.0)
            self._deferred_gc.collect_if_due()  # (off in the loop, evtol.realtime): no step to be late for
        if self.server.stats.handshake_timeouts > refused:
            self.log(f"closed {self.server.stats.handshake_timeouts - refused} HIL connection(s) that sent no "
                     f"autopilot HEARTBEAT within {self.server.handshake_timeout_s:g} s")
        if self.link is None:
            return False
        while not self.hub.commander_connected and time.monotonic() < deadline:
            self.hub.poll(0.02)
        if not self.hub.commander_connected:
            return False
        self.log("autopilot connected")
        return True

    def _drop_link(self, why: str) -> None:
        self.counters.autopilot_disconnects += 1
        self.log(f"autopilot link lost ({why}); waiting for it to come back")
        if self.link is not None:
            self.counters.hil_bad_data += self.link.stats.bad_data
            self.link.close()
        self.link = None
        self.tracker.reset()
        self._hil_sensor_every = 0  # a new HIL client asks again

    def _poll_commands(self) -> list:
        """Frames already waiting for the local ESC nodes, without blocking (one busy-poll probe)."""
        return self.bus.recv_batch(0.0)

    def _handle_hil(self) -> None:
        if self.link is None:
            return
        try:
            msgs = self.link.poll(0.0)
        except hil.LinkClosedError as exc:
            self._drop_link(str(exc))
            return
        for m in msgs:
            try:
                if m.get_type() == "COMMAND_LONG":
                    self._command(m)
            except Exception as exc:  # one bad message never kills the link
                self.link.stats.handler_errors += 1
                self.log(f"bad command dropped: {exc}")

    def _command(self, m) -> None:
        if m.target_system not in (0, hil.PLANT_SYSID) or m.target_component not in (0, hil.PLANT_COMPID):
            return
        if m.command == mavlink.MAV_CMD_INJECT_FAILURE:
            result = self._inject(m.param1, m.param2, m.param3, m.param4)
        elif m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(m.param1, m.param2)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        ack = mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self.link.send(ack)

    def _set_interval(self, msg_id: float, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL for HIL_SENSOR (the one optional message): interval in us, rounded to
        whole steps (0 = every step, -1 = off); anything else is UNSUPPORTED, a bad interval DENIED."""
        if not (math.isfinite(msg_id) and int(msg_id) == mavlink.MAVLINK_MSG_ID_HIL_SENSOR):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not math.isfinite(interval_us) or not (interval_us == -1 or 0 <= interval_us <= 60e6):
            return mavlink.MAV_RESULT_DENIED
        self._hil_sensor_every = 0 if interval_us == -1 else max(1, int(round(interval_us / STEP_US)))
        self.log("HIL_SENSOR " + ("off" if interval_us == -1 else f"every {self._hil_sensor_every} step(s)"))
        return mavlink.MAV_RESULT_ACCEPTED

    def _inject(self, unit: float, ftype: float, instance: float, power: float) -> int:
        if not (math.isfinite(unit) and int(unit) == mavlink.FAILURE_UNIT_SYSTEM_MOTOR):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not (math.isfinite(instance) and float(instance).is_integer() and 0 <= instance <= 6):
            return mavlink.MAV_RESULT_DENIED
        motors = range(1, 7) if int(instance) == 0 else (int(instance),)
        t = int(ftype) if math.isfinite(ftype) else -1
        if t == mavlink.FAILURE_TYPE_OK:
            for mot in motors:
                self.plant.restore(mot)
                self.counters.injection_log.append({"t_s": self.plant.t_s, "motor": mot, "power": None})
            self.log(f"failure cleared on motor(s) {list(motors)}")
        elif t in (mavlink.FAILURE_TYPE_OFF, mavlink.FAILURE_TYPE_WRONG):
            r = 0.0 if t == mavlink.FAILURE_TYPE_OFF else power
            if not (math.isfinite(r) and 0.0 <= r <= 1.0):
                return mavlink.MAV_RESULT_DENIED
            for mot in motors:
                self.plant.inject(MotorFailure(mot, float(r), at_s=self.plant.t_s))
                self.counters.injection_log.append({"t_s": self.plant.t_s, "motor": mot, "power": float(r)})
            self.log(f"motor(s) {list(motors)} failed to {100 * r:.0f}% of hover power")
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self.counters.injections += 1
        return mavlink.MAV_RESULT_ACCEPTED

    # ---- one step -------------------------------------------------------------------------------
    def publish(self) -> None:
        """ESC telemetry, then the HIL messages, for the current step k.

        The ESC statuses carry the plant core's report of the step (``NonlinearPlant.telemetry``: speeds now,
        power and flags of the step just taken, noise drawn once), the same report the in-process harness
        gives the flight core."""
        pl = self.plant
        k = pl.k
        s = pl.s
        telem = pl.telemetry()
        t_us = k * STEP_US
        msgs = [hil.odometry_message(t_us, s)]
        if self._hil_sensor_every and k % self._hil_sensor_every == 0:
            msgs.append(hil.hil_sensor_message(t_us, s, pl.specific_force_B()))
        if k % HEARTBEAT_EVERY == 0:
            msgs.append(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_INVALID,
                                                          0, 0, mavlink.MAV_STATE_ACTIVE, 3))
        speeds, power, flags = telem.rotor_speed_rad_s.tolist(), telem.power_W.tolist(), telem.flags.tolist()
        el = pl.electrical() if k % ELECTRICAL_EVERY == 0 else None  # the pack's voltage, each ESC's current
        # ESC statuses first, HIL last: the autopilot waits on its HIL socket, so it wakes once per step
        # with the whole step already in (see autopilot.app.Autopilot._wait). The MARK after them tells
        # the autopilot that every status of step k that was not lost is in.
        if self._drawer is None:  # the step's records packed at once (MotorBusCodec.pack_step: no frame objects)
            now = time.time()
            blob = self.codec.pack_step(EscStatus, k, speeds, power, flags, now=now)
            if el is not None:
                blob += self.codec.pack_step(EscElectrical, k, el.voltage_V.tolist(), el.current_A.tolist(),
                                             el.temperature_C.tolist(), now=now)
            self.hub.send_local_records(blob, N_ROTORS if el is None else 2 * N_ROTORS, mark=k)
        else:  # frame by frame: each frame meets its fate (loss, duplication, delay) on the way
            enc = self.codec.encode
            frames = [enc(EscStatus(i, n_i, p_i, f_i, k)) for i, n_i, p_i, f_i in
                      zip(range(1, N_ROTORS + 1), speeds, power, flags, strict=True)]
            if el is not None:
                for i, (v, a, c) in enumerate(zip(el.voltage_V.tolist(), el.current_A.tolist(),
                                                  el.temperature_C.tolist(), strict=True), 1):
                    frames.append(enc(EscElectrical(i, v, a, c, k)))
            self.bus.send_batch(self._impair_down(k, frames), mark=k)
        if self.link is not None:
            try:
                self.link.send(*msgs)
            except hil.LinkClosedError as exc:
                self._drop_link(str(exc))

    def collect(self, deadline: float | None) -> np.ndarray | None:
        """The six commands of step k; None if the deadline passed or the link dropped first.

        In lockstep (no deadline) a step whose commands have not come within RESEND_AFTER_S of wall
        time is published again (its sensor messages may have been lost to garbage on the link).
        """
        k = self.plant.k
        got: dict[int, float] = self._pending.pop(k, {})
        if self._delay_up:
            due = [f for r, f in self._delay_up if r <= k]
            self._delay_up = [(r, f) for r, f in self._delay_up if r > k]
            self._sort_commands(due, k, got, impaired=False)
        resend_at = time.perf_counter() + RESEND_AFTER_S
        while len(got) < 6:
            if self.link is None:
                return None
            if deadline is None and time.perf_counter() > resend_at:
                self.counters.resends += 1
                self.publish()
                resend_at = time.perf_counter() + RESEND_AFTER_S
            timeout = 0.02 if deadline is None else max(0.0, deadline - time.perf_counter())
            frames = self.busy_poll.wait(self._poll_commands, self.bus.recv_batch, timeout)
            self._sort_commands(frames, k, got)
            self._handle_hil()
            if deadline is not None and time.perf_counter() >= deadline and len(got) < 6:
                return None  # a miss: the plant holds the previous commands; this step's stragglers count late
        u = np.array([got[i] for i in range(1, 7)])
        return u

    def _sort_late(self) -> None:
        """Between two free-running steps: frames already in, sorted for the step to come (late ones of
        the step just taken are counted)."""
        frames = self.bus.recv_batch(0.0)
        if frames:
            k_next = self.plant.k
            self._sort_commands(frames, k_next, self._pending.setdefault(k_next, {}))

    def _impair_down(self, k: int, frames: list) -> list:
        """The frames of step k's publish after loss, duplication and delay (delayed ones of earlier steps
        that are due come first). A step published again gets fresh draws (attempt + 1)."""
        attempt = self._pub[1] + 1 if self._pub[0] == k else 0
        self._pub = (k, attempt)
        fate, delay = self._drawer.draw(DOWN, k, attempt, len(frames))
        self.can_down.add(fate)
        out = []
        if self._delay_down:
            out = [f for r, f in self._delay_down if r <= k]
            self._delay_down = [(r, f) for r, f in self._delay_down if r > k]
        for f, fa, d in zip(frames, fate.tolist(), delay.tolist(), strict=True):
            if fa == Fate.DELIVERED:
                out.append(f)
            elif fa == Fate.DUPLICATED:
                out += (f, f)
            elif fa == Fate.DELAYED:
                self._delay_down.append((k + d, f))
        return out

    def _up_fate(self, step: int, esc: int) -> tuple[int, int]:
        """(fate, delay) of ESC ``esc``'s command for ``step`` (the same for every copy of it)."""
        fates = self._up_fates.get(step)
        if fates is None:
            fate, delay = self._drawer.draw(UP, step, 0, N_ROTORS)
            self.can_up.add(fate)
            fates = self._up_fates[step] = (fate.tolist(), delay.tolist())
            if len(self._up_fates) > 64:  # keep the recent steps only
                for s in sorted(self._up_fates)[:-32]:
                    del self._up_fates[s]
        return fates[0][esc - 1], fates[1][esc - 1]

    def _sort_commands(self, frames: list, k: int, got: dict[int, float], impaired: bool = True) -> None:
        """Decode and count command frames: step k's go into ``got`` (ESC -> u, 0 if disarmed), steps up to
        MAX_EARLY_STEPS ahead are kept for their own step, further ones are refused, older ones are counted
        late; anything else is rejected. With impairment (and ``impaired``), each ESC's command meets its
        fate first: a lost or delayed one leaves the ESC on its previous command for its step."""
        for f in frames:
            d = self.codec.decode(f)
            if not isinstance(d, EscCommand):
                if d is None:
                    self.counters.frames_rejected += 1
                continue
            copies = 1
            if impaired and self._drawer is not None:
                full = k + ((d.step - k + (1 << 31)) % (1 << 32) - (1 << 31))
                fate, delay = self._up_fate(full, d.esc) if full >= 0 else (Fate.DELIVERED, 0)
                if fate in (Fate.LOST, Fate.DELAYED):
                    if fate == Fate.DELAYED:
                        self._delay_up.append((k + delay, f))
                    if full == k and d.esc not in got:
                        got[d.esc] = float(self._u_last[d.esc - 1])
                        self.counters.commands_held += 1
                    continue
                copies = 2 if fate == Fate.DUPLICATED else 1
            for _ in range(copies):
                self._sort_command(d, k, got)

    def _sort_command(self, d: EscCommand, k: int, got: dict[int, float]) -> None:
        """One command frame that reached ESC ``d.esc``: counted, then used, kept or counted late."""
        ev = self.tracker.observe(d.esc, d.step)
        self.counters.commands_received += 1
        if ev.name == "DUPLICATE":
            self.counters.commands_duplicate += 1
        elif ev.name == "OUT_OF_ORDER":
            self.counters.commands_out_of_order += 1
        u = d.u_rad_s2 if d.armed else 0.0
        if d.step == k % (1 << 32):
            if d.esc not in got:
                got[d.esc] = u
        elif (d.step - k) % (1 << 32) < (1 << 31):  # early: keep for its own step, if near
            ahead = (d.step - k) % (1 << 32)
            if ahead <= MAX_EARLY_STEPS:
                self._pending.setdefault(k + ahead, {})[d.esc] = u
            else:
                self.counters.commands_refused_future += 1
        else:
            self.counters.commands_late += 1

    def record(self, t_s: float, x: np.ndarray, u: np.ndarray) -> None:
        """Log the step just taken: its start time and state x (18,), the command u (6,), the true
        u_max (6,) and the motor power in % of hover at its start (from what the ESCs applied). ``run``
        calls it after the next step's publish (which reads the plant and changes nothing), so that the
        logging is off the critical path: the autopilot is computing meanwhile."""
        n, u_max, u_applied = self.plant.applied()
        r = self._rec
        r["t_s"].append(t_s)
        r["x"].append(x)
        r["u"].append(u.copy())
        r["u_max"].append(u_max)
        r["power_pct"].append(100.0 * self.af.rotor_spin_kg_m2 * u_applied * n / self._ph)
        r["elec_W"].append(self.plant.electrical_power_W)

    # ---- runs -----------------------------------------------------------------------------------
    def run(self) -> int:
        o = self.opts
        n_steps = math.inf if math.isinf(o.duration_s) else int(round(o.duration_s / STEP_S))
        if not self.wait_for_autopilot(o.connect_timeout_s):
            raise CliError(f"no autopilot connected within {o.connect_timeout_s:g} s")
        quiet_gc()  # start-up's objects out of the collector's way (evtol.realtime)
        self._gc.start()
        self._deferred_gc.start()  # collections run while the autopilot computes, not inside a step
        pacer = Pacer(o.spin_s)
        wall0 = time.perf_counter()
        sim0 = self.plant.t_s
        pending = None  # (t_s, x, u) of the step just taken, recorded once the next step is published
        while self.plant.k < n_steps:
            if self.link is None and not self.wait_for_autopilot(o.connect_timeout_s):
                self.log("autopilot did not come back; stopping")
                break
            tick = time.perf_counter()
            # Free-running, the wall clock starts after the first step: its first calls (tens of ms) would
            # make the run begin late and every step catch up.
            first_free = not o.lockstep and self.counters.steps == 0
            if not o.lockstep and not first_free:
                ideal = wall0 + (self.plant.t_s - sim0) / o.speed_factor
                self.counters.jitter_us.append(1e6 * (tick - ideal))
            self.publish()
            t_pub = time.perf_counter()
            if pending is not None:  # the step is out, the autopilot computes meanwhile: log the last one
                self.record(*pending)
                pending = None
            self._deferred_gc.collect_if_due()
            if o.lockstep:
                u = self.collect(None)
                if u is None:
                    continue  # link lost; republish this step after the reconnect
            else:
                deadline = wall0 + (self.plant.t_s - sim0 + STEP_S) / o.speed_factor
                u = self.collect(deadline)
                if u is None:
                    self.counters.deadline_misses += 1
                    u = self._u_last
                else:
                    self.counters.response_us.append(1e6 * (time.perf_counter() - t_pub))
            self._u_last = u
            t_before, x_before = self.plant.t_s, self.plant.design_state()
            self.plant.step(u)
            pending = (t_before, x_before, u)
            self.counters.steps += 1
            if first_free:
                wall0, sim0 = time.perf_counter(), self.plant.t_s
            if o.lockstep and math.isfinite(o.speed_factor):
                pacer.wait_until(wall0 + (self.plant.t_s - sim0) / o.speed_factor)
            elif not o.lockstep:
                # late commands of the step just taken arrive while it waits: counted, not silently dropped
                pacer.wait_until(wall0 + (self.plant.t_s - sim0) / o.speed_factor, self._sort_late)
        if pending is not None:
            self.record(*pending)
        wall = time.perf_counter() - wall0
        self._deferred_gc.stop()
        self._gc.stop()
        self.finish(wall)
        return 0

    def finish(self, wall_s: float) -> None:
        c = self.counters
        sim = self.plant.t_s
        summary = {
            "sim_s": sim, "wall_s": wall_s, "realtime_factor": sim / wall_s if wall_s > 0 else math.inf,
            "lockstep": self.opts.lockstep, "steps": c.steps, "commands_received": c.commands_received,
            "commands_late": c.commands_late, "commands_lost": self.tracker.totals().lost,
            "commands_duplicate": c.commands_duplicate, "commands_out_of_order": c.commands_out_of_order,
            "frames_rejected": c.frames_rejected + self.codec.stats.rejected, "deadline_misses": c.deadline_misses,
            "hil_bad_data": c.hil_bad_data + (self.link.stats.bad_data if self.link else 0),
            "autopilot_disconnects": c.autopilot_disconnects, "hil_server": dataclasses.asdict(self.server.stats),
            "resends": c.resends, "injections": c.injections,
            "injection_log": c.injection_log,
            "busy_poll": {"budget_us": round(self.busy_poll.budget_s * 1e6), "hits": self.busy_poll.stats.hits,
                          "misses": self.busy_poll.stats.misses, "blocked": self.busy_poll.stats.blocked},
            "can": self.can_summary(),
            "gc": self._gc.stats.as_dict(),
        }
        if c.jitter_us:
            j = np.abs(np.asarray(c.jitter_us))
            summary["jitter_us"] = {"median": float(np.median(j)), "p99": float(np.percentile(j, 99)),
                                    "max": float(j.max())}
        if c.response_us:  # free run: how long the autopilot took to answer, on the steps it answered in time
            r = np.asarray(c.response_us)
            summary["response_us"] = {"median": float(np.median(r)), "p90": float(np.percentile(r, 90)),
                                      "p99": float(np.percentile(r, 99)), "max": float(r.max())}
        self.log("done: " + json.dumps(summary))
        if self.opts.metrics_json is not None:
            m = self.metrics() if self._rec["t_s"] else {"case": self.case_name, "error": "no step was run"}
            m["link"] = summary
            self.opts.metrics_json.write_text(json.dumps(m, indent=1) + "\n")
        if self.opts.record is not None:
            r = self._rec
            np.savez(self.opts.record, t_s=np.asarray(r["t_s"]), x=np.asarray(r["x"]), u=np.asarray(r["u"]),
                     u_max=np.asarray(r["u_max"]), power_pct=np.asarray(r["power_pct"]))

    def metrics(self) -> dict:
        """The same metrics object as ``python -m sitl.run --json`` (controller-side fields are None)."""
        from sitl.metrics import RunResult, metrics

        r = self._rec
        K = len(r["t_s"])
        nan = np.full((K, 4), np.nan)
        res = RunResult(
            case=self.case_name, controller="autopilot process", plant="nonlinear", dt_s=STEP_S,
            t_s=np.asarray(r["t_s"]), x=np.asarray(r["x"]), u=np.asarray(r["u"]), u_max_true=np.asarray(r["u_max"]),
            u_max_ctrl=np.asarray(r["u_max"]), power_pct=np.asarray(r["power_pct"]), rho=np.full(K, np.nan),
            ref=nan, solve_s=np.array([]), step_s=np.array([]), wall_s=0.0, qp_failures=-1, fallback_steps=-1,
            electrical_power_W=np.asarray(r["elec_W"]),
            battery=run_summary(self.plant.battery, self._soc_start), hover_speed_rad_s=self.af.hover_speed_rad_s,
        )
        m = metrics(res)
        for k in ("qp_failures", "fallback_steps", "solve_ms"):
            m[k] = None
        return m

    def can_summary(self) -> dict:
        """The motor bus's counters: who was refused, what the impairment did (the token's path, never it)."""
        imp = self.opts.can_impairment
        c = self.counters
        return {
            "token_file": str(self.token_path), "commander": self.hub.commander_peer,
            "hub": asdict(self.hub.stats),
            "commands_refused_future": c.commands_refused_future, "commands_held": c.commands_held,
            "impairment": {"loss": imp.loss, "duplicate": imp.duplicate, "delay": imp.delay,
                           "max_delay_steps": imp.max_delay_steps, "seed": imp.seed,
                           "down": asdict(self.can_down), "up": asdict(self.can_up)},
        }

    case_name: str = "custom"

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        self.server.close()
        self.hub.close()
        remove_token_file(self.token_path, self._can_token)


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.plant``: the command line, in sitl.plant_cli (imported here, when called: it imports
    this module)."""
    from sitl.plant_cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":
    sys.exit(run_cli(main))
