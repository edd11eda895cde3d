"""Benchmark of the CAN motor bus: codec cost, framing cost, loopback round trips, bus load.

    python bench/can_bus.py --json [--steps 5000]

Prints one JSON object:
- ``codec``: per-frame encode / decode time (us) of each frame type through ``MotorBusCodec`` (the
  fast path compiled from the DBC), the same through the codec's cantools path (what a layout the
  fast path refuses uses, and what every layout used before the fast path: cached cantools messages,
  ``scaling=False``, our range check and scaling), and cantools' own strict encode;
- ``layout_choice``: the FD 12-byte status of the DBC against a classic-CAN 8-byte alternative
  (16-bit step, 1e-3 rad/s, 1 W), codec and transport, plus the bus load each needs on a real bus;
- ``record``: wire-record pack / unpack time (us) of one status record, and per record in a batch of
  six (``pack_records`` / ``parse_records``, what ``send_batch`` / ``recv_batch`` use);
- ``round_trip``: one lockstep step = 6 commands autopilot -> hub -> plant and 6 statuses back,
  us per step (median, p99, max), with the hub and a plant stand-in in a second process (the real
  deployment) and, for reference, everything in one process. ``per_frame`` uses python-can's
  ``send`` / ``recv`` per frame; ``batched`` uses ``send_batch`` / ``recv_batch`` (one write and
  usually one read per step and side). ``client_cpu_us_per_step`` / ``server_cpu_us_per_step``:
  CPU time (user + system) per step of each process; in lockstep the two alternate, so the step
  time is about their sum plus two wake-ups. ``raw_transport_*``: the same with prebuilt frames and
  no codec, 8 or 12 data bytes (the classic-vs-FD payload question). ``two_process_socket_floor``:
  a bare Python TCP ping-pong of the same bytes between two processes, measured in the same run:
  what the machine itself costs per step (it varies with other load on a shared machine).

The echo side is this script with ``--echo-server`` (internal).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy: evtol/__init__.py
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import socket  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402
import cantools  # noqa: E402

from evtol.wire.can_tcp import (  # noqa: E402
    TcpCanBus,
    TcpCanHub,
    pack_record,
    pack_records,
    parse_records,
    unpack_record,
)
from evtol.wire.motor_bus import (  # noqa: E402
    EscCommand,
    EscElectrical,
    EscStatus,
    MotorBusCodec,
    StepCollector,
    load_database,
)
from evtol.wire.motor_bus.codec import _cantools_path  # noqa: E402  (the codec's fallback, for comparison)

# A classic-CAN alternative of the status frame, for the layout comparison only (not used by the stack).
CLASSIC_STATUS_DBC = """VERSION ""
NS_ :
BS_:
BU_: Autopilot ESC1
BO_ 513 ESC1_Status: 8 ESC1
 SG_ Step : 0|16@1+ (1,0) [0|65535] "" Autopilot
 SG_ RotorSpeed : 16|20@1- (0.001,0) [-500|500] "rad/s" Autopilot
 SG_ ShaftPower : 36|20@1- (1,0) [-500000|500000] "W" Autopilot
 SG_ PowerLimit : 56|1@1+ (1,0) [0|1] "" Autopilot
 SG_ TorqueLimit : 57|1@1+ (1,0) [0|1] "" Autopilot
 SG_ OverTemperature : 58|1@1+ (1,0) [0|1] "" Autopilot
 SG_ CommandTimeout : 59|1@1+ (1,0) [0|1] "" Autopilot
