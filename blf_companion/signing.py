"""MAVLink 2 message signing, shared by the companion's link and sim_plant's endpoints.

The key (32 bytes) comes from a file (32 raw bytes or 64 hex digits), from the file named by
$BLF_MAVLINK_KEY_FILE, or from $BLF_MAVLINK_KEY (64 hex digits) - never from a command line,
where every user of the machine could read it.  Outgoing frames are signed by pymavlink (the
companion's setpoints by :mod:`blf_companion.fast_mavlink`, byte for byte the same way);
incoming ones are verified here (:class:`MessageSigning`), because pymavlink's own check records
a stream's timestamp before checking the signature, so a single forged frame with a far-future
timestamp would lock the real sender out.
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

KEY_FILE_ENV = "BLF_MAVLINK_KEY_FILE"
KEY_HEX_ENV = "BLF_MAVLINK_KEY"
IFLAG_SIGNED = 0x01
SIGNING_EPOCH_S = 1420070400                # 2015-01-01T00:00:00Z
SIGNING_NEW_STREAM_WINDOW = 6000 * 1000     # a new stream may lag our clock by 1 min [10 µs]


def signing_clock_now() -> int:
    """The MAVLink signing timestamp of the current wall time [10 µs since 2015-01-01]."""
    return signing_clock_at(time.time())


def signing_clock_at(unix_s: float) -> int:
    """The MAVLink signing timestamp of the wall time ``unix_s`` [s; UNIX] [10 µs since 2015-01-01]."""
    return int((unix_s - SIGNING_EPOCH_S) * 100_000)


class SigningKeyError(ValueError):
    """A signing key that cannot be read or has the wrong length."""


def load_signing_key(path: str | os.PathLike | None, environ=os.environ, *,
                     file_env: str = KEY_FILE_ENV, hex_env: str = KEY_HEX_ENV) -> bytes | None:
    """A 32-byte key (by default the MAVLink 2 signing key), or None for none.

    From ``path`` if given (32 raw bytes or 64 hex digits), else from the file named by
    $``file_env`` ($BLF_MAVLINK_KEY_FILE), else from $``hex_env`` ($BLF_MAVLINK_KEY, 64 hex
    digits). Same rules as sim-plant; the fleet's record key (record_seal) uses them too.
    """
    if path is None and environ.get(file_env):
        path = environ[file_env]
    if path is not None:
        try:
            data = Path(path).read_bytes()
        except OSError as error:
            raise SigningKeyError(f"signing key file {path}: {error.strerror or error}") from None
        if len(data) == 32:
            return data
        return _key_from_hex(data.decode("ascii", "replace").strip(), f"signing key file {path}")
    if environ.get(hex_env):
        return _key_from_hex(environ[hex_env].strip(), f"${hex_env}")
    return None


def _key_from_hex(text: str, where: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise SigningKeyError(f"{where}: need 32 raw bytes or 64 hex digits")
    return key


class MessageSigning:
    """MAVLink 2 signing of one link: verifies incoming frames, configures outgoing signing."""

    def __init__(self, key: bytes, link_id: int = 0):
        if len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        self.key = bytes(key)
        self._keyed = hashlib.sha256(self.key)   # SHA-256 state after the key: copied per frame
        self.link_id = link_id
        self._last_timestamp: dict[tuple[int, int, int], int] = {}   # per (link, sys, comp)

    def configure_sender(self, mav: mavlink.MAVLink) -> None:
        """Make pymavlink sign everything ``mav`` packs."""
        mav.signing.secret_key = self.key
        mav.signing.link_id = self.link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_clock_now()

    def verify(self, frame: bytes, src_system: int, src_component: int, now: int) -> str | None:
        """None if ``frame`` is correctly signed and new, else the counter name of the failure.

        ``now``: our signing clock [10 µs]; a stream seen for the first time may be at most one
        minute behind it (the spec's rule against replaying old captures to a fresh receiver).
        """
        if not frame[2] & IFLAG_SIGNED:
            return "unsigned"
        digest = self._keyed.copy()           # SHA-256(key + frame so far), without joining them
        digest.update(frame[:-6])
        if digest.digest()[:6] != frame[-6:]:
            return "bad_signature"
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], src_system, src_component)     # link id, source
        last = self._last_timestamp.get(stream)
        if (timestamp <= last) if last is not None else (timestamp + SIGNING_NEW_STREAM_WINDOW < now):
            return "replayed"
        self._last_timestamp[stream] = timestamp
        return None
