"""fast_mavlink against pymavlink, the reference: same fields, same frames, same counters.

Decoder: randomised field values (seeded, bounded count) packed by pymavlink, unsigned and
signed, zero-truncated payloads included, decode to the values pymavlink's parser yields; whole
datagram streams with junk between frames, bad CRCs, MAVLink 1, unknown ids, bad incompat flags
and frames split across datagrams yield pymavlink's own sequence of messages and BAD_DATA. The
link: a Link on the fast path and one with every frame through pymavlink see the same datagrams
and end with the same counters (signed: good signatures accepted, wrong key, unsigned and
replayed rejected), telemetry, status and tlog. Encoder: SET_ATTITUDE_TARGET byte for byte as
pymavlink's pack(), which parses (and verifies) it.
"""
import itertools
import math
import random
import re
import struct

import pytest
from pymavlink.dialects.v20 import common as M

from blf_companion.fast_mavlink import AttitudeTargetEncoder, FastDecoder, FastMessage
from blf_companion.link import AUTOPILOT_COMPONENT, COMPANION_COMPONENT, Link
from blf_companion.signing import MessageSigning, signing_clock_at, signing_clock_now

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
SEED = 15
# The damaged streams' signing timestamps: fixed, so their signatures, and with them where a
# parser resynchronises after junk, are the same in every run (in the future, so a link still
# takes each of their streams as new: a new stream may not lag the wall clock by a minute).
STREAM_SIGNING_BASE = signing_clock_at(4.0e9)
SPLIT_DATAGRAMS = 15      # datagrams of damaged_stream ending inside a frame
TELEMETRY = {   # what the link reads of each (None: admitted, never unpacked): the streams
    M.MAVLink_attitude_message: ("time_boot_ms", "roll", "pitch", "yaw", "yawspeed"),
    M.MAVLink_attitude_quaternion_message: ("time_boot_ms", "q1", "q2", "q3", "q4"),
    M.MAVLink_local_position_ned_message: ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"),
    M.MAVLink_global_position_int_message: ("alt",),
    M.MAVLink_extended_sys_state_message: ("landed_state",),
    M.MAVLink_gps_raw_int_message: (),
}
SLOW = {        # and the slower messages, every one the link reads but STATUSTEXT
    M.MAVLink_heartbeat_message: ("base_mode", "custom_mode", "system_status"),
    M.MAVLink_named_value_int_message: ("name", "value"),      # a char array: NULs stripped
    M.MAVLink_timesync_message: ("tc1", "ts1"),
    M.MAVLink_command_ack_message: ("command", "result", "target_system", "target_component"),
    M.MAVLink_gps_global_origin_message: ("latitude", "longitude", "altitude"),
    M.MAVLink_home_position_message: ("latitude", "longitude", "altitude", "x", "y", "z"),
}
FIELDS = {**TELEMETRY, **SLOW}
SPECIAL_FLOATS = (0.0, -0.0, math.inf, -math.inf, math.nan, 1e-45, 3.4e38)


def random_value(rng: random.Random, kind: str):
    """A random value of a struct format letter (floats: ordinary, special or zero)."""
    if kind in "fd":
        pick = rng.random()
        return rng.choice(SPECIAL_FLOATS) if pick < 0.2 else 0.0 if pick < 0.35 else rng.uniform(-1e3, 1e3)
    bits = {"B": 8, "b": 8, "H": 16, "h": 16, "I": 32, "i": 32, "Q": 64, "q": 64}[kind]
    if rng.random() < 0.3:
        return 0
    value = rng.getrandbits(bits)
    return value - (1 << bits - 1) if kind.islower() and value >= 1 << bits - 1 else value


def random_message(rng: random.Random, msgtype):
    """An instance of ``msgtype`` with random fields (declared order; arrays as lists; char
    arrays as bytes of random length up to theirs, NULs included)."""
    flat = []             # wire-order items, numeric arrays expanded: a format letter, or a char size
    for count, kind in re.findall(r"(\d*)([a-zA-Z?])", msgtype.unpacker.format.lstrip("<")):
        flat += [int(count)] if kind == "s" else [kind] * int(count or 1)
    args = []
    for name, order in zip(msgtype.fieldnames, msgtype.orders):
        start, length = sum(msgtype.lengths[:order]), msgtype.lengths[order]
        if isinstance(flat[start], int):
            args.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(0, flat[start]))))
            continue
        values = [random_value(rng, kind) for kind in flat[start:start + length]]
        args.append(values if length > 1 else values[0])
    return msgtype(*args)


def sender(system=1, component=1, key=None, seq=0, timestamp=None):
    """A pymavlink sender; signed with ``key``, from ``timestamp`` [10 µs since 2015] (default now)."""
    mav = M.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    if key is not None:
        MessageSigning(key).configure_sender(mav)
        if timestamp is not None:
            mav.signing.timestamp = timestamp
    return mav


