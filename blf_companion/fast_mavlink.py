"""Precompiled MAVLink 2 decode and encode for the companion's hot path (issue 15).

pymavlink's generic parser builds a message object per frame through several layers (about
8 µs a message); its ``pack`` costs about 4 µs. The companion needs only a few fields of the
few messages it reads (per control step two telemetry messages) and sends one
SET_ATTITUDE_TARGET per step, so for those:

- :class:`FastDecoder` splits a datagram into frames itself, checks each frame's CRC-16/MCRF4XX
  (with the message's crc_extra; fastcrc, which pymavlink itself requires and uses) and unpacks
  the payload with a :class:`struct.Struct` precompiled from pymavlink's own message definition
  (a MAVLink 2 payload cut short by zero truncation is padded with zeros first, as the spec and
  pymavlink do). Everything else - other message ids, bad CRCs, bad incompat flags, junk,
  MAVLink 1, a frame split across datagrams (or serial reads) - goes through pymavlink as
  before, which stays the reference: every piece handed to it is cut where pymavlink itself
  would cut (a whole frame by its length byte, a run of junk up to the next start marker, to a
  frame it holds from the last read exactly the bytes it still needs), and the fast path only
  runs while pymavlink holds nothing, so the messages and BAD_DATA that come out are the ones
  pymavlink alone would yield, in the same order (tests/test_fast_mavlink.py).
- :class:`FrameEncoder` frames a wire-order payload byte for byte as pymavlink's ``pack`` does
  (trailing zeros stripped, header, CRC with crc_extra, and with signing the 13-byte block:
  link id, 48-bit timestamp [10 µs since 2015-01-01], the first 6 bytes of SHA-256(key + frame
  so far), as the MAVLink 2 signing spec and pymavlink compute it), sharing the sequence
  number and signing timestamp of the sender's pymavlink MAVLink object so both can be
  interleaved. :class:`AttitudeTargetEncoder` packs the companion's SET_ATTITUDE_TARGET with it;
  :class:`MessageEncoder` packs any pymavlink message object with it (sim_plant's telemetry).
- :class:`MessageDecoder` decodes one whole frame of any type into the message object
  pymavlink's ``decode`` builds (sim_plant's receive path; tests/test_sim_plant_encoding.py).

Signatures of incoming frames are not checked here: the link checks every frame, fast or not,
with :class:`blf_companion.signing.MessageSigning`.
"""
from __future__ import annotations

import hashlib
import operator
import re
import struct
from typing import Callable

from fastcrc import crc16
from pymavlink.dialects.v20 import common as mavlink

M = mavlink
_mcrf4xx = crc16.mcrf4xx          # CRC-16/MCRF4XX (MAVLink's X.25 checksum), in Rust
HEADER_LEN = 10                   # MAVLink 2: magic, len, incompat, compat, seq, sys, comp, id (3)
HEADER_LEN_V1 = 6
CRC_LEN = 2
SIGNATURE_LEN = M.MAVLINK_SIGNATURE_BLOCK_LEN   # 13: link id, 6-byte timestamp, 6-byte signature
_V2, _V1 = M.PROTOCOL_MARKER_V2, M.PROTOCOL_MARKER_V1   # start markers
_SIGNED = M.MAVLINK_IFLAG_SIGNED
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGNATURE_STAMP = struct.Struct("<BQ")          # link id + timestamp, of which 7 bytes are sent


def _find(data: bytes, byte: int, start: int) -> int:
    """Index of the first ``byte`` at or after ``start``, else len(data)."""
    found = data.find(byte, start)
    return len(data) if found < 0 else found


def _wire_items(msgtype) -> list[tuple[str, str]]:
    """(count, struct letter) of each wire field of ``msgtype``, in wire order (count "" for a
    scalar; letter ``s``: a char array)."""
    return re.findall(r"(\d*)([a-zA-Z?])", msgtype.unpacker.format.lstrip("<"))


def _scalar_index(msgtype, name: str) -> int:
    """Where field ``name`` of ``msgtype`` lands in its wire-order unpacked tuple (pymavlink's
    decode rule: fields sorted by size on the wire, arrays flattened)."""
    order = msgtype.orders[msgtype.fieldnames.index(name)]
    if msgtype.lengths[order] != 1:
        raise ValueError(f"{msgtype.msgname}.{name} is an array")
    return sum(msgtype.lengths[:order])


