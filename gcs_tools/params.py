"""Ground-station side of the MAVLink parameter protocol (python -m gcs_tools params ...).

- ``param_list``: PARAM_REQUEST_LIST, collect PARAM_VALUE by ``param_index``; the transfer is complete
  when every index 0..param_count-1 has arrived with one consistent ``param_count``. When the stream goes
  quiet (``idle_s``) with indices missing, each missing index is asked for with PARAM_REQUEST_READ (by
  index), for a bounded number of rounds, as QGroundControl and MAVProxy do.
- ``param_get``: PARAM_REQUEST_READ by name, resent every ``resend_s``; an unknown name is answered by
  the autopilot with a STATUSTEXT only, which ends the wait at once.
- ``param_set``: read the old value, send PARAM_SET (REAL32: the autopilot holds every parameter as a
  float32, docs/gcs.md §6), wait for the echoed PARAM_VALUE. The set took effect when the echo carries the
  float32 of what was sent; a refused set echoes the old value, and the STATUSTEXT saying why
  ("param rejected: ...") is reported with it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from gcs_tools.commands import Session, ToolError
from gcs_tools.link import mavlink

__all__ = ["ParamValue", "ParamSetResult", "param_list", "param_get", "param_set", "to_float32", "format_value",
           "check_name"]

MAX_NAME = 16


def to_float32(x: float) -> float:
    """The float32 the wire carries for ``x`` (NaN stays NaN; overflow becomes +-inf)."""
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


def format_value(v: float) -> str:
    """Shortest text that reads back as the same float32 ('0.01', '20', '4e+08')."""
    if math.isnan(v) or math.isinf(v):
        return str(v)
    if v == int(v) and abs(v) < 1e7:
        return str(int(v))
    for digits in range(6, 10):
        s = f"{v:.{digits}g}"
        if to_float32(float(s)) == to_float32(v):
            return s
    return repr(v)


def check_name(name: str) -> str:
    """A parameter name as MAVLink carries it: 1..16 printable ASCII characters."""
    if not name or len(name) > MAX_NAME or not name.isascii() or not name.isprintable():
        raise ToolError(f"bad parameter name {name!r}: 1..{MAX_NAME} ASCII characters")
    return name


@dataclass(frozen=True)
class ParamValue:
    name: str
    value: float
    param_type: int
    index: int
    count: int


def _pv(m) -> ParamValue:
    return ParamValue(m.param_id, float(m.param_value), m.param_type, m.param_index, m.param_count)


def param_list(session: Session, timeout_s: float, *, idle_s: float = 1.0, rounds: int = 3) -> list[ParamValue]:
    """Every parameter, in index order; ToolError if the list is not complete within ``timeout_s``."""
    link = session.link
    tsys, tcomp = session.target
    got: dict[int, ParamValue] = {}
    counts: set[int] = set()

    def on_value(m) -> None:
        if m.get_srcSystem() != tsys or m.param_index < 0 or m.param_index >= 0xFFFF:
            return
        got[m.param_index] = _pv(m)
        counts.add(m.param_count)

    link.add_handler("PARAM_VALUE", on_value)
    try:
        return _collect(session, timeout_s, idle_s, rounds, got, counts)
    finally:
        link.remove_handler("PARAM_VALUE", on_value)


def _collect(session: Session, timeout_s: float, idle_s: float, rounds: int, got: dict[int, ParamValue],
             counts: set[int]) -> list[ParamValue]:
    link = session.link
    tsys, tcomp = session.target
    t0 = link.clock()
    deadline = t0 + timeout_s
    link.send(mavlink.MAVLink_param_request_list_message(tsys, tcomp))

    def complete() -> bool:
        return len(counts) == 1 and len(got) == next(iter(counts)) and all(i in got for i in range(len(got)))

    rounds_done = 0
    while not complete() and link.clock() < deadline:
        n_before = len(got)
        link.run_for(min(idle_s, max(0.0, deadline - link.clock())), until=complete)
        if complete() or len(got) > n_before:
            continue  # still arriving
        if not counts:
            if rounds_done >= rounds:
                break
            link.send(mavlink.MAVLink_param_request_list_message(tsys, tcomp))
            rounds_done += 1
            continue
        if rounds_done >= rounds:
            break
        count = max(counts)
        for i in (i for i in range(count) if i not in got):
            link.send(mavlink.MAVLink_param_request_read_message(tsys, tcomp, b"", i))
        rounds_done += 1
    if not counts:
        raise ToolError(f"no PARAM_VALUE within {timeout_s:g} s")
    if len(counts) != 1:
        raise ToolError(f"inconsistent param_count in the answers: {sorted(counts)}")
    count = next(iter(counts))
    missing = [i for i in range(count) if i not in got]
    if missing:
        raise ToolError(f"parameter list incomplete after {timeout_s:g} s: {len(missing)} of {count} missing "
                          f"(indices {missing[:10]}{' ...' if len(missing) > 10 else ''})")
    names = [got[i].name for i in range(count)]
    if len(set(names)) != count:
        raise ToolError("parameter list has duplicate names")
    return [got[i] for i in range(count)]


def _wait_value(session: Session, name: str, send, timeout_s: float, resend_s: float, mark: int,
                stop_on_text: str | None) -> ParamValue | None:
    """Send (and resend every ``resend_s``) until a PARAM_VALUE for ``name`` arrives, or a STATUSTEXT
    containing ``stop_on_text`` and the name says it will not (None), or ``timeout_s`` passes (None)."""
    link = session.link
    tsys = session.target[0]
    found: list[ParamValue] = []

    def on_value(m) -> None:
        if m.param_id == name and m.get_srcSystem() == tsys:
            found.append(_pv(m))

    def done() -> bool:
        return bool(found) or (stop_on_text is not None and any(
            stop_on_text in t.text and name in t.text for t in link.texts_since(mark)))

    link.add_handler("PARAM_VALUE", on_value)
    try:
        deadline = link.clock() + timeout_s
        while not done() and link.clock() < deadline:
            send()
            link.run_for(min(resend_s, max(0.0, deadline - link.clock())), until=done)
    finally:
        link.remove_handler("PARAM_VALUE", on_value)
    return found[0] if found else None


def param_get(session: Session, name: str, timeout_s: float, resend_s: float = 1.0) -> ParamValue:
    """One parameter by name; ToolError if it is unknown or does not come."""
    check_name(name)
    link = session.link
    tsys, tcomp = session.target
    mark = link.text_count
    pv = _wait_value(session, name, lambda: link.send(mavlink.MAVLink_param_request_read_message(
        tsys, tcomp, name.encode(), -1)), timeout_s, resend_s, mark, "unknown parameter")
    if pv is None:
        why = [t.text for t in link.texts_since(mark) if name in t.text]
        raise ToolError(f"{name}: " + (why[0] if why else f"no PARAM_VALUE within {timeout_s:g} s"))
    return pv


@dataclass(frozen=True)
class ParamSetResult:
    name: str
    requested: float
    old: float
    now: float
    accepted: bool
    reason: str


def param_set(session: Session, name: str, value: float, timeout_s: float, resend_s: float = 1.0,
              settle_s: float = 0.5) -> ParamSetResult:
    """Set a parameter (REAL32) and confirm it from the echo; a refusal is returned, not raised.

    Accepted: an echo carries the float32 of ``value``. Refused: a 'param rejected' STATUSTEXT naming it,
    or only old-value echoes for ``settle_s`` after the first one (a late answer to our read could carry
    the old value too, so one old echo alone does not decide)."""
    check_name(name)
    link = session.link
    tsys, tcomp = session.target
    t_end = link.clock() + timeout_s
    old = param_get(session, name, timeout_s, resend_s)
    mark = link.text_count
    wire = to_float32(value)
    echoes: list[ParamValue] = []

    def on_value(m) -> None:
        if m.param_id == name and m.get_srcSystem() == tsys:
            echoes.append(_pv(m))

    link.add_handler("PARAM_VALUE", on_value)
    try:
        return _confirm_set(session, name, value, wire, old, echoes, mark, t_end, resend_s, settle_s)
    finally:
        link.remove_handler("PARAM_VALUE", on_value)


def _confirm_set(session: Session, name: str, value: float, wire: float, old: ParamValue, echoes: list[ParamValue],
                 mark: int, t_end: float, resend_s: float, settle_s: float) -> ParamSetResult:
    link = session.link
    tsys, tcomp = session.target

    def matched() -> bool:
        return not math.isnan(wire) and any(to_float32(e.value) == wire for e in echoes)

    def rejected() -> bool:
        return any("rejected" in t.text and name in t.text for t in link.texts_since(mark))

    first_echo: list[float] = []

    def decided() -> bool:
        if matched() or rejected():
            return True
        if echoes and not first_echo:
            first_echo.append(link.clock())
        return bool(first_echo) and link.clock() - first_echo[0] >= settle_s

    while not decided() and link.clock() < t_end:
        if not echoes:
            link.send(mavlink.MAVLink_param_set_message(tsys, tcomp, name.encode(), wire,
                                                        mavlink.MAV_PARAM_TYPE_REAL32))
        link.run_for(min(resend_s, max(0.0, t_end - link.clock())), until=decided)
    if matched():
        return ParamSetResult(name, value, old.value, wire, True, "")
    if not echoes and not rejected():
        raise ToolError(f"{name}: no PARAM_VALUE echo to the set")
    texts = [t.text for t in link.texts_since(mark) if name in t.text]
    now = echoes[-1].value if echoes else old.value
    return ParamSetResult(name, value, old.value, now, False,
                          texts[0] if texts else "the vehicle echoed a different value")
