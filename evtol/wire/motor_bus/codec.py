"""Motor-bus codec: typed ESC frames <-> python-can messages, through the one DBC file.

The layout of every frame (ids, bit positions, scaling, ranges, cycle times) lives only in
``evtol/wire/motor_bus.dbc``; this module loads it once (``importlib.resources``, package
``evtol.wire``) and reads ids, signal ranges and lengths from it. Nothing here repeats a bit
position or a scale factor: ``MotorBusCodec`` generates each frame's encoder and decoder from the
loaded DBC's signals (shifts and masks on the payload as one little-endian integer, cantools'
scaling formula; the layouts and the generated code are ``codegen``'s) and falls back to cantools for any
layout that cannot be done exactly that way.

Inputs/outputs:
- ``MotorBusCodec.encode(frame) -> can.Message``: raises ``ValueError`` for a value outside the DBC
  range (frames are finite by construction), ``TypeError`` for a non-frame. Never sends NaN.
- ``MotorBusCodec.decode(msg) -> frame | None``: never raises; a rejected message increments one
  counter of ``codec.stats`` (``DecodeStats``).
- ``MotorBusCodec.fallbacks -> {frame id: reason}``: layouts on the cantools path (none for the
  shipped DBC); ``MotorBusCodec.fast_path_source(kind, esc) -> str``: the generated code, for review.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, Final

import can
import cantools
from cantools.database.can import Database

from evtol.messages import N_ROTORS as N_ESC
from evtol.wire.can_tcp.record import pack_records
from evtol.wire.motor_bus.codegen import (  # noqa: F401  (the id bases: re-exported, evtol.wire.motor_bus)
    _BIT_FIELDS,
    _FIELDS,
    COMMAND_ID_BASE,
    ELECTRICAL_ID_BASE,
    STATUS_ID_BASE,
    _build_layouts,
    _columns,
    _compile_fast_path,
    _compile_step_packer,
    _Layout,
    _NoFastPathError,
    _range_error,
)
from evtol.wire.motor_bus.frames import STEP_MODULUS, EscCommand, EscElectrical, EscFrame, EscStatus, _check_esc

DBC_RESOURCE: Final = "motor_bus.dbc"


# ---- the DBC ------------------------------------------------------------------------------------
@functools.cache
def load_database() -> Database:
    """The motor-bus DBC, parsed once per process (cached). Strict cantools checks on load."""
    text = resources.files("evtol.wire").joinpath(DBC_RESOURCE).read_text(encoding="utf-8")
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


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
    integer: shifts, masks, sign extension; see ``evtol.wire.motor_bus.codegen``), with cantools'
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