class FastMessage:
    """One message id decoded on the fast path: ``fields`` come out as a tuple, in that order.

    ``handler`` (the caller's: the link keeps its handler method there) receives that tuple;
    None means the message is only admitted (counted, timed, recorded), never unpacked. A char
    array field comes out as bytes with its trailing NULs stripped, as pymavlink's ``decode``
    leaves its raw value (``_<name>_raw``).
    """

    __slots__ = ("msgtype", "fields", "handler", "extra", "size", "struct", "zeros", "pick", "_attributes")

    def __init__(self, msgtype: type, fields: tuple[str, ...], handler: Callable | None):
        self.msgtype, self.fields, self.handler = msgtype, tuple(fields), handler
        self.extra = bytes([msgtype.crc_extra])
        self.size = msgtype.unpacker.size
        self.struct = struct.Struct(msgtype.unpacker.format)
        self.zeros = bytes(self.size)
        indices = [_scalar_index(msgtype, name) for name in self.fields]
        letters = {name: letter for name, (_, letter) in zip(msgtype.ordered_fieldnames, _wire_items(msgtype))}
        strings = [k for k, name in enumerate(self.fields) if letters[name] == "s"]
        # itemgetter/attrgetter of one key return the item, not a tuple: always make it a tuple.
        pick = (operator.itemgetter(*indices) if len(indices) > 1
                else (lambda values, i=indices[0]: (values[i],)) if indices else None)
        if strings:
            self.pick = lambda values, pick=pick: tuple(
                value.rstrip(b"\0") if k in strings else value for k, value in enumerate(pick(values)))
        else:
            self.pick = pick
        names = [f"_{name}_raw" if k in strings else name for k, name in enumerate(self.fields)]
        self._attributes = (operator.attrgetter(*names) if len(names) > 1
                            else (lambda message, name=names[0]: (getattr(message, name),))
                            if names else (lambda message: ()))

    def values_of(self, message) -> tuple:
        """The same tuple from a message pymavlink decoded."""
        return self._attributes(message)


class FastDecoder:
    """Splits datagrams into frames, decoding the ``messages`` ids itself (see the module doc).

    ``parser``: the pymavlink MAVLink object that parses everything else (robust parsing on, so
    that junk is reported rather than raised; no signing key: signatures are the caller's
    business); a frame it holds from the previous datagram is completed first.
    """

    def __init__(self, parser: mavlink.MAVLink, messages: list[FastMessage]):
        self.parser = parser
        self.messages = {m.msgtype.id: m for m in messages}
        self.fast_frames = 0
        """frames decoded here rather than by pymavlink"""

    def parse(self, data: bytes) -> list:
        """The datagram's content in order: for a fast frame a tuple (FastMessage, frame bytes,
        source system, source component, field values or None), else pymavlink's message
        objects (BAD_DATA included)."""
        out = []
        parser = self.parser
        pos, size = 0, len(data)
        while parser.buf_len() and pos < size:
            # The frame pymavlink holds from the last datagram: give it exactly what it lacks.
            need = parser.bytes_needed()
            out.extend(parser.parse_buffer(data[pos:pos + need]) or ())
            pos += need
        if not parser.buf_len():        # pymavlink holds no partial frame: we may cut frames
            messages = self.messages
            while size - pos >= 3:
                marker = data[pos]
                if marker == _V2:
                    payload_len = data[pos + 1]
                    payload_end = pos + HEADER_LEN + payload_len
                    end = payload_end + CRC_LEN + (SIGNATURE_LEN if data[pos + 2] & _SIGNED else 0)
                elif marker == _V1:
                    end = pos + HEADER_LEN_V1 + data[pos + 1] + CRC_LEN
                else:                   # junk: pymavlink reads up to the next marker as one BAD_DATA
                    end = min(_find(data, _V2, pos + 1), _find(data, _V1, pos + 1))
                    out.extend(parser.parse_buffer(data[pos:end]))
                    pos = end
                    continue
                if end > size:
                    break               # incomplete: pymavlink keeps it for the next datagram
                fast = messages.get(data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16) \
                    if marker == _V2 else None
                if (fast is None or data[pos + 2] & ~_SIGNED
                        or _mcrf4xx(fast.extra, _mcrf4xx(data[pos + 1:payload_end], 0xFFFF))
                        != data[payload_end] | data[payload_end + 1] << 8):
                    out.extend(parser.parse_buffer(data[pos:end]) or ())   # exactly one frame
                else:
                    values = None
                    if fast.pick is not None:
                        if payload_len >= fast.size:
                            values = fast.pick(fast.struct.unpack_from(data, pos + HEADER_LEN))
                        else:           # zero-truncated payload (MAVLink 2)
                            values = fast.pick(fast.struct.unpack(
                                data[pos + HEADER_LEN:payload_end] + fast.zeros[payload_len:]))
                    out.append((fast, data[pos:end], data[pos + 5], data[pos + 6], values))
                    self.fast_frames += 1
                pos = end
        if pos < size:
            out.extend(parser.parse_buffer(data[pos:] if pos else data) or ())
        return out


