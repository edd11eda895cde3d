"""Many ground stations on one link: who hears the telemetry, who flies, and how much of a poll each gets.

- ``Destination``: one address a link sends to, with its own MAVLink encoder (so each ground station sees
  its own unbroken sequence numbers and signing timestamps) and its own stream schedule (a
  SET_MESSAGE_INTERVAL from one ground station changes what that one receives, not what the others do).
- ``PeerTable``: the destinations of one link: the configured default remote (always, never expires:
  a listen-only ground station on 14550 always hears the vehicle) plus up to ``max_peers`` ground stations
  heard from within ``timeout_s`` (monotonic wall-clock seconds). When the table is full a new peer takes the
  place of the one heard from least recently, never the controlling one's.
- ``ControlArbiter``: the controlling ground station. The first peer to send a flight-changing message
  (arm, disarm, takeoff, land, mode, failure injection, PARAM_SET, SETUP_SIGNING) takes control; another
  peer's flight-changing messages are refused until the controller has been silent for ``timeout_s``
  (monotonic seconds; any valid message counts as not silent) or has released control, or until the other
  peer takes over deliberately (CHANGE_OPERATOR_CONTROL with control_request 0).
- ``RateLimiter``: token buckets per key (refusal texts per peer), a bounded number of keys.

Pure state machines: every method takes the time (seconds) it needs; no clock, no socket.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

PeerId = tuple[str, str, int]
"""(link name, host, port): a ground station as the vehicle tells them apart."""


def peer_label(peer: PeerId) -> str:
    """'127.0.0.1:14550' (the link name is left out: it is in the context)."""
    return f"{peer[1]}:{peer[2]}"


@dataclass
class Destination:
    """One address a link sends to: its encoder (any object with ``send(msg)``), its stream schedule
    (msg id -> interval override us, -1 disabled; msg id -> next due sim time us) and when it was last
    heard from (monotonic s; None for the default remote until a ground station speaks from it)."""

    addr: tuple[str, int]
    mav: object
    is_default: bool = False
    last_heard_s: float | None = None
    interval_override_us: dict[int, int] = field(default_factory=dict)
    next_due_us: dict[int, int] = field(default_factory=dict)


class PeerTable:
    """The destinations of one link (see the module docstring).

    ``make_encoder(addr)`` builds a destination's encoder. ``pinned(addr)`` says whether an address must not be
    evicted (the controlling ground station).
    """

    def __init__(self, default_addr: tuple[str, int], make_encoder: Callable[[tuple[str, int]], object],
                 max_peers: int, timeout_s: float) -> None:
        if max_peers < 1:
            raise ValueError("max_peers must be >= 1")
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError("peer timeout must be > 0 s")
        self._make = make_encoder
        self.max_peers = max_peers
        self.timeout_s = timeout_s
        self.default = Destination(default_addr, make_encoder(default_addr), is_default=True)
        self._peers: OrderedDict[tuple[str, int], Destination] = OrderedDict()  # least recently heard first
        self.evictions = 0
        self.expirations = 0
        self.last_heard: Destination | None = None

    def heard(self, addr: tuple[str, int], now_s: float, pinned: Callable[[tuple[str, int]], bool]) -> Destination:
        """Record a valid message from ``addr`` at ``now_s``; returns its destination (created if new)."""
        if addr == self.default.addr:
            d = self.default
        else:
            d = self._peers.pop(addr, None)
            if d is None:
                if len(self._peers) >= self.max_peers:
                    victim = next((a for a in self._peers if not pinned(a)), None)
                    if victim is not None:
                        self._peers.pop(victim)
                        self.evictions += 1
                d = Destination(addr, self._make(addr))
            self._peers[addr] = d
        d.last_heard_s = now_s
        self.last_heard = d
        return d

    def expire(self, now_s: float, pinned: Callable[[tuple[str, int]], bool]) -> None:
        """Drop the peers silent for longer than ``timeout_s`` (never the default, never a pinned one)."""
        for addr in [a for a, d in self._peers.items()
                     if now_s - (d.last_heard_s or 0.0) > self.timeout_s and not pinned(a)]:
            d = self._peers.pop(addr)
            self.expirations += 1
            if self.last_heard is d:
                self.last_heard = None

    def get(self, addr: tuple[str, int]) -> Destination | None:
        return self.default if addr == self.default.addr else self._peers.get(addr)

    def destinations(self) -> Iterator[Destination]:
        """The default remote, then every live peer."""
        yield self.default
        yield from self._peers.values()

    @property
    def peer_count(self) -> int:
        return len(self._peers)

    def current(self) -> Destination:
        """The ground station heard from last (still live), else the default remote."""
        return self.last_heard if self.last_heard is not None else self.default


class ControlArbiter:
    """Which ground station flies (see the module docstring). ``timeout_s``: monotonic seconds of silence
    after which the controlling ground station loses control."""

    def __init__(self, timeout_s: float) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError("control timeout must be > 0 s")
        self.timeout_s = timeout_s
        self.controller: PeerId | None = None  # the last ground station to have had control
        self._last_heard_s = -math.inf
        self._released = False
        self.handovers = 0

    def heard(self, peer: PeerId, now_s: float) -> None:
        """Any valid message from ``peer``: the controller is not silent."""
        if peer == self.controller and not self._released:
            self._last_heard_s = now_s

    def active(self, now_s: float) -> PeerId | None:
        """The controlling ground station now (None: nobody, it released control, or it has been silent too
        long)."""
        if self.controller is None or self._released or now_s - self._last_heard_s > self.timeout_s:
            return None
        return self.controller

    def is_controller(self, peer: PeerId, now_s: float) -> bool:
        return self.active(now_s) == peer

    def request(self, peer: PeerId, now_s: float) -> tuple[bool, str]:
        """A flight-changing message from ``peer``: (allowed, text). ``text`` is non-empty when control
        passes from one ground station to another (for every ground station) or when it is refused (for
        the sender)."""
        active = self.active(now_s)
        if active == peer:
            self._last_heard_s = now_s
            return True, ""
        if active is None:
            # Taking control of a vehicle nobody controlled is silent (one ground station sees what it saw
            # before); a hand-over from a ground station that fell silent is told to every one.
            previous, why = self.controller, "released" if self._released else "silent"
            self._take(peer, now_s)
            if previous is None or previous == peer:
                return True, ""
            return True, f"pilot: GCS {peer_label(peer)} has control ({peer_label(previous)} {why})"
        return False, "denied: another GCS has control"

    def take_over(self, peer: PeerId, now_s: float) -> str:
        """A deliberate take-over (CHANGE_OPERATOR_CONTROL request): ``peer`` controls from now; the text for
        every ground station."""
        previous = self.active(now_s)
        self._take(peer, now_s)
        if previous is None or previous == peer:
            return f"pilot: GCS {peer_label(peer)} has control"
        return f"pilot: GCS {peer_label(peer)} took over from {peer_label(previous)}"

    def release(self, peer: PeerId, now_s: float) -> bool:
        """``peer`` gives up control (silently: whoever takes it next is announced); False if it did not have it."""
        if self.active(now_s) != peer:
            return False
        self._released = True
        return True

    def _take(self, peer: PeerId, now_s: float) -> None:
        if self.controller is not None and self.controller != peer:
            self.handovers += 1
        self.controller = peer
        self._released = False
        self._last_heard_s = now_s


class RateLimiter:
    """Token buckets per key: ``burst`` events at once, then ``rate_per_s`` (monotonic seconds). At most
    ``max_keys`` keys are kept (the oldest is forgotten), so a flood of new keys costs bounded memory."""

    def __init__(self, rate_per_s: float, burst: int, max_keys: int = 64) -> None:
        if not (rate_per_s > 0 and burst >= 1 and max_keys >= 1):
            raise ValueError("rate_per_s > 0, burst >= 1 and max_keys >= 1 are required")
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_keys = max_keys
        self._buckets: OrderedDict[object, tuple[float, float]] = OrderedDict()
        self.suppressed = 0

    def allow(self, key: object, now_s: float) -> bool:
        tokens, t = self._buckets.pop(key, (float(self.burst), now_s))
        tokens = min(float(self.burst), tokens + max(0.0, now_s - t) * self.rate_per_s)
        ok = tokens >= 1.0
        if ok:
            tokens -= 1.0
        else:
            self.suppressed += 1
        self._buckets[key] = (tokens, now_s)
        while len(self._buckets) > self.max_keys:
            self._buckets.popitem(last=False)
        return ok
