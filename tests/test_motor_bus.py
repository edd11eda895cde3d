"""Motor-bus DBC and codec: layout, resolution, round trips, validation, bad frames, step counters."""

from __future__ import annotations

import dataclasses
import math

import can
import numpy as np
import pytest

from evtol.wire.motor_bus import (
    N_ESC,
    STEP_MODULUS,
    EscCommand,
    EscElectrical,
    EscFlags,
    EscStatus,
    MotorBusCodec,
    StepCollector,
    StepEvent,
    StepTracker,
    load_database,
)

KINDS = (EscCommand, EscStatus, EscElectrical)


@pytest.fixture
def codec() -> MotorBusCodec:
    return MotorBusCodec()


def _signal(kind: type, name: str):
    suffix = {EscCommand: "Command", EscStatus: "Status", EscElectrical: "Electrical"}[kind]
    return load_database().get_message_by_name(f"ESC1_{suffix}").get_signal_by_name(name)


# ---- the DBC ------------------------------------------------------------------------------------
def test_dbc_defines_18_standard_fd_frames_with_documented_ids(codec: MotorBusCodec) -> None:
    db = load_database()
    assert len(db.messages) == 18
    expected = {0x100 + i for i in range(1, 7)} | {0x200 + i for i in range(1, 7)} | {0x210 + i for i in range(1, 7)}
    assert set(codec.frame_ids()) == expected
    for m in db.messages:
        assert m.is_fd and not m.is_extended_frame
    for i in range(1, 7):
        assert codec.frame_id(EscCommand, i) == 0x100 + i
        assert codec.frame_id(EscStatus, i) == 0x200 + i
        assert codec.frame_id(EscElectrical, i) == 0x210 + i
        assert db.get_message_by_frame_id(0x100 + i).senders == ["Autopilot"]
        assert db.get_message_by_frame_id(0x200 + i).senders == [f"ESC{i}"]


def test_dbc_cycle_times_are_1ms_for_command_and_status_and_100ms_for_electrical() -> None:
    db = load_database()
    for i in range(1, 7):
        assert db.get_message_by_frame_id(0x100 + i).cycle_time == 1
        assert db.get_message_by_frame_id(0x200 + i).cycle_time == 1
        assert db.get_message_by_frame_id(0x210 + i).cycle_time == 100


def test_every_esc_message_of_a_kind_has_the_same_layout() -> None:
    db = load_database()

    def layout(m):
        return (
            m.length,
            m.is_fd,
            [(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.minimum, s.maximum, s.unit)
             for s in m.signals],
        )  # fmt: skip

    for suffix in ("Command", "Status", "Electrical"):
        first = layout(db.get_message_by_name(f"ESC1_{suffix}"))
        for i in range(2, 7):
            assert layout(db.get_message_by_name(f"ESC{i}_{suffix}")) == first, suffix


def test_scaling_does_not_limit_control_resolution_and_range() -> None:
    u = _signal(EscCommand, "PropAccelCmd")
    assert u.scale <= 0.001 and u.minimum <= 0.0 and u.maximum >= 500.0 and u.unit == "rad/s^2"
    n = _signal(EscStatus, "RotorSpeed")
    assert n.scale <= 0.001 and n.minimum <= 0.0 and n.maximum >= 300.0 and n.unit == "rad/s"
    p = _signal(EscStatus, "ShaftPower")
    assert p.scale <= 1.0 and p.minimum <= 0.0 and p.maximum >= 300_000.0 and p.unit == "W"
    for kind in KINDS:
        step = _signal(kind, "Step")
        assert step.length == 32 and not step.is_signed and step.maximum == STEP_MODULUS - 1
    # the declared range must be representable by the raw bits (else cantools would wrap)
    for kind in KINDS:
        for s in load_database().get_message_by_name(f"ESC1_{kind.__name__[3:]}").signals:
            raw_lo = -(2 ** (s.length - 1)) if s.is_signed else 0
            raw_hi = 2 ** (s.length - 1) - 1 if s.is_signed else 2**s.length - 1
            assert raw_lo * s.scale + s.offset <= s.minimum and s.maximum <= raw_hi * s.scale + s.offset, s.name


def test_codec_bytes_equal_cantools_strict_encoding_of_the_dbc(codec: MotorBusCodec) -> None:
    db = load_database()
    msg = codec.encode(EscStatus(esc=4, rotor_speed_rad_s=100.7, power_W=62_000.0, flags=0b1010, step=123456))
    strict = db.encode_message(
        0x204,
        {"Step": 123456, "RotorSpeed": 100.7, "ShaftPower": 62_000.0, "PowerLimit": 0, "TorqueLimit": 1,
         "OverTemperature": 0, "CommandTimeout": 1},
    )  # fmt: skip
    assert bytes(msg.data) == strict
    assert msg.arbitration_id == 0x204 and msg.is_fd and msg.bitrate_switch and not msg.is_extended_id


# ---- round trips --------------------------------------------------------------------------------
def test_command_round_trip_within_half_a_resolution_step(codec: MotorBusCodec) -> None:
    res = _signal(EscCommand, "PropAccelCmd").scale
    lo, hi = codec.signal_range(EscCommand, "u_rad_s2")
    rng = np.random.default_rng(4)
    values = [lo, hi, 0.0, 87.96, 199.99995, *rng.uniform(lo, hi, 200)]
    for k, u in enumerate(values):
        frame = EscCommand(esc=1 + k % 6, u_rad_s2=float(u), step=k * 977, armed=k % 3 != 0)
        back = codec.decode(codec.encode(frame))
        assert isinstance(back, EscCommand)
        assert (back.esc, back.step, back.armed) == (frame.esc, frame.step, frame.armed)
        assert abs(back.u_rad_s2 - frame.u_rad_s2) <= res / 2 * (1 + 1e-9)