def pack(mav, message, **kwargs) -> bytes:
    frame = message.pack(mav, **kwargs)
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def reference_parser():
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    return parser


def fast_decoder():
    return FastDecoder(reference_parser(), [FastMessage(t, f, None) for t, f in FIELDS.items()])


def normalised(items, decoder):
    """Decoder output and pymavlink messages alike as (type, frame bytes, repr of the fields the
    fast path reads, or None for everything else)."""
    out = []
    for item in items:
        if type(item) is tuple:
            fast, frame, system, component, values = item
            assert (system, component) == (frame[5], frame[6])
            out.append((fast.msgtype.msgname, frame, repr(values) if fast.fields else None))
        else:
            fast = decoder.messages.get(item.get_msgId()) if item.get_type() != "BAD_DATA" else None
            values = repr(fast.values_of(item)) if fast is not None and fast.fields else None
            out.append((item.get_type(), bytes(item.get_msgbuf()), values))
    return out


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_random_fields_decode_as_pymavlink_decodes_them(key):
    rng = random.Random(SEED)
    decoder, parser = fast_decoder(), reference_parser()
    truncated = 0
    for msgtype in FIELDS:
        mav = sender(rng.randint(1, 255), rng.randint(0, 255), key, seq=rng.randint(0, 255))
        for _ in range(150):
            frame = pack(mav, random_message(rng, msgtype))
            truncated += frame[1] < msgtype.unpacker.size
            fast = decoder.parse(frame)
            assert [type(item) for item in fast] == [tuple], "decoded by pymavlink, not the fast path"
            assert normalised(fast, decoder) == normalised(parser.parse_buffer(frame), decoder)
    assert decoder.fast_frames == 150 * len(FIELDS)
    assert truncated > 50          # zero truncation well exercised (trailing zero fields)


def test_a_payload_cut_to_one_byte_is_padded_with_zeros():
    decoder = fast_decoder()
    frame = pack(sender(), M.MAVLink_local_position_ned_message(7, 0, 0, 0, 0, 0, 0))
    assert frame[1] == 1                      # MAVLink 2 keeps one byte of an all-zero payload
    [(_, _, _, _, values)] = decoder.parse(frame)
    assert values == (7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def damaged_stream(rng: random.Random, key):
    """Datagrams as a faulty or hostile peer might send them, with every kind of damage.

    Signed, the timestamps count from STREAM_SIGNING_BASE, so the stream is the same in every run."""
    clock = itertools.count(STREAM_SIGNING_BASE, 1000)          # each sender 10 ms after the last
    autopilot, other = sender(1, 1, key, timestamp=next(clock)), sender(1, 1, OTHER_KEY if key else None,
                                                                       timestamp=next(clock))
    kinds = ("fast", "fast", "fast", "other", "junk", "bad_crc", "mavlink1", "unknown_id",
             "bad_incompat", "foreign_key", "replay", "other_source")
    datagrams = [pack(autopilot, M.MAVLink_heartbeat_message(2, 12, 0x81, 6 << 16, 4, 3))]
    sent = []
    for _ in range(150):
        chunk = b""
        for _ in range(rng.randint(1, 6)):
            kind = rng.choice(kinds)
            if kind == "fast":
                frame = pack(autopilot, random_message(rng, rng.choice(list(TELEMETRY))))
                sent.append(frame)
            elif kind == "other":      # a slower message, or one the link leaves to pymavlink
                frame = pack(autopilot, random_message(rng, rng.choice(list(SLOW))) if rng.random() < 0.5
                             else rng.choice([M.MAVLink_param_value_message(b"MPC_XY_VEL_MAX", 12.0, 9, 100, 3),
                                              M.MAVLink_statustext_message(6, b"hello", 0, 0)]))
            elif kind == "junk":
                frame = bytes(rng.choice([0x00, 0x41, 0xFD, 0xFE, 0xFF]) for _ in range(rng.randint(1, 12)))
            elif kind == "bad_crc":
                frame = bytearray(pack(autopilot, random_message(rng, rng.choice(list(FIELDS)))))
                frame[10 + frame[1]] ^= 0x5A
                frame = bytes(frame)
            elif kind == "mavlink1":
                frame = pack(autopilot, M.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0), force_mavlink1=True)
            elif kind == "unknown_id":
                frame = bytes([0xFD, 3, 0, 0, 9, 1, 1, 0x56, 0x34, 0x12, 1, 2, 3, 0xAA, 0xBB])
            elif kind == "bad_incompat":
                frame = bytearray(pack(autopilot, M.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0)))
                frame[2] |= 0x04
                frame = bytes(frame)
            elif kind == "foreign_key":
                frame = pack(other, M.MAVLink_attitude_message(6, 0.4, 0.5, 0.6, 0, 0, 0))
            elif kind == "replay":
                frame = rng.choice(sent) if sent else b"\x00"
            else:
                frame = pack(sender(7, 1, key, timestamp=next(clock)), M.MAVLink_attitude_message(8, 0.1, 0.1, 0.1, 0, 0, 0))
            chunk += frame
        datagrams.append(chunk)
    # Some datagrams end in the middle of a frame that the next one completes.
    for i in rng.sample(range(1, len(datagrams) - 1), SPLIT_DATAGRAMS):
        cut = rng.randint(1, len(datagrams[i]) - 1)
        datagrams[i], datagrams[i + 1] = datagrams[i][:cut], datagrams[i][cut:] + datagrams[i + 1]
    return datagrams


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_damaged_streams_yield_pymavlinks_own_sequence(key):
    decoder, parser = fast_decoder(), reference_parser()
    fast, reference = [], []
    for datagram in damaged_stream(random.Random(SEED + 1), key):
        fast += normalised(decoder.parse(datagram), decoder)
        reference += normalised(parser.parse_buffer(datagram) or [], decoder)
    assert fast == reference
    fast_types = {t.msgname for t in FIELDS}
    decodable = sum(kind in fast_types for kind, _, _ in reference)
    # All but the frames cut across two datagrams (pymavlink completes those: the 15 cut on
    # purpose) and those behind junk holding a frame marker that claims the datagram's rest (a
    # few per split), however damaged the datagrams around them.
    assert decodable - 3 * SPLIT_DATAGRAMS <= decoder.fast_frames < decodable
    assert sum(kind == "BAD_DATA" for kind, _, _ in fast) > 50      # and the damage was there


