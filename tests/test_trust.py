"""Trust at the boundaries, unit level: sealed records, plausibility gating, the udpin peer lock,
the launcher's key and port checks. (The attacks against a flying fleet: test_hostile.py.)"""
from __future__ import annotations

import hmac
import os
import select
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from blf_companion.interfaces import LinkCounters
from blf_companion.link import UdpPeerSocket, open_transport
from blf_companion.neighbours import (MISSED, DecodeError, DropReason, LossReason, NeighbourFilter,
                                      NeighbourState, Plausibility, lost_neighbours)
from blf_companion.record_seal import TRAILER_SIZE, RecordSeal, load_fleet_key, new_key_file
from blf_companion.tools.fleet import gcs_port, taken_udp_ports

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(32))
KEY_EXPR = "blf/test/2/state"


class Clock:
    def __init__(self, t=1_700_000_000.0):
        self.t = t

    def __call__(self):
        return self.t


def state(seq, t=0.0, position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0), vehicle=2):
    return NeighbourState(vehicle, seq, t, position, velocity, (0.0,) * 3, (0.0,) * 3)


# ---- record seal ------------------------------------------------------------------------------

def test_sealed_record_opens_and_carries_the_record():
    clock = Clock()
    sender, receiver = RecordSeal(KEY, clock=clock), RecordSeal(KEY, clock=clock)
    record = state(7).encode()
    sealed = sender.seal(KEY_EXPR, record)
    assert len(sealed) == len(record) + TRAILER_SIZE
    assert receiver.open(KEY_EXPR, sealed, NeighbourState.SIZE) == record


@pytest.mark.parametrize("tamper, reason", [
    (lambda sealed: sealed[:NeighbourState.SIZE], DropReason.UNSIGNED),           # bare record
    (lambda sealed: sealed[:-1], DropReason.WRONG_SIZE),
    (lambda sealed: sealed[:30] + bytes([sealed[30] ^ 1]) + sealed[31:], DropReason.BAD_MAC),
    (lambda sealed: sealed[:-16] + bytes(16), DropReason.BAD_MAC),
])
def test_tampered_records_are_refused_with_their_reason(tamper, reason):
    clock = Clock()
    sealed = RecordSeal(KEY, clock=clock).seal(KEY_EXPR, state(1).encode())
    with pytest.raises(DecodeError) as refused:
        RecordSeal(KEY, clock=clock).open(KEY_EXPR, tamper(sealed), NeighbourState.SIZE)
    assert refused.value.reason is reason


def test_the_tag_is_hmac_sha256_of_the_key_expression_and_the_body_per_key():
    """The seal's tag, as record_seal documents it, for records on several keys in turn (the
    per-key HMAC state is copied, never advanced)."""
    clock = Clock()
    seal = RecordSeal(KEY, clock=clock)
    derived = hmac.digest(KEY, b"blf-records-v1", "sha256")
    for key_expr in (KEY_EXPR, "blf/test/3/state", KEY_EXPR):
        sealed = seal.seal(key_expr, state(1).encode())
        body = sealed[:-16]
        assert sealed[-16:] == hmac.digest(derived, key_expr.encode() + b"\0" + body, "sha256")[:16]


def test_a_record_cannot_move_to_another_key_or_be_sealed_with_another_key():
    clock = Clock()
    sealed = RecordSeal(KEY, clock=clock).seal(KEY_EXPR, state(1).encode())
    receiver = RecordSeal(KEY, clock=clock)
    with pytest.raises(DecodeError) as moved:
        receiver.open("blf/test/3/state", sealed, NeighbourState.SIZE)
    assert moved.value.reason is DropReason.BAD_MAC
    forged = RecordSeal(bytes(32), clock=clock).seal(KEY_EXPR, state(1).encode())
    with pytest.raises(DecodeError) as wrong_key:
        receiver.open(KEY_EXPR, forged, NeighbourState.SIZE)
    assert wrong_key.value.reason is DropReason.BAD_MAC


