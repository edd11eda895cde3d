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
