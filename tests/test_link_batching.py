"""The link's batched receive path on loopback UDP (issue 15): the clocks read once per datagram
and the tlog handed to its file once per poll must leave what a frame-by-frame link left.

A signed link on a real udpin socket hears rounds of datagrams from its autopilot (good
telemetry, a frame signed with another key, a replay of an accepted frame, a correctly signed
frame of another system, junk) and one from a rogue address; after each poll it sends a
setpoint. The counters are those the mix was built to produce, the tlog holds exactly the
admitted frames and the link's own in the order they were heard and sent (a setpoint after the
frames its poll admitted), stamped within the wall-clock window of their round, and the frames
the autopilot received are the link's own as recorded.
"""
import socket
import time

from pymavlink.dialects.v20 import common as M

from blf_companion.link import COMPANION_COMPONENT, Link, Tlog
from blf_companion.signing import MessageSigning

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))
ROUNDS = 12
JUNK = bytes([0x01, 0x02, 0x03, 0x04, 0x05])


def sender(system: int, key: bytes) -> M.MAVLink:
    mav = M.MAVLink(None, srcSystem=system, srcComponent=1)
    MessageSigning(key).configure_sender(mav)
    return mav


def pack(mav: M.MAVLink, message) -> bytes:
    frame = message.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def tlog_records(path):
    """(UNIX time [s], raw frame) of each tlog record."""
    data, records, pos = path.read_bytes(), [], 0
    while pos < len(data):
        stamp = int.from_bytes(data[pos:pos + 8], "big") * 1e-6
        start = pos + 8
        end = start + 12 + data[start + 1] + (13 if data[start + 2] & 1 else 0)
        records.append((stamp, data[start:end]))
        pos = end
    return records


def poll_until(link, condition, what: str, timeout_s: float = 5.0):
    """Poll ``link`` (waiting on its socket) until ``condition()``; the samples it returned."""
    deadline, samples = time.monotonic() + timeout_s, []
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        sample = link.poll(0.05)
        if sample is not None:
            samples.append(sample)
    return samples


def drain(sock) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(65535))
        except BlockingIOError:
            return out


def frames_of(datagrams: list[bytes]) -> list[bytes]:
    """Split datagrams of whole MAVLink 2 frames."""
    out = []
    for data in datagrams:
        pos = 0
        while pos < len(data):
            end = pos + 12 + data[pos + 1] + (13 if data[pos + 2] & 1 else 0)
            out.append(data[pos:end])
            pos = end
    return out


def open_link(tmp_path) -> Link:
    """A signed udpin link on a free loopback port (retried if another process took it first)."""
    for attempt in range(3):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        probe.close()
        try:
            return Link(f"udpin:127.0.0.1:{port}", 1, source_system=1, signing_key=KEY,
                        tlog_path=tmp_path / "link.tlog")
        except OSError:
            if attempt == 2:
                raise


def test_batched_receive_keeps_counters_tlog_order_and_stamps(tmp_path):
    link = open_link(tmp_path)
    address = link._transport.sock.getsockname()
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good, wrong_key, system_2 = sender(1, KEY), sender(1, OTHER_KEY), sender(2, KEY)
    reference = M.MAVLink(None)
    reference.robust_parsing = True
    junk_bad_data = len(reference.parse_buffer(JUNK) or ())
    try:
        autopilot.bind(("127.0.0.1", 0))
        autopilot.setblocking(False)
        heartbeat = pack(good, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
        autopilot.sendto(heartbeat, address)
        poll_until(link, lambda: link.connected, "the heartbeat")
        heard = [heartbeat]              # every frame the link should admit, in order
        expected_order = [heartbeat]     # admitted frames and our setpoints, as they should be recorded
        windows = []                     # (first, last) UNIX time of each round [s]
        replay = heartbeat
        for k in range(ROUNDS):
            t_ms = 1000 + 10 * k
            attitude = pack(good, M.MAVLink_attitude_message(t_ms, 0.01, -0.02, 0.3, 0, 0, 0))
            position = pack(good, M.MAVLink_local_position_ned_message(t_ms, 1.0 + k, 2.0, -3.0, 0, 0, 0))
            datagram = b"".join((attitude, pack(wrong_key, M.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0)),
                                 JUNK, replay, pack(system_2, M.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0)),
                                 position))
            first_s = time.time()
            rogue.sendto(pack(good, M.MAVLink_attitude_message(t_ms, 9, 9, 9, 0, 0, 0)), address)
            autopilot.sendto(datagram, address)
            accepted = link.counters.accepted + 2
            samples = poll_until(link, lambda: link.counters.accepted >= accepted, f"round {k}")
            assert samples and samples[-1].position_m[1] == 1.0 + k      # NED x -> ENU y
            link.send_attitude_target((0.0, 0.0, 0.3), (0.0, 0.0, 0.0), 0.5, samples[-1].time_s)
            windows.append((first_s, time.time()))
            heard += [attitude, position]
            replay = attitude
            expected_order += [attitude, position, "setpoint"]
        link.poll()                        # the last setpoint's record is handed to the file
        counters = link.counters
        assert (counters.accepted, counters.bad_signature, counters.replayed, counters.other_source,
                counters.other_address, counters.bad_data, counters.setpoints_sent) == \
            (1 + 2 * ROUNDS, ROUNDS, ROUNDS, ROUNDS, ROUNDS, ROUNDS * junk_bad_data, ROUNDS)
        sent_by_link = frames_of(drain(autopilot))
    finally:
        link.close()
        autopilot.close()
        rogue.close()
    records = tlog_records(tmp_path / "link.tlog")
    incoming = [frame for _, frame in records if frame[6] != COMPANION_COMPONENT]
    assert incoming == heard
    setpoint_id = M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
    order = [frame if frame[6] != COMPANION_COMPONENT else "setpoint" for _, frame in records
             if frame[6] != COMPANION_COMPONENT or frame[7] | frame[8] << 8 | frame[9] << 16 == setpoint_id]
    assert order == expected_order
    # What went out after the peer was locked is what the tlog recorded of our own, in order.
    ours = [frame for _, frame in records if frame[6] == COMPANION_COMPONENT]
    assert sent_by_link and ours[-len(sent_by_link):] == sent_by_link
    stamps = [stamp for stamp, _ in records]
    assert stamps == sorted(stamps)
    round_frames = [(stamp, frame) for stamp, frame in records if frame in heard[1:]]
    for k, (first_s, last_s) in enumerate(windows):
        for stamp, _ in round_frames[2 * k:2 * k + 2]:
            assert first_s - 1e-6 <= stamp <= last_s + 1e-6


def test_queued_tlog_frames_count_as_lost_once_the_file_failed(tmp_path):
    tlog = Tlog("/dev/full", flush_interval_s=0.0)
    frame = b"\xfd" + bytes(20)
    tlog.write(frame, 1.0)
    tlog.commit()                          # the write fails at its flush: the file stops
    assert tlog.error is not None and tlog.frames_lost == 1
    tlog.write(frame, 2.0)
    tlog.write(frame, 3.0)
    assert tlog.frames_lost == 3           # queued after the failure: they cannot reach the disk
    tlog.close()
    assert tlog.frames_lost == 3