def test_status_round_trip_keeps_every_flag_combination(codec: MotorBusCodec) -> None:
    for flags in range(16):
        frame = EscStatus(esc=1 + flags % 6, rotor_speed_rad_s=100.7, power_W=61_999.96, flags=flags, step=flags)
        back = codec.decode(codec.encode(frame))
        assert isinstance(back, EscStatus)
        assert back.flags == flags and back.step == flags and back.esc == frame.esc
        assert abs(back.rotor_speed_rad_s - 100.7) <= 0.5e-4 * (1 + 1e-9)
        assert abs(back.power_W - 61_999.96) <= 0.05 * (1 + 1e-9)
    assert EscFlags.POWER_LIMIT | EscFlags.COMMAND_TIMEOUT == 9


def test_electrical_round_trip(codec: MotorBusCodec) -> None:
    frame = EscElectrical(esc=6, voltage_V=799.9996, current_A=-77.5004, temperature_C=-12.345, step=2**31)
    back = codec.decode(codec.encode(frame))
    assert isinstance(back, EscElectrical)
    assert (back.esc, back.step) == (6, 2**31)
    assert math.isclose(back.voltage_V, 800.0, abs_tol=1e-9)
    assert math.isclose(back.current_A, -77.5, abs_tol=1e-9)
    assert abs(back.temperature_C - -12.345) <= 0.005 * (1 + 1e-9)


def test_step_is_sent_modulo_2_to_the_32(codec: MotorBusCodec) -> None:
    back = codec.decode(codec.encode(EscCommand(esc=2, u_rad_s2=1.0, step=STEP_MODULUS + 41)))
    assert isinstance(back, EscCommand) and back.step == 41


def test_codec_works_over_the_python_can_virtual_bus(codec: MotorBusCodec) -> None:
    channel = "test_motor_bus_virtual"
    with (
        can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as a,
        can.Bus(interface="virtual", channel=channel) as b,
    ):
        cmds = [EscCommand(esc=i, u_rad_s2=80.0 + i, step=7) for i in range(1, 7)]
        for c in cmds:
            a.send(codec.encode(c))
        got = [codec.decode(b.recv(timeout=1.0)) for _ in cmds]
        assert [g.esc for g in got] == [1, 2, 3, 4, 5, 6]
        assert all(isinstance(g, EscCommand) and g.step == 7 for g in got)


# ---- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make",
    [
        lambda: EscCommand(esc=0, u_rad_s2=1.0, step=0),
        lambda: EscCommand(esc=7, u_rad_s2=1.0, step=0),
        lambda: EscCommand(esc=True, u_rad_s2=1.0, step=0),
        lambda: EscCommand(esc=1.0, u_rad_s2=1.0, step=0),
        lambda: EscCommand(esc=1, u_rad_s2=float("nan"), step=0),
        lambda: EscCommand(esc=1, u_rad_s2=float("inf"), step=0),
        lambda: EscCommand(esc=1, u_rad_s2="1", step=0),
        lambda: EscCommand(esc=1, u_rad_s2=1.0, step=-1),
        lambda: EscCommand(esc=1, u_rad_s2=1.0, step=1.5),
        lambda: EscCommand(esc=1, u_rad_s2=1.0, step=0, armed=1),
        lambda: EscStatus(esc=1, rotor_speed_rad_s=float("nan"), power_W=0.0, flags=0, step=0),
        lambda: EscStatus(esc=1, rotor_speed_rad_s=1.0, power_W=float("-inf"), flags=0, step=0),
        lambda: EscStatus(esc=1, rotor_speed_rad_s=1.0, power_W=0.0, flags=16, step=0),
        lambda: EscStatus(esc=1, rotor_speed_rad_s=1.0, power_W=0.0, flags=-1, step=0),
        lambda: EscElectrical(esc=1, voltage_V=float("nan"), current_A=0.0, temperature_C=20.0, step=0),
    ],
)
def test_frames_reject_bad_values_on_construction(make) -> None:
    with pytest.raises(ValueError):
        make()


def test_frames_are_frozen_and_coerce_numpy_scalars() -> None:
    f = EscCommand(esc=np.int64(3), u_rad_s2=np.float32(2.5), step=np.uint32(9))
    assert type(f.esc) is int and type(f.u_rad_s2) is float and type(f.step) is int
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.esc = 2  # type: ignore[misc]


@pytest.mark.parametrize(
    "frame",
    [
        EscCommand(esc=1, u_rad_s2=800.1, step=0),
        EscCommand(esc=1, u_rad_s2=-800.1, step=0),
        EscStatus(esc=2, rotor_speed_rad_s=1e4, power_W=0.0, flags=0, step=0),
        EscStatus(esc=2, rotor_speed_rad_s=100.0, power_W=1e7, flags=0, step=0),
        EscElectrical(esc=3, voltage_V=-1.0, current_A=0.0, temperature_C=20.0, step=0),
        EscElectrical(esc=3, voltage_V=800.0, current_A=0.0, temperature_C=400.0, step=0),
    ],
)
def test_encode_rejects_values_outside_the_dbc_range(codec: MotorBusCodec, frame) -> None:
    with pytest.raises(ValueError, match="outside the wire range"):
        codec.encode(frame)


