"""The MAVLink 2 HIL link between plant and autopilot (PX4's simulator convention: TCP 4560, plant serves).

Plant -> autopilot, every simulation step k (time_usec = k dt in microseconds, simulated time):
  HIL_SENSOR  body specific force (m/s^2), body rates (rad/s), magnetic field (gauss), pressure (hPa),
              pressure altitude (m), temperature (degC)
  ODOMETRY    frame MAV_FRAME_LOCAL_NED / child MAV_FRAME_BODY_FRD: position NED (m), quaternion q_NB
              (w, x, y, z), velocity in the body frame (m/s), body rates (rad/s): the full rigid-body state
              (the paper assumes every state measured). Rotor speeds come from the ESC bus.
  COMMAND_ACK replies to relayed commands; HEARTBEAT at 1 Hz of simulated time.
Autopilot -> plant:
  COMMAND_LONG MAV_CMD_INJECT_FAILURE (the relay of a ground station's failure injection), HEARTBEAT.

``MavStream`` wraps one TCP socket with pymavlink's parser: non-blocking reads, every message parsed
by pymavlink (robust parsing: bad CRC or garbage is counted as bad data and dropped), sequence gaps
counted. Encoding and parsing are pymavlink's; only the socket handling is ours.

The handshake: a client (``connect``) sends a HEARTBEAT as soon as it is connected; the server
(``MavServer.accept``) takes as its peer the first connection whose HEARTBEAT comes from the expected
(system, component) within ``HANDSHAKE_TIMEOUT_S``. Up to ``MAX_CANDIDATES`` connections are
handshaken at once; an idle, stale or foreign one is closed at its timeout (counted in
``ServerStats``), so a queued connection can never take the autopilot's place.
"""

from __future__ import annotations

import errno
import math
import os
import selectors
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from evtol.realtime import fine_selector

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

HIL_PORT = 4560
PLANT_SYSID = 1
PLANT_COMPID = mavlink.MAV_COMP_ID_USER1  # the simulator, distinct from the autopilot (component 1)
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
#: A connection must present its HEARTBEAT within this long, s, or it is closed.
HANDSHAKE_TIMEOUT_S = 1.0
#: Connections handshaken at the same time; more are closed at once (counted).
MAX_CANDIDATES = 8
SEA_LEVEL_HPA = 1013.25
_NAN_COV = [math.nan] + [0.0] * 20


class LinkClosedError(ConnectionError):
    """The peer closed the connection or the socket failed."""


def require_loopback(host: str) -> str:
    """Refuse any address outside 127.0.0.0/8 (the project is loopback-only)."""
    try:
        ip = socket.gethostbyname(host)
    except OSError as exc:
        raise ValueError(f"cannot resolve {host!r}: {exc}") from None
    if not ip.startswith("127."):
        raise ValueError(f"refusing non-loopback address {host} ({ip}); this stack runs on 127.0.0.1 only")
    return ip


@dataclass
class LinkStats:
    rx_messages: int = 0
    tx_messages: int = 0
    bad_data: int = 0
    seq_gaps: int = 0
    handler_errors: int = 0
    reconnects: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class MavStream:
    """pymavlink over one connected TCP socket (non-blocking)."""

    def __init__(self, sock: socket.socket, src_system: int, src_component: int) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.mav.robust_parsing = True
        self.stats = LinkStats()
        self._last_seq: dict[tuple[int, int], int] = {}
        self._sel = fine_selector()  # sub-millisecond timeouts (evtol.realtime)
        self._sel.register(sock, selectors.EVENT_READ)
        self.closed = False
        self._held: list = []  # messages read during the handshake, returned by the next poll

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, *msgs) -> None:
        """Pack and send messages (pymavlink MAVLink_message objects)."""
        if self.closed:
            raise LinkClosedError("link closed")
        buf = b"".join(m.pack(self.mav) for m in msgs)
        self.stats.tx_messages += len(msgs)
        self._send_all(buf)

    def send_raw(self, data: bytes) -> None:
        """Send raw bytes (tests inject garbage with it)."""
        self._send_all(data)

    def _send_all(self, buf: bytes, timeout_s: float = 2.0) -> None:
        """Send everything; a peer that stops reading for timeout_s is treated as gone."""
        view = memoryview(buf)
        while view:
            try:
                n = self.sock.send(view)
                view = view[n:]
            except BlockingIOError:
                with selectors.DefaultSelector() as sel:
                    sel.register(self.sock, selectors.EVENT_WRITE)
                    if not sel.select(timeout_s):
                        self.close()
                        raise LinkClosedError("peer stopped reading") from None
            except OSError as exc:
                self.close()
                raise LinkClosedError(str(exc)) from None

    def poll(self, timeout_s: float = 0.0) -> list:
        """Messages received within timeout_s (0: only what is already there). Raises LinkClosedError."""
        if self._held:
            held, self._held = self._held, []
            return held
        if self.closed:
            raise LinkClosedError("link closed")
        if timeout_s > 0 and not self._sel.select(timeout_s):
            return []
        chunks = []
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                self.close()
                raise LinkClosedError(str(exc)) from None
            if not data:
                self.close()
                if chunks:
                    break
                raise LinkClosedError("peer closed the connection")
            chunks.append(data)
            if len(data) < 65536:
                break
        if not chunks:
            return []
        try:
            msgs = self.mav.parse_buffer(b"".join(chunks)) or []
        except Exception:  # a malformed field pymavlink cannot unpack: count, keep the link
            self.stats.bad_data += 1
            return []
        out = []
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            self.stats.rx_messages += 1
            self.stats.by_type[t] = self.stats.by_type.get(t, 0) + 1
            key = (m.get_srcSystem(), m.get_srcComponent())
            seq = m.get_seq()
            last = self._last_seq.get(key)
            if last is not None and seq != (last + 1) % 256:
                self.stats.seq_gaps += 1
            self._last_seq[key] = seq
            out.append(m)
        return out

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._sel.close()
            except Exception:
                pass
            try:
                self.sock.close()
            except OSError:
                pass


