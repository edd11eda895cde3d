"""Motor-bus codec: typed ESC frames <-> python-can messages, through the one DBC file.

The layout of every frame (ids, bit positions, scaling, ranges, cycle times) lives only in
``evtol/wire/motor_bus.dbc``; this module loads it once (``importlib.resources``, package
``evtol.wire``) and reads ids, signal ranges and lengths from it. Nothing here repeats a bit
position or a scale factor: ``MotorBusCodec`` generates each frame's encoder and decoder from the
loaded DBC's signals (shifts and masks on the payload as one little-endian integer, cantools'
scaling formula) and falls back to cantools for any layout that cannot be done exactly that way.

Inputs/outputs:
- ``MotorBusCodec.encode(frame) -> can.Message``: raises ``ValueError`` for a value outside the DBC
  range (frames are finite by construction), ``TypeError`` for a non-frame. Never sends NaN.
- ``MotorBusCodec.decode(msg) -> frame | None``: never raises; a rejected message increments one
  counter of ``codec.stats`` (``DecodeStats``).
- ``MotorBusCodec.fallbacks -> {frame id: reason}``: layouts on the cantools path (none for the
  shipped DBC); ``MotorBusCodec.fast_path_source(kind, esc) -> str``: the generated code, for review.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Final

import can
import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from evtol.messages import N_ROTORS as N_ESC
from evtol.wire.can_tcp.record import FixedRecords, new_message, pack_records
from evtol.wire.motor_bus.frames import STEP_MODULUS, EscCommand, EscElectrical, EscFrame, EscStatus, _check_esc

DBC_RESOURCE: Final = "motor_bus.dbc"

# Frame-id bases. The DBC is the authority: ``_Layout`` checks these against it at load time.
COMMAND_ID_BASE: Final = 0x100
STATUS_ID_BASE: Final = 0x200
ELECTRICAL_ID_BASE: Final = 0x210


# ---- the DBC ------------------------------------------------------------------------------------
@functools.cache
def load_database() -> Database:
    """The motor-bus DBC, parsed once per process (cached). Strict cantools checks on load."""
    text = resources.files("evtol.wire").joinpath(DBC_RESOURCE).read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


# Frame field -> DBC signal name, for the scaled (physical) signals of each frame class. Step, the
# Armed bit and the flag bits are handled by name below. Bit positions, widths, scale factors,
# offsets and ranges are read from the DBC, never written here.
_FIELDS: Final[dict[type, tuple[tuple[str, str], ...]]] = {
    EscCommand: (("u_rad_s2", "PropAccelCmd"),),
    EscStatus: (("rotor_speed_rad_s", "RotorSpeed"), ("power_W", "ShaftPower")),
    EscElectrical: (("voltage_V", "BusVoltage"), ("current_A", "Current"), ("temperature_C", "MotorTemperature")),
}
_MESSAGE_SUFFIX: Final[dict[type, str]] = {EscCommand: "Command", EscStatus: "Status", EscElectrical: "Electrical"}
_ID_BASE: Final[dict[type, int]] = {
    EscCommand: COMMAND_ID_BASE,
    EscStatus: STATUS_ID_BASE,
    EscElectrical: ELECTRICAL_ID_BASE,
}
# The one-bit signals of each frame class: (frame field, DBC signal per bit of that field). Bit j of
# ``EscStatus.flags`` is the j-th signal (EscFlags); ``EscCommand.armed`` is the Armed bit.
_BIT_FIELDS: Final[dict[type, tuple[str, tuple[str, ...]] | None]] = {
    EscCommand: ("armed", ("Armed",)),
    EscStatus: ("flags", ("PowerLimit", "TorqueLimit", "OverTemperature", "CommandTimeout")),
    EscElectrical: None,
}


@dataclass(frozen=True, slots=True)
class _Layout:
    """One DBC message with what the codec needs from it, read once from the DBC."""

    kind: type
    esc: int
    dbc: DbcMessage
    frame_id: int
    length: int
    is_fd: bool
    scaled: tuple[tuple[str, str, float, float, float, float], ...]  # (field, signal, scale, offset, min, max)


def _build_layouts(db: Database) -> dict[int, _Layout]:
    layouts: dict[int, _Layout] = {}
    for kind, suffix in _MESSAGE_SUFFIX.items():
        for esc in range(1, N_ESC + 1):
            m = db.get_message_by_name(f"ESC{esc}_{suffix}")
            if m.frame_id != _ID_BASE[kind] + esc or m.is_extended_frame:
                raise RuntimeError(f"DBC message {m.name} has id {m.frame_id:#x}, expected {_ID_BASE[kind] + esc:#x}")
            step = m.get_signal_by_name("Step")
            if step.length != 32 or step.is_signed or step.is_float or step.scale != 1 or step.offset != 0:
                raise RuntimeError(f"DBC signal {m.name}.Step must be an unscaled unsigned 32-bit integer counter")
            scaled = []
            for fname, sname in _FIELDS[kind]:
                sig = m.get_signal_by_name(sname)
                if sig.minimum is None or sig.maximum is None or sig.is_float:
                    raise RuntimeError(f"DBC signal {m.name}.{sname} needs an integer layout and a [min|max] range")
                scaled.append(
                    (fname, sname, float(sig.scale), float(sig.offset), float(sig.minimum), float(sig.maximum))
                )
            layouts[m.frame_id] = _Layout(kind, esc, m, m.frame_id, m.length, m.is_fd, tuple(scaled))
    return layouts


# ---- the compiled fast path ---------------------------------------------------------------------
# Every signal the fast path accepts is little-endian ("Intel", DBC ``@1``) with an integer raw
# value, so the payload read as ONE little-endian integer v holds signal s in bits
# [s.start, s.start + s.length) of v (DBC bit k is bit k % 8 of byte k // 8, exactly int.from_bytes'
# order). Encoding ORs the raw values into v and writes v.to_bytes(length, "little"): bits no signal
# uses stay 0, as cantools' ``padding=False`` leaves them. Decoding shifts and masks, and
# sign-extends a signed field with ((r ^ h) - h), h = 2**(length - 1); bits no signal uses are
# ignored, as cantools ignores them. Scaling is cantools' formula: raw = round((x - offset) / scale)
# (round half to even), x = raw * scale + offset. Anything else (big-endian or float signals,
# multiplexing, containers, a signal the codec does not know, a range the raw bits cannot hold) gets
# no fast path: that layout keeps the cantools path, and ``MotorBusCodec.fallbacks`` says why.


class _NoFastPathError(Exception):
    """A DBC layout the compiled fast path cannot represent exactly (the message says why)."""


def _range_error(lay: _Layout, frame: EscFrame, i: int) -> ValueError:
    fname, _sname, _scale, _offset, lo, hi = lay.scaled[i]
    x = getattr(frame, fname)
    return ValueError(f"{type(frame).__name__}.{fname} = {x!r} outside the wire range [{lo}, {hi}] ({lay.dbc.name})")


def _literal(x: float | int) -> str:
    """Python source of a number that parses back to exactly ``x`` (floats: repr round-trips)."""
    if isinstance(x, float) and not math.isfinite(x):
        raise _NoFastPathError(f"non-finite number {x!r}")
    return repr(x)


def _mask(x: int) -> str:
    """Python source of a bit mask (hex)."""
    return hex(x)


def _check_fast_path_layout(lay: _Layout) -> None:
    """Raise _NoFastPathError unless every signal of ``lay`` is little-endian, integer, known and disjoint."""
    m = lay.dbc
    if m.is_container:
        raise _NoFastPathError("container message")
    if m.is_multiplexed() or any(s.is_multiplexer or s.multiplexer_ids for s in m.signals):
        raise _NoFastPathError("multiplexed message")
    bits = _BIT_FIELDS[lay.kind]
    known = {"Step", *(sname for _f, sname, *_ in lay.scaled), *(bits[1] if bits else ())}
    names = {s.name for s in m.signals}
    if names != known:
        raise _NoFastPathError(f"signals {sorted(names ^ known)} differ from what the codec maps")
    used = 0
    for s in m.signals:
        if s.byte_order != "little_endian":
            raise _NoFastPathError(f"signal {s.name} is big-endian")
        if s.is_float:
            raise _NoFastPathError(f"signal {s.name} is a float")
        if s.length < 1 or s.start < 0 or s.start + s.length > 8 * m.length:
            raise _NoFastPathError(
                f"signal {s.name} (bits {s.start}|{s.length}) is not inside the {m.length}-byte payload"
            )
        mask = ((1 << s.length) - 1) << s.start
        if used & mask:
            raise _NoFastPathError(f"signal {s.name} overlaps another signal")
        used |= mask
    for sname in bits[1] if bits else ():
        s = m.get_signal_by_name(sname)
        if s.length != 1 or s.is_signed or s.scale != 1 or s.offset != 0:
            raise _NoFastPathError(f"signal {sname} must be a 1-bit unsigned unscaled signal")
    for _f, sname, scale, offset, lo, hi in lay.scaled:
        s = m.get_signal_by_name(sname)
        if not (math.isfinite(scale) and scale != 0 and math.isfinite(offset)):
            raise _NoFastPathError(f"signal {sname} has scale {scale!r}, offset {offset!r}")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise _NoFastPathError(f"signal {sname} has range [{lo}, {hi}]")
        bits_for_magnitude = s.length - 1 if s.is_signed else s.length
        raw_lo, raw_hi = -(1 << (s.length - 1)) if s.is_signed else 0, (1 << bits_for_magnitude) - 1
        # round((x - offset) / scale) is monotonic in x, so the range ends bound every raw value
        for x in (lo, hi):
            if not raw_lo <= round((x - offset) / scale) <= raw_hi:
                raise _NoFastPathError(f"signal {sname}: {x} does not fit its {s.length} raw bits")


def _sig_bits(m: DbcMessage, sname: str) -> tuple[int, int, int, bool]:
    """(start bit, length, raw mask, signed) of signal ``sname`` of DBC message ``m``."""
    s = m.get_signal_by_name(sname)
    return s.start, s.length, (1 << s.length) - 1, bool(s.is_signed)


def _extract(start: int, mask: int) -> str:
    return f"(v >> {start} & {_mask(mask)})" if start else f"(v & {_mask(mask)})"


def _encode_lines(lay: _Layout, value: Callable[[str], str], range_error: Callable[[int, str], str],
                  tag: str = "") -> tuple[list[str], str]:
    """(statements, expression) encoding one frame of ``lay`` as the payload integer: the statements bind
    and range-check each scaled value (``value(field)`` is its source expression; ``range_error(i, var)`` the
    statement raising for scaled field i held in ``var``), the expression ORs the raw values into place.
    ``tag`` makes the local names unique when several frames are encoded in one function."""
    m = lay.dbc
    lines: list[str] = []
    terms: list[str] = []
    for i, (fname, sname, scale, offset, lo, hi) in enumerate(lay.scaled):
        start, _length, mask, _signed = _sig_bits(m, sname)
        x = f"x{tag}{i}"
        lines += [f"    {x} = {value(fname)}", f"    if not {_literal(lo)} <= {x} <= {_literal(hi)}:",
                  f"        {range_error(i, x)}"]  # fmt: skip
        num = x if offset == 0 else f"({x} - {_literal(offset)})"
        terms.append(f"((round({num} / {_literal(scale)}) & {_mask(mask)}) << {start})")
    s_start, _s_len, s_mask, _signed = _sig_bits(m, "Step")
    terms.insert(0, f"({value('step')} & {_mask(s_mask)})" + (f" << {s_start}" if s_start else ""))
    bits = _BIT_FIELDS[lay.kind]
    if bits is not None:
        bfield, bsignals = bits
        starts = [_sig_bits(m, b)[0] for b in bsignals]
        if len(starts) == 1:  # one bool
            terms.append(f"({_mask(1 << starts[0])} if {value(bfield)} else 0)")
        else:
            width = _mask((1 << len(starts)) - 1)
            if starts == list(range(starts[0], starts[0] + len(starts))):  # contiguous, ascending
                terms.append(f"(({value(bfield)} & {width}) << {starts[0]})")
            else:
                terms.append(f"_bits_of{tag}[{value(bfield)} & {width}]")
    return lines, " | ".join(terms)


def _fast_path_source(lay: _Layout, positional_message: bool) -> str:
    """Python source of ``encode(frame) -> can.Message`` and ``decode(data) -> frame | None`` for ``lay``.

    Only numbers from the DBC (as exact literals) and the frame's own field names go into the
    source; everything else is bound in the namespace ``_compile_fast_path`` passes to exec.
    """
    _check_fast_path_layout(lay)
    m, kind = lay.dbc, lay.kind
    n_bytes = m.length
    lines, payload = _encode_lines(lay, lambda f: f"frame.{f}", lambda i, _x: f"raise _range_error(_lay, frame, {i})")
    enc = ["def encode(frame):", *lines, f"    v = {payload}"]
    dec = ["def decode(data):", '    v = _from_bytes(data, "little")']
    values: dict[str, str] = {"esc": _literal(lay.esc)}
    for i, (fname, sname, scale, offset, lo, hi) in enumerate(lay.scaled):
        start, length, mask, signed = _sig_bits(m, sname)
        raw = _extract(start, mask)
        if signed:
            half = _mask(1 << (length - 1))
            raw = f"(({raw} ^ {half}) - {half})"
        # raw * scale + offset, as cantools; "+ 0.0" is dropped only where it cannot change the float
        tail = "" if offset == 0 and scale > 0 else f" + {_literal(offset)}"
        dec += [f"    x{i} = {raw} * {_literal(scale)}{tail}",
                f"    if not {_literal(lo)} <= x{i} <= {_literal(hi)}:", "        return None"]  # fmt: skip
        values[fname] = f"x{i}"
    s_start, _s_len, s_mask, _signed = _sig_bits(m, "Step")
    values["step"] = _extract(s_start, s_mask)
    bits = _BIT_FIELDS[kind]
    if bits is not None:
        bfield, bsignals = bits
        starts = [_sig_bits(m, b)[0] for b in bsignals]
        if len(starts) == 1:  # one bool
            values[bfield] = f"({_extract(starts[0], 1)} == 1)"
        elif starts == list(range(starts[0], starts[0] + len(starts))):  # contiguous, ascending
            values[bfield] = _extract(starts[0], (1 << len(starts)) - 1)
        else:
            values[bfield] = f"_value_of[v & {_mask(sum(1 << s for s in starts))}]"
    data = f'bytearray(v.to_bytes({n_bytes}, "little"))'
    fd = repr(bool(lay.is_fd))
    if positional_message:  # timestamp, id, extended, remote, error, channel, dlc, data, fd, rx, brs, esi, check
        enc.append(f"    return _Message(0.0, {_mask(lay.frame_id)}, False, False, False, None, {n_bytes}, {data}, "
                   f"{fd}, False, {fd}, False, False)")  # fmt: skip
    else:
        enc.append(f"    return _Message(arbitration_id={_mask(lay.frame_id)}, is_extended_id=False, is_fd={fd}, "
                   f"bitrate_switch={fd}, dlc={n_bytes}, data={data}, is_rx=False, check=False)")  # fmt: skip
    missing = {f.name for f in dataclasses.fields(kind)} ^ set(values)
    if missing:  # a frame class and the maps above disagree: a bug here, not in the DBC
        raise RuntimeError(f"fast path of {kind.__name__} does not set fields {sorted(missing)}")
    dec.append("    f = _new(_kind)")
    dec += [f"    _set_{fname}(f, {expr})" for fname, expr in values.items()]
    dec.append("    return f")
    return "\n".join(enc) + "\n\n\n" + "\n".join(dec) + "\n"


def _bits_table(lay: _Layout) -> tuple[int, ...] | None:
    """For a multi-bit field whose signals are not contiguous: its value -> the bits on the wire."""
    bits = _BIT_FIELDS[lay.kind]
    if bits is None or len(bits[1]) < 2:
        return None
    starts = [lay.dbc.get_signal_by_name(b).start for b in bits[1]]
    return tuple(sum(((value >> j) & 1) << s for j, s in enumerate(starts)) for value in range(1 << len(starts)))


def _compile_fast_path(lay: _Layout) -> tuple[str, Callable[[Any], can.Message], Callable[[Any], Any]]:
    """(source, encode, decode) of ``lay``'s fast path; raises _NoFastPathError (with the reason)."""
    source = _fast_path_source(lay, new_message is can.Message)
    kind = lay.kind
    namespace: dict[str, Any] = {
        "__builtins__": {"round": round, "bytearray": bytearray},
        "_from_bytes": int.from_bytes,
        "_Message": new_message,
        "_lay": lay,
        "_range_error": _range_error,
        "_kind": kind,
        "_new": object.__new__,
    }
    # Decoded values are valid by construction (esc from the layout, step masked to 32 bits, values
    # inside their DBC range hence finite floats, flags inside EscFlags), so the decoder fills the
    # frozen frame's slots directly instead of re-running __post_init__'s checks.
    for f in dataclasses.fields(kind):
        namespace[f"_set_{f.name}"] = kind.__dict__[f.name].__set__
    table = _bits_table(lay)
    if table is not None:
        namespace["_bits_of"] = table
        namespace["_value_of"] = {b: value for value, b in enumerate(table)}
    exec(compile(source, f"<motor_bus fast path {lay.dbc.name}>", "exec"), namespace)  # noqa: S102 - numbers only
    return source, namespace["encode"], namespace["decode"]