def test_encode_rejects_what_is_not_a_frame(codec: MotorBusCodec) -> None:
    with pytest.raises(TypeError):
        codec.encode("EscCommand(1, 2, 3)")  # type: ignore[arg-type]


# ---- bad frames ---------------------------------------------------------------------------------
def test_decode_counts_unknown_id_wrong_length_remote_error_and_extended_frames(codec: MotorBusCodec) -> None:
    good = codec.encode(EscStatus(esc=1, rotor_speed_rad_s=1.0, power_W=1.0, flags=0, step=1))
    bad = [
        can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False),  # status is 12 bytes
        can.Message(arbitration_id=0x201, data=bytes(16), is_extended_id=False, is_fd=True),
        can.Message(arbitration_id=0x101, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x101, is_error_frame=True, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x201, data=bytes(good.data), is_extended_id=True, is_fd=True),
    ]
    for m in bad:
        assert codec.decode(m) is None
    st = codec.stats
    assert (st.unknown_id, st.wrong_length, st.not_data_frame, st.undecodable, st.decoded) == (2, 2, 2, 0, 0)
    assert st.rejected == 6
    assert codec.decode(good) is not None and st.decoded == 1 and st.by_id == {0x201: 1}


def test_decode_rejects_raw_values_beyond_the_declared_range(codec: MotorBusCodec) -> None:
    data = bytearray(codec.encode(EscCommand(esc=1, u_rad_s2=1.0, step=0)).data)
    data[4:7] = (0x7FFFFF).to_bytes(3, "little")  # raw max: 838.86 rad/s^2 > 800
    msg = can.Message(arbitration_id=0x101, data=bytes(data), is_extended_id=False, is_fd=True)
    assert codec.decode(msg) is None and codec.stats.undecodable == 1


def test_decode_accepts_the_8_byte_command_in_classic_framing(codec: MotorBusCodec) -> None:
    fd = codec.encode(EscCommand(esc=5, u_rad_s2=3.25, step=3))
    classic = can.Message(arbitration_id=fd.arbitration_id, data=bytes(fd.data), is_extended_id=False)
    assert codec.decode(classic) == codec.decode(fd)


def test_decode_of_random_frames_never_raises_and_counts_each(codec: MotorBusCodec) -> None:
    rng = np.random.default_rng(12345)
    ids = list(codec.frame_ids())
    lengths = [0, 1, 7, 8, 12, 16, 64]
    n = 2000
    for _ in range(n):
        arb = int(rng.choice(ids)) if rng.random() < 0.8 else int(rng.integers(0, 0x800))
        length = int(rng.choice(lengths))
        data = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
        msg = can.Message(
            arbitration_id=arb, data=data, is_extended_id=bool(rng.random() < 0.05), is_fd=length > 8, check=False
        )
        codec.decode(msg)
    assert codec.stats.decoded + codec.stats.rejected == n
    assert codec.stats.decoded > 0 and codec.stats.wrong_length > 0 and codec.stats.undecodable > 0


def test_decode_of_a_message_with_no_data_attribute_is_counted(codec: MotorBusCodec) -> None:
    msg = can.Message(arbitration_id=0x101, is_extended_id=False, check=False)
    msg.data = None  # type: ignore[assignment]
    assert codec.decode(msg) is None and codec.stats.rejected == 1


# ---- step counters ------------------------------------------------------------------------------
def test_step_tracker_classifies_next_gap_duplicate_and_out_of_order() -> None:
    t = StepTracker()
    assert t.observe(1, 10) is StepEvent.FIRST
    assert t.observe(1, 11) is StepEvent.NEXT
    assert t.observe(1, 11) is StepEvent.DUPLICATE
    assert t.observe(1, 14) is StepEvent.GAP  # 12, 13 lost
    assert t.observe(1, 12) is StepEvent.OUT_OF_ORDER  # late: last stays 14
    assert t.observe(1, 15) is StepEvent.NEXT
    assert t.counts(1) == t.totals()
    c = t.counts(1)
    assert (c.received, c.lost, c.duplicate, c.out_of_order) == (6, 2, 1, 1)
    assert t.last_step(1) == 15 and t.last_step(2) is None


def test_step_tracker_is_per_esc_and_wraps_at_2_to_the_32() -> None:
    t = StepTracker()
    t.observe(3, STEP_MODULUS - 1)
    assert t.observe(3, 0) is StepEvent.NEXT
    assert t.observe(3, STEP_MODULUS + 1) is StepEvent.NEXT  # full step k reduces modulo 2**32
    assert t.observe(4, 5) is StepEvent.FIRST
    assert t.counts(3).lost == 0 and t.counts(4).received == 1
    t.reset()
    assert t.last_step(3) is None and t.totals().received == 0
    with pytest.raises(ValueError):
        t.observe(N_ESC + 1, 0)


def test_step_collector_completes_a_step_once_all_six_escs_arrived() -> None:
    g = StepCollector(expected_step=100)
    frames = [EscCommand(esc=i, u_rad_s2=1.0, step=100) for i in (3, 1, 2, 6, 5)]
    for f in frames:
        assert g.offer(f)
    assert not g.complete and g.missing() == (4,)
    assert not g.offer(EscCommand(esc=3, u_rad_s2=9.0, step=100))  # repeat: first one wins
    assert not g.offer(EscCommand(esc=4, u_rad_s2=1.0, step=99))  # stale
    with pytest.raises(RuntimeError, match="missing ESCs"):
        g.take()
    assert g.offer(EscCommand(esc=4, u_rad_s2=1.0, step=100))
    out = g.take()
    assert [f.esc for f in out] == [1, 2, 3, 4, 5, 6] and out[2].u_rad_s2 == 1.0
    assert g.expected_step == 101 and not g.complete


