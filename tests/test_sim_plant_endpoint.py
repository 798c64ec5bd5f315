"""sim_plant.endpoint on loopback: frame splitting, malformed input, signing verification.

The endpoint under test listens on an OS-assigned port; a plain UDP socket plays the peer."""
import hashlib
import socket
import sys
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_plant.endpoint import Endpoint, MAX_DATAGRAM_BYTES, MessageSigning, signing_clock_now

KEY = bytes(range(32))


@pytest.fixture
def peer():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    yield s
    s.close()


def make_endpoint(peer, signing=None):
    return Endpoint(1, ("127.0.0.1", 0), [peer.getsockname()], signing)


def heartbeat_frame(mav=None):
    mav = mav or mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    frame = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def deliver(endpoint, peer, *datagrams, expect=None):
    """Send datagrams to the endpoint and receive until all have been read."""
    for d in datagrams:
        peer.sendto(d, endpoint.listen_address)
    out = []
    deadline = time.monotonic() + 2.0
    while endpoint.counters.datagrams < (expect or 0) + len(datagrams) and time.monotonic() < deadline:
        out += endpoint.receive()
        time.sleep(0.001)
    return out


def test_frames_junk_and_truncation(peer):
    ep = make_endpoint(peer)
    good = heartbeat_frame()
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    datagram = b"\x00\x01junk" + good + bytes(bad_crc) + good + good[:7]
    got = deliver(ep, peer, datagram)
    assert [m.get_type() for m, _ in got] == ["HEARTBEAT", "HEARTBEAT"]
    c = ep.counters
    # junk prefix, the bad CRC, and the truncated tail (12 > 7 bytes: a truncated header)
    assert c.bad_frames == 3 and c.accepted == 2
    ep.close()


def test_resynchronises_after_a_bad_length(peer):
    ep = make_endpoint(peer)
    good = heartbeat_frame()
    liar = bytearray(heartbeat_frame())
    liar[1] = 200                                    # claims a 200-byte payload: runs past the end
    got = deliver(ep, peer, bytes(liar[:12]) + good)
    assert [m.get_type() for m, _ in got] == ["HEARTBEAT"]
    assert ep.counters.bad_frames >= 1
    ep.close()


def test_mavlink1_and_unknown_ids_counted(peer):
    ep = make_endpoint(peer)
    v1 = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    v1_frame = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(v1, force_mavlink1=True)
    payload = b"\x01\x02\x03"
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 245, 190, 0xBEEF, 0x77)   # id 0x77BEEF
    unknown = header + payload + b"\x00\x00"
    got = deliver(ep, peer, v1_frame, unknown)
    assert got == []
    assert ep.counters.mavlink1 == 1 and ep.counters.unknown_ids == 1
    ep.close()


def test_send_batches_frames_into_bounded_datagrams(peer):
    ep = make_endpoint(peer)
    msg = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    for _ in range(100):
        ep.queue(msg)
    ep.flush()
    decoder = mavlink.MAVLink(None)
    seqs, sizes = [], []
    while len(seqs) < 100:
        data, address = peer.recvfrom(65535)
        assert address == ep.listen_address            # sent from the socket it listens on
        sizes.append(len(data))
        seqs += [m.get_seq() for m in decoder.parse_buffer(data)]
    assert seqs == list(range(100))
    assert max(sizes) <= MAX_DATAGRAM_BYTES and len(sizes) < 10
    ep.close()


def test_learns_sender_as_peer(peer):
    ep = Endpoint(1, ("127.0.0.1", 0), [], None)
    deliver(ep, peer, heartbeat_frame())
    ep.queue(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))
    ep.flush()
    data, _ = peer.recvfrom(65535)
    assert mavlink.MAVLink(None).parse_buffer(data)[0].get_type() == "ATTITUDE"
    ep.close()


def signed_mav(key, timestamp=None, system=245):
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=190)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_clock_now() if timestamp is None else timestamp
    return mav


def test_signing_accepts_signed_drops_unsigned_forged_replayed(peer):
    ep = make_endpoint(peer, MessageSigning(KEY))
    good_mav = signed_mav(KEY)
    first = heartbeat_frame(good_mav)
    second = heartbeat_frame(good_mav)
    unsigned = heartbeat_frame()
    forged = heartbeat_frame(signed_mav(b"\x55" * 32))
    got = deliver(ep, peer, first, unsigned, forged, first, second)
    assert len(got) == 2                              # first and second, once each
    c = ep.counters
    assert (c.unsigned, c.bad_signature, c.replayed) == (1, 1, 1)
    ep.close()


def test_forged_future_timestamp_does_not_lock_out_the_real_sender(peer):
    ep = make_endpoint(peer, MessageSigning(KEY))
    # A frame with a valid-looking signature block, a far-future timestamp and a wrong digest.
    frame = bytearray(heartbeat_frame(signed_mav(KEY, timestamp=signing_clock_now() + 10 ** 12)))
    frame[-1] ^= 0x01
    genuine = heartbeat_frame(signed_mav(KEY))
    got = deliver(ep, peer, bytes(frame), genuine)
    assert len(got) == 1 and ep.counters.bad_signature == 1
    ep.close()


def test_new_stream_older_than_a_minute_is_a_replay(peer):
    ep = make_endpoint(peer, MessageSigning(KEY))
    stale = heartbeat_frame(signed_mav(KEY, timestamp=signing_clock_now() - 2 * 60 * 100_000))
    assert deliver(ep, peer, stale) == []
    assert ep.counters.replayed == 1
    ep.close()


def test_outgoing_frames_are_signed_with_the_key(peer):
    ep = make_endpoint(peer, MessageSigning(KEY))
    ep.queue(mavlink.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0))
    ep.flush()
    frame, _ = peer.recvfrom(65535)
    assert frame[2] & 0x01                            # incompat flag: signed
    assert hashlib.sha256(KEY + frame[:-6]).digest()[:6] == frame[-6:]
    timestamp = int.from_bytes(frame[-12:-6], "little")
    assert abs(timestamp - signing_clock_now()) < 5 * 100_000      # follows the wall clock
    ep.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kernel receive timestamps: Linux")
def test_arrival_time_is_when_the_datagram_arrived_not_when_it_was_read(peer):
    ep = make_endpoint(peer)
    assert ep.kernel_timestamps
    sent_s = time.time()
    peer.sendto(heartbeat_frame(), ep.listen_address)
    time.sleep(0.3)                               # the reader is busy elsewhere for a while
    got = []
    deadline = time.monotonic() + 2.0
    while not got and time.monotonic() < deadline:
        got = ep.receive_timed()
    read_s = time.time()
    (message, _frame, arrival_s), = got
    assert message.get_type() == "HEARTBEAT"
    assert sent_s <= arrival_s < sent_s + 0.1 and read_s - arrival_s >= 0.25
    ep.close()
