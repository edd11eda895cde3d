"""MAVLink parameter protocol: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE.

Inputs: the three request messages (through the endpoint's dispatch table) and the ``ParamStore``.
Outputs: PARAM_VALUE (every parameter as MAV_PARAM_TYPE_REAL32; a list transfer is sent in batches of
``GcsConfig.params_per_poll`` per link per poll), STATUSTEXT warnings for refused requests.
State: the PARAM_VALUE queue of each link's list transfer in progress.
Counters: not_for_us, param_sets_accepted, param_sets_refused.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.links import UdpLink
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


def param_value_message(params: ParamStore, index: int) -> mavlink.MAVLink_param_value_message:
    """PARAM_VALUE of parameter ``index``: the value now held, as REAL32."""
    d = params.by_index(index)
    value = float(params.get(d.name))
    return mavlink.MAVLink_param_value_message(
        d.name.encode("ascii"), value, mavlink.MAV_PARAM_TYPE_REAL32, params.count, index
    )


def decode_param_set_value(params: ParamStore, name: str, raw: float, param_type: int) -> tuple[float | None, str]:
    """The value a PARAM_SET of ``name`` means, or (None, reason). The store then checks it against the
    parameter's own declaration (finite, integral for an int parameter, in range), whatever the sender claimed.

    REAL32: the float itself. Integer types: per MAVLink the float's bytes hold the integer (bytewise,
    PX4/QGC/MAVSDK), the bytes the type does not use being zero; some clients C-cast instead (MAVProxy,
    pymavlink scripts). The bytewise reading is taken when those unused bytes are zero and the integer is in
    the parameter's range; otherwise the float itself when it is an integer of the claimed type's range (a
    C-cast integer k != 0 has a bit pattern >= 0x3F800000, a small bytewise integer is a denormal float, so
    within +-2**24 the two never collide); anything else is refused. A non-finite float is refused under every
    type: its bits read as an integer would be a plausible 0 (UINT8/16) or 2143289344 (INT32).
    """
    if param_type == mavlink.MAV_PARAM_TYPE_REAL32:
        return raw, ""
    fmt = PARAM_INT_TYPES.get(param_type)
    if fmt is None:
        return None, f"{name}: param_type {param_type} unsupported"
    if not math.isfinite(raw):
        return None, f"{name}: {raw} is not finite"
    bits = struct.pack("<f", raw)
    size = struct.calcsize(fmt)
    bytewise = float(struct.unpack(fmt, bits[:size])[0])
    d = params.definition(name)
    if bits[size:] == bytes(4 - size) and d.min <= bytewise <= d.max:
        return bytewise, ""
    lo, hi = _INT_RANGE[fmt]
    if raw == int(raw) and lo <= raw <= hi:
        return raw, ""
    return None, f"{name}: {raw:g} is not a {_TYPE_NAMES[param_type]} value"


_INT_RANGE = {"<B": (0, 2**8 - 1), "<b": (-(2**7), 2**7 - 1), "<H": (0, 2**16 - 1), "<h": (-(2**15), 2**15 - 1),
              "<I": (0, 2**32 - 1), "<i": (-(2**31), 2**31 - 1)}
_TYPE_NAMES = {t: mavlink.enums["MAV_PARAM_TYPE"][t].name.removeprefix("MAV_PARAM_TYPE_") for t in PARAM_INT_TYPES}


class ParamProtocol:
    """The parameter-protocol handlers of the endpoint.

    ``statustext(severity, text, link=None)`` and ``broadcast(msg)`` are the endpoint's senders: a
    PARAM_SET's answer goes to every link, so every ground station stays in sync.
    """

    def __init__(
        self,
        params: ParamStore,
        config: GcsConfig,
        stats: GcsStats,
        statustext: Callable[..., None],
        broadcast: Callable[[object], None],
    ) -> None:
        self._params = params
        self._cfg = config
        self._stats = stats
        self._statustext = statustext
        self._broadcast = broadcast
        self._queues: dict[str, deque[int]] = {}

    def on_request_list(self, lk: UdpLink, m) -> None:
        """Start (or restart) the list transfer on ``lk``; it is sent by ``send_batch``."""
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        self._queues[lk.name] = deque(range(self._params.count))

    def send_batch(self, lk: UdpLink) -> None:
        """Send the next ``params_per_poll`` PARAM_VALUE of the list transfer on ``lk``, if any."""
        queue = self._queues.get(lk.name)
        for _ in range(self._cfg.params_per_poll):
            if not queue:
                return
            lk.send(param_value_message(self._params, queue.popleft()))

    def on_request_read(self, lk: UdpLink, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        if m.param_index >= 0:
            if m.param_index >= self._params.count:
                self._statustext(mavlink.MAV_SEVERITY_WARNING,
                                 f"PARAM_REQUEST_READ: no parameter index {m.param_index}", link=lk.name)
                return
            lk.send(param_value_message(self._params, m.param_index))
            return
        name = m.param_id
        if name not in self._params:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"PARAM_REQUEST_READ: unknown parameter {name!r}",
                             link=lk.name)
            return
        lk.send(param_value_message(self._params, self._params.index(name)))

    def on_set(self, lk: UdpLink, m) -> None:
        if not self._cfg.is_target(m.target_system, m.target_component):
            self._stats.not_for_us += 1
            return
        name = m.param_id
        if name not in self._params:
            self._stats.param_sets_refused += 1
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"param rejected: unknown {name!r}")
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
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"param rejected: {text}")
