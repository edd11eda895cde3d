"""The hub owner's participant as a python-can bus: ``HubLocalBus`` (``TcpCanHub.local_bus()``).

The plant talks to the motor bus through this object like any python-can bus, but it has no socket:
it is a thin adapter over the hub's local-participant methods (``send_local``, ``send_local_many``,
``recv_local``, ``recv_local_batch``; ``evtol.wire.can_tcp.hub``). It keeps no frames of its own
(python-can's software filters aside): the hub stays the only queue and the plant's loop the only clock.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:  # the hub constructs this bus; importing it at run time would be a cycle
    from evtol.wire.can_tcp.hub import TcpCanHub


class HubLocalBus(can.BusABC):
    """The hub owner's participant as a python-can bus (``TcpCanHub.local_bus()``).

    ``recv(timeout)`` drives the hub (``poll``) until a frame arrives or the timeout passes, so the
    plant's loop stays the only clock. ``send`` is non-blocking. ``shutdown`` does not close the hub.
    """

    _can_protocol = can.CanProtocol.CAN_FD

    def __init__(self, hub: TcpCanHub, **kwargs: Any) -> None:
        self._hub = hub
        self.channel_info = f"evtol_tcp hub local endpoint {hub.channel}"
        super().__init__(channel=hub.channel, **kwargs)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        try:
            self._hub.send_local(msg)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send {msg!r}: {exc}") from None

    def send_batch(self, msgs: Iterable[can.Message], timeout: float | None = None,
                   mark: int | None = None) -> None:
        """Send several frames with one write per client (fast path; same order as ``msgs``);
        ``mark``: then a MARK record for that step to the authenticated clients (``TcpCanHub.send_local_many``)."""
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        try:
            self._hub.send_local_many(msgs, mark)
        except ValueError as exc:
            raise can.CanOperationError(f"cannot send batch: {exc}") from None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        return self._hub.recv_local(timeout), False

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """Every frame queued now, polling the hub up to ``timeout`` for the first (fast path).

        Returns [] on timeout. Software filters apply as in ``recv``.
        """
        if self._is_shutdown:
            raise can.CanOperationError("local bus is shut down")
        out = self._hub.recv_local_batch(timeout)
        if self._filters:
            out = [m for m in out if self._matches_filters(m)]
        return out