class FrameEncoder:
    """Frames of one message type as pymavlink's ``pack(mav)`` builds them, from a payload packed
    in wire order (``payload``: the type's own precompiled struct): trailing zeros stripped
    (MAVLink 2 zero truncation, at least one byte kept), header with ``mav``'s sequence number and
    source ids, CRC with crc_extra and, when ``mav`` signs, the 13-byte signature block (link id,
    48-bit timestamp [10 µs since 2015-01-01], the first 6 bytes of SHA-256(key + frame so far))
    with the signing timestamp advanced by one. Like ``pack``, it does not advance ``mav.seq``."""

    __slots__ = ("payload", "_extra", "_id_low", "_id_high")

    def __init__(self, msgtype: type):
        self.payload = struct.Struct(msgtype.unpacker.format)
        self._extra = bytes([msgtype.crc_extra])
        self._id_low, self._id_high = msgtype.id & 0xFFFF, msgtype.id >> 16

    def frame(self, mav: mavlink.MAVLink, payload: bytes) -> bytes:
        """The whole frame around ``payload`` (the full, untruncated wire-order payload)."""
        payload = payload.rstrip(b"\0") or b"\0"
        signing = mav.signing
        signed = signing.sign_outgoing
        frame = _HEADER.pack(_V2, len(payload), _SIGNED if signed else 0, 0,
                             mav.seq, mav.srcSystem, mav.srcComponent, self._id_low, self._id_high) + payload
        crc = _mcrf4xx(self._extra, _mcrf4xx(frame[1:], 0xFFFF))
        frame += _CRC.pack(crc)
        if signed:
            frame += _SIGNATURE_STAMP.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        return frame

    def pack(self, mav: mavlink.MAVLink, *values) -> bytes:
        """The frame of the payload ``values`` (wire order, arrays flattened)."""
        return self.frame(mav, self.payload.pack(*values))


class MessageEncoder:
    """Any pymavlink message object of one type framed as its ``pack(mav)`` would (the sim_plant's
    send path, issue 15): the fields are read in wire order - char arrays as the raw bytes
    pymavlink packs (``_<name>_raw``), numeric arrays flattened - and framed by a
    :class:`FrameEncoder`. :meth:`for_type` keeps one per message type."""

    __slots__ = ("frames", "_get", "_arrays")
    _by_type: dict = {}

    def __init__(self, msgtype: type):
        self.frames = FrameEncoder(msgtype)
        items = _wire_items(msgtype)
        names = [f"_{name}_raw" if letter == "s" else name
                 for name, (_, letter) in zip(msgtype.ordered_fieldnames, items)]
        self._arrays = [(k, int(count)) for k, (count, letter) in enumerate(items) if count and letter != "s"]
        # attrgetter of one name returns the value itself, not a tuple: always make it a tuple.
        self._get = (operator.attrgetter(*names) if len(names) > 1
                     else lambda message, name=names[0]: (getattr(message, name),))

    @classmethod
    def for_type(cls, msgtype: type) -> "MessageEncoder":
        encoder = cls._by_type.get(msgtype)
        if encoder is None:
            encoder = cls._by_type[msgtype] = cls(msgtype)
        return encoder

    def pack(self, mav: mavlink.MAVLink, message) -> bytes:
        """``message.pack(mav)``'s bytes (its signing timestamp advanced alike; ``seq`` not)."""
        values = self._get(message)
        if self._arrays:
            flat = list(values)
            for k, count in reversed(self._arrays):
                flat[k:k + 1] = flat[k][:count]
            values = flat
        return self.frames.frame(mav, self.frames.payload.pack(*values))


