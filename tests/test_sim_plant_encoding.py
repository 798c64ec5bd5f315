"""sim-plant's MAVLink codec against pymavlink, the reference: every frame byte for byte, every
decoded message field for field.

The plant packs with blf_companion.fast_mavlink.MessageEncoder instead of pymavlink's ``pack``
and decodes with MessageDecoder instead of its ``decode`` (issue 15). Here, unsigned and signed:
random instances of every message type of the dialect (the plant's included) pack to pymavlink's
own bytes and leave the signing state as pymavlink would; every kind of message the plant
builds, queued on an Endpoint and sent over loopback, arrives as the frames pymavlink packs from
the same message, sequence number and signing timestamp, which pymavlink parses and whose
signatures it accepts; and every type decodes to pymavlink's message (fields, header, CRC,
buffers), zero-truncated or longer than the dialect knows, and a broken CRC raises as there.
"""
import random
import socket
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M
from pymavlink.generator.mavcrc import x25crc

from blf_companion.fast_mavlink import MessageDecoder, MessageEncoder
from blf_companion.signing import MessageSigning, signing_clock_now
from sim_plant.endpoint import Endpoint
from sim_plant.telemetry import STATE_FRAMES, Home, LocalFrames, MessageBuilder, Snapshot
from test_fast_mavlink import KEY, random_message, reference_parser, sender

SEED = 151
PER_TYPE = 4          # random instances of each message type


def checker(key):
    parser = reference_parser()
    if key is not None:
        parser.signing.secret_key = key           # pymavlink verifies each signature
    return parser


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_every_message_type_packs_as_pymavlink_packs_it(key):
    rng = random.Random(SEED)
    ours, theirs = sender(7, 1, key, seq=200), sender(7, 1, key, seq=200)
    if key is not None:
        start = signing_clock_now() - 1000
        for mav in (ours, theirs):
            mav.signing.link_id, mav.signing.timestamp = 2, start
    parser, frames = checker(key), 0
    for msgtype in sorted(M.mavlink_map.values(), key=lambda t: t.id):
        for _ in range(PER_TYPE):
            message = random_message(rng, msgtype)
            frame = MessageEncoder.for_type(msgtype).pack(ours, message)
            assert frame == message.pack(theirs), msgtype.msgname
            assert ours.signing.timestamp == theirs.signing.timestamp
            for mav in (ours, theirs):
                mav.seq = (mav.seq + 1) & 0xFF
            [parsed] = parser.parse_buffer(frame)
            assert parsed.get_type() == msgtype.msgname
            frames += 1
    assert frames == PER_TYPE * len(M.mavlink_map)
    if key is not None:
        assert parser.signing.goodsig_count == frames