class MemoryTransport:
    """Hands the link the given datagrams one per recv (b"" when none is left); keeps its sends."""

    fd = -1

    def __init__(self):
        self.inbox, self.sent = [], []

    def recv(self, size):
        return self.inbox.pop(0) if self.inbox else b""

    def write(self, frame):
        self.sent.append(frame)

    def close(self):
        pass


def make_link(tmp_path, name, key, fast=True):
    transport = MemoryTransport()
    link = Link(None, 1, source_system=1, signing_key=key, transport=transport,
                tlog_path=tmp_path / f"{name}.tlog")
    if not fast:    # every frame through pymavlink and Link._handle: the path before fast_mavlink
        link._decoder.parse = lambda data: link._rx.parse_buffer(data) or ()
    return link, transport


def tlog_frames(path):
    """The raw frames of a tlog (each after its 8-byte time stamp)."""
    data, frames, pos = path.read_bytes(), [], 0
    while pos < len(data):
        start = pos + 8
        length = 12 + data[start + 1] + (13 if data[start + 2] & 1 else 0)
        frames.append(data[start:start + length])
        pos = start + length
    return frames


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_link_counters_telemetry_status_and_tlog_as_with_pymavlink(tmp_path, key):
    datagrams = damaged_stream(random.Random(SEED + 2), key)
    links = [make_link(tmp_path, "fast", key), make_link(tmp_path, "reference", key, fast=False)]
    samples = {0: [], 1: []}
    for datagram in datagrams:
        for k, (link, transport) in enumerate(links):
            transport.inbox.append(datagram)
            sample = link.poll()
            if sample is not None:
                samples[k].append(sample)
    (fast, _), (reference, _) = links
    for link, _ in links:
        link.close()
    assert fast._decoder.fast_frames > 60
    assert fast.counters == reference.counters
    assert fast.counters.accepted > 100 and fast.counters.bad_data > 50 and fast.counters.other_source > 10
    if key is not None:
        assert fast.counters.replayed > 10 and fast.counters.bad_signature > 10
    assert [repr((s.time_s, s.position_m, s.velocity_mps, s.euler_rad)) for s in samples[0]] == \
        [repr((s.time_s, s.position_m, s.velocity_mps, s.euler_rad)) for s in samples[1]]
    assert len(samples[0]) >= 10
    assert fast.status == reference.status
    received = [[f for f in tlog_frames(tmp_path / f"{name}.tlog") if f[6] != COMPANION_COMPONENT]
                for name in ("fast", "reference")]    # not the link's own heartbeats (own stamps)
    assert received[0] == received[1]
    assert len(received[0]) == fast.counters.accepted