class MessageDecoder:
    """A whole MAVLink 2 frame of one type decoded into the message object pymavlink's
    ``MAVLink.decode`` builds for a parser without a signing key (the sim_plant's receive path,
    issue 15): the same length and CRC (with crc_extra) checks, raising MAVError as it does, the
    payload zero-padded or cut to the type's size, arrays and NUL-terminated strings as pymavlink
    gives them, and the same ``_header``, ``_crc``, ``_msgbuf``, ``_payload`` and ``_signed``
    (False: signatures are the caller's business). Only the parser's signing counters, which
    nothing reads without a key, are not kept. :meth:`for_id` keeps one per message id."""

    __slots__ = ("msgtype", "_struct", "_size", "_zeros", "_extra", "_fields", "_strings")
    _by_id: dict = {}

    def __init__(self, msgtype: type):
        self.msgtype = msgtype
        self._struct = struct.Struct(msgtype.unpacker.format)
        self._size = self._struct.size
        self._zeros = bytes(self._size)
        self._extra = bytes([msgtype.crc_extra])
        lengths = msgtype.lengths
        # Declared field i is wire item tip (a scalar, or a string) or items tip..tip+L (an array).
        self._fields = [(sum(lengths[:order]), lengths[order]) for order in msgtype.orders]
        unpacked = [letter for count, letter in _wire_items(msgtype)
                    for letter in [letter] * (1 if letter == "s" else int(count or 1))]   # one per tuple item
        self._strings = [i for i, (tip, _) in enumerate(self._fields) if unpacked[tip] == "s"]

    @classmethod
    def for_id(cls, msg_id: int) -> "MessageDecoder | None":
        """The decoder of message id ``msg_id`` (None: not in the dialect)."""
        decoder = cls._by_id.get(msg_id)
        if decoder is None:
            msgtype = M.mavlink_map.get(msg_id)
            if msgtype is None:
                return None
            decoder = cls._by_id[msg_id] = cls(msgtype)
        return decoder

    def decode(self, frame: bytes):
        """The message of ``frame`` (one whole MAVLink 2 frame of this type, signed or not)."""
        signature_len = SIGNATURE_LEN if frame[2] & M.MAVLINK_IFLAG_SIGNED else 0
        mlen = frame[1]
        if mlen != len(frame) - (HEADER_LEN + CRC_LEN + signature_len):
            raise M.MAVError(f"invalid MAVLink message length: {len(frame)} bytes for payload {mlen}")
        payload_end = HEADER_LEN + mlen
        crc = frame[payload_end] | frame[payload_end + 1] << 8
        if _mcrf4xx(self._extra, _mcrf4xx(frame[1:payload_end], 0xFFFF)) != crc:
            raise M.MAVError(f"invalid MAVLink CRC in msgID {self.msgtype.id}")
        if mlen >= self._size:
            t = self._struct.unpack_from(frame, HEADER_LEN)
        else:                                   # zero-truncated payload (MAVLink 2)
            t = self._struct.unpack(frame[HEADER_LEN:payload_end] + self._zeros[mlen:])
        values = [t[tip] if length == 1 else list(t[tip:tip + length]) for tip, length in self._fields]
        for i in self._strings:
            values[i] = values[i].rstrip(b"\0")
        message = self.msgtype(*values)
        message._signed = False
        message._msgbuf = bytearray(frame)
        message._payload = message._msgbuf[6:-(CRC_LEN + signature_len)]     # pymavlink's own slice
        message._crc = crc
        message._header = M.MAVLink_header(frame[7] | frame[8] << 8 | frame[9] << 16, frame[2], frame[3], mlen,
                                           frame[4], frame[5], frame[6])
        return message


class AttitudeTargetEncoder:
    """SET_ATTITUDE_TARGET packed as pymavlink's ``pack(mav)`` would, from ``mav``'s state
    (seq, source ids, signing); like ``pack``, it advances the signing timestamp, not ``seq``."""

    _frames = FrameEncoder(M.MAVLink_set_attitude_target_message)

    def __init__(self, mav: mavlink.MAVLink):
        self.mav = mav

    def pack(self, time_boot_ms: int, target_system: int, target_component: int, type_mask: int,
             q, body_rates, thrust: float) -> bytes:
        """``q`` (w, x, y, z) [NED/FRD], ``body_rates`` [rad/s; FRD], ``thrust`` [0..1]."""
        return self._frames.pack(self.mav, time_boot_ms, q[0], q[1], q[2], q[3], body_rates[0], body_rates[1],
                                 body_rates[2], thrust, target_system, target_component, type_mask)
