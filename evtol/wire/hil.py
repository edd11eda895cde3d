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
"""

from __future__ import annotations

import errno
import math
import os
import selectors
import socket
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

HIL_PORT = 4560
PLANT_SYSID = 1
PLANT_COMPID = mavlink.MAV_COMP_ID_USER1  # the simulator, distinct from the autopilot (component 1)
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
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
        self._sel = selectors.DefaultSelector()
        self._sel.register(sock, selectors.EVENT_READ)
        self.closed = False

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


def connect(host: str, port: int, src_system: int, src_component: int, timeout_s: float = 1.0) -> MavStream:
    """Connect a TCP client stream (raises OSError if nobody listens)."""
    require_loopback(host)
    sock = socket.create_connection((host, port), timeout=timeout_s)
    return MavStream(sock, src_system, src_component)


class MavServer:
    """A TCP listener that accepts one peer at a time (the plant's side of the HIL link)."""

    def __init__(self, host: str = "127.0.0.1", port: int = HIL_PORT) -> None:
        require_loopback(host)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(1)
        self.sock.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.sock, selectors.EVENT_READ)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def accept(self, timeout_s: float, src_system: int, src_component: int) -> MavStream | None:
        if not self._sel.select(timeout_s):
            return None
        try:
            conn, _ = self.sock.accept()
        except BlockingIOError:
            return None
        return MavStream(conn, src_system, src_component)

    def close(self) -> None:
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