def test_records_known_authentic_in_the_process_get_the_verdicts_of_the_tag():
    """A payload sealed (or already checked) in this process skips its tag computation in the
    other seals of the fleet key; every verdict is still the tag's: checked against hmac.digest
    for the genuine payload, its tampered copies, another key expression and another fleet key."""
    clock = Clock()
    derived = hmac.digest(KEY, b"blf-records-v1", "sha256")
    sender, receiver = RecordSeal(KEY, clock=clock), RecordSeal(KEY, clock=clock)
    sealed = sender.seal(KEY_EXPR, state(3).encode())
    candidates = [(KEY_EXPR, sealed), ("blf/test/3/state", sealed),
                  (KEY_EXPR, sealed[:-1] + bytes([sealed[-1] ^ 1])),
                  (KEY_EXPR, sealed[:20] + bytes([sealed[20] ^ 4]) + sealed[21:])]
    for key_expr, payload in candidates * 2:          # twice: after each verdict is known
        right = payload[-16:] == hmac.digest(derived, key_expr.encode() + b"\0" + payload[:-16], "sha256")[:16]
        try:
            verdict = receiver.verify(key_expr, payload, NeighbourState.SIZE) == payload[:-TRAILER_SIZE]
        except DecodeError as refused:
            verdict = refused.reason
        assert verdict == (True if right else DropReason.BAD_MAC), (key_expr, payload)
    with pytest.raises(DecodeError) as other_fleet:
        RecordSeal(bytes(32), clock=clock).verify(KEY_EXPR, sealed, NeighbourState.SIZE)
    assert other_fleet.value.reason is DropReason.BAD_MAC
    assert receiver.open(KEY_EXPR, sealed, NeighbourState.SIZE) == state(3).encode()
    with pytest.raises(DecodeError) as replay:        # the stamp checks still run
        receiver.open(KEY_EXPR, sealed, NeighbourState.SIZE)
    assert replay.value.reason is DropReason.OLD_STAMP


def test_replays_and_records_outside_the_window_are_refused():
    clock = Clock()
    sender, receiver = RecordSeal(KEY, clock=clock), RecordSeal(KEY, clock=clock)
    first = sender.seal(KEY_EXPR, state(1).encode())
    receiver.open(KEY_EXPR, first, NeighbourState.SIZE)
    with pytest.raises(DecodeError) as replay:
        receiver.open(KEY_EXPR, first, NeighbourState.SIZE)
    assert replay.value.reason is DropReason.OLD_STAMP
    captured = sender.seal(KEY_EXPR, state(2).encode())
    clock.t += 5.0                                    # replayed to a fresh receiver 5 s later
    with pytest.raises(DecodeError) as late:
        RecordSeal(KEY, clock=clock).open(KEY_EXPR, captured, NeighbourState.SIZE)
    assert late.value.reason is DropReason.OUT_OF_WINDOW


def test_a_far_future_stamp_needs_the_key_so_nobody_is_locked_out():
    clock = Clock()
    receiver = RecordSeal(KEY, clock=clock)
    future = RecordSeal(bytes(32), clock=Clock(clock.t + 1e6)).seal(KEY_EXPR, state(2**64 - 2).encode())
    with pytest.raises(DecodeError):
        receiver.open(KEY_EXPR, future, NeighbourState.SIZE)
    genuine = RecordSeal(KEY, clock=clock).seal(KEY_EXPR, state(1).encode())
    assert receiver.open(KEY_EXPR, genuine, NeighbourState.SIZE) == state(1).encode()


def test_stamps_increase_even_when_the_clock_does_not():
    clock = Clock()
    sender, receiver = RecordSeal(KEY, clock=clock), RecordSeal(KEY, clock=clock)
    for seq in range(5):                              # five records within one clock tick
        receiver.open(KEY_EXPR, sender.seal(KEY_EXPR, state(seq).encode()), NeighbourState.SIZE)