def _columns(kind: type) -> tuple[str, ...]:
    """The per-ESC value fields of a frame class, in its field order (every field but esc and step)."""
    return tuple(f.name for f in dataclasses.fields(kind) if f.name not in ("esc", "step"))


def _batch_range_error(lay: _Layout, i: int, x: Any) -> ValueError:
    fname, _sname, _scale, _offset, lo, hi = lay.scaled[i]
    return ValueError(f"{lay.kind.__name__}.{fname} of ESC {lay.esc} = {x!r} outside the wire range [{lo}, {hi}] "
                      f"({lay.dbc.name})")


def _step_packer_source(kind: type, lays: list[_Layout]) -> str:
    """Python source of ``pack(step, <one sequence per value field>, now) -> bytes``: the records of one frame
    of ``kind`` per ESC (ESC 1..N in order) for one step, from the same DBC-generated terms as the frame
    encoders, with the frame classes' own checks (step an int >= 0, flags an int of EscFlags bits, armed a
    bool, every scaled value inside its DBC range, which NaN never is)."""
    cols = _columns(kind)
    src = [f"def pack(step, {', '.join(cols)}, now):",
           "    if type(step) is not int or step < 0:",
           '        raise ValueError(f"step must be a non-negative int, got {step!r}")']  # fmt: skip
    bits = _BIT_FIELDS[kind]
    payloads = []
    for j, lay in enumerate(lays):
        tag = f"_{lay.esc}_"
        if bits is not None:
            b = f"{bits[0]}[{j}]"
            if len(bits[1]) == 1:
                src += [f"    if type({b}) is not bool:",
                        f'        raise ValueError(f"{bits[0]} must be a bool, got {{{b}!r}}")']  # fmt: skip
            else:
                src += [f"    if type({b}) is not int or not 0 <= {b} <= {_mask((1 << len(bits[1])) - 1)}:",
                        f'        raise ValueError(f"{bits[0]} must be an int of EscFlags bits, got {{{b}!r}}")']
        lines, payload = _encode_lines(
            lay, lambda f, j=j: "step" if f == "step" else f"{f}[{j}]",
            lambda i, x, esc=lay.esc: f"raise _range_error(_lay_{esc}, {i}, {x})", tag)
        src += lines
        payloads.append(f"({payload}).to_bytes({lay.length}, \"little\")")
    src.append(f"    return _records.pack(({', '.join(payloads)},), now)")
    return "\n".join(src) + "\n"


