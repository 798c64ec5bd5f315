"""One simulated vehicle's MAVLink 2 link over UDP (PX4 SITL port convention).

Like PX4, the vehicle sends from the socket it listens on (e.g. local 14580+i → remote 14540+i
and → the GCS port 14550), so a client's replies come back to it. Any other address that sends
an accepted message becomes a peer too (at most ``MAX_LEARNED_PEERS``), so ``udpout:`` clients
also get telemetry and their COMMAND_ACKs.

Receive path, per datagram (a datagram holds whole frames; nothing is carried over to the next):
find each MAVLink 2 frame, decode it into pymavlink's message object (CRC with crc_extra,
payload; by blf_companion.fast_mavlink.MessageDecoder, pymavlink's ``decode`` at half its cost;
unknown ids through pymavlink), and, with signing on, verify it. Every failure is counted by
reason (:class:`LinkCounters`) and the bytes after it are searched for the next frame; nothing
raises out of :meth:`Endpoint.receive`. Junk, truncated frames, bad CRCs, MAVLink 1 frames and
unknown message ids are all dropped.

Send path: :meth:`Endpoint.queue` packs a message (one pymavlink MAVLink object per vehicle
keeps the sequence number and the signing state; message objects may be shared by all
vehicles; the bytes are pymavlink's ``pack``'s, built by fast_mavlink.MessageEncoder at a third
to a half of its cost; :meth:`Endpoint.queue_payload` frames a payload packed already) and
:meth:`Endpoint.flush` sends everything queued as few datagrams as possible
(≤ ``MAX_DATAGRAM_BYTES`` each, well below MAVSDK's 2048-byte receive buffer) to every peer.

Impairment (sim_plant.impairment): with ``downlink`` / ``uplink`` set, what is sent / received
is held, lost, delayed, duplicated per datagram, and the owner's loop sends and handles it when
due (:meth:`Endpoint.send_due`, :meth:`Endpoint.held_due`, :attr:`Endpoint.next_due_s`).

Signing (https://mavlink.io/en/guide/message_signing.html): outgoing frames are signed by
pymavlink with the link's 32-byte key and a timestamp kept at or above the wall clock (10 µs
units since 2015-01-01). Incoming frames are verified by :class:`MessageSigning` rather than by
pymavlink's ``check_signature``, because that one records a stream's timestamp *before*
checking the signature, so one forged frame with a far-future timestamp would make every later
genuine frame look like a replay.
"""
from __future__ import annotations

import errno
import logging
import math
import socket
import struct
import sys
import time
from dataclasses import dataclass, fields

from pymavlink.dialects.v20 import common as mavlink

from blf_companion.fast_mavlink import FrameEncoder, MessageDecoder, MessageEncoder
from blf_companion.signing import IFLAG_SIGNED, MessageSigning, signing_clock_now
from sim_plant.impairment import ImpairedLink

log = logging.getLogger("sim_plant.endpoint")

MAGIC_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
MAX_DATAGRAM_BYTES = 1200
MAX_LEARNED_PEERS = 4
SO_TIMESTAMPNS = 35                 # Linux (asm-generic/socket.h); Python's socket module lacks it
_TIMESPEC = struct.Struct("@qq")    # struct timespec: seconds, nanoseconds
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)