def test_step_collector_matches_wire_steps_modulo_2_to_the_32() -> None:
    g = StepCollector(expected_step=STEP_MODULUS + 5)
    assert g.offer(EscStatus(esc=1, rotor_speed_rad_s=0.0, power_W=0.0, flags=0, step=5))


def test_codec_bytes_equal_cantools_strict_scaled_encoding_for_random_frames(codec: MotorBusCodec) -> None:
    """The codec's own scaling (raw = round((x - offset) / scale)) gives cantools' bytes, bit for bit."""
    db = load_database()
    rng = np.random.default_rng(7)
    for _ in range(300):
        esc = int(rng.integers(1, 7))
        step = int(rng.integers(0, STEP_MODULUS))
        u_lo, u_hi = codec.signal_range(EscCommand, "u_rad_s2")
        u = float(rng.uniform(u_lo, u_hi))
        cmd = codec.encode(EscCommand(esc=esc, u_rad_s2=u, step=step, armed=bool(rng.integers(2))))
        ref = db.encode_message(0x100 + esc, {"Step": step, "PropAccelCmd": u, "Armed": int(cmd.data[7] & 1)})
        assert bytes(cmd.data) == ref
        n, p, flags = float(rng.uniform(-800, 800)), float(rng.uniform(-8e5, 8e5)), int(rng.integers(16))
        st = codec.encode(EscStatus(esc=esc, rotor_speed_rad_s=n, power_W=p, flags=flags, step=step))
        ref = db.encode_message(
            0x200 + esc,
            {"Step": step, "RotorSpeed": n, "ShaftPower": p, "PowerLimit": flags & 1, "TorqueLimit": flags >> 1 & 1,
             "OverTemperature": flags >> 2 & 1, "CommandTimeout": flags >> 3 & 1},
        )  # fmt: skip
        assert bytes(st.data) == ref
        v, i, t = float(rng.uniform(0, 1500)), float(rng.uniform(-5000, 5000)), float(rng.uniform(-100, 300))
        el = codec.encode(EscElectrical(esc=esc, voltage_V=v, current_A=i, temperature_C=t, step=step))
        ref = db.encode_message(0x210 + esc, {"Step": step, "BusVoltage": v, "Current": i, "MotorTemperature": t})
        assert bytes(el.data) == ref
        # and decoding agrees with cantools' scaled decoding
        back = codec.decode(st)
        ref_dec = db.decode_message(0x200 + esc, bytes(st.data), decode_choices=False)
        assert (back.rotor_speed_rad_s, back.power_W) == (ref_dec["RotorSpeed"], ref_dec["ShaftPower"])


def test_codec_reports_wire_resolution_from_the_dbc(codec: MotorBusCodec) -> None:
    assert codec.resolution(EscCommand, "u_rad_s2") == 1e-4
    assert codec.resolution(EscStatus, "rotor_speed_rad_s") == 1e-4
    assert codec.resolution(EscStatus, "power_W") == 0.1
    assert codec.resolution(EscElectrical, "temperature_C") == 0.01
    with pytest.raises(KeyError):
        codec.resolution(EscStatus, "flags")


# ---- the compiled fast path against cantools --------------------------------------------------------
_FLAG_SIGNALS = ("PowerLimit", "TorqueLimit", "OverTemperature", "CommandTimeout")
_SUFFIX = {EscCommand: "Command", EscStatus: "Status", EscElectrical: "Electrical"}


def _dbc_text() -> str:
    from importlib import resources

    return resources.files("evtol.wire").joinpath("motor_bus.dbc").read_text(encoding="utf-8")


def _variant_db(*edits: tuple[str, str]):
    """The shipped DBC with text replacements (each must match exactly once), loaded strictly."""
    import cantools

    text = _dbc_text()
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    return cantools.database.load_string(text, database_format="dbc", strict=True)


def _in_message(text_of_message: str, old: str, new: str) -> tuple[str, str]:
    """An edit of one signal line inside one message block (BO_ line + its SG_ lines)."""
    return text_of_message, text_of_message.replace(old, new)


def _message_block(name: str) -> str:
    text = _dbc_text()
    start = text.index(f" {name}: ")
    start = text.rindex("BO_ ", 0, start)
    return text[start : text.index("\n\n", start)]


def _signals_of(frame) -> dict[str, float | int]:
    """The scaled signal values cantools takes for ``frame`` (same mapping as the codec's)."""
    if isinstance(frame, EscCommand):
        return {"Step": frame.step % STEP_MODULUS, "PropAccelCmd": frame.u_rad_s2, "Armed": int(frame.armed)}
    if isinstance(frame, EscStatus):
        out = {"Step": frame.step % STEP_MODULUS, "RotorSpeed": frame.rotor_speed_rad_s, "ShaftPower": frame.power_W}
        out.update({name: frame.flags >> j & 1 for j, name in enumerate(_FLAG_SIGNALS)})
        return out
    return {"Step": frame.step % STEP_MODULUS, "BusVoltage": frame.voltage_V, "Current": frame.current_A,
            "MotorTemperature": frame.temperature_C}  # fmt: skip


