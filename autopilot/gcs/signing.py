"""MAVLink 2 message signing: the key, its file, the accept rule, and pymavlink's signing with one fix.

The signing itself is pymavlink's (``MAVLink.signing``: SHA-256 over key + packet, 48-bit timestamp in
10 us units since 2015-01-01, per-stream replay check on (link id, system id, component id)); this module
only feeds it and decides what it does not:

- ``SigningKey``: 32 bytes, validated; its ``repr``/``str`` never show it (so a log line cannot).
- ``load_key_file(path)``: a key file is either exactly 32 raw bytes, or one line of text, the passphrase,
  hashed with SHA-256 as MAVProxy's ``signing setup`` / ``signing key`` does (so the same passphrase works
  in both). The file must be a regular file readable by us and by nobody else (mode ``0600`` or ``0400``).
  Every problem is a ``SigningKeyError`` with one line that never contains the key.
- ``ALLOWED_UNSIGNED``: the messages accepted unsigned while signing is on (HEARTBEAT, RADIO_STATUS and
  RADIO, as the spec suggests and MAVProxy and ArduPilot do): they change nothing on this vehicle. Every
  other unsigned, wrongly signed or replayed packet is dropped by the parser, counted, never dispatched.
- ``VerifyingMAVLink`` (``evtol.mavlink_signing``, shared with gcs_tools): pymavlink's ``MAVLink`` whose
  ``check_signature`` no longer lets a packet with a *bad* signature move a stream's last timestamp
  (pymavlink 2.4.50 stores the timestamp before it checks the hash, so one forged packet with timestamp
  2**48-1 would lock the real ground station out).
- ``enable(mav, key, link_id, timestamp)`` / ``disable(mav)``: what ``mavfile.setup_signing`` does, for a
  bare ``MAVLink`` object (the endpoint's links are not ``mavfile``\\ s).
- ``setup_signing_action``: the pure rule for a SETUP_SIGNING message (see its docstring).

Signing authenticates; it does not encrypt: telemetry can still be read by anyone on the path.
"""

from __future__ import annotations

import enum
import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from evtol.mavlink_signing import VerifyingMAVLink  # noqa: F401  (the endpoint's parser; shared with gcs_tools)
from evtol.signing_key import MAX_KEY_FILE_BYTES, KeyFileError
from evtol.signing_key import load_key_file as read_key_file

KEY_LEN = 32
MAX_PASSPHRASE_FILE = MAX_KEY_FILE_BYTES
"""Bytes; a key file longer than this is refused (it is not a passphrase)."""
SIGNING_EPOCH_S = 1420070400
"""2015-01-01T00:00:00Z, the origin of MAVLink signing timestamps."""
ALLOWED_UNSIGNED = frozenset({
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink.MAVLINK_MSG_ID_RADIO,
})
"""Message ids accepted without a valid signature while signing is on (they change nothing here)."""


class SigningKeyError(ValueError):
    """A key file that cannot be used (one line, never the key)."""


@dataclass(frozen=True)
class SigningKey:
    """A MAVLink 2 secret key: exactly 32 bytes. Printing it shows a short fingerprint, never the key."""

    secret: bytes

    def __post_init__(self) -> None:
        if not isinstance(self.secret, bytes) or len(self.secret) != KEY_LEN:
            raise SigningKeyError(f"a signing key is {KEY_LEN} bytes")
        if self.secret == bytes(KEY_LEN):
            raise SigningKeyError("an all-zero signing key means 'signing off' in SETUP_SIGNING; use another key")

    @classmethod
    def from_passphrase(cls, passphrase: str) -> SigningKey:
        """SHA-256 of the ASCII passphrase (MAVProxy's ``passphrase_to_key``)."""
        if not passphrase or not passphrase.isascii() or any(c.isspace() for c in passphrase):
            raise SigningKeyError("a passphrase is ASCII without spaces (as MAVProxy's 'signing key' takes it)")
        return cls(hashlib.sha256(passphrase.encode("ascii")).digest())

    @property
    def fingerprint(self) -> str:
        """First 4 bytes of SHA-256(key), hex: tells two keys apart without revealing either."""
        return hashlib.sha256(b"evtol-key-id" + self.secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint})"

    __str__ = __repr__