@dataclass
class LinkCounters:
    """What one endpoint received and dropped, by reason (cumulative counts)."""

    datagrams: int = 0
    accepted: int = 0          # frames decoded, verified and handed on
    bad_frames: int = 0        # junk, truncated frame, bad CRC/length, unknown incompat flag
    mavlink1: int = 0          # MAVLink 1 frames (this autopilot speaks MAVLink 2 only)
    unknown_ids: int = 0       # message ids the dialect does not know
    unsigned: int = 0          # unsigned frame while signing is required
    bad_signature: int = 0     # signature does not match the key (forged or corrupted)
    replayed: int = 0          # signature timestamp not newer than the stream's last one
    handler_errors: int = 0    # accepted messages whose handling failed (a bug; logged)
    send_errors: int = 0

    @property
    def dropped(self) -> int:
        """All frames dropped for being malformed, unknown or failing signing."""
        return (self.bad_frames + self.mavlink1 + self.unknown_ids + self.unsigned
                + self.bad_signature + self.replayed)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Endpoint:
    """The UDP socket, MAVLink codec and peers of one vehicle (system id ``system_id``, comp 1)."""

    def __init__(self, system_id: int, listen_address: tuple[str, int],
                 destinations: list[tuple[str, int]], signing: MessageSigning | None = None):
        self.system_id = system_id
        self.component_id = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.counters = LinkCounters()
        self.signing = signing
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(listen_address)
        self.sock.setblocking(False)
        self.kernel_timestamps = False
        """True when arrival times come from the kernel (else: when the datagram is read)"""
        if sys.platform.startswith("linux"):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_timestamps = True
            except OSError:
                pass
        self.listen_address = self.sock.getsockname()
        self.fixed_peers = tuple(destinations)
        self.learned_peers: list[tuple[str, int]] = []
        self._peers = self.fixed_peers      # fixed then learned: who each datagram goes to
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=self.component_id)
        self._rx = mavlink.MAVLink(None)      # decoder only: no key, signatures checked here
        if signing is not None:
            signing.configure_sender(self._tx)
        self._queued: list[bytes] = []
        self.downlink: ImpairedLink | None = None
        """impairs what we send (None: sent as it is flushed): datagrams held until due"""
        self.uplink: ImpairedLink | None = None
        """impairs what we receive (None: decoded as read): (datagram, sender, arrival) held until due"""

    # ---- sending --------------------------------------------------------------------------
    def queue(self, message: mavlink.MAVLink_message) -> None:
        """Pack ``message`` as this vehicle (next sequence number; signed if signing is on), with
        the precompiled :class:`MessageEncoder` of its type (pymavlink's ``pack`` byte for byte)."""
        tx = self._tx
        self._queued.append(MessageEncoder.for_type(type(message)).pack(tx, message))
        tx.seq = (tx.seq + 1) & 0xFF

    def queue_payload(self, frames: FrameEncoder, payload: bytes) -> None:
        """As :meth:`queue`, for a message already packed into its wire-order ``payload``
        (``frames``: its type's framer)."""
        tx = self._tx
        self._queued.append(frames.frame(tx, payload))
        tx.seq = (tx.seq + 1) & 0xFF

    def flush(self) -> float | None:
        """Send everything queued to every peer, packed into as few datagrams as fit. With a
        ``downlink`` the datagrams are handed to it instead (:meth:`send_due` sends them when
        due). Returns the delay of the first datagram [s] (0 without a downlink; None: it was lost
        or nothing was queued)."""
        queued = self._queued
        if not queued:
            return None
        self._queued = []
        if self.signing is not None:
            # Keep the signing timestamp at or above the wall clock (it also advances by one per
            # frame), so a receiver that joins late does not take our stream for an old replay.
            tx_signing = self._tx.signing
            tx_signing.timestamp = max(tx_signing.timestamp, signing_clock_now())
        data = b"".join(queued)           # the usual case: one datagram (what _datagrams yields then)
        datagrams = (data,) if len(data) <= MAX_DATAGRAM_BYTES else _datagrams(queued)
        downlink = self.downlink
        if downlink is None:
            for datagram in datagrams:
                self._send(datagram)
            return 0.0
        now, first = time.time(), None
        for k, datagram in enumerate(datagrams):
            times = downlink.send(now, datagram)
            if k == 0 and times:
                first = min(times) - now
        return first

    def send_due(self, now_s: float) -> None:
        """Send the downlink's datagrams due by ``now_s`` [s; UNIX wall clock]."""
        for _, datagram in self.downlink.due(now_s):
            self._send(datagram)

    @property
    def next_due_s(self) -> float:
        """When the next held datagram, either way, is due [s; UNIX] (inf: none)."""
        return min(self.downlink.next_due if self.downlink is not None else math.inf,
                   self.uplink.next_due if self.uplink is not None else math.inf)

    def _send(self, datagram: bytes) -> None:
        sendto = self.sock.sendto
        for peer in self._peers:
            try:
                sendto(datagram, peer)
            except OSError as exc:   # e.g. ENOBUFS, or ECONNREFUSED reported by a late ICMP
                self.counters.send_errors += 1
                if exc.errno not in (errno.ECONNREFUSED, errno.ENOBUFS, errno.EAGAIN):
                    log.warning("vehicle sysid %d: send to %s failed: %s", self.system_id, peer, exc)

    # ---- receiving ------------------------------------------------------------------------
    def receive(self, max_datagrams: int = 64) -> list[tuple[mavlink.MAVLink_message, bytes]]:
        """Read up to ``max_datagrams`` pending datagrams; returns the accepted (message, frame)
        pairs in order. The bound keeps one flooded vehicle from starving the others."""
        return [(message, frame) for message, frame, _ in self.receive_timed(max_datagrams)]

    def receive_timed(self, max_datagrams: int = 64) -> list[tuple[mavlink.MAVLink_message, bytes, float]]:
        """As :meth:`receive`, each message with its datagram's arrival time [s; UNIX wall
        clock]: the kernel's receive timestamp where the OS gives one (``kernel_timestamps``),
        so a busy reader does not stretch the times it measures. With an ``uplink`` the datagrams
        read are held by it and those due are returned (:meth:`held_due`), each with its arrival
        at the socket (so a loop latency measured from it leaves the injected delay out)."""
        accepted: list = []
        uplink = self.uplink
        for _ in range(max_datagrams):
            try:
                data, ancillary, _flags, address = self.sock.recvmsg(65535, _ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:          # ICMP errors from earlier sends surface here; not fatal
                continue
            arrival_s = _arrival_time(ancillary)
            self.counters.datagrams += 1
            if uplink is None:
                self._accept(data, address, arrival_s, accepted)
            else:
                uplink.send(arrival_s, (data, address, arrival_s))
        if uplink is not None:
            accepted.extend(self.held_due(time.time()))
        return accepted

    def held_due(self, now_s: float) -> list[tuple[mavlink.MAVLink_message, bytes, float]]:
        """The uplink's datagrams due by ``now_s`` [s; UNIX], decoded as :meth:`receive_timed`'s."""
        accepted: list = []
        for _, (data, address, arrival_s) in self.uplink.due(now_s):
            self._accept(data, address, arrival_s, accepted)
        return accepted

    def _accept(self, data: bytes, address, arrival_s: float, accepted: list) -> None:
        messages = self._decode_datagram(data)
        if messages:
            self._learn_peer(address)
            accepted.extend((message, frame, arrival_s) for message, frame in messages)

    def _decode_datagram(self, data: bytes) -> list[tuple[mavlink.MAVLink_message, bytes]]:
        counters = self.counters
        out = []
        n = len(data)
        i = 0
        now = signing_clock_now() if self.signing is not None else 0
        resyncing = False          # skipping the rest of a candidate frame already counted as bad
        while i < n:
            start = data.find(MAGIC_V2, i)
            if start < 0:
                start = n
            if start > i:                           # bytes that are not a MAVLink 2 frame
                if data[i] == mavlink.PROTOCOL_MARKER_V1:
                    counters.mavlink1 += 1
                elif not resyncing:
                    counters.bad_frames += 1
                i = start
                continue
            resyncing = True
            if n - start < HEADER_LEN + CRC_LEN:
                counters.bad_frames += 1             # truncated header
                break
            flags = data[start + 2]
            length = HEADER_LEN + data[start + 1] + CRC_LEN + (SIGNATURE_LEN if flags & IFLAG_SIGNED else 0)
            if flags & ~IFLAG_SIGNED or start + length > n:
                counters.bad_frames += 1             # unknown incompat flag or truncated frame
                i = start + 1
                continue
            frame = data[start:start + length]
            decoder = MessageDecoder.for_id(frame[7] | frame[8] << 8 | frame[9] << 16)
            try:
                message = self._rx.decode(bytearray(frame)) if decoder is None else decoder.decode(frame)
            except Exception:                       # noqa: BLE001 - untrusted input, never fatal
                counters.bad_frames += 1
                i = start + 1
                continue
            resyncing = False
            i = start + length
            if isinstance(message, mavlink.MAVLink_unknown):
                counters.unknown_ids += 1
                continue
            if self.signing is not None:
                failure = self.signing.verify(frame, message._header.srcSystem,
                                              message._header.srcComponent, now)
                if failure is not None:
                    setattr(counters, failure, getattr(counters, failure) + 1)
                    continue
            counters.accepted += 1
            out.append((message, frame))
        return out

    def _learn_peer(self, address: tuple[str, int]) -> None:
        if address in self.fixed_peers or address in self.learned_peers:
            return
        if len(self.learned_peers) >= MAX_LEARNED_PEERS:
            self.learned_peers.pop(0)
        self.learned_peers.append(address)
        self._peers = self.fixed_peers + tuple(self.learned_peers)
        log.info("vehicle sysid %d: new peer %s:%d", self.system_id, *address)

    def close(self) -> None:
        self.sock.close()


def _arrival_time(ancillary) -> float:
    """A datagram's kernel receive timestamp [s; UNIX] from recvmsg's ancillary data, else now."""
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
            seconds, nanoseconds = _TIMESPEC.unpack_from(payload)
            return seconds + nanoseconds * 1e-9
    return time.time()


def _datagrams(frames: list[bytes]):
    """Concatenate frames into datagrams of at most MAX_DATAGRAM_BYTES (a frame is never split)."""
    chunk: list[bytes] = []
    size = 0
    for frame in frames:
        if chunk and size + len(frame) > MAX_DATAGRAM_BYTES:
            yield b"".join(chunk)
            chunk, size = [], 0
        chunk.append(frame)
        size += len(frame)
    if chunk:
        yield b"".join(chunk)