def _compile_step_packer(kind: type, lays: list[_Layout]) -> tuple[str, Callable[..., bytes]]:
    """(source, pack) of ``kind``'s step packer; raises _NoFastPathError if a layout has no fast path."""
    for lay in lays:
        _check_fast_path_layout(lay)
    records = FixedRecords((lay.frame_id, lay.length, lay.is_fd, lay.is_fd) for lay in lays)
    source = _step_packer_source(kind, lays)
    namespace: dict[str, Any] = {"__builtins__": {"round": round, "type": type, "int": int, "bool": bool,
                                                  "ValueError": ValueError},
                                 "_records": records, "_range_error": _batch_range_error}
    for lay in lays:
        namespace[f"_lay_{lay.esc}"] = lay
        table = _bits_table(lay)
        if table is not None:
            namespace[f"_bits_of_{lay.esc}_"] = table
    exec(compile(source, f"<motor_bus step packer {kind.__name__}>", "exec"), namespace)  # noqa: S102 - numbers only
    return source, namespace["pack"]


def _cantools_path(lay: _Layout) -> tuple[Callable[[Any], can.Message], Callable[[Any], Any]]:
    """(encode, decode) of ``lay`` through cantools (``scaling=False``) and the codec's own scaling.

    For a layout the fast path refuses. Same contract as the fast path: encode raises ValueError
    for an out-of-range value; decode returns None for an out-of-range raw value (and may raise for
    an undecodable payload: the caller counts both as undecodable).
    """
    kind, dbc = lay.kind, lay.dbc

    def encode(frame: Any) -> can.Message:
        raw: dict[str, int] = {"Step": frame.step % STEP_MODULUS}
        for i, (fname, sname, scale, offset, lo, hi) in enumerate(lay.scaled):
            x = getattr(frame, fname)
            if not lo <= x <= hi:  # also False for NaN
                raise _range_error(lay, frame, i)
            raw[sname] = round((x - offset) / scale)
        if kind is EscStatus:
            f = frame.flags
            for j, sname in enumerate(_BIT_FIELDS[EscStatus][1]):  # type: ignore[index]
                raw[sname] = (f >> j) & 1
        elif kind is EscCommand:
            raw["Armed"] = 1 if frame.armed else 0
        data = dbc.encode(raw, scaling=False, padding=False, strict=False)
        return can.Message(arbitration_id=lay.frame_id, is_extended_id=False, is_fd=lay.is_fd,
                           bitrate_switch=lay.is_fd, dlc=lay.length, data=data, is_rx=False, check=False)  # fmt: skip

    def decode(data: Any) -> EscFrame | None:
        raw = dbc.decode(bytes(data), decode_choices=False, scaling=False)
        values = []
        for _f, sname, scale, offset, lo, hi in lay.scaled:
            x = raw[sname] * scale + offset
            if not lo <= x <= hi:
                return None
            values.append(x)
        if kind is EscStatus:
            flags = 0
            for j, sname in enumerate(_BIT_FIELDS[EscStatus][1]):  # type: ignore[index]
                flags |= raw[sname] << j
            return EscStatus(lay.esc, values[0], values[1], flags, raw["Step"])
        if kind is EscCommand:
            return EscCommand(lay.esc, values[0], raw["Step"], raw["Armed"] == 1)
        return EscElectrical(lay.esc, values[0], values[1], values[2], raw["Step"])

    return encode, decode