def test_key_file_is_private_and_loads(tmp_path):
    path = tmp_path / "fleet.key"
    key = new_key_file(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert load_fleet_key(path, environ={}) == key
    assert load_fleet_key(None, environ={"BLF_FLEET_KEY_FILE": str(path)}) == key
    assert load_fleet_key(None, environ={}) is None
    with pytest.raises(FileExistsError):             # never overwritten in place
        new_key_file(path)


# ---- plausibility -------------------------------------------------------------------------------

LIMITS = Plausibility(max_speed_mps=10.0, max_accel_mps2=40.0, position_tolerance_m=0.05,
                      velocity_tolerance_mps=0.2, jitter_s=0.02, faulty_after=3)


def fed_filter(limits=LIMITS):
    filt = NeighbourFilter({2}, stale_after_s=None, plausibility=limits)
    assert filt.offer(2, state(0, 1.00).encode(), 1.00) is None
    return filt


def test_a_smooth_trajectory_is_accepted():
    filt = fed_filter()
    for k in range(1, 50):                            # 1 m/s east, 100 Hz
        t = 1.0 + 0.01 * k
        accepted = filt.offer(2, state(k, t, position=(0.01 * k, 0.0, 1.0), velocity=(1.0, 0.0, 0.0)).encode(), t)
        assert accepted is None, k
    assert filt.counts[DropReason.IMPLAUSIBLE.value] == 0


@pytest.mark.parametrize("jump", [
    dict(position=(5.0, 0.0, 1.0)),                   # the 5 m spoof
    dict(velocity=(0.0, 8.0, 0.0)),                   # 8 m/s in 10 ms
    dict(velocity=(30.0, 0.0, 0.0)),                  # faster than any vehicle of the fleet
])
def test_one_jump_is_dropped_and_changes_nothing(jump):
    filt = fed_filter()
    assert filt.offer(2, state(1, 1.01, **jump).encode(), 1.01) is DropReason.IMPLAUSIBLE
    assert filt.latest(2) == state(0, 1.00)
    assert not filt.faulty


def test_repeated_implausible_samples_make_the_neighbour_faulty_and_lost():
    filt = fed_filter()
    for k in range(1, 4):
        filt.offer(2, state(k, 1.0 + 0.01 * k, position=(5.0, 0.0, 1.0)).encode(), 1.0 + 0.01 * k)
    assert 2 in filt.faulty
    lost = lost_neighbours(filt.ages(1.05), {2: True}, timeout_s=1.0, faulty=filt.faulty)
    assert lost == {2: LossReason.FAULTY}
    filt.forget(2)                                    # a new session starts afresh
    assert not filt.faulty


def test_a_good_sample_resets_the_implausible_run():
    filt = fed_filter()
    for k in range(1, 20):
        bad = k % 2 == 1
        position = (5.0, 0.0, 1.0) if bad else (0.0, 0.0, 1.0)
        filt.offer(2, state(k, 1.0 + 0.01 * k, position=position).encode(), 1.0 + 0.01 * k)
    assert not filt.faulty
    assert filt.counts[DropReason.IMPLAUSIBLE.value] == 10


def test_sequence_gaps_count_as_missed():
    filt = fed_filter()
    filt.offer(2, state(5, 1.05).encode(), 1.05)
    assert filt.counts[MISSED] == 4


# ---- the udpin peer lock --------------------------------------------------------------------------

def udp(port=0):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.0)
    return sock


def free_udp_port() -> int:
    probe = udp()
    try:
        return probe.getsockname()[1]
    finally:
        probe.close()


def drain(sock):
    try:
        return sock.recv(65535)
    except BlockingIOError:
        return None


def wait_readable(transport, timeout_s=2.0):
    return bool(select.select([transport.fd], [], [], timeout_s)[0])


