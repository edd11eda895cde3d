"""bench/hostile.py — hostile and clumsy input against a hovering vehicle, and what it changed (nothing).

    python bench/hostile.py --json            # the full campaign (about 2 minutes)
    python bench/hostile.py --scale 0.1       # a tenth of every count (a quick look)

A plant (lockstep, real time, air start hovering at 10 m) and the autopilot with its ground-station
endpoint. A pilot ground station (pymavlink on the default GCS port) takes control with a mode command
and heartbeats at 1 Hz. Then, in turn:

  * an attacker on another UDP port: random datagrams paced and in a burst, CRC-valid random messages of
    every type the endpoint handles (random and non-finite fields, commands it does not have, commands
    it has with hostile arguments), heartbeats from 4096 system/component pairs;
  * the pilot itself, clumsy: about a hundred hostile commands (NaN, inf, 1e9 arguments, bogus modes,
    motors 7 / 255 / -1, other target ids), and every parameter set to NaN, inf, -inf, +-1e30 under the
    REAL32, INT32 and UINT8 types;
  * the HIL port: an idle connection and one that sends 10 MB of garbage;
  * the CAN hub: raw garbage and truncated records, and a second client's ESC commands for the coming steps.

Measured: the altitude band over the whole attack (from the pilot's LOCAL_POSITION_NED), whether the
vehicle is still armed in hover hold, every parameter before and after (they must be equal), the pilot's
ATTITUDE rate before and during the attack, the STATUSTEXTs the pilot received (how many, and whether
any carries text the attacker chose), both processes alive. JSON on stdout with --json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import struct
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from tests.procs import stack  # noqa: E402

MARK = "ZQX"  # attacker-chosen text: must never reach the pilot verbatim
PX4_LOITER = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)  # base mode, PX4 main AUTO, sub LOITER


class Pilot:
    """The pilot's ground station: reads everything, heartbeats at 1 Hz, records what matters."""

    def __init__(self, port: int) -> None:
        self.c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.alt: list[tuple[float, float]] = []  # (wall s, altitude up m)
        self.att_wall: list[float] = []
        self.texts: list[str] = []
        self.last: dict[str, object] = {}
        self._hb = 0.0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            now = time.monotonic()
            if now - self._hb >= 1.0:
                self._heartbeat(now)
            m = self.c.recv_match(blocking=True, timeout=max(0.0, min(0.05, end - now)))
            if m is not None:
                self._seen(m)
            if time.monotonic() >= end:
                return

    def _heartbeat(self, now: float) -> None:
        try:
            self.c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            self._hb = now
        except OSError:  # no peer address yet (udpin learns it from the first datagram)
            pass

    def _seen(self, m) -> None:
        t = m.get_type()
        self.last[t] = m
        if t == "LOCAL_POSITION_NED":
            self.alt.append((time.monotonic(), -float(m.z)))
        elif t == "ATTITUDE":
            self.att_wall.append(time.monotonic())
        elif t == "STATUSTEXT":
            self.texts.append(m.text)

    def command(self, cmd: int, params, target=(1, 1), timeout_s: float = 5.0) -> int | None:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        self.c.mav.command_long_send(target[0], target[1], cmd, 0, *p)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            self._seen(m)
            if m.get_type() == "COMMAND_ACK" and m.command == cmd and m.result != mav.MAV_RESULT_IN_PROGRESS:
                return int(m.result)
        return None

    def params(self, timeout_s: float = 20.0) -> dict[str, float]:
        self.c.mav.param_request_list_send(1, 1)
        got: dict[int, tuple[str, float]] = {}
        count = None
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and (count is None or len(got) < count):
            m = self.c.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            self._seen(m)
            if m.get_type() == "PARAM_VALUE":
                count = m.param_count
                got[m.param_index] = (m.param_id, float(m.param_value))
        return dict(got.values())

    def rate(self, t0: float, t1: float) -> float:
        return sum(1 for t in self.att_wall if t0 <= t < t1) / max(1e-9, t1 - t0)


def _floats(rng: np.random.Generator, n: int) -> list[float]:
    pool = [math.nan, math.inf, -math.inf, 1e9, -1e9, 1e30, 0.0, -1.0, 65535.0]
    return [float(pool[rng.integers(len(pool))]) if rng.random() < 0.5 else float(rng.normal(0, 1e4))
            for _ in range(n)]