def plant_sends():
    """One of each kind of message the plant sends, as (message, how the plant queues it on an
    Endpoint): its builders' (three vehicles, off-symmetric states and one all zero, so that
    payloads get truncated), its constructors' and the state streams packed for the fleet."""
    rng = np.random.default_rng(SEED)
    home = Home()
    states = rng.normal(0.0, [30.0, 3.0, 0.5, 0.5], (3, 3, 4)).transpose(2, 0, 1)  # position, velocity, euler, rate
    states[:, 2] = 0.0
    builder = MessageBuilder(home, rng.normal(0.0, 5.0, (3, 3)))
    s = Snapshot(*states, home, LocalFrames(home, rng.normal(0.0, 20.0, (3, 3))))
    copy = lambda m: type(m)(*(getattr(m, name) if not isinstance(getattr(m, name), str)      # noqa: E731
                               else getattr(m, f"_{name}_raw") for name in m.fieldnames))
    # The builders fill one shared object per type: copy each so the reference packs what was sent.
    sends = [(copy(m), lambda endpoint, m=m: endpoint.queue(m)) for m in (
        builder.fill_global_position(0, 12345, s), builder.fill_gps_raw(1, 12345678, s),
        builder.fill_heartbeat(True, 6 << 16, 6, False), builder.fill_sys_status(420, 3, 2, 1),
        builder.fill_extended_sys_state(2), builder.fill_home_position(1, 12345678), builder.fill_release(12345, 2000),
        builder.gps_global_origin(0, 12345678), MessageBuilder.autopilot_version(2),
        MessageBuilder.param_value("MPC_XY_VEL_MAX", 12.0, 9, 3),
        MessageBuilder.ftp_nak([7, 0, 4, 1] + [0] * 247, 10, 245, 190),
        M.MAVLink_command_ack_message(400, 0, 0, 0, 245, 190), M.MAVLink_timesync_message(123456789, 987),
        M.MAVLink_message_interval_message(31, 10000),
        *MessageBuilder.statustext(4, "SET_ATTITUDE_TARGET rejected: a reason long enough for two chunks", 9))]
    payloads = s.state_payloads(12345)
    for i in range(3):
        for message, frames, payload in zip(
                (M.MAVLink_attitude_message(12345, *s.euler_ned[i], *s.rates_frd[i]),
                 M.MAVLink_attitude_quaternion_message(12345, *s.quat[i], *s.rates_frd[i]),
                 M.MAVLink_local_position_ned_message(12345, *s.pos_ned[i], *s.vel_ned[i])), STATE_FRAMES, payloads):
            size = frames.payload.size
            sends.append((message, lambda endpoint, f=frames, p=payload[i * size:(i + 1) * size]:
                          endpoint.queue_payload(f, p)))
    return sends


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_the_plants_messages_go_out_as_pymavlink_packs_them(key):
    sends = plant_sends()
    messages = [message for message, _ in sends]
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    endpoint = Endpoint(3, ("127.0.0.1", 0), [peer.getsockname()], MessageSigning(KEY) if key else None)
    try:
        for _, queue in sends:
            queue(endpoint)
        endpoint.flush()
        parser, parsed = checker(key), []
        while len(parsed) < len(messages):         # bounded: recv times out after 2 s
            parsed += parser.parse_buffer(peer.recv(65535)) or []
    finally:
        endpoint.close()
        peer.close()
    assert [p.get_type() for p in parsed] == [m.get_type() for m in messages]
    truncated = 0
    for seq, (message, got) in enumerate(zip(messages, parsed)):
        frame = bytes(got.get_msgbuf())
        assert frame[4] == seq                      # one sequence number per frame
        twin = sender(3, 1, key, seq=seq)
        if key is not None:                         # pymavlink packing from the frame's signing state
            twin.signing.link_id, twin.signing.timestamp = frame[-13], int.from_bytes(frame[-12:-6], "little")
        assert frame == message.pack(twin), message.get_type()
        truncated += frame[1] < message.unpacker.size
    assert truncated >= 3                           # the all-zero vehicle's state streams at least
    if key is not None:
        assert parser.signing.goodsig_count == len(messages)


def decoded(message) -> tuple:
    """Everything a decoded message holds: its type, every attribute (fields, raw strings, CRC,
    buffers, signed flag; repr, so that NaN equals NaN) and its header's."""
    return (type(message), {name: repr(value) for name, value in vars(message).items() if name != "_header"},
            vars(message._header))


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_every_message_type_decodes_as_pymavlink_decodes_it(key):
    """Random instances of every type, whole, zero-truncated by pymavlink's pack, with a longer
    payload than the dialect knows (a newer sender's extension) and with a broken CRC."""
    rng = random.Random(SEED + 1)
    mav, reference = sender(9, 1, key), M.MAVLink(None)      # the plant's parser has no key
    extensions = 0
    for msgtype in sorted(M.mavlink_map.values(), key=lambda t: t.id):
        decoder = MessageDecoder.for_id(msgtype.id)
        for _ in range(PER_TYPE):
            frame = random_message(rng, msgtype).pack(mav)
            mav.seq = (mav.seq + 1) & 0xFF
            assert decoded(decoder.decode(frame)) == decoded(reference.decode(bytearray(frame))), msgtype.msgname
        if frame[1] <= 252:                   # room for three more payload bytes
            longer = extended(frame, rng.randbytes(3))
            assert decoded(decoder.decode(longer)) == decoded(reference.decode(bytearray(longer)))
            extensions += 1
        broken = frame[:-3 if key is None else -16] + bytes([frame[-3 if key is None else -16] ^ 0x55]) + \
            frame[-2 if key is None else -15:]
        for decode in (decoder.decode, lambda f: reference.decode(bytearray(f))):
            with pytest.raises(M.MAVError):
                decode(broken)
    assert extensions > 0.9 * len(M.mavlink_map)
    assert MessageDecoder.for_id(0xFFFFFF) is None


def extended(frame: bytes, extra: bytes) -> bytes:
    """``frame`` (unsigned or signed) with ``extra`` appended to its payload, CRC recomputed, the
    signature block kept (its bytes are not checked by a parser without a key)."""
    signature = frame[2] & M.MAVLINK_IFLAG_SIGNED and M.MAVLINK_SIGNATURE_BLOCK_LEN
    body = frame[:10 + frame[1]] + extra
    body = body[:1] + bytes([len(body) - 10]) + body[2:]
    msgtype = M.mavlink_map[frame[7] | frame[8] << 8 | frame[9] << 16]
    crc = x25crc(body[1:])
    crc.accumulate(bytes([msgtype.crc_extra]))
    return body + struct.pack("<H", crc.crc) + (frame[-signature:] if signature else b"")