def test_udpin_binds_exclusively_and_answers_only_its_peer():
    counters = LinkCounters()
    transport = open_transport(f"udpin://127.0.0.1:{free_udp_port()}", counters, source_system=1,
                               source_component=191)
    try:
        assert isinstance(transport, UdpPeerSocket)
        port = transport.sock.getsockname()[1]
        with pytest.raises(OSError):                  # a second process cannot take the port
            open_transport(f"udpin:127.0.0.1:{port}", LinkCounters(), source_system=1, source_component=191)
        with pytest.raises(OSError):                  # not even with SO_REUSEADDR (pymavlink's way)
            rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rogue.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                rogue.bind(("127.0.0.1", port))
            finally:
                rogue.close()
        autopilot, stranger = udp(), udp()
        transport.write(b"before the lock")           # nobody to send to yet
        autopilot.sendto(b"hb", ("127.0.0.1", port))
        assert wait_readable(transport) and transport.recv(100) == b"hb"
        transport.lock_to_last_sender()
        for k in range(20):
            stranger.sendto(b"x", ("127.0.0.1", port))
        autopilot.sendto(b"telemetry", ("127.0.0.1", port))
        assert wait_readable(transport) and transport.recv(100) == b"telemetry"
        assert counters.other_address == 20
        transport.write(b"setpoint")
        autopilot.settimeout(2.0)
        assert autopilot.recv(100) == b"setpoint"
        assert drain(stranger) is None                # nothing ever went to the stranger
        autopilot.close()
        stranger.close()
    finally:
        transport.close()


# ---- the launcher's checks ---------------------------------------------------------------------------

def test_taken_ports_are_found():
    holder = udp()
    port = holder.getsockname()[1]
    try:
        assert taken_udp_ports([port]) == [port]
    finally:
        holder.close()
    assert taken_udp_ports([port]) == []


def test_the_gcs_port_moves_with_the_port_base_and_avoids_the_fleets_ports():
    assert gcs_port(14540, 3) == 14550                # PX4's convention beside the default base
    assert gcs_port(15540, 3) == 15550
    for vehicles in (3, 10, 11, 50, 100):
        companion_ports = set(range(15000, 15000 + vehicles))
        plant_ports = set(range(15000 + max(40, vehicles), 15000 + max(40, vehicles) + vehicles))
        assert gcs_port(15000, vehicles) not in companion_ports | plant_ports


def test_a_second_companion_on_a_taken_port_exits_2_with_one_line(tmp_path):
    holder = udp()
    port = holder.getsockname()[1]
    try:
        done = subprocess.run(
            [sys.executable, "-m", "blf_companion.companion_cli", "--config", str(ROOT / "configs" / "paper_3quads.yaml"),
             "--vehicle", "1", "--autopilot-url", f"udpin:127.0.0.1:{port}", "--log-dir", str(tmp_path)],
            capture_output=True, text=True, timeout=60)
    finally:
        holder.close()
    assert done.returncode == 2
    errors = [line for line in done.stderr.splitlines() if " ERROR " in line or "Traceback" in line]
    assert len(errors) == 1 and "Traceback" not in done.stderr


def test_the_peer_lock_opens_again_only_while_the_autopilot_is_lost():
    counters = LinkCounters()
    transport = open_transport(f"udpin:127.0.0.1:{free_udp_port()}", counters, source_system=1,
                               source_component=191)
    port = transport.sock.getsockname()[1]
    first, restarted = udp(), udp()
    try:
        first.sendto(b"hb", ("127.0.0.1", port))
        assert wait_readable(transport) and transport.recv(100) == b"hb"
        transport.lock_to_last_sender()
        restarted.sendto(b"hb2", ("127.0.0.1", port))
        first.sendto(b"hb1", ("127.0.0.1", port))
        assert wait_readable(transport) and transport.recv(100) == b"hb1"      # the restart is not heard
        transport.unlock()                                  # the link lost the autopilot
        restarted.sendto(b"hb3", ("127.0.0.1", port))
        assert wait_readable(transport) and transport.recv(100) == b"hb3"
        transport.lock_to_last_sender()
        transport.write(b"setpoint")
        restarted.settimeout(2.0)
        assert restarted.recv(100) == b"setpoint"
    finally:
        for sock in (first, restarted):
            sock.close()
        transport.close()