def _random_message(rng: np.random.Generator, known_cmds: list[int]):
    """A CRC-valid message of a type the endpoint handles, with random, non-finite or hostile fields."""
    kind = int(rng.integers(11))
    name = (MARK + "".join(chr(int(c)) for c in rng.integers(65, 91, 8))).encode()[:16]
    tgt = int(rng.choice([0, 1, 2, 255]))
    if kind == 0:
        return mav.MAVLink_heartbeat_message(int(rng.integers(256)), int(rng.integers(256)), int(rng.integers(256)),
                                             int(rng.integers(1 << 32)), int(rng.integers(256)), 3)
    if kind == 1:
        return mav.MAVLink_param_request_read_message(tgt, 1, name, int(rng.integers(-1, 200)))
    if kind == 2:
        return mav.MAVLink_param_set_message(tgt, 1, name, _floats(rng, 1)[0], int(rng.integers(1, 11)))
    if kind in (3, 4):
        # a command the vehicle does not have, or one it has with hostile arguments (never from the controller)
        cmd = int(rng.integers(1, 65535)) if kind == 3 else int(rng.choice(known_cmds))
        return mav.MAVLink_command_long_message(tgt, int(rng.choice([0, 1, 190])), cmd, int(rng.integers(256)),
                                                *_floats(rng, 7))
    if kind == 5:
        cmd = int(rng.choice(known_cmds))
        f = _floats(rng, 4)
        return mav.MAVLink_command_int_message(tgt, 1, int(rng.integers(256)), cmd, 0, 0, *f,
                                               int(rng.integers(-(1 << 31), 1 << 31)),
                                               int(rng.integers(-(1 << 31), 1 << 31)), _floats(rng, 1)[0])
    if kind == 6:
        return mav.MAVLink_set_mode_message(tgt, int(rng.integers(256)), int(rng.integers(1 << 32)))
    if kind == 7:
        return mav.MAVLink_mission_count_message(tgt, 1, int(rng.integers(65536)), int(rng.integers(256)))
    if kind == 8:
        return mav.MAVLink_mission_request_int_message(tgt, 1, int(rng.integers(65536)), int(rng.integers(256)))
    if kind == 9:
        payload = [int(v) for v in rng.integers(0, 256, 251)]
        return mav.MAVLink_file_transfer_protocol_message(0, tgt, 1, payload)
    return mav.MAVLink_param_request_list_message(tgt, int(rng.integers(256)))


def _hostile_commands() -> list[tuple[int, list[float], tuple[int, int]]]:
    """About a hundred commands a clumsy pilot could send: each must be refused or ignored."""
    nan, inf = math.nan, math.inf
    bad = [nan, inf, -inf, 1e9, -1e9]
    out: list[tuple[int, list[float], tuple[int, int]]] = []
    for v in bad:
        out += [(mav.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, nan, nan, nan, v], (1, 1)),
                (mav.MAV_CMD_COMPONENT_ARM_DISARM, [v, v], (1, 1)),
                (mav.MAV_CMD_COMPONENT_ARM_DISARM, [0, v], (1, 1)),
                (mav.MAV_CMD_DO_SET_MODE, [v, v, v], (1, 1)),
                (mav.MAV_CMD_SET_MESSAGE_INTERVAL, [30, -2.0 if abs(v) == 1e9 else v], (1, 1)),  # 1e9 us is valid
                (mav.MAV_CMD_SET_MESSAGE_INTERVAL, [v, 1000], (1, 1)),
                (mav.MAV_CMD_REQUEST_MESSAGE, [v], (1, 1)),
                (mav.MAV_CMD_GET_MESSAGE_INTERVAL, [v], (1, 1))]
        for motor in (7, 255, -1, v):
            out.append((mav.MAV_CMD_INJECT_FAILURE, [mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF, motor],
                        (1, 1)))
    for mode in ((1, 99, 0), (1, 4, 99), (0, 0, 0), (1, 7, 0), (255, 255, 255)):
        out.append((mav.MAV_CMD_DO_SET_MODE, list(mode), (1, 1)))
    for target in ((2, 1), (1, 2), (255, 0), (0, 255)):
        out += [(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196], target),
                (mav.MAV_CMD_NAV_LAND, [], target)]
    out += [(mav.MAV_CMD_COMPONENT_ARM_DISARM, [0], (1, 1)),  # disarm in flight without force: refused
            (mav.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, nan, nan, nan, 10.0], (1, 1))]  # already in the air
    return out