def load_key_file(path: str | os.PathLike) -> SigningKey:
    """The key in ``path``: 32 raw bytes, or a one-line passphrase (hashed as MAVProxy does).

    Refused (``SigningKeyError``): missing, not a regular file, unreadable, readable or writable by group or
    others, empty, longer than ``MAX_PASSPHRASE_FILE`` bytes, text that is not one ASCII line without spaces,
    an all-zero key (``evtol.signing_key``, shared with gcs_tools).
    """
    try:
        return SigningKey(read_key_file(path))
    except KeyFileError as exc:
        raise SigningKeyError(str(exc)) from None


def signing_timestamp(wall_s: float) -> int:
    """MAVLink signing time for the Unix time ``wall_s``: 10 us units since 2015-01-01 (never negative)."""
    return int(max(0.0, wall_s - SIGNING_EPOCH_S) * 100_000)


def allow_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    """pymavlink's ``allow_unsigned_callback``: only ``ALLOWED_UNSIGNED``."""
    return msg_id in ALLOWED_UNSIGNED


def enable(mav: mavlink.MAVLink, key: SigningKey, link_id: int, timestamp: int,
           allow: Callable[[mavlink.MAVLink, int], bool] = allow_unsigned) -> None:
    """Sign everything ``mav`` sends and check everything it parses (``mavfile.setup_signing``'s fields)."""
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id must be 0..255, got {link_id!r}")
    s = mav.signing
    s.secret_key = key.secret
    s.sign_outgoing = True
    s.allow_unsigned_callback = allow
    s.link_id = link_id
    s.timestamp = max(int(s.timestamp or 0), int(timestamp))


def disable(mav: mavlink.MAVLink) -> None:
    """``mavfile.disable_signing``: send unsigned, accept everything."""
    s = mav.signing
    s.secret_key = None
    s.sign_outgoing = False
    s.allow_unsigned_callback = None
    s.link_id = 0


def refresh_timestamp(mav: mavlink.MAVLink, timestamp: int) -> None:
    """Keep ``mav``'s next signing timestamp at least the clock's (as MAVProxy's idle task does), so an idle
    link never sends timestamps a restarted receiver takes for a replay."""
    if mav.signing.secret_key is not None and timestamp > mav.signing.timestamp:
        mav.signing.timestamp = timestamp


class SetupAction(enum.Enum):
    """What a SETUP_SIGNING asks for and is granted."""

    REFUSE = "refuse"
    CONFIRM = "confirm"  # the key we have: only the timestamp moves on
    ENABLE = "enable"  # signing was off: on with the new key
    CHANGE = "change"  # signing was on: the new key replaces it (this run only)
    DISABLE = "disable"  # all-zero key: signing off


def setup_signing_action(current: SigningKey | None, new_secret: bytes, armed: bool, remote_bound: bool,
                         is_controller: bool) -> tuple[SetupAction, str]:
    """The rule for SETUP_SIGNING (its packet already passed the parser: signed with the current key when
    signing is on). Returns the action and a STATUSTEXT (never containing a key).

    - while armed: refused (as ArduPilot: a key is not changed in flight);
    - from a ground station that is not the controlling one: refused;
    - all-zero key: turns signing off, except while a link is bound to a non-loopback address (signing is
      what allows that binding);
    - the key we already have: confirmed (the timestamp moves on);
    - any other key: signing on with it, for this run only (the key file is not rewritten).
    """
    zero = new_secret == bytes(KEY_LEN)
    if len(new_secret) != KEY_LEN:
        return SetupAction.REFUSE, "signing: SETUP_SIGNING key is not 32 bytes"
    if armed:
        return SetupAction.REFUSE, "signing: key not changed while armed"
    if not is_controller:
        return SetupAction.REFUSE, "signing: only the controlling GCS may set the key"
    if zero:
        if current is None:
            return SetupAction.CONFIRM, "signing: already off"
        if remote_bound:
            return SetupAction.REFUSE, "signing: stays on while bound to a non-loopback address"
        return SetupAction.DISABLE, "signing: off (SETUP_SIGNING)"
    if current is not None and new_secret == current.secret:
        return SetupAction.CONFIRM, "signing: key confirmed"
    if current is None:
        return SetupAction.ENABLE, "signing: on (key from SETUP_SIGNING, this run only)"
    return SetupAction.CHANGE, "signing: new key (SETUP_SIGNING, this run only)"