def heartbeat_message(mav_type: int = mavlink.MAV_TYPE_HEXAROTOR, autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
                      state: int = mavlink.MAV_STATE_ACTIVE):
    """The HEARTBEAT a HIL peer sends on connecting (the handshake) and at 1 Hz."""
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, state, 3)


def connect(host: str, port: int, src_system: int, src_component: int, timeout_s: float = 1.0) -> MavStream:
    """Connect a TCP client stream and send the handshake HEARTBEAT (raises OSError if nobody listens)."""
    require_loopback(host)
    sock = socket.create_connection((host, port), timeout=timeout_s)
    stream = MavStream(sock, src_system, src_component)
    try:
        stream.send(heartbeat_message())
    except LinkClosedError as exc:
        raise ConnectionError(f"HIL handshake not sent: {exc}") from None
    return stream


@dataclass
class ServerStats:
    """Counters of a MavServer's handshakes."""

    connections: int = 0  # TCP connections accepted
    peers: int = 0  # connections that presented the expected HEARTBEAT and became the peer
    handshake_timeouts: int = 0  # idle, silent or foreign connections closed at HANDSHAKE_TIMEOUT_S
    closed_early: int = 0  # connections that closed before their handshake
    over_limit: int = 0  # connections closed at once because MAX_CANDIDATES were being handshaken