"""


def _us(fn, number: int) -> float:
    """Best-of-5 mean time of ``fn`` in microseconds."""
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def _summary(samples_ns: list[int]) -> dict[str, float]:
    s = sorted(samples_ns)
    n = len(s)
    return {
        "steps": n,
        "median_us": round(statistics.median(s) / 1e3, 1),
        "p99_us": round(s[min(n - 1, int(0.99 * n))] / 1e3, 1),
        "max_us": round(s[-1] / 1e3, 1),
        "mean_us": round(statistics.fmean(s) / 1e3, 1),
    }


# ---- codec ------------------------------------------------------------------------------------------
def bench_codec(number: int) -> dict:
    codec = MotorBusCodec()
    frames = {
        "command": EscCommand(esc=1, u_rad_s2=87.96, step=123456),
        "status": EscStatus(esc=1, rotor_speed_rad_s=100.7, power_W=62_000.0, flags=1, step=123456),
        "electrical": EscElectrical(esc=1, voltage_V=800.0, current_A=77.5, temperature_C=65.0, step=123456),
    }
    out: dict = {}
    for name, f in frames.items():
        msg = codec.encode(f)
        enc = _us(lambda f=f: codec.encode(f), number)
        dec = _us(lambda m=msg: codec.decode(m), number)
        slow_enc, slow_dec = _cantools_path(codec._by_kind[(type(f), f.esc)])  # the fallback, for comparison
        cenc = _us(lambda f=f, e=slow_enc: e(f), number)
        cdec = _us(lambda d=bytes(msg.data), c=slow_dec: c(d), number)
        out[name] = {"bytes": len(msg.data), "encode_us": round(enc, 2), "decode_us": round(dec, 2),
                     "encode_decode_us": round(enc + dec, 2),
                     "cantools_path_encode_decode_us": round(cenc + cdec, 2)}  # fmt: skip
    db = load_database()
    sig = {"Step": 1, "RotorSpeed": 100.7, "ShaftPower": 6.2e4, "PowerLimit": 1, "TorqueLimit": 0,
           "OverTemperature": 0, "CommandTimeout": 0}  # fmt: skip
    out["cantools_db_encode_message_strict_us"] = round(_us(lambda: db.encode_message(0x201, sig), number), 2)
    out["frame_construction_us"] = round(
        _us(lambda: EscStatus(esc=1, rotor_speed_rad_s=100.7, power_W=6.2e4, flags=0, step=1), number), 2
    )
    return out


def bench_records(number: int) -> dict:
    codec = MotorBusCodec()
    msg = codec.encode(EscStatus(esc=1, rotor_speed_rad_s=100.7, power_W=6.2e4, flags=0, step=1))
    rec = pack_record(msg, now=1.0)
    six = [codec.encode(EscStatus(esc=i, rotor_speed_rad_s=100.7, power_W=6.2e4, flags=0, step=1)) for i in range(1, 7)]
    blob = bytearray(pack_records(six, now=1.0))
    return {
        "record_bytes_status": len(rec),
        "pack_us": round(_us(lambda: pack_record(msg, now=1.0), number), 2),
        "unpack_us": round(_us(lambda: unpack_record(rec), number), 2),
        "batch_of_6_pack_us_per_record": round(_us(lambda: pack_records(six, now=1.0), number) / 6, 2),
        "batch_of_6_parse_us_per_record": round(_us(lambda: parse_records(blob), number) / 6, 2),
    }


# ---- bus load on a real bus (ISO 11898-1 frame lengths) ---------------------------------------------
def classic_frame_us(n: int, bitrate: float = 1e6) -> tuple[float, float]:
    """(no stuffing, worst-case stuffing) duration of a classic base-format data frame with n bytes,
    including the 3-bit interframe space (Davis et al. 2007: 8n + 47 + floor((34 + 8n - 1) / 4))."""
    bits = 8 * n + 47
    return bits / bitrate * 1e6, (bits + (34 + 8 * n - 1) // 4) / bitrate * 1e6


def fd_frame_us(n: int, nominal: float = 1e6, data: float = 5e6) -> tuple[float, float]:
    """(no dynamic stuffing, worst case) duration of a CAN FD base-format frame with bit-rate switch.

    Nominal phase: SOF, 11-bit id, RRS, IDE, FDF, res, BRS (17 bits) + ACK, ACK delimiter, EOF,
    IFS (12 bits). Data phase: ESI, DLC (5) + 8n + stuff count (4) + CRC (17 if n <= 16 else 21)
    + fixed stuff bits (one per 4 bits of stuff count and CRC) + CRC delimiter (1).
    Worst-case dynamic stuffing: one bit per 4 over SOF..data.
    """
    crc = 17 if n <= 16 else 21
    fixed = -(-(4 + crc) // 4)
    nom_bits = 17 + 12
    data_bits = 5 + 8 * n + 4 + crc + fixed + 1
    best = nom_bits / nominal + data_bits / data
    worst = (nom_bits + (17 - 1) // 4) / nominal + (data_bits + (5 + 8 * n) // 4) / data
    return best * 1e6, worst * 1e6


def bus_load() -> dict:
    """Share of each 1 ms step the bus is busy: 6 commands + 6 statuses + 6 electrical / 100."""

    def load(cmd_us: tuple[float, float], st_us: tuple[float, float], el_us: tuple[float, float]) -> list[float]:
        return [round(100 * (6 * cmd_us[i] + 6 * st_us[i] + 0.06 * el_us[i]) / 1000.0, 1) for i in (0, 1)]

    fd5 = (fd_frame_us(8), fd_frame_us(12), fd_frame_us(12))
    fd8 = (fd_frame_us(8, data=8e6), fd_frame_us(12, data=8e6), fd_frame_us(12, data=8e6))
    cl = (classic_frame_us(8), classic_frame_us(8), classic_frame_us(8))
    return {
        "note": "percent of each 1 ms step, [no stuffing, worst-case stuffing]; >100 means it cannot fit",
        "classic_1Mbit_8B_frames_pct": load(*cl),
        "fd_1M_5M_this_dbc_pct": load(*fd5),
        "fd_1M_8M_this_dbc_pct": load(*fd8),
        "frame_us": {
            "classic_8B_1M": [round(x, 1) for x in classic_frame_us(8)],
            "fd_8B_1M_5M": [round(x, 1) for x in fd_frame_us(8)],
            "fd_12B_1M_5M": [round(x, 1) for x in fd_frame_us(12)],
        },
    }


def bench_layout_choice(number: int) -> dict:
    fd = MotorBusCodec()
    fd_status = EscStatus(esc=1, rotor_speed_rad_s=100.7, power_W=62_000.0, flags=1, step=123456)
    fd_msg = fd.encode(fd_status)
    classic_def = cantools.database.load_string(CLASSIC_STATUS_DBC, "dbc").get_message_by_name("ESC1_Status")
    sig = {"Step": 123456 % 65536, "RotorSpeed": 100.7, "ShaftPower": 62_000.0, "PowerLimit": 1, "TorqueLimit": 0,
           "OverTemperature": 0, "CommandTimeout": 0}  # fmt: skip
    fd_sig = dict(sig, Step=123456)
    fd_def = load_database().get_message_by_frame_id(0x201)
    classic_data = classic_def.encode(sig, strict=False)
    fd_data = bytes(fd_msg.data)

    def cantools_cost(d, s, data):
        e = _us(lambda: d.encode(s, strict=False), number)
        r = _us(lambda: d.decode(data, decode_choices=False), number)
        return round(e + r, 2)

    return {
        "status_fd_12B_cantools_encode_decode_us": cantools_cost(fd_def, fd_sig, fd_data),
        "status_classic_8B_cantools_encode_decode_us": cantools_cost(classic_def, sig, classic_data),
        "bus_load": bus_load(),
    }


# ---- round trips ------------------------------------------------------------------------------------
def echo_server(mode: str, batched: bool, payload: int, idle_s: float) -> None:
    """Plant stand-in: hub + local endpoint; answers each step's 6 commands with 6 statuses."""
    codec = MotorBusCodec()
    with TcpCanHub(port=0) as hub:
        print(hub.address[1], flush=True)
        if not hub.wait_for_clients(1, 20.0):
            return
        local = hub.local_bus()
        gate = StepCollector(expected_step=0)
        raw_reply = [can.Message(arbitration_id=0x200 + i, data=bytes(payload), is_fd=payload > 8,
                                 is_extended_id=False) for i in range(1, 7)]  # fmt: skip
        raw_count = 0
        steps = 0
        cpu0 = time.process_time_ns()
        idle_deadline = time.monotonic() + idle_s
        pending: list[can.Message] = []
        while hub.n_clients:
            if not pending:
                pending = local.recv_batch(0.05) if batched else [m for m in [local.recv(0.05)] if m is not None]
                pending.reverse()
            if not pending:
                if time.monotonic() > idle_deadline:
                    break
                continue
            msg = pending.pop()
            idle_deadline = time.monotonic() + idle_s
            if mode == "raw":
                raw_count += 1
                if raw_count % 6:
                    continue
                replies = raw_reply
            else:
                f = codec.decode(msg)
                if f is None:
                    continue
                if not gate.offer(f) and f.step != gate.expected_step:
                    gate.reset(f.step)  # the client restarted its step count
                    gate.offer(f)
                if not gate.complete:
                    continue
                k = gate.expected_step
                replies = [codec.encode(EscStatus(esc=c.esc, rotor_speed_rad_s=100.7, power_W=62_000.0, flags=0,
                                                  step=k)) for c in gate.take()]  # fmt: skip
            if batched:
                local.send_batch(replies)
            else:
                for r in replies:
                    local.send(r)
            steps += 1
        print(json.dumps({"server_cpu_us_per_step": round((time.process_time_ns() - cpu0) / max(steps, 1) / 1e3, 1)}),
              flush=True)  # fmt: skip


