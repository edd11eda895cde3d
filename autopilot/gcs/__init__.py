"""MAVLink 2 ground-station endpoint of the autopilot (PX4 conventions), driven by the autopilot loop.

Inputs: UDP datagrams from ground stations and API clients; ``VehicleTelemetry`` snapshots from a
``VehicleAPI``; the ``ParamStore``; the sim time ``now_s`` passed to ``poll``.
Outputs: HEARTBEAT, telemetry streams and the vehicle's STATUSTEXT to every ground station of every link;
command acknowledgements, PARAM_VALUE, mission-protocol answers, COMPONENT_METADATA, MAVLink FTP replies (the
component metadata files) and refusal texts to the ground station that asked; calls to ``VehicleAPI`` for
commands (flight-changing ones only from the controlling ground station).

Links (PX4 SITL's ports, px4-rc.mavlink): "gcs" bound on 127.0.0.1:18570 sending to 127.0.0.1:14550
(QGroundControl, MAVProxy), "api" bound on 127.0.0.1:14580 sending to 127.0.0.1:14540 (MAVSDK,
scripts). Each link sends to its default remote always and to every ground station heard from in the last
few seconds (``peers``), each with its own sequence numbers and stream rates. Loopback only unless
``GcsConfig.allow_non_loopback`` (the CLI allows it only with signing, ``cli``); multicast and broadcast
addresses are always refused. MAVLink 2 signing with ``GcsConfig.signing_key`` (``signing``).

Non-blocking: ``poll(now_s)`` reads what is pending (bounded per poll), dispatches each message
through a table (message type -> handler, each guarded: an exception is counted, the link lives on),
expires pending commands, sends a bounded number of PARAM_VALUE of any list transfer in progress, and
sends the telemetry streams that are due at their rates in sim time. Nothing here reads the wall
clock, so a test drives time explicitly and every run is deterministic.

Encoding and decoding use pymavlink's generated MAVLink 2 classes (the ardupilotmega dialect, a
superset of common that also holds ESC_TELEMETRY_1_TO_4/5_TO_8, and for PROTOCOL_VERSION and
COMPONENT_METADATA, which pymavlink 2.4.50 does not define, one-message dialects generated here with pymavlink's
mavgen); the sockets are ours because no mavutil connection binds a fixed local port and sends to a default
remote before a client appears.

Modules (split as PX4 splits its mavlink module):

- ``links``: ``LinkConfig``, ``GCS_LINK``, ``API_LINK``, the address rules, ``UdpLink`` (socket, parser and
  destinations), ``Sender`` (who a message came from, as handlers see it).
- ``peers``: the destinations of a link, the controlling ground station, the refusal-text rate limit.
- ``signing``: the key and its file, what may stay unsigned, pymavlink's signing with a fix, SETUP_SIGNING.
- ``cli``: the ground-station options of ``python -m autopilot`` and the remote-bind policy.
- ``config``: ``GcsConfig`` (validated settings) and ``GcsStats`` (the counters).
- ``endpoint``: ``GcsEndpoint``: poll loop, receiver and dispatch table, sequence tracking and the stream
  commands (message intervals, REQUEST_MESSAGE).
- ``stream_schedule``: ``StreamScheduler``: which stream is due on which destination, the telemetry
  snapshot of the poll, the heartbeat on a state change, building and sending the due streams.
- ``param_protocol``: PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET, PARAM_VALUE batching.
- ``command_protocol``: COMMAND_LONG / COMMAND_INT / SET_MODE, the vehicle commands, ACKs, pending commands,
  AUTOPILOT_VERSION and PROTOCOL_VERSION.
- ``dialect``: PROTOCOL_VERSION (300) and COMPONENT_METADATA (397): their XML, pymavlink's mavgen output for
  each, the regeneration (``python -m autopilot.gcs.dialect``) and ``decode_protocol_version`` /
  ``decode_component_metadata`` for frames an ardupilotmega parser cannot read.
- ``component_metadata``: the general and parameter metadata files made from the parameter declarations at
  start-up, their CRC32 and ``mftp://`` URIs, the COMPONENT_METADATA message (pure).
- ``ftp``: the read-only MAVLink FTP server of those files (sessions, reads, bursts, NAKs; pure).
- ``mission_ftp``: the empty mission protocol.
- ``streams``: the stream table and the message builders (pure functions of a snapshot and the time).
- ``statustext``: STATUSTEXT chunking and encoding, the state-change texts.

See docs/gcs.md for the message list, the commands, the parameter encoding and client set-up.
"""

from __future__ import annotations

from autopilot.gcs.command_protocol import PX4_FORCE_MAGIC
from autopilot.gcs.config import GcsConfig, GcsStats
from autopilot.gcs.endpoint import GcsEndpoint
from autopilot.gcs.links import API_LINK, GCS_LINK, LinkConfig
from autopilot.gcs.statustext import statustext_chunks
from autopilot.gcs.streams import EARTH_RADIUS_M, STREAM_RATE_PARAMS, ned_to_global

__all__ = [
    "LinkConfig",
    "GcsConfig",
    "GcsStats",
    "GcsEndpoint",
    "GCS_LINK",
    "API_LINK",
    "PX4_FORCE_MAGIC",
    "EARTH_RADIUS_M",
    "STREAM_RATE_PARAMS",
    "ned_to_global",
]

_statustext_chunks = statustext_chunks  # the name tests/test_gcs_endpoint.py imports (was private in gcs.py)
