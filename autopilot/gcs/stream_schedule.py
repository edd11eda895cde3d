"""``StreamScheduler``: which telemetry stream is due on which destination, and the building and sending of it.

Inputs: the sim time ``now_us`` of the poll (us, from ``GcsEndpoint.poll``); the destinations of every link
(``UdpLink.peers``) with their per-destination schedule (``Destination.next_due_us``: sim time us each stream
is next due; ``Destination.interval_override_us``: MAV_CMD_SET_MESSAGE_INTERVAL's intervals, us, -1 disabled);
the stream rates (``GCS_RATE_*`` parameters, Hz); ``VehicleTelemetry`` snapshots from the ``VehicleAPI``.
Outputs: the messages of the due streams (built by the pure builders of ``streams``) sent to each destination;
a HEARTBEAT at once when armed, mode or system state changes; the state-change STATUSTEXT
(``GcsConfig.auto_statustext``) through the endpoint's ``statustext``.

State owned here: the earliest sim time any stream is due (a shortcut that lets the common poll with nothing due
skip the scan of every stream on every destination; the endpoint invalidates it whenever something may change
the schedule: a datagram, a peer coming or going), the last good telemetry snapshot and the sim time it was
asked for (at most one vehicle call per poll), the (armed, mode, system state) of the last snapshot streamed,
and the ESC telemetry counter. The per-destination due times live on the destinations themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.links import Sender, UdpLink
from autopilot.gcs.peers import Destination
from autopilot.gcs.statustext import StateChangeReporter
from autopilot.gcs.streams import STREAM_RATE_PARAMS, STREAMS, StreamDef, StreamInputs, heartbeat
from autopilot.params import ParamStore
from autopilot.vehicle_api import VehicleAPI, VehicleTelemetry

_RETRY_EMPTY_US = 100_000  # a stream that built nothing is asked again after 0.1 s of simulated time
_STATUS_POLL_US = 20_000  # telemetry is read at least every 20 ms sim time to report state changes


class StreamScheduler:
    """The telemetry stream schedule of every destination of every link, owned and driven by ``GcsEndpoint``.

    Use: ``send_due(now_us)`` once per poll (sim time, us); ``invalidate()`` when something may have changed
    the schedule (a datagram, a peer added or expired); ``reset_time()`` when sim time jumped backwards;
    ``on_param_changed`` subscribed to the ``ParamStore``. ``fetch_telemetry``, ``build`` and ``interval_us``
    serve the stream commands (MAV_CMD_REQUEST_MESSAGE, MAV_CMD_GET_MESSAGE_INTERVAL) and
    ``GcsEndpoint.message_interval_us``.
    """

    def __init__(self, links: Mapping[str, UdpLink], vehicle: VehicleAPI, params: ParamStore, config: GcsConfig,
                 stats: GcsStats, statustext: Callable[[int, str], None],
                 on_error: Callable[[str, BaseException], None], *, wall_clock: Callable[[], float]) -> None:
        """``links``: the endpoint's links (the same mapping, read on every call); ``stats``: the endpoint's
        counters (telemetry_errors, heartbeats_on_change are counted here; the receive counters feed SYS_STATUS);
        ``statustext(severity, text)``: sends a STATUSTEXT to every ground station; ``on_error(where, exc)``: counts
        and logs a failure (the vehicle's telemetry, a stream builder); ``wall_clock``: Unix seconds, for
        SYSTEM_TIME."""
        self._links = links
        self._vehicle = vehicle
        self._params = params
        self._cfg = config
        self._stats = stats
        self._statustext = statustext
        self._on_error = on_error
        self._wall = wall_clock
        self._streams: dict[int, StreamDef] = {s.msg_id: s for s in STREAMS}
        self._telemetry: VehicleTelemetry | None = None  # the last good snapshot
        self._telemetry_ok = False  # the snapshot asked for at _last_telemetry_us came
        self._last_telemetry_us: int | None = None  # sim time (us) of the last vehicle.telemetry() call
        self._heartbeat_key: tuple | None = None  # (armed, mode, system state) of the last snapshot streamed
        self._earliest_due_us: float | None = None  # no stream is due before this sim time (None: rescan)
        self._esc_count = 0  # the count of the last ESC_TELEMETRY message built (16 bits, wrapping)
        self._reporter = StateChangeReporter()

    @property
    def telemetry(self) -> VehicleTelemetry | None:
        """The last good snapshot (None before the first one)."""
        return self._telemetry

    def is_stream(self, msg_id: int) -> bool:
        """Whether message ``msg_id`` is one of the streams (``streams.STREAMS``)."""
        return msg_id in self._streams

    def invalidate(self) -> None:
        """Something may have changed the schedule (rates, intervals, destinations): the next ``send_due``
        rescans every stream on every destination instead of trusting the earliest-due shortcut."""
        self._earliest_due_us = None

    def reset_time(self) -> None:
        """Sim time jumped backwards: every destination starts its streams afresh at the next ``send_due``,
        and the next snapshot is asked for whatever the time."""
        for lk in self._links.values():
            for dest in lk.peers.destinations():
                dest.next_due_us.clear()
        self._last_telemetry_us = None
        self._earliest_due_us = None

    def on_param_changed(self, name: str, value: float) -> None:
        """A ``ParamStore`` subscriber: a changed ``GCS_RATE_*`` restarts the streams it rates on every
        destination (due at the next ``send_due``)."""
        if name in STREAM_RATE_PARAMS:
            for lk in self._links.values():
                for dest in lk.peers.destinations():
                    for msg_id, s in self._streams.items():
                        if s.rate_param == name:
                            dest.next_due_us.pop(msg_id, None)
            self._earliest_due_us = None

    def interval_us(self, lk: Destination | Sender, msg_id: int) -> int | None:
        """Interval of stream ``msg_id`` to one destination in us (>= 1), None if disabled: the destination's
        MAV_CMD_SET_MESSAGE_INTERVAL override, else the stream's rate (Hz: its parameter, or fixed)."""
        override = lk.interval_override_us.get(msg_id)
        if override is not None:
            return None if override < 0 else override
        s = self._streams[msg_id]
        hz = s.fixed_hz if s.rate_param is None else float(self._params.get(s.rate_param))
        if not hz > 0.0:
            return None
        return max(1, int(round(1e6 / hz)))

    def fetch_telemetry(self, now_us: int) -> VehicleTelemetry | None:
        """A fresh snapshot at sim time ``now_us`` (us; at most one vehicle call per ``now_us``), or None if the
        vehicle failed to give one now (counted; the last good snapshot stays in ``telemetry`` for HEARTBEAT).
        A good snapshot also feeds the state-change STATUSTEXT if ``auto_statustext``."""
        if self._last_telemetry_us == now_us:
            return self._telemetry if self._telemetry_ok else None
        self._last_telemetry_us = now_us
        try:
            tel = self._vehicle.telemetry()
            if not isinstance(tel, VehicleTelemetry):
                raise TypeError(f"vehicle.telemetry() returned {type(tel).__name__}")
        except Exception as exc:  # noqa: BLE001 - keep the link (and heartbeat) alive
            self._stats.telemetry_errors += 1
            self._on_error("telemetry", exc)
            self._telemetry_ok = False
            return None
        self._telemetry_ok = True
        self._telemetry = tel
        if self._cfg.auto_statustext:
            for severity, text in self._reporter.update(tel):
                self._statustext(severity, text)
        return tel

    def build(self, msg_id: int, tel: VehicleTelemetry, now_us: int) -> list:
        """The messages of stream ``msg_id`` from snapshot ``tel`` at sim time ``now_us`` (us); a stream that
        counts ESC messages takes the next count. May raise what the builder raises."""
        s = self._streams[msg_id]
        count = (self._esc_count + 1) & 0xFFFF if s.counts_esc else self._esc_count
        inputs = StreamInputs(self._stats.rx_messages, sum(self._stats.seq_gaps.values()), self._stats.rx_bad_data,
                              count, int(self._wall() * 1e6))
        msgs = s.build(tel, now_us, inputs)
        self._esc_count = count
        return msgs

    def send_due(self, now_us: int) -> None:
        """Send every stream due at sim time ``now_us`` (us) to each destination of each link, and schedule
        its next time; with ``auto_statustext``, read the telemetry at least every ``_STATUS_POLL_US``."""
        now = now_us
        if self._earliest_due_us is not None and now < self._earliest_due_us:
            return  # nothing due (the common poll): skip the scan of every stream on every link
        due: list[tuple[Destination, int]] = []
        earliest = math.inf
        for lk in (d for link in self._links.values() for d in link.peers.destinations()):
            for msg_id in self._streams:
                interval = self.interval_us(lk, msg_id)
                if interval is None:
                    continue
                nxt = lk.next_due_us.get(msg_id)
                if nxt is None:
                    # Streams start together and stay in phase: the telemetry snapshot they share is taken
                    # once per poll that has anything due, so in-phase streams cost one snapshot per period.
                    nxt = now
                    lk.next_due_us[msg_id] = nxt
                if now >= nxt:
                    due.append((lk, msg_id))
                    nxt += interval
                    nxt = nxt if nxt > now else now + interval
                    lk.next_due_us[msg_id] = nxt
                earliest = min(earliest, nxt)
        stale = self._last_telemetry_us is None or now - self._last_telemetry_us >= _STATUS_POLL_US
        if self._cfg.auto_statustext:
            earliest = min(earliest, now + _STATUS_POLL_US if stale else self._last_telemetry_us + _STATUS_POLL_US)
        # Valid until something changes the schedule: a datagram (rates, intervals, commands) or a time reset.
        self._earliest_due_us = earliest
        if not due and not (self._cfg.auto_statustext and stale):
            return
        tel = self.fetch_telemetry(now)
        if tel is not None:
            # A HEARTBEAT at once when what it says changes (armed, mode, system state: a failsafe, an arming),
            # besides the 1 Hz ones, so that a ground station sees a failsafe within a poll, not a second later.
            key = (tel.armed, tel.flight_mode, tel.system_status)
            if self._heartbeat_key is not None and key != self._heartbeat_key:
                hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
                queued = {id(lk) for lk, m in due if m == hb}
                due.extend((lk, hb) for link in self._links.values() for lk in link.peers.destinations()
                           if id(lk) not in queued and self.interval_us(lk, hb) is not None)
                self._stats.heartbeats_on_change += 1
            self._heartbeat_key = key
        built: dict[int, list] = {}
        for lk, msg_id in due:
            if msg_id not in built:
                if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                    built[msg_id] = heartbeat(self._telemetry, now)
                elif tel is None:
                    built[msg_id] = []
                else:
                    try:
                        built[msg_id] = self.build(msg_id, tel, now)
                    except Exception as exc:  # noqa: BLE001 - a bad value in one stream must not stop the others
                        self._on_error(f"stream {msg_id}", exc)
                        built[msg_id] = []
            if not built[msg_id] and msg_id != mavlink.MAVLINK_MSG_ID_HEARTBEAT and tel is not None:
                # Nothing to say yet (BATTERY_STATUS before the first supply report): ask again soon rather
                # than a whole period later, so a client hears the pack within _RETRY_EMPTY_US of it being known
                # (MAVSDK reads the battery off SYS_STATUS until the first BATTERY_STATUS).
                retry = now + _RETRY_EMPTY_US
                if retry < lk.next_due_us.get(msg_id, retry):
                    lk.next_due_us[msg_id] = retry
                    self._earliest_due_us = min(self._earliest_due_us, retry)
            for msg in built[msg_id]:
                lk.mav.send(msg)