def _drive(bus: can.BusABC, steps: int, warmup: int, mode: str, batched: bool, payload: int,
           pump=None) -> list[int]:  # fmt: skip
    codec = MotorBusCodec()
    raw_cmds = [can.Message(arbitration_id=0x100 + i, data=bytes(payload), is_fd=payload > 8,
                            is_extended_id=False) for i in range(1, 7)]  # fmt: skip
    samples: list[int] = []
    for k in range(warmup + steps):
        t0 = time.perf_counter_ns()
        if mode == "raw":
            cmds = raw_cmds
        else:
            cmds = [codec.encode(EscCommand(esc=i, u_rad_s2=87.96, step=k)) for i in range(1, 7)]
        if batched:
            bus.send_batch(cmds)
        else:
            for m in cmds:
                bus.send(m)
        got = 0
        gate = StepCollector(expected_step=k)
        while got < 6:
            if pump is not None:
                pump()
            wait = 0.0 if pump is not None else 5.0
            msgs = bus.recv_batch(wait) if batched else [m for m in [bus.recv(wait)] if m is not None]
            if not msgs:
                if pump is None:
                    raise RuntimeError(f"step {k}: status timeout")
                continue
            for msg in msgs:
                if mode == "raw":
                    got += 1
                else:
                    f = codec.decode(msg)
                    if f is not None and gate.offer(f):
                        got += 1
        if k >= warmup:
            samples.append(time.perf_counter_ns() - t0)
    return samples