@dataclass
class DecodeStats:
    """Counters of ``MotorBusCodec.decode`` (mutable; copy with ``dataclasses.replace`` for a snapshot)."""

    decoded: int = 0
    unknown_id: int = 0  # arbitration id not in the DBC, or an extended id
    wrong_length: int = 0  # payload length differs from the DBC message length
    not_data_frame: int = 0  # remote or error frame
    undecodable: int = 0  # the payload could not be decoded, or a value is out of its DBC range
    by_id: dict[int, int] = field(default_factory=dict)  # decoded count per arbitration id

    @property
    def rejected(self) -> int:
        """All messages decode returned None for."""
        return self.unknown_id + self.wrong_length + self.not_data_frame + self.undecodable


class MotorBusCodec:
    """Encode/decode ESC frames with layouts compiled from the motor-bus DBC.

    At construction every DBC message gets a fast path generated from its signals' start bit,
    length, byte order, signedness, scale, offset, min and max (the payload as one little-endian
    integer: shifts, masks, sign extension; see the comment above ``_NoFastPathError``), with cantools'
    own scaling formula, raw = round((x - offset) / scale), x = raw * scale + offset. The bytes equal
    cantools' strict scaled encoding (tested). A layout the fast path cannot represent exactly
    (big-endian or float signals, multiplexing, ...) keeps the cantools path instead
    (``fallbacks`` lists them with the reason), so a DBC edit can never produce wrong bytes.

    Inputs/outputs: ``encode(frame) -> can.Message`` raises ValueError (naming the field) for a value
    outside its DBC range or NaN, TypeError for a non-frame. ``decode(msg) -> frame | None`` never
    raises; each rejection increments one counter of ``stats``.
    """

    def __init__(self, db: Database | None = None) -> None:
        self.db: Database = load_database() if db is None else db
        self._layouts: dict[int, _Layout] = _build_layouts(self.db)
        self._by_kind: dict[tuple[type, int], _Layout] = {(lay.kind, lay.esc): lay for lay in self._layouts.values()}
        self._encoders: dict[type, dict[int, Callable[[Any], can.Message]]] = {kind: {} for kind in _FIELDS}
        self._decoders: dict[int, tuple[int, Callable[[Any], Any], int]] = {}
        self._sources: dict[int, str] = {}
        self._fallbacks: dict[int, str] = {}
        for fid, lay in self._layouts.items():
            try:
                self._sources[fid], enc, dec = _compile_fast_path(lay)
            except _NoFastPathError as exc:
                self._fallbacks[fid] = f"{lay.dbc.name}: {exc}"
                enc, dec = _cantools_path(lay)
            self._encoders[lay.kind][lay.esc] = enc
            self._decoders[fid] = (lay.length, dec, fid)
        self._step_packers: dict[type, Callable[..., bytes]] = {}
        self._step_sources: dict[type, str] = {}
        for kind in _FIELDS:
            lays = [self._by_kind[(kind, esc)] for esc in range(1, N_ESC + 1)]
            try:
                self._step_sources[kind], self._step_packers[kind] = _compile_step_packer(kind, lays)
            except _NoFastPathError:  # (listed in fallbacks already): frame by frame through ``encode``
                self._step_packers[kind] = functools.partial(self._pack_step_by_frame, kind)
        self.stats = DecodeStats()

    # ---- introspection (for docs, tests, the plant and the autopilot) -------------------------------
    def frame_id(self, kind: type, esc: int) -> int:
        """Arbitration id of frame class ``kind`` for ESC ``esc`` (1..6)."""
        return self._by_kind[(kind, _check_esc(esc))].frame_id

    def signal_range(self, kind: type, field_name: str) -> tuple[float, float]:
        """(min, max) of a frame field on the wire, from the DBC (same for every ESC)."""
        for fname, _s, _scale, _offset, lo, hi in self._by_kind[(kind, 1)].scaled:
            if fname == field_name:
                return lo, hi
        raise KeyError(f"{kind.__name__} has no scaled wire field {field_name!r}")

    def resolution(self, kind: type, field_name: str) -> float:
        """Wire resolution (DBC scale factor) of a frame field, in its SI unit."""
        for fname, _s, scale, _offset, _lo, _hi in self._by_kind[(kind, 1)].scaled:
            if fname == field_name:
                return scale
        raise KeyError(f"{kind.__name__} has no scaled wire field {field_name!r}")

    def frame_ids(self) -> tuple[int, ...]:
        """All arbitration ids of the bus, ascending."""
        return tuple(sorted(self._layouts))

    @property
    def fallbacks(self) -> dict[int, str]:
        """Frame id -> why that layout runs through cantools instead of the fast path (a copy).

        Empty for the shipped DBC (tested).
        """
        return dict(self._fallbacks)

    def fast_path_source(self, kind: type, esc: int) -> str:
        """The generated Python source of the fast path of ``kind`` for ESC ``esc`` (for review).

        Raises KeyError if that layout has no fast path (see ``fallbacks``).
        """
        fid = self.frame_id(kind, esc)
        if fid not in self._sources:
            raise KeyError(f"{kind.__name__} of ESC {esc} has no fast path: {self._fallbacks[fid]}")
        return self._sources[fid]

    # ---- encode -------------------------------------------------------------------------------------
    def encode(self, frame: EscFrame) -> can.Message:
        """``frame`` -> can.Message (standard id, CAN FD with bit-rate switch, timestamp 0.0).

        Raises ValueError if a value is outside its DBC range (message names the field), TypeError if
        ``frame`` is not an EscCommand / EscStatus / EscElectrical.
        """
        by_esc = self._encoders.get(type(frame))
        enc = None if by_esc is None else by_esc.get(frame.esc)  # type: ignore[union-attr]
        if enc is None:
            raise TypeError(f"cannot encode {frame!r}: expected EscCommand, EscStatus or EscElectrical")
        return enc(frame)

    def pack_step(self, kind: type, step: int, *columns: Sequence[Any], now: float | None = None) -> bytes:
        """The evtol_tcp wire records of one ``kind`` frame per ESC (1..6, in order) for step ``step``: one
        sequence of 6 values per value field of the frame class, in its field order (EscStatus: rotor speeds
        rad/s, powers W, flags; EscCommand: u rad/s^2, armed; EscElectrical: V, A, degC). ``now``: the records'
        timestamp (s; default time.time()).

        Byte for byte ``pack_records([encode(kind(esc, *values, step)) ...], now)`` (tested), with the same
        refusals (ValueError for a value outside its DBC range, NaN, a bad step, flags or armed), but without
        a frame object, a can.Message or a per-frame header: a sender of the same six frames every step
        (the plant's statuses, the autopilot's commands) hands the bytes to ``TcpCanBus.send_records`` /
        ``TcpCanHub.send_local_records``. Generated from the DBC like the frame encoders
        (``step_packer_source``)."""
        packer = self._step_packers.get(kind)
        if packer is None:
            raise TypeError(f"cannot pack {kind!r}: expected EscCommand, EscStatus or EscElectrical")
        if len(columns) != len(_columns(kind)):
            raise TypeError(f"pack_step({kind.__name__}) takes the columns {_columns(kind)}, got {len(columns)}")
        for name, col in zip(_columns(kind), columns, strict=True):
            if len(col) != N_ESC:
                raise ValueError(f"pack_step({kind.__name__}): {name} has {len(col)} values, one per ESC "
                                 f"({N_ESC}) needed")
        return packer(step, *columns, time.time() if now is None else now)

    def _pack_step_by_frame(self, kind: type, step: int, *args: Any) -> bytes:
        *columns, now = args
        names = _columns(kind)
        frames = [self.encode(kind(esc=esc, step=step, **dict(zip(names, values, strict=True))))
                  for esc, values in enumerate(zip(*columns, strict=True), 1)]
        return pack_records(frames, now)

    def step_packer_source(self, kind: type) -> str:
        """The generated source of ``pack_step`` for ``kind`` (for review). KeyError if it runs frame by frame."""
        return self._step_sources[kind]

    # ---- decode -------------------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> EscFrame | None:
        """can.Message -> frame, or None (one ``stats`` counter incremented). Never raises.

        Accepted: a data frame with a standard id of the DBC and exactly the DBC length (classic or
        FD framing alike). Rejected: unknown/extended id, wrong length, remote/error frame, a payload
        that cannot be decoded, or a value outside its DBC range. Bits no signal uses are ignored
        (as cantools does).
        """
        st = self.stats
        try:
            if msg.is_error_frame or msg.is_remote_frame:
                st.not_data_frame += 1
                return None
            entry = None if msg.is_extended_id else self._decoders.get(msg.arbitration_id)
            if entry is None:
                st.unknown_id += 1
                return None
            length, dec, fid = entry
            data = msg.data
            if data is None or len(data) != length:
                st.wrong_length += 1
                return None
            frame = dec(data)
        except Exception:  # noqa: BLE001 - a bad frame must never kill the caller's loop
            frame = None
        if frame is None:
            st.undecodable += 1
            return None
        st.decoded += 1
        by_id = st.by_id
        by_id[fid] = by_id.get(fid, 0) + 1
        return frame