def _frame_of(kind: type, esc: int, decoded: dict) -> object:
    """The frame a codec must return for cantools' scaled decoding ``decoded``."""
    if kind is EscCommand:
        return EscCommand(esc, float(decoded["PropAccelCmd"]), decoded["Step"], decoded["Armed"] == 1)
    if kind is EscStatus:
        flags = sum(decoded[name] << j for j, name in enumerate(_FLAG_SIGNALS))
        return EscStatus(esc, float(decoded["RotorSpeed"]), float(decoded["ShaftPower"]), flags, decoded["Step"])
    return EscElectrical(esc, float(decoded["BusVoltage"]), float(decoded["Current"]),
                         float(decoded["MotorTemperature"]), decoded["Step"])  # fmt: skip


def _random_values(codec: MotorBusCodec, kind: type, name: str, rng: np.random.Generator, n: int) -> list[float]:
    """Uniform values, both range ends, zero, negatives, and exact rounding halves (k + 1/2) * scale."""
    lo, hi = codec.signal_range(kind, name)
    res = codec.resolution(kind, name)
    halves = [(int(k) + 0.5) * res for k in rng.integers(round(lo / res), round(hi / res), n)]
    halves = [x for x in halves if lo <= x <= hi]
    edges = [lo, hi, lo + res / 2, hi - res / 2, 0.0, -0.0, res / 2, -res / 2]
    return [x for x in edges if lo <= x <= hi] + halves + [float(x) for x in rng.uniform(lo, hi, n)]


def _random_frames(codec: MotorBusCodec, kind: type, esc: int, rng: np.random.Generator, n: int) -> list:
    steps = [0, STEP_MODULUS - 1, STEP_MODULUS, 2**40 + 3, *(int(s) for s in rng.integers(0, 2**34, n))]
    names = [f for f, _s in [("u_rad_s2", 0), ("rotor_speed_rad_s", 0), ("power_W", 0), ("voltage_V", 0),
                             ("current_A", 0), ("temperature_C", 0)] if _has_field(kind, f)]  # fmt: skip
    columns = [_random_values(codec, kind, f, rng, n) for f in names]
    count = max(len(c) for c in columns)
    frames = []
    for i in range(count):
        vals = [c[i % len(c)] for c in columns]
        step = steps[i % len(steps)]
        if kind is EscCommand:
            frames.append(EscCommand(esc, vals[0], step, armed=bool(i % 2)))
        elif kind is EscStatus:
            frames.append(EscStatus(esc, vals[0], vals[1], i % 16, step))
        else:
            frames.append(EscElectrical(esc, vals[0], vals[1], vals[2], step))
    return frames


def _has_field(kind: type, name: str) -> bool:
    return name in {f.name for f in dataclasses.fields(kind)}


def _assert_codec_matches_cantools(codec: MotorBusCodec, db, rng: np.random.Generator, n: int) -> int:
    """Every kind, every ESC: bytes == cantools' strict scaled encoding; decode == cantools' decode and
    round-trips; returns how many exact rounding halves were encoded."""
    exact_halves = 0
    for kind in KINDS:
        for esc in range(1, N_ESC + 1):
            dbc = db.get_message_by_name(f"ESC{esc}_{_SUFFIX[kind]}")
            for frame in _random_frames(codec, kind, esc, rng, n):
                msg = codec.encode(frame)
                ref = dbc.encode(_signals_of(frame), strict=True)
                assert bytes(msg.data) == ref, (frame, bytes(msg.data).hex(), ref.hex())
                assert (msg.arbitration_id, msg.dlc, msg.is_fd, msg.bitrate_switch) == (dbc.frame_id, dbc.length,
                                                                                        True, True)  # fmt: skip
                assert type(msg.data) is bytearray and not msg.is_extended_id and msg.timestamp == 0.0
                back = codec.decode(msg)
                assert back == _frame_of(kind, esc, dbc.decode(ref, decode_choices=False))
                for fname, sname, *_ in codec._by_kind[(kind, esc)].scaled:  # this ESC's own layout
                    x, sig = getattr(frame, fname), dbc.get_signal_by_name(sname)
                    slack = 8 * math.ulp(max(abs(x), 1.0))  # x = raw * scale + offset rounds once or twice
                    assert abs(getattr(back, fname) - x) <= sig.scale / 2 + slack
                    exact_halves += ((x - sig.offset) / sig.scale) % 1 == 0.5
                assert (back.esc, back.step) == (esc, frame.step % STEP_MODULUS)
                assert type(back) is kind and all(type(getattr(back, f)) is type(getattr(frame, f))
                                                  for f in ("esc", "step"))  # fmt: skip
    return exact_halves


def test_shipped_dbc_gets_a_fast_path_for_every_layout(codec: MotorBusCodec) -> None:
    assert codec.fallbacks == {}
    for kind in KINDS:
        for esc in range(1, N_ESC + 1):
            src = codec.fast_path_source(kind, esc)
            assert "def encode(frame):" in src and "def decode(data):" in src


def test_fast_path_bytes_equal_cantools_strict_encoding_for_every_kind_and_esc(codec: MotorBusCodec) -> None:
    exact_halves = _assert_codec_matches_cantools(codec, load_database(), np.random.default_rng(20240611), 60)
    assert exact_halves > 50  # round-half-to-even really was exercised