def run(scale: float, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    n = {k: max(1, int(round(v * scale))) for k, v in
         {"paced": 10_000, "burst": 20_000, "valid": 10_000, "heartbeat_pairs": 4096, "can_garbage": 200,
          "can_commands": 300}.items()}
    blob_bytes = int(10e6 * scale)
    known = [mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_DO_SET_MODE,
             mav.MAV_CMD_INJECT_FAILURE, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL,
             mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES]
    out: dict = {"seed": seed, "scale": scale, "counts": dict(n), "hil_blob_bytes": blob_bytes}
    with stack() as st:
        plant = st.plant("--air-start", "10", "--speed-factor", "1", "--duration", "600", "--quiet")
        ap = st.autopilot("--reconnect-timeout", "5", "--quiet", gcs=True)
        pilot = Pilot(st.gcs_port)
        end = time.monotonic() + 60
        while "LOCAL_POSITION_NED" not in pilot.last and time.monotonic() < end:
            pilot.pump(0.2)
        if "LOCAL_POSITION_NED" not in pilot.last:
            raise SystemExit("no telemetry from the autopilot within 60 s")
        out["take_control"] = pilot.command(mav.MAV_CMD_DO_SET_MODE, list(PX4_LOITER))
        pilot.pump(2.0)
        before = pilot.params()
        t_quiet0 = time.monotonic()
        pilot.pump(3.0)
        t_attack0 = time.monotonic()
        n_texts0 = len(pilot.texts)

        atk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        atk.bind(("127.0.0.1", 0))
        dest = ("127.0.0.1", st.gcs_bind_port)
        amav = mav.MAVLink(None, srcSystem=200, srcComponent=190)

        def send(data: bytes) -> None:
            try:
                atk.sendto(data, dest)
            except OSError:  # the kernel's buffer is full: a burst that outruns the reader
                out["attacker_send_errors"] = out.get("attacker_send_errors", 0) + 1

        # 1. Random datagrams, paced (about 2000 per second, the pilot's link served in between), then a burst.
        for i in range(n["paced"]):
            send(rng.bytes(int(rng.integers(1, 300))))
            if i % 40 == 39:
                pilot.pump(0.02)
        for _ in range(n["burst"]):
            send(rng.bytes(int(rng.integers(1, 300))))
        pilot.pump(1.0)
        # 2. CRC-valid random messages of the handled types.
        for i in range(n["valid"]):
            amav.srcSystem = int(rng.integers(1, 256))
            send(_random_message(rng, known).pack(amav))
            if i % 40 == 39:
                pilot.pump(0.02)
        # 3. Heartbeats from many system/component pairs.
        for i in range(n["heartbeat_pairs"]):
            amav.srcSystem, amav.srcComponent = 1 + i % 255, 1 + (i // 255) % 255
            send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3).pack(amav))
            if i % 100 == 99:
                pilot.pump(0.02)
        t_udp1 = time.monotonic()
        # 4. The clumsy pilot: hostile commands and parameter sets.
        results = []
        accepted = []
        for cmd, params, target in _hostile_commands():
            r = pilot.command(cmd, params, target, timeout_s=1.0 if target == (1, 1) else 0.2)
            results.append(r)
            if r == mav.MAV_RESULT_ACCEPTED:
                accepted.append({"command": cmd, "params": [repr(float(p)) for p in params], "target": target})
        out["hostile_commands"] = {"sent": len(results), "accepted": accepted,
                                   "refused": sum(1 for r in results if r not in (None, 0)),
                                   "no_ack": sum(1 for r in results if r is None)}
        t_cmds = time.monotonic()
        sets = 0
        for name in before:
            for value in (math.nan, math.inf, -math.inf, 1e30, -1e30):
                for ptype in (mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_UINT8):
                    pilot.c.mav.param_set_send(1, 1, name.encode(), value, ptype)
                    sets += 1
            pilot.pump(0.01)
        out["param_sets"] = sets
        pilot.pump(1.0)
        # 5. The HIL port: an idle connection and 10 MB of garbage (the plant already has its autopilot).
        idle = socket.create_connection(("127.0.0.1", st.hil_port), timeout=2)
        blob = socket.create_connection(("127.0.0.1", st.hil_port), timeout=2)
        blob.setblocking(False)
        sent = 0
        chunk = rng.bytes(65536)
        t_blob = time.monotonic()
        while sent < blob_bytes and time.monotonic() - t_blob < 10:
            try:
                sent += blob.send(chunk[: min(len(chunk), blob_bytes - sent)])
            except BlockingIOError:
                pilot.pump(0.01)
        out["hil_blob_sent_bytes"] = sent
        # 6. The CAN hub: raw garbage and truncated records on one connection each, then a reader's commands.
        for i in range(n["can_garbage"]):
            try:
                with socket.create_connection(("127.0.0.1", st.can_port), timeout=2) as s:
                    s.sendall(_can_garbage(rng, i))
            except OSError:
                pass
            if i % 20 == 19:
                pilot.pump(0.02)
        out["can_commands"] = _reader_commands(st.can_port, n["can_commands"], pilot)
        pilot.pump(2.0)
        t_attack1 = time.monotonic()
        after = pilot.params()
        pilot.pump(1.0)
        idle.close()
        blob.close()
        atk.close()
        alive = {"plant": plant.poll() is None, "autopilot": ap.poll() is None}
        hb = pilot.last.get("HEARTBEAT")
        alts = [a for t, a in pilot.alt if t_attack0 <= t <= t_attack1]
        texts = pilot.texts[n_texts0:]
        out.update({
            "alive": alive,
            "armed": bool(hb is not None and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
            "custom_mode": None if hb is None else int(hb.custom_mode),
            "altitude_band_m": (max(alts) - min(alts)) if alts else None,
            "altitude_samples": len(alts),
            "attack_wall_s": t_attack1 - t_attack0,
            "params": {"count": len(before), "changed": sorted(k for k in before if after.get(k) != before[k]),
                       "missing_after": sorted(set(before) - set(after))},
            "attitude_rate_hz": {"before": pilot.rate(t_quiet0, t_attack0),
                                 "during_udp_attack": pilot.rate(t_attack0, t_udp1),
                                 "during": pilot.rate(t_attack0, t_attack1),
                                 "after_commands": pilot.rate(t_cmds, t_attack1)},
            "changed_values": {k: [before[k], after.get(k)] for k in before if after.get(k) != before[k]},
            "statustext": {"received": len(texts), "with_attacker_text": sum(1 for t in texts if MARK in t),
                           "distinct": sorted(set(texts))[:40]},
        })
    return out


def _can_garbage(rng: np.random.Generator, i: int) -> bytes:
    """Malformed motor-bus records (evtol/wire/can_tcp/record.py): random bytes, a truncated header, bad
    flags, a too-long length, an AUTH with a wrong token, a control record of an unknown kind."""
    kind = i % 6
    if kind == 0:
        return rng.bytes(int(rng.integers(1, 64)))
    if kind == 1:
        return b"\xca\x01\x00\x08"
    if kind == 2:
        return b"\xca\x01\xc0\x00" + bytes(12)
    if kind == 3:
        return b"\xca\x01\x00\x09" + struct.pack("<Id", 0x10, 0.0) + bytes(9)
    if kind == 4:
        return b"\xca\xc1\x01\x04" + struct.pack("<Id", 0, 0.0) + b"evil"
    return b"\xca\xc1\x09\x00" + struct.pack("<Id", 0, 0.0)


def _reader_commands(port: int, n: int, pilot: Pilot) -> dict:
    """A second CAN client (not the autopilot: it has no token) sends zero commands for the coming steps."""
    import can

    from evtol.wire.motor_bus import EscCommand, EscStatus, MotorBusCodec

    codec = MotorBusCodec()
    bus = can.Bus(interface="evtol_tcp", channel=f"127.0.0.1:{port}")
    sent = 0
    try:
        step = None
        end = time.monotonic() + 5
        while step is None and time.monotonic() < end:
            f = bus.recv(0.1)
            d = codec.decode(f) if f is not None else None
            if isinstance(d, EscStatus):
                step = d.step
        if step is None:
            return {"sent": 0, "error": "no ESC status seen"}
        for k in range(step + 1, step + 1 + n):
            try:
                bus.send_batch([codec.encode(EscCommand(i, 0.0, k)) for i in range(1, 7)])
                sent += 6
            except can.CanError:
                break
            if k % 20 == 0:
                pilot.pump(0.01)
    finally:
        bus.shutdown()
    return {"sent": sent, "for_steps_from": step}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every count (0 < scale <= 1)")
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not (0 < args.scale <= 1):
        ap.error("--scale must be in (0, 1]")
    res = run(args.scale, args.seed)
    print(json.dumps(res, indent=1) if args.json else json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
