"""MAVLink parameter protocol: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE.

Inputs: the three request messages (through the endpoint's dispatch table) and the ``ParamStore``.
Outputs: PARAM_VALUE (every parameter as MAV_PARAM_TYPE_REAL32; a list transfer is sent to the ground
station that asked, in batches of ``GcsConfig.params_per_poll`` per poll; the value held after a PARAM_SET
to every ground station), STATUSTEXT warnings for refused requests (to the sender only, rate-limited by the
endpoint; a parameter name we do not know is never echoed as sent: ``printable_name``).
Control: a PARAM_SET goes through ``gate(sender)`` first (only the controlling ground station sets).
State: the PARAM_VALUE queue of each ground station's list transfer in progress.
Counters: not_for_us, param_sets_accepted, param_sets_refused.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.links import Sender
from autopilot.params import ParamStore

PARAM_INT_TYPES = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}
"""struct formats of the integer MAV_PARAM_TYPEs a PARAM_SET may carry."""
WIRE_PARAM_TYPE = mavlink.MAV_PARAM_TYPE_REAL32
"""The MAV_PARAM_TYPE every PARAM_VALUE carries, int parameters included (docs/gcs.md section 6); the component
metadata (``component_metadata``) declares the same type."""


def param_value_message(params: ParamStore, index: int) -> mavlink.MAVLink_param_value_message:
    """PARAM_VALUE of parameter ``index``: the value now held, as REAL32 (``WIRE_PARAM_TYPE``)."""
    d = params.by_index(index)
    value = float(params.get(d.name))
    return mavlink.MAVLink_param_value_message(
        d.name.encode("ascii"), value, WIRE_PARAM_TYPE, params.count, index
    )


def decode_param_set_value(params: ParamStore, name: str, raw: float, param_type: int) -> tuple[float | None, str]:
    """The value a PARAM_SET of ``name`` means, or (None, reason). The store then checks it against the
    parameter's own declaration (finite, integral for an int parameter, in range), whatever the sender claimed.

    REAL32: the float itself. Integer types: per MAVLink the float's bytes hold the integer (bytewise,
    PX4/QGC/MAVSDK), the bytes the type does not use being zero; some clients C-cast instead (MAVProxy,
    pymavlink scripts). The bytewise reading is taken when those unused bytes are zero, the integer is in
    the parameter's range, and either the parameter is an int one or the float is a denormal: a float
    parameter is never read off a normal float's bits (any float's bits are some INT32). Otherwise the
    float itself when it is an integer of the claimed type's range (a C-cast integer k != 0 has a bit
    pattern >= 0x3F800000, a small bytewise integer is a denormal float, so within +-2**24 the two never
    collide); anything else is refused. A non-finite float is refused under every type: its bits read as
    an integer would be a plausible 0 (UINT8/16) or 2143289344 (INT32).
    """
    if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return raw, ""
    fmt = PARAM_INT_TYPES.get(param_type)
    if fmt is None:
        return None, f"{name}: param_type {param_type} unsupported"
    if not math.isfinite(raw):
        return None, f"{name}: {raw} is not finite"
    d = params.definition(name)
    if d.kind == "int" or abs(raw) < _FLT_MIN_NORMAL:
        # Bytewise for an int parameter, or when the float is a denormal (the bits of an integer below
        # 2**23: no value a client means as a float). Never a normal float's bits for a float parameter:
        # every float is some INT32 (1e30 -> 1900671690, inside the MPC_Q_* weights' range).
        bits = struct.pack("<f", raw)
        size = struct.calcsize(fmt)
        bytewise = float(struct.unpack(fmt, bits[:size])[0])
        if bits[size:] == bytes(4 - size) and d.min <= bytewise <= d.max:
            return bytewise, ""
    lo, hi = _INT_RANGE[fmt]
    if raw == int(raw) and lo <= raw <= hi:
        return raw, ""
    return None, f"{name}: {raw:g} is not a {_TYPE_NAMES[param_type]} value"


_FLT_MIN_NORMAL = 1.1754943508222875e-38  # the smallest normal float32

_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_")


def printable_name(name: object) -> str:
    """A client's parameter name as we may print it: at most 16 characters (the field's size), every character
    outside A-Z a-z 0-9 _ shown as '?', so a refusal text never carries a client's text verbatim."""
    text = name if isinstance(name, str) else bytes(name or b"").decode("ascii", errors="replace")
    return "".join(c if c in _NAME_CHARS else "?" for c in text[:16])


