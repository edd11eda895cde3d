"""The motor-bus layouts read from the DBC, and the Python code generated from them (for ``codec``).

``build_layouts(db)`` reads, for every ESC message of the loaded DBC, its id, length, FD flag and the start bit,
length, byte order, signedness, scale, offset and range of each signal the frame classes map (``_FIELDS``,
``_BIT_FIELDS``), checking the ids against the bases below. From a layout, ``_compile_fast_path`` generates one
frame's ``encode(frame) -> can.Message`` and ``decode(data) -> frame | None`` and ``_compile_step_packer`` one
step's ``pack(step, *columns, now) -> bytes`` (the records of one frame per ESC); both raise
``_NoFastPathError`` (with the reason) for a layout they cannot represent exactly, which then keeps the cantools
path (``codec._cantools_path``). Only numbers read from the DBC, as exact literals, and the frame classes' field
names go into the generated source; ``MotorBusCodec.fast_path_source`` / ``step_packer_source`` show it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import can
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from evtol.messages import N_ROTORS as N_ESC
from evtol.wire.can_tcp.record import FixedRecords, new_message
from evtol.wire.motor_bus.frames import EscCommand, EscElectrical, EscFrame, EscStatus

# Frame-id bases. The DBC is the authority: ``_Layout`` checks these against it at load time.
COMMAND_ID_BASE: Final = 0x100
STATUS_ID_BASE: Final = 0x200
ELECTRICAL_ID_BASE: Final = 0x210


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
