"""Authenticated neighbour records: a MAC and a replay-proof stamp around every Zenoh payload.

A sealed payload is the record followed by a 24-byte trailer::

    record | stamp u64 (little endian) [µs since the UNIX epoch; sender's wall clock] | tag (16 bytes)

    tag = HMAC-SHA256(K_r, key_expr | 0x00 | record | stamp)[:16]
    K_r = HMAC-SHA256(fleet key, "blf-records-v1")

The key expression is inside the MAC, so a record cannot be moved to another vehicle's key or
another fleet's. Replay protection follows MAVLink 2 signing: per key expression the stamp must
increase, and it must lie within ``window_s`` of the receiver's wall clock, so a captured record
cannot be replayed later and - since nobody can produce a stamp without the key - a forged
far-future stamp (or sequence number, which the MAC also covers) cannot lock the real sender out.
The fleet's wall clocks must agree to well within the window (NTP/GPS; one machine in SITL).

The fleet key is 32 bytes, from a file (32 raw bytes or 64 hex digits) or the environment
($BLF_FLEET_KEY_FILE, $BLF_FLEET_KEY), never the command line; ``blf-fleet run`` writes a fresh
one per run (mode 0600). The record key K_r is derived from it, so the same file may also serve
as the MAVLink signing key without the two protocols sharing a key.

Pure but for the injected wall clock; cost measured in bench/bus_roundtrip.py.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import struct
import time
from collections.abc import Callable

from .neighbours import DecodeError, DropReason
from .signing import load_signing_key

FLEET_KEY_FILE_ENV = "BLF_FLEET_KEY_FILE"
FLEET_KEY_HEX_ENV = "BLF_FLEET_KEY"
DEFAULT_WINDOW_S = 1.0       # a stamp further than this from our wall clock is refused [s]
TAG_SIZE = 16                # bytes of HMAC-SHA256 kept (128 bits)
_STAMP = struct.Struct("<Q")
TRAILER_SIZE = _STAMP.size + TAG_SIZE
_DOMAIN = b"blf-records-v1"
_BLOCK_SIZE = 64             # SHA-256 block, the HMAC key pad length [bytes]

# Per record key (named by its hash), per key expression: the last payload known authentic in
# this process, sealed here or with a tag that checked. The vehicles one process flies share the
# fleet key, so a record one of them seals needs no tag computed by the others that receive it:
# a payload equal to a known-authentic one has the same, right, tag. Only the tag is skipped
# (open's stamp checks still run). Bounded by the fleet's key expressions.
_AUTHENTIC: dict[bytes, dict[str, bytes]] = {}


def load_fleet_key(path: str | os.PathLike | None, environ=os.environ) -> bytes | None:
    """The 32-byte fleet key from ``path``, else $BLF_FLEET_KEY_FILE, else $BLF_FLEET_KEY; None
    if none is given. Raises signing.SigningKeyError for an unreadable or malformed key."""
    return load_signing_key(path, environ, file_env=FLEET_KEY_FILE_ENV, hex_env=FLEET_KEY_HEX_ENV)


def new_key_file(path: str | os.PathLike) -> bytes:
    """Write a fresh random fleet key (64 hex digits) to ``path``, readable by its owner only
    (created 0600, never widened); returns the key."""
    key = os.urandom(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as file:
        file.write(key.hex() + "\n")
    return key


class RecordSeal:
    """Seals outgoing payloads and opens incoming ones under one fleet key.

    ``clock``: wall clock [s; UNIX epoch]. :meth:`open` keeps the last stamp per key
    expression (one per neighbour plus the mission start: bounded by the fleet).
    """

    def __init__(self, fleet_key: bytes, *, window_s: float = DEFAULT_WINDOW_S,
                 clock: Callable[[], float] = time.time):
        if len(fleet_key) != 32:
            raise ValueError("a fleet key is 32 bytes")
        record_key = hmac.digest(fleet_key, _DOMAIN, "sha256").ljust(_BLOCK_SIZE, b"\0")
        # HMAC(K, m) = H((K ^ opad) | H((K ^ ipad) | m)) (RFC 2104) on hashlib's SHA-256 states:
        # the pads (and, per key expression, the key expression) are hashed once and the states
        # copied per tag, all in C (hmac.HMAC's copy/digest are Python: this is 1.6x cheaper).
        self._authentic = _AUTHENTIC.setdefault(hashlib.sha256(record_key).digest(), {})
        self._inner = hashlib.sha256(bytes(b ^ 0x36 for b in record_key))
        self._outer = hashlib.sha256(bytes(b ^ 0x5C for b in record_key))
        self.window_us = int(window_s * 1e6)
        self._clock = clock
        self._last_sent_us = 0
        self._last_stamp: dict[str, int] = {}
        self._inners: dict = {}   # key expression -> the inner SHA-256 state that has taken it

    def _tag(self, key_expr: str, body: bytes) -> bytes:
        """HMAC-SHA256(K_r, key_expr NUL body), first TAG_SIZE bytes."""
        inner = self._inners.get(key_expr)
        if inner is None:
            inner = self._inners[key_expr] = self._inner.copy()
            inner.update(key_expr.encode() + b"\0")
        inner = inner.copy()
        inner.update(body)
        outer = self._outer.copy()
        outer.update(inner.digest())
        return outer.digest()[:TAG_SIZE]

    def seal(self, key_expr: str, record: bytes) -> bytes:
        """``record`` with its stamp (strictly increasing, at or after our wall clock) and tag."""
        stamp = self._last_sent_us = max(int(self._clock() * 1e6), self._last_sent_us + 1)
        body = record + _STAMP.pack(stamp)
        sealed = self._authentic[key_expr] = body + self._tag(key_expr, body)
        return sealed

    def verify(self, key_expr: str, payload: bytes, record_size: int | None) -> bytes:
        """The record inside ``payload`` if its tag is right (no replay check: for watchers that
        poll the latest record); raises DecodeError (UNSIGNED, WRONG_SIZE, BAD_MAC).
        ``record_size``: the record's fixed length (a bare record of it is UNSIGNED), or None for
        records of any length (plans)."""
        if record_size is not None and len(payload) == record_size:
            raise DecodeError(DropReason.UNSIGNED, "no MAC")
        if len(payload) <= TRAILER_SIZE or (record_size is not None and len(payload) != record_size + TRAILER_SIZE):
            raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes")
        if self._authentic.get(key_expr) != payload:
            if not hmac.compare_digest(payload[-TAG_SIZE:], self._tag(key_expr, payload[:-TAG_SIZE])):
                raise DecodeError(DropReason.BAD_MAC, "MAC does not match the fleet key")
            self._authentic[key_expr] = payload
        return payload[:-TRAILER_SIZE]

    def open(self, key_expr: str, payload: bytes, record_size: int | None) -> bytes:
        """The record inside an authentic, new ``payload`` received on ``key_expr``; raises
        DecodeError (UNSIGNED, WRONG_SIZE, BAD_MAC, OLD_STAMP, OUT_OF_WINDOW). Only an accepted
        payload advances the key's last stamp. ``record_size`` as for :meth:`verify`."""
        record = self.verify(key_expr, payload, record_size)
        (stamp,) = _STAMP.unpack_from(payload, len(record))
        last = self._last_stamp.get(key_expr)
        if last is not None and stamp <= last:
            raise DecodeError(DropReason.OLD_STAMP, f"stamp {stamp} not after {last}")
        if abs(stamp - self._clock() * 1e6) > self.window_us:
            raise DecodeError(DropReason.OUT_OF_WINDOW, f"stamp {stamp} µs is "
                              f"{(stamp - self._clock() * 1e6) / 1e6:+.3f} s from our clock")
        self._last_stamp[key_expr] = stamp
        return record