def round_trip_two_process(steps: int, mode: str, batched: bool, payload: int = 12) -> dict:
    args = [sys.executable, str(Path(__file__).resolve()), "--echo-server", "--mode", mode, "--payload", str(payload)]
    if batched:
        args.append("--batched")
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline())
        bus = TcpCanBus(channel=f"127.0.0.1:{port}")
        try:
            cpu0 = time.process_time_ns()
            samples = _drive(bus, steps, warmup=200, mode=mode, batched=batched, payload=payload)
            client_cpu = (time.process_time_ns() - cpu0) / (steps + 200) / 1e3
        finally:
            bus.shutdown()
        server = json.loads(proc.stdout.readline() or "{}")
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    return {**_summary(samples), "client_cpu_us_per_step": round(client_cpu, 1), **server}


def pingpong_server() -> None:
    """Bare TCP echo (the floor): no framing, no python-can, no codec."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        print(listener.getsockname()[1], flush=True)
        listener.settimeout(20.0)
        conn, _ = listener.accept()
        with conn:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            while data := conn.recv(65536):
                conn.sendall(data)


def socket_floor(steps: int, nbytes: int = 6 * 28) -> dict:
    """Two-process TCP ping-pong of one step's bytes (6 records of 28 bytes) each way."""
    proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--pingpong-server"],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        port = int(proc.stdout.readline())
        with socket.create_connection(("127.0.0.1", port), timeout=5.0) as s:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            blob = bytes(nbytes)
            samples = []
            for k in range(steps + 200):
                t0 = time.perf_counter_ns()
                s.sendall(blob)
                got = 0
                while got < nbytes:
                    got += len(s.recv(65536))
                if k >= 200:
                    samples.append(time.perf_counter_ns() - t0)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    return _summary(samples)