_INT_RANGE = {"<B": (0, 2**8 - 1), "<b": (-(2**7), 2**7 - 1), "<H": (0, 2**16 - 1), "<h": (-(2**15), 2**15 - 1),
              "<I": (0, 2**32 - 1), "<i": (-(2**31), 2**31 - 1)}
_TYPE_NAMES = {t: mavlink.enums["MAV_PARAM_TYPE"][t].name.removeprefix("MAV_PARAM_TYPE_") for t in PARAM_INT_TYPES}


class ParamProtocol:
    """The parameter-protocol handlers of the endpoint.

    ``refusal(sender, text)`` (a rate-limited text to one ground station) and ``broadcast(msg)`` (to every
    ground station) are the endpoint's senders: a PARAM_SET's answer goes to every ground station, so every one
    stays in sync; ``gate(sender) -> bool`` says whether a PARAM_SET from ``sender`` may go on.
    """

    def __init__(
        self,
        params: ParamStore,
        config: GcsConfig,
        stats: GcsStats,
        refusal: Callable[..., None],
        broadcast: Callable[[object], None],
        gate: Callable[[Sender], bool] | None = None,
    ) -> None:
        self._params = params
        self._cfg = config
        self._stats = stats
        self._refusal = refusal
        self._broadcast = broadcast
        self._gate = gate or (lambda sender: True)
        self._queues: dict[tuple, tuple[Sender, deque[int]]] = {}

    def on_request_list(self, lk: Sender, m) -> None:
        """Start (or restart) the list transfer to ``lk``; it is sent by ``send_batches``."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        self._queues[lk.peer] = (lk, deque(range(self._params.count)))
        while len(self._queues) > 4 * self._cfg.max_peers:  # bounded: the oldest transfer is dropped
            self._queues.pop(next(iter(self._queues)))

    def send_batches(self) -> None:
        """Send the next ``params_per_poll`` PARAM_VALUE of every list transfer in progress."""
        for key in list(self._queues):
            sender, queue = self._queues[key]
            for _ in range(self._cfg.params_per_poll):
                if not queue:
                    break
                sender.send(param_value_message(self._params, queue.popleft()))
            if not queue:
                del self._queues[key]

    def on_request_read(self, lk: Sender, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        if m.param_index >= 0:
            if m.param_index >= self._params.count:
                self._refusal(lk, f"PARAM_REQUEST_READ: no parameter index {m.param_index}")
                return
            lk.send(param_value_message(self._params, m.param_index))
            return
        name = m.param_id
        if name not in self._params:
            self._refusal(lk, f"PARAM_REQUEST_READ: unknown parameter '{printable_name(name)}'")
            return
        lk.send(param_value_message(self._params, self._params.index(name)))

    def on_set(self, lk: Sender, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        name = m.param_id
        if name not in self._params:
            self._stats.param_sets_refused += 1
            self._refusal(lk, f"param rejected: unknown '{printable_name(name)}'")
            return
        if not self._gate(lk):
            self._stats.param_sets_refused += 1
            lk.send(param_value_message(self._params, self._params.index(name)))  # the value stays
            return
        value, reason = decode_param_set_value(self._params, name, m.param_value, m.param_type)
        if value is None:
            result_ok, text = False, reason
        else:
            result = self._params.set(name, value)
            result_ok, text = result.ok, result.reason
        if result_ok:
            self._stats.param_sets_accepted += 1
        else:
            self._stats.param_sets_refused += 1
        # Broadcast the value now held (new on success, old on refusal) so every GCS stays in sync.
        self._broadcast(param_value_message(self._params, self._params.index(name)))
        if not result_ok:
            self._refusal(lk, f"param rejected: {text}")