class MavServer:
    """A TCP listener that takes one peer at a time: the first connection whose HEARTBEAT comes from the
    expected (system, component) within ``handshake_timeout_s`` (the plant's side of the HIL link)."""

    def __init__(self, host: str = "127.0.0.1", port: int = HIL_PORT, *,
                 handshake_timeout_s: float = HANDSHAKE_TIMEOUT_S, max_candidates: int = MAX_CANDIDATES) -> None:
        require_loopback(host)
        if not (handshake_timeout_s > 0 and math.isfinite(handshake_timeout_s)):
            raise ValueError(f"handshake_timeout_s must be a finite number > 0, got {handshake_timeout_s!r}")
        if not (isinstance(max_candidates, int) and max_candidates >= 1):
            raise ValueError(f"max_candidates must be an int >= 1, got {max_candidates!r}")
        self.handshake_timeout_s = float(handshake_timeout_s)
        self.max_candidates = max_candidates
        self.stats = ServerStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(max_candidates)
        self.sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.sock, selectors.EVENT_READ)
        self._candidates: dict[int, tuple[MavStream, float]] = {}  # fd -> (stream, handshake deadline)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def n_candidates(self) -> int:
        """Connections accepted and not yet handshaken."""
        return len(self._candidates)

    def accept(self, timeout_s: float, src_system: int, src_component: int,
               expect: tuple[int, int] = (1, AUTOPILOT_COMPID)) -> MavStream | None:
        """The new peer, or None if none has handshaken within timeout_s (candidates stay for the next call).

        ``expect`` (system, component): whose HEARTBEAT makes a connection the peer. Messages that
        arrived with the HEARTBEAT are returned by the peer's first ``poll``. The other candidates are
        closed when a peer is chosen (the link has one peer).
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            now = time.monotonic()
            wait = max(0.0, deadline - now)
            if self._candidates:
                wait = min(wait, max(0.0, min(d for _, d in self._candidates.values()) - now))
            for key, _ in self._sel.select(wait):
                if key.fileobj is self.sock:
                    self._accept_candidates(src_system, src_component)
                else:
                    peer = self._handshake(key.fd, expect)
                    if peer is not None:
                        return peer
            self._expire(time.monotonic())
            if time.monotonic() >= deadline:
                return None

    def _accept_candidates(self, src_system: int, src_component: int) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.stats.connections += 1
            if len(self._candidates) >= self.max_candidates:
                self.stats.over_limit += 1
                conn.close()
                continue
            stream = MavStream(conn, src_system, src_component)
            self._candidates[stream.fileno()] = (stream, time.monotonic() + self.handshake_timeout_s)
            self._sel.register(stream.sock, selectors.EVENT_READ)

    def _drop_candidate(self, fd: int) -> MavStream:
        stream, _ = self._candidates.pop(fd)
        try:
            self._sel.unregister(stream.sock)
        except (KeyError, ValueError):
            pass
        return stream

    def _handshake(self, fd: int, expect: tuple[int, int]) -> MavStream | None:
        if fd not in self._candidates:
            return None
        stream, _ = self._candidates[fd]
        try:
            msgs = stream.poll(0.0)
        except LinkClosedError:
            self._drop_candidate(fd).close()
            self.stats.closed_early += 1
            return None
        for i, m in enumerate(msgs):
            if m.get_type() == "HEARTBEAT" and (m.get_srcSystem(), m.get_srcComponent()) == expect:
                self._drop_candidate(fd)
                stream._held = msgs[i + 1:]
                for other in list(self._candidates):
                    self._drop_candidate(other).close()
                self.stats.peers += 1
                return stream
        return None

    def _expire(self, now: float) -> None:
        for fd in [fd for fd, (_, d) in self._candidates.items() if d <= now]:
            self._drop_candidate(fd).close()
            self.stats.handshake_timeouts += 1

    def close(self) -> None:
        for fd in list(self._candidates):
            self._drop_candidate(fd).close()
        self._sel.close()
        self.sock.close()


# ---- the HIL messages -------------------------------------------------------------------------------

def pressure_hpa(altitude_m: float) -> float:
    """ISA pressure at an altitude above sea level (troposphere), hPa."""
    return SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * altitude_m) ** 5.25588


def odometry_message(step_time_usec: int, s: np.ndarray):
    """ODOMETRY for plant state s (19,): NED position, q_NB, FRD body velocity and rates (the autopilot's state)."""
    p, v, q, w = s[0:3], s[3:6], s[6:10], s[10:13]
    return mavlink.MAVLink_odometry_message(
        step_time_usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        float(p[0]), float(p[1]), float(p[2]), [float(q[0]), float(q[1]), float(q[2]), float(q[3])],
        float(v[0]), float(v[1]), float(v[2]), float(w[0]), float(w[1]), float(w[2]),
        _NAN_COV, _NAN_COV, 0, mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 100,
    )


def hil_sensor_message(step_time_usec: int, s: np.ndarray, specific_force_B: np.ndarray, home_alt_m: float = 0.0):
    """HIL_SENSOR for plant state s (19,) and the body specific force (3,) m/s^2 (accelerometer, gyro, a constant
    magnetic field, ISA pressure)."""
    w = s[10:13]
    alt = home_alt_m - float(s[2])
    return mavlink.MAVLink_hil_sensor_message(
        step_time_usec, float(specific_force_B[0]), float(specific_force_B[1]), float(specific_force_B[2]),
        float(w[0]), float(w[1]), float(w[2]), 0.21, 0.0, 0.43, pressure_hpa(alt), 0.0, alt, 15.0,
        0x1FFF, 0,
    )


def sensor_messages(step_time_usec: int, s: np.ndarray, specific_force_B: np.ndarray,
                    home_alt_m: float = 0.0) -> tuple:
    """HIL_SENSOR and ODOMETRY for plant state s (19,) and the body specific force (3,) m/s^2."""
    return (hil_sensor_message(step_time_usec, s, specific_force_B, home_alt_m),
            odometry_message(step_time_usec, s))


def plant_state_from_odometry(odom, rotor_speed_rad_s: np.ndarray) -> np.ndarray:
    """Plant state s (19,) from an ODOMETRY message (NED / body FRD) and six rotor speeds.

    The quaternion is normalised; a zero or non-finite one gives the identity attitude.
    """
    q = odom.q
    q0, q1, q2, q3 = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if nq > 0 and math.isfinite(nq):
        q0, q1, q2, q3 = q0 / nq, q1 / nq, q2 / nq, q3 / nq
    else:
        q0, q1, q2, q3 = 1.0, 0.0, 0.0, 0.0
    n = rotor_speed_rad_s
    return np.array((odom.x, odom.y, odom.z, odom.vx, odom.vy, odom.vz, q0, q1, q2, q3,
                     odom.rollspeed, odom.pitchspeed, odom.yawspeed, n[0], n[1], n[2], n[3], n[4], n[5]), dtype=float)


def inject_failure_command(target_system: int, target_component: int, motor: int, failure_type: int,
                           power: float | None):
    """COMMAND_LONG MAV_CMD_INJECT_FAILURE: unit motor, type OK/OFF/WRONG, instance motor, param4 power."""
    return mavlink.MAVLink_command_long_message(
        target_system, target_component, mavlink.MAV_CMD_INJECT_FAILURE, 0,
        float(mavlink.FAILURE_UNIT_SYSTEM_MOTOR), float(failure_type), float(motor),
        math.nan if power is None else float(power), 0.0, 0.0, 0.0,
    )