def test_fast_path_decode_of_random_payloads_agrees_with_cantools_and_counts_each(codec: MotorBusCodec) -> None:
    """Random bytes (unused bits set too): the codec returns cantools' values when they are in range, else
    None counted as undecodable."""
    db = load_database()
    rng = np.random.default_rng(99)
    expected_undecodable = 0
    for fid in codec.frame_ids():
        dbc = db.get_message_by_frame_id(fid)
        kind = next(k for k in KINDS if dbc.name.endswith(_SUFFIX[k]))
        esc = int(dbc.name[3])
        for _ in range(150):
            data = rng.integers(0, 256, dbc.length, dtype=np.uint8).tobytes()
            msg = can.Message(arbitration_id=fid, data=data, is_extended_id=False, is_fd=True)
            ref = dbc.decode(data, decode_choices=False)
            in_range = all(s.minimum <= ref[s.name] <= s.maximum for s in dbc.signals if s.length > 1)
            got = codec.decode(msg)
            if in_range:
                assert got == _frame_of(kind, esc, ref)
            else:
                assert got is None
                expected_undecodable += 1
    assert codec.stats.undecodable == expected_undecodable > 0
    assert codec.stats.decoded + codec.stats.undecodable == 150 * len(codec.frame_ids())


def test_decode_ignores_bits_no_signal_uses_as_cantools_does(codec: MotorBusCodec) -> None:
    clean = codec.encode(EscStatus(esc=2, rotor_speed_rad_s=-12.5, power_W=-3.25, flags=0b0101, step=77))
    data = bytearray(clean.data)
    data[10] |= 0xF0  # bits 84..95 are reserved
    data[11] = 0xFF
    msg = can.Message(arbitration_id=0x202, data=data, is_extended_id=False, is_fd=True)
    assert codec.decode(msg) == codec.decode(clean) == EscStatus(2, -12.5, -3.2, 0b0101, 77)
    cmd = bytearray(codec.encode(EscCommand(esc=1, u_rad_s2=-0.5, step=3, armed=False)).data)
    cmd[7] |= 0xFE  # bits 57..63
    back = codec.decode(can.Message(arbitration_id=0x101, data=cmd, is_extended_id=False, is_fd=True))
    assert back == EscCommand(esc=1, u_rad_s2=-0.5, step=3, armed=False)


def test_encode_names_the_field_for_nan_and_out_of_range_values(codec: MotorBusCodec) -> None:
    cases = [
        (EscCommand(esc=1, u_rad_s2=1.0, step=0), "u_rad_s2"),
        (EscStatus(esc=2, rotor_speed_rad_s=1.0, power_W=1.0, flags=0, step=0), "power_W"),
        (EscElectrical(esc=3, voltage_V=1.0, current_A=1.0, temperature_C=1.0, step=0), "temperature_C"),
    ]
    for frame, name in cases:
        for bad in (float("nan"), float("inf"), 1e12, -1e12):
            object.__setattr__(frame, name, bad)  # frames refuse these; a corrupted one must not be sent
            with pytest.raises(ValueError, match=rf"{type(frame).__name__}\.{name} = .* outside the wire range"):
                codec.encode(frame)
    lo, hi = codec.signal_range(EscStatus, "rotor_speed_rad_s")
    for x in (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)):
        with pytest.raises(ValueError, match="rotor_speed_rad_s"):
            codec.encode(EscStatus(esc=1, rotor_speed_rad_s=x, power_W=0.0, flags=0, step=0))
    for x in (lo, hi):  # the ends themselves are on the wire
        assert codec.decode(codec.encode(EscStatus(esc=1, rotor_speed_rad_s=x, power_W=0.0, flags=0, step=0)))


def test_a_big_endian_signal_gets_no_fast_path_and_still_encodes_exactly_like_cantools() -> None:
    block = _message_block("ESC3_Status")
    db = _variant_db(_in_message(block, " SG_ RotorSpeed : 32|24@1-", " SG_ RotorSpeed : 39|24@0-"))
    assert db.get_message_by_name("ESC3_Status").get_signal_by_name("RotorSpeed").byte_order == "big_endian"
    codec = MotorBusCodec(db)
    assert list(codec.fallbacks) == [0x203] and "big-endian" in codec.fallbacks[0x203]
    with pytest.raises(KeyError, match="no fast path"):
        codec.fast_path_source(EscStatus, 3)
    _assert_codec_matches_cantools(codec, db, np.random.default_rng(3), 15)
    # the layouts really differ: the shipped codec's bytes would be wrong for this DBC
    frame = EscStatus(esc=3, rotor_speed_rad_s=100.7, power_W=1.0, flags=0, step=1)
    assert bytes(MotorBusCodec().encode(frame).data) != bytes(codec.encode(frame).data)


def test_a_float_signal_is_refused_at_load_with_a_clear_message() -> None:
    block = _message_block("ESC3_Status")
    moved = block.replace(" SG_ ShaftPower : 56|24@1-", " SG_ ShaftPower : 56|32@1-")
    for j, name in enumerate(_FLAG_SIGNALS):
        moved = moved.replace(f" SG_ {name} : {80 + j}|1@1+", f" SG_ {name} : {88 + j}|1@1+")
    float_power = _variant_db(
        (block, moved), ('BA_DEF_  "BusType"', 'SIG_VALTYPE_ 515 ShaftPower : 1;\nBA_DEF_  "BusType"')
    )
    assert float_power.get_message_by_name("ESC3_Status").get_signal_by_name("ShaftPower").is_float
    with pytest.raises(RuntimeError, match="ESC3_Status.ShaftPower needs an integer layout"):
        MotorBusCodec(float_power)
    float_step = _variant_db(('BA_DEF_  "BusType"', 'SIG_VALTYPE_ 257 Step : 1;\nBA_DEF_  "BusType"'))
    with pytest.raises(RuntimeError, match="ESC1_Command.Step must be an unscaled unsigned 32-bit integer"):
        MotorBusCodec(float_step)