def test_unsigned_frames_are_dropped_on_the_fast_path_when_signing_is_on(tmp_path):
    link, transport = make_link(tmp_path, "fast", KEY)
    transport.inbox.append(pack(sender(), M.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0, 0, 0))
                           + pack(sender(), M.MAVLink_local_position_ned_message(5, 1, 2, 3, 0, 0, 0)))
    assert link.poll() is None
    assert link._decoder.fast_frames == 2
    assert (link.counters.unsigned, link.counters.accepted) == (2, 0)
    signed = sender(key=KEY)
    transport.inbox.append(pack(signed, M.MAVLink_attitude_message(6, 0.1, 0.2, 0.3, 0, 0, 0))
                           + pack(signed, M.MAVLink_local_position_ned_message(6, 1, 2, 3, 0, 0, 0)))
    sample = link.poll()
    assert sample is not None and sample.position_m == pytest.approx((2.0, 1.0, -3.0))
    link.close()


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_set_attitude_target_bytes_are_pymavlinks(key):
    rng = random.Random(SEED + 3)
    ours, theirs = sender(1, 191, key, seq=250), sender(1, 191, key, seq=250)
    if key is not None:
        start = signing_clock_now() - 1000
        for mav in (ours, theirs):
            mav.signing.link_id, mav.signing.timestamp = 3, start
    encoder = AttitudeTargetEncoder(ours)
    checker = reference_parser()
    if key is not None:
        checker.signing.secret_key = key       # pymavlink verifies each signature
    for _ in range(300):
        message = random_message(rng, M.MAVLink_set_attitude_target_message)
        frame = encoder.pack(message.time_boot_ms, message.target_system, message.target_component,
                             message.type_mask, message.q, (message.body_roll_rate, message.body_pitch_rate,
                                                            message.body_yaw_rate), message.thrust)
        assert frame == message.pack(theirs)
        assert ours.signing.timestamp == theirs.signing.timestamp
        for mav in (ours, theirs):
            mav.seq = (mav.seq + 1) & 0xFF
        [parsed] = checker.parse_buffer(frame)
        assert parsed.get_type() == "SET_ATTITUDE_TARGET"
        assert struct.pack("<4ff", *parsed.q, parsed.thrust) == struct.pack("<4ff", *message.q, message.thrust)
    if key is not None:
        assert checker.signing.goodsig_count == 300


def test_link_setpoints_are_signed_sequenced_and_recorded(tmp_path):
    link, transport = make_link(tmp_path, "fast", KEY)
    for _ in range(3):
        link.send_attitude_target((0.1, -0.2, 0.3), (0.01, 0.02, 0.03), 0.6, sample_time_s=1.5)
    link.close()
    setpoints = [f for f in transport.sent if f[7] | f[8] << 8 | f[9] << 16 == M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET]
    assert len(setpoints) == 3
    assert [f[4] for f in setpoints] == [0, 1, 2]        # the sequence number advances per frame
    verifier = MessageSigning(KEY)
    assert [verifier.verify(f, 1, 191, signing_clock_now()) for f in setpoints] == [None] * 3
    parser = reference_parser()
    parsed = [parser.parse_buffer(f)[0] for f in setpoints]
    assert {(m.time_boot_ms, m.target_system, m.target_component, m.type_mask) for m in parsed} == \
        {(1500, 1, AUTOPILOT_COMPONENT, 0)}
    assert parsed[0].thrust == pytest.approx(0.6)
    assert tlog_frames(tmp_path / "fast.tlog") == setpoints


def test_a_statustext_is_not_taken_for_a_heartbeat(tmp_path):
    """STATUSTEXT has a field named ``id`` (0 for a one-chunk text), which hides pymavlink's class
    attribute of that name: the link must dispatch on the frame's message id."""
    link, transport = make_link(tmp_path, "fast", None)
    transport.inbox.append(pack(sender(), M.MAVLink_statustext_message(4, b"Offboard rejected", 0, 0)))
    link.poll()
    assert (link.counters.accepted, link.status.heartbeats, link.connected) == (1, 0, False)
    link.close()


def test_the_release_name_is_read_as_pymavlink_reads_it(tmp_path):
    """NAMED_VALUE_INT's name on the fast path: the raw bytes cut at the first NUL, as pymavlink's
    ``name`` is (only REL_MS, however padded, announces the release)."""
    names = [b"REL_M", b"REL_MSX", b"REL_MS\xff", b"XREL_MS", b"REL_MS\0junk", b"REL_MS"]
    links = [make_link(tmp_path, "fast", None), make_link(tmp_path, "reference", None, fast=False)]
    releases = {0: [], 1: []}
    mav = sender()
    for value, name in enumerate(names, start=100):
        frame = pack(mav, M.MAVLink_named_value_int_message(5, name, value))
        for k, (link, transport) in enumerate(links):
            transport.inbox.append(frame)
            link.poll()
            releases[k].append(link.release_ms)
    assert links[0][0]._decoder.fast_frames == len(names)
    assert releases[0] == releases[1] == [None, None, None, None, 104, 105]
    for link, _ in links:
        link.close()