def round_trip_in_process(steps: int, batched: bool) -> dict:
    """Autopilot client, hub and plant stand-in in one thread (no cross-process scheduling)."""
    codec = MotorBusCodec()
    with TcpCanHub(port=0) as hub:
        bus = TcpCanBus(channel=hub.channel)
        try:
            hub.wait_for_clients(1, 5.0)
            local = hub.local_bus()
            gate = StepCollector(expected_step=0)

            def plant() -> None:
                while True:
                    msgs = local.recv_batch(0.0) if batched else [m for m in [local.recv(0.0)] if m is not None]
                    if not msgs:
                        return
                    for f in map(codec.decode, msgs):
                        if not (f is not None and gate.offer(f) and gate.complete):
                            continue
                        k = gate.expected_step
                        replies = [codec.encode(EscStatus(esc=c.esc, rotor_speed_rad_s=100.7, power_W=6.2e4,
                                                          flags=0, step=k)) for c in gate.take()]  # fmt: skip
                        if batched:
                            local.send_batch(replies)
                        else:
                            for r in replies:
                                local.send(r)

            samples = _drive(bus, steps, warmup=200, mode="codec", batched=batched, payload=12, pump=plant)
        finally:
            bus.shutdown()
    return _summary(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    ap.add_argument("--steps", type=int, default=5000, help="round-trip steps per configuration")
    ap.add_argument("--number", type=int, default=5000, help="repetitions per micro-benchmark")
    ap.add_argument("--echo-server", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--pingpong-server", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="codec", choices=["codec", "raw"], help=argparse.SUPPRESS)
    ap.add_argument("--batched", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--payload", type=int, default=12, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.pingpong_server:
        pingpong_server()
        return
    if a.echo_server:
        echo_server(a.mode, a.batched, a.payload, idle_s=10.0)
        return
    result = {
        "bench": "can_bus",
        "python": platform.python_version(),
        "python_can": can.__version__,
        "cantools": cantools.__version__,
        "cpus": os.cpu_count(),
        "load_average_1min_at_start": round(os.getloadavg()[0], 2),
        "codec": bench_codec(a.number),
        "record": bench_records(a.number),
        "layout_choice": bench_layout_choice(a.number),
        "round_trip": {
            "two_process_socket_floor": socket_floor(a.steps),
            "two_process": {
                "per_frame": round_trip_two_process(a.steps, "codec", batched=False),
                "batched": round_trip_two_process(a.steps, "codec", batched=True),
                "raw_transport_12B_batched": round_trip_two_process(a.steps, "raw", batched=True, payload=12),
                "raw_transport_8B_batched": round_trip_two_process(a.steps, "raw", batched=True, payload=8),
            },
            "in_process": {
                "per_frame": round_trip_in_process(a.steps, batched=False),
                "batched": round_trip_in_process(a.steps, batched=True),
            },
        },
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