def test_a_multiplexed_or_unknown_signal_gets_no_fast_path() -> None:
    block = _message_block("ESC2_Electrical")
    extra = block + '\n SG_ Spare : 96|8@1+ (1,0) [0|255] "" Autopilot'
    extra = extra.replace("BO_ 530 ESC2_Electrical: 12 ESC2", "BO_ 530 ESC2_Electrical: 16 ESC2")
    codec = MotorBusCodec(_variant_db((block, extra)))
    assert list(codec.fallbacks) == [0x212] and "Spare" in codec.fallbacks[0x212]
    mux = block.replace(" SG_ MotorTemperature : 80|16@1-", " SG_ Mode M : 88|8@1+ (1,0) [0|255] \"\" Autopilot\n"
                        " SG_ MotorTemperature m0 : 64|16@1-")  # fmt: skip
    mux = mux.replace(" SG_ Current : 56|24@1-", " SG_ Current : 40|24@1-").replace(
        " SG_ BusVoltage : 32|24@1+", " SG_ BusVoltage : 32|8@1+"
    )
    try:
        mux_db = _variant_db((block, mux))
    except Exception as exc:  # noqa: BLE001 - a layout cantools itself refuses is fine too
        pytest.skip(f"cantools refused the multiplexed variant: {exc}")
    assert mux_db.get_message_by_name("ESC2_Electrical").is_multiplexed()
    codec = MotorBusCodec(mux_db)
    assert 0x212 in codec.fallbacks


def test_offsets_integer_scales_and_scattered_flag_bits_take_the_fast_path_and_match_cantools() -> None:
    status = _message_block("ESC2_Status")
    scattered = status
    for j, name in enumerate(_FLAG_SIGNALS):  # flags in reverse bit order, one of them in the last byte
        scattered = scattered.replace(f" SG_ {name} : {80 + j}|1@1+", f" SG_ {name} : {(83 - j) if j else 95}|1@1+")
    electrical = _message_block("ESC2_Electrical")
    shifted = electrical.replace(' SG_ MotorTemperature : 80|16@1- (0.01,0) [-100|300]',
                                 ' SG_ MotorTemperature : 80|16@1- (0.01,100) [-100|300]')  # fmt: skip
    shifted = shifted.replace(
        " SG_ BusVoltage : 32|24@1+ (0.001,0) [0|1500]", " SG_ BusVoltage : 32|24@1+ (2,-10) [0|1500]"
    )
    command = _message_block("ESC5_Command")
    moved = command.replace(" SG_ Armed : 56|1@1+", " SG_ Armed : 63|1@1+")
    db = _variant_db((status, scattered), (electrical, shifted), (command, moved))
    codec = MotorBusCodec(db)
    assert codec.fallbacks == {}
    assert "_value_of[" in codec.fast_path_source(EscStatus, 2) and "- 100.0" in codec.fast_path_source(
        EscElectrical, 2
    )
    _assert_codec_matches_cantools(codec, db, np.random.default_rng(8), 20)


def test_a_range_the_raw_bits_cannot_hold_gets_no_fast_path() -> None:
    electrical = _message_block("ESC1_Electrical")
    too_wide = electrical.replace(' SG_ MotorTemperature : 80|16@1- (0.01,0) [-100|300]',
                                  ' SG_ MotorTemperature : 80|16@1- (0.01,-50) [-100|300]')  # fmt: skip
    codec = MotorBusCodec(_variant_db((electrical, too_wide)))
    assert list(codec.fallbacks) == [0x211] and "does not fit" in codec.fallbacks[0x211]


def test_decode_counts_are_the_same_on_the_cantools_path() -> None:
    """A codec whose status layouts all use cantools counts random traffic exactly like the fast one."""
    edits = []
    for esc in range(1, N_ESC + 1):
        block = _message_block(f"ESC{esc}_Status")
        edits.append(_in_message(block, " SG_ RotorSpeed : 32|24@1-", " SG_ RotorSpeed : 39|24@0-"))
    slow = MotorBusCodec(_variant_db(*edits))
    assert len(slow.fallbacks) == N_ESC
    fast = MotorBusCodec()
    rng = np.random.default_rng(1234)
    for _ in range(1500):
        arb = int(rng.choice([0x101, 0x106, 0x213, 0x7FF]))
        length = int(rng.choice([8, 12, 16]))
        data = rng.integers(0, 256, size=length, dtype=np.uint8).tobytes()
        msg = can.Message(arbitration_id=arb, data=data, is_extended_id=bool(rng.random() < 0.05), is_fd=True)
        assert fast.decode(msg) == slow.decode(msg)
    assert dataclasses.asdict(fast.stats) == dataclasses.asdict(slow.stats)
    assert fast.stats.decoded > 0 and fast.stats.undecodable > 0 and fast.stats.wrong_length > 0


# ---- one step's records at once (MotorBusCodec.pack_step) -------------------------------------------
def _random_columns(kind: type, codec: MotorBusCodec, rng: np.random.Generator) -> list[list]:
    cols = []
    for f in dataclasses.fields(kind):
        if f.name in ("esc", "step"):
            continue
        if f.name == "flags":
            cols.append([int(x) for x in rng.integers(0, int(EscFlags.POWER_LIMIT | EscFlags.TORQUE_LIMIT
                                                             | EscFlags.OVER_TEMPERATURE
                                                             | EscFlags.COMMAND_TIMEOUT) + 1, N_ESC)])
        elif f.name == "armed":
            cols.append([bool(x) for x in rng.integers(0, 2, N_ESC)])
        else:
            lo, hi = codec.signal_range(kind, f.name)
            cols.append([float(x) for x in rng.uniform(lo, hi, N_ESC)])
    return cols


def _frame_by_frame(codec: MotorBusCodec, kind: type, step: int, cols: list[list], now: float) -> bytes:
    from evtol.wire.can_tcp.record import pack_records

    names = [f.name for f in dataclasses.fields(kind) if f.name not in ("esc", "step")]
    frames = [codec.encode(kind(esc=esc, step=step, **dict(zip(names, vals, strict=True))))
              for esc, vals in enumerate(zip(*cols, strict=True), 1)]
    return pack_records(frames, now)


def _assert_step_packer_matches_frame_by_frame(codec: MotorBusCodec, rng: np.random.Generator, n: int) -> None:
    for kind in KINDS:
        for _ in range(n):
            step = int(rng.integers(0, 2**40))
            now = float(rng.uniform(0.0, 2e9))
            cols = _random_columns(kind, codec, rng)
            assert codec.pack_step(kind, step, *cols, now=now) == _frame_by_frame(codec, kind, step, cols, now)


def test_pack_step_writes_the_same_bytes_as_the_frames_one_by_one(codec: MotorBusCodec) -> None:
    """The plant's six statuses and the autopilot's six commands packed at once are byte for byte the
    records of the six frames encoded and packed one by one (every kind, random values over the DBC ranges,
    steps past 2**32, the range ends)."""
    _assert_step_packer_matches_frame_by_frame(codec, np.random.default_rng(21), 300)
    for kind in KINDS:
        cols = _random_columns(kind, codec, np.random.default_rng(5))
        for f in dataclasses.fields(kind):
            if f.name not in ("esc", "step", "flags", "armed"):
                lo, hi = codec.signal_range(kind, f.name)
                i = [g.name for g in dataclasses.fields(kind) if g.name not in ("esc", "step")].index(f.name)
                cols[i] = [lo, hi, lo, hi, 0.0, -0.0]
        assert codec.pack_step(kind, 7, *cols, now=1.5) == _frame_by_frame(codec, kind, 7, cols, 1.5)


def test_pack_step_is_generated_from_the_dbc_and_follows_a_changed_layout() -> None:
    """A DBC with scattered flag bits, an offset and a moved Armed bit: the packed step still equals the
    frames one by one; a big-endian layout (no fast path) packs frame by frame and equals them too."""
    status = _message_block("ESC2_Status")
    scattered = status
    for j, name in enumerate(_FLAG_SIGNALS):
        scattered = scattered.replace(f" SG_ {name} : {80 + j}|1@1+", f" SG_ {name} : {(83 - j) if j else 95}|1@1+")
    command = _message_block("ESC5_Command")
    moved = command.replace(" SG_ Armed : 56|1@1+", " SG_ Armed : 63|1@1+")
    electrical = _message_block("ESC2_Electrical")
    shifted = electrical.replace(
        " SG_ BusVoltage : 32|24@1+ (0.001,0) [0|1500]", " SG_ BusVoltage : 32|24@1+ (2,-10) [0|1500]"
    )
    codec = MotorBusCodec(_variant_db((status, scattered), (command, moved), (electrical, shifted)))
    assert "_bits_of_2_[" in codec.step_packer_source(EscStatus)
    _assert_step_packer_matches_frame_by_frame(codec, np.random.default_rng(9), 100)
    big = MotorBusCodec(_variant_db(_in_message(_message_block("ESC3_Status"), " SG_ RotorSpeed : 32|24@1-",
                                                " SG_ RotorSpeed : 39|24@0-")))  # fmt: skip
    with pytest.raises(KeyError):
        big.step_packer_source(EscStatus)
    _assert_step_packer_matches_frame_by_frame(big, np.random.default_rng(10), 50)


@pytest.mark.parametrize("bad", ["nan", "range", "step", "flags", "armed", "columns", "short", "kind"])
def test_pack_step_refuses_what_a_frame_would_refuse(codec: MotorBusCodec, bad: str) -> None:
    """NaN, a value outside the DBC range (named with its ESC), a negative step, flags outside EscFlags, an
    armed that is not a bool, the wrong number of columns, a column without one value per ESC and a non-frame
    class: refused, nothing packed."""
    speeds, power, flags = [100.0] * N_ESC, [1000.0] * N_ESC, [0] * N_ESC
    args: tuple = (EscStatus, 3, speeds, power, flags)
    if bad == "nan":
        speeds[4] = math.nan
        match = "rotor_speed_rad_s of ESC 5"
    elif bad == "range":
        power[0] = 2 * codec.signal_range(EscStatus, "power_W")[1]
        match = "power_W of ESC 1"
    elif bad == "step":
        args, match = (EscStatus, -1, speeds, power, flags), "step"
    elif bad == "flags":
        flags[2], match = 16, "flags"
    elif bad == "armed":
        args, match = (EscCommand, 3, [0.0] * N_ESC, [True] * 5 + [1]), "armed"
    elif bad == "columns":
        args, match = (EscStatus, 3, speeds, power), "columns"
    elif bad == "short":
        args, match = (EscStatus, 3, speeds, power[:5], flags), "power_W has 5 values"
    else:
        args, match = (int, 3, speeds), "cannot pack"
    with pytest.raises((ValueError, TypeError), match=match):
        codec.pack_step(*args, now=0.0)
