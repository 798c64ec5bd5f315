"""blf_companion.link against a small in-test autopilot (pymavlink over loopback UDP).

The fake autopilot is system 1, component 1. Timeouts run on an injected clock, so retries and
silence are tested without sleeping; the link is polled with timeout 0 (loopback delivery is
immediate).
"""
import math
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from blf_companion.interfaces import CommandResult
from blf_companion.link import COMMAND_TIMEOUT_S, COMMAND_TRIES, COMPANION_COMPONENT, Link
from blf_companion.offboard import OFFBOARD_REQUESTS, Offboard, OffboardState
from blf_companion.protocol import PX4_AUTO, PX4_AUTO_LOITER, PX4_OFFBOARD, PX4_POSCTL, px4_mode
from sim_plant.endpoint import MessageSigning, signing_clock_now

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now

    def advance(self, seconds):
        self.now += seconds


class FakeAutopilot:
    """A PX4-like autopilot on a UDP socket: answers what the tests tell it to."""

    def __init__(self, link_port, key=None, system=1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.link_address = ("127.0.0.1", link_port)
        self.tx = M.MAVLink(None, srcSystem=system, srcComponent=1)
        self.rx = M.MAVLink(None)
        self.rx.robust_parsing = True
        self.verifier = MessageSigning(key) if key else None
        if key:
            MessageSigning(key).configure_sender(self.tx)
        self.frames = []          # raw frames received from the link
        self.armed, self.main, self.sub = False, PX4_AUTO, PX4_AUTO_LOITER
        self.setpoint_times = []  # fake-clock times of SET_ATTITUDE_TARGETs
        self.mode_requests = []   # (main mode, MAV_RESULT) per DO_SET_MODE

    def send(self, message, mav=None):
        mav = mav or self.tx
        frame = message.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        self.sock.sendto(frame, self.link_address)
        return frame

    def heartbeat(self):
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                                              (self.main << 16) | (self.sub << 24), M.MAV_STATE_ACTIVE, 3))

    def ack(self, command, result=M.MAV_RESULT_ACCEPTED, target=(1, COMPANION_COMPONENT)):
        self.send(M.MAVLink_command_ack_message(command, result, 0, 0, *target))

    def receive(self):
        """Messages the link sent since the last call."""
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            for message in self.rx.parse_buffer(data) or []:
                self.frames.append(bytes(message.get_msgbuf()))
                out.append(message)

    def commands(self, messages, command=None):
        return [m for m in messages if m.get_type() == "COMMAND_LONG" and command in (None, m.command)]

    def serve(self, messages, now, offboard_needs_stream=True):
        """PX4 semantics for arm, mode changes and heartbeat requests."""
        for m in messages:
            if m.get_type() == "SET_ATTITUDE_TARGET":
                self.setpoint_times.append(now)
            if m.get_type() != "COMMAND_LONG":
                continue
            result = M.MAV_RESULT_ACCEPTED
            if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1
            elif m.command == M.MAV_CMD_DO_SET_MODE:
                recent = [t for t in self.setpoint_times if now - t < 1.0]
                if int(m.param2) == PX4_OFFBOARD and offboard_needs_stream and len(recent) < 3:
                    result = M.MAV_RESULT_DENIED
                else:
                    self.main, self.sub = int(m.param2), int(m.param3)
                self.mode_requests.append((int(m.param2), result))
            self.ack(m.command, result)
            if m.command == M.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == M.MAVLINK_MSG_ID_HEARTBEAT:
                self.heartbeat()

    def close(self):
        self.sock.close()


@pytest.fixture
def clock():
    return FakeClock()


def make_link(clock, key=None, **kwargs):
    transport = mavutil.mavlink_connection("udpin:127.0.0.1:0")
    port = transport.port.getsockname()[1]
    link = Link(None, 1, source_system=1, signing_key=key, clock=clock, transport=transport, **kwargs)
    return link, port


@pytest.fixture
def pair(clock):
    link, port = make_link(clock)
    autopilot = FakeAutopilot(port)
    yield link, autopilot
    link.close()
    autopilot.close()


def connect(link, autopilot):
    autopilot.heartbeat()
    link.poll()
    assert link.connected
    autopilot.receive()


# ---- telemetry ----------------------------------------------------------------------------------


def test_attitude_and_position_make_one_sample_in_enu(pair):
    link, autopilot = pair
    connect(link, autopilot)
    # NED: 1 m north, 2 m east, 3 m up; moving 0.5 m/s north and 0.2 m/s down.
    autopilot.send(M.MAVLink_local_position_ned_message(1234, 1.0, 2.0, -3.0, 0.5, 0.0, 0.2))
    assert link.poll() is None                     # attitude still missing
    # NED/FRD roll 0.1, pitch 0.2, yaw 90 deg (nose east) == ENU/FLU roll 0.1, pitch -0.2, yaw 0.
    autopilot.send(M.MAVLink_attitude_message(1234, 0.1, 0.2, math.pi / 2, 0.0, 0.0, 0.0))
    sample = link.poll()
    assert sample is not None and sample.time_s == pytest.approx(1.234)
    assert sample.position_m == pytest.approx((2.0, 1.0, 3.0))
    assert sample.velocity_mps == pytest.approx((0.0, 0.5, -0.2))
    assert sample.euler_rad == pytest.approx((0.1, -0.2, 0.0), abs=1e-6)
    assert link.poll() is None                     # nothing new


def test_quaternion_attitude_is_accepted_too(pair):
    link, autopilot = pair
    connect(link, autopilot)
    half = math.sqrt(0.5)   # NED yaw 90 deg: nose east = ENU yaw 0
    autopilot.send(M.MAVLink_attitude_quaternion_message(50, half, 0.0, 0.0, half, 0.0, 0.0, 0.0))
    autopilot.send(M.MAVLink_local_position_ned_message(50, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    sample = link.poll()
    assert sample.euler_rad == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)


def test_frames_from_other_systems_are_ignored(pair):
    link, autopilot = pair
    connect(link, autopilot)
    intruder = M.MAVLink(None, srcSystem=2, srcComponent=1)
    autopilot.send(M.MAVLink_local_position_ned_message(7, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0), intruder)
    autopilot.send(M.MAVLink_attitude_message(7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), intruder)
    assert link.poll() is None
    assert link.counters.other_source == 2


def test_release_announcement_is_kept(pair):
    link, autopilot = pair
    connect(link, autopilot)
    autopilot.send(M.MAVLink_named_value_int_message(3000, b"REL_MS", 2500))
    link.poll()
    assert link.release_ms == 2500


# ---- setpoints ----------------------------------------------------------------------------------


def test_setpoint_is_an_ned_frd_quaternion_with_frd_rates(pair):
    link, autopilot = pair
    connect(link, autopilot)
    # ENU yaw 0 faces east = NED yaw 90 deg: q = (cos 45, 0, 0, sin 45). FLU rates (p, q, r) are
    # (p, -q, -r) in FRD.
    link.send_attitude_target((0.0, 0.0, 0.0), (0.1, 0.2, 0.3), 0.6)
    (setpoint,) = [m for m in autopilot.receive() if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert setpoint.q == pytest.approx([math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    assert (setpoint.body_roll_rate, setpoint.body_pitch_rate, setpoint.body_yaw_rate) == pytest.approx(
        (0.1, -0.2, -0.3))
    assert setpoint.thrust == pytest.approx(0.6)
    assert setpoint.type_mask == 0
    assert (setpoint.target_system, setpoint.target_component) == (1, 1)
    assert setpoint.get_srcComponent() == COMPANION_COMPONENT
    assert link.counters.setpoints_sent == 1


def test_setpoint_pitch_up_in_enu_is_nose_up_in_ned(pair):
    link, autopilot = pair
    connect(link, autopilot)
    # ENU/FLU pitch +0.3 about body y (left) tips the nose down toward +x: that is NED/FRD pitch
    # -0.3 (FRD y points right). Check by rotating body x into NED.
    link.send_attitude_target((0.0, 0.3, math.pi / 2), (0.0, 0.0, 0.0), 0.5)
    (setpoint,) = [m for m in autopilot.receive() if m.get_type() == "SET_ATTITUDE_TARGET"]
    w, x, y, z = setpoint.q
    nose_down = 2 * (x * z - w * y)   # NED z component of body x = sin(nose-down angle)
    assert nose_down == pytest.approx(math.sin(0.3), abs=1e-6)
    north = 1 - 2 * (y * y + z * z)  # ENU yaw 90 deg faces north
    assert north == pytest.approx(math.cos(0.3), abs=1e-6)


# ---- commands -----------------------------------------------------------------------------------


def test_command_is_retried_like_mavsdk_then_times_out(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    command = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, label="arm")
    confirmations = [m.confirmation for m in autopilot.commands(autopilot.receive())]
    for _ in range(COMMAND_TRIES + 1):
        clock.advance(COMMAND_TIMEOUT_S + 0.01)
        link.poll()
        confirmations += [m.confirmation for m in autopilot.commands(autopilot.receive())]
    assert confirmations == list(range(COMMAND_TRIES))   # 3 sends, confirmation 0, 1, 2
    assert command.result is CommandResult.TIMEOUT and command.mav_result is None


def test_ack_after_a_retry_completes_the_command(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    command = link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    clock.advance(COMMAND_TIMEOUT_S + 0.01)
    link.poll()
    assert len(autopilot.commands(autopilot.receive())) == 2
    autopilot.ack(M.MAV_CMD_COMPONENT_ARM_DISARM)
    link.poll()
    assert command.accepted


def test_acks_from_others_or_for_others_are_ignored(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    command = link.command(M.MAV_CMD_DO_SET_MODE, 1, 6)
    autopilot.ack(M.MAV_CMD_DO_SET_MODE, target=(1, 190))                 # another component's
    autopilot.send(M.MAVLink_command_ack_message(M.MAV_CMD_DO_SET_MODE, 0, 0, 0, 1, COMPANION_COMPONENT),
                   M.MAVLink(None, srcSystem=7, srcComponent=1))         # not our autopilot
    autopilot.ack(M.MAV_CMD_COMPONENT_ARM_DISARM)                        # another command
    link.poll()
    assert not command.done
    autopilot.ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED)
    link.poll()
    assert command.result is CommandResult.REJECTED and command.mav_result == M.MAV_RESULT_DENIED


def test_in_progress_extends_the_deadline_without_resending(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    command = link.command(M.MAV_CMD_NAV_TAKEOFF)
    clock.advance(0.4)
    autopilot.ack(M.MAV_CMD_NAV_TAKEOFF, M.MAV_RESULT_IN_PROGRESS)
    link.poll()
    clock.advance(0.4)                   # 0.8 s after the send, 0.4 s after IN_PROGRESS
    link.poll()
    assert len(autopilot.commands(autopilot.receive())) == 1 and not command.done


def test_same_command_id_waits_for_the_previous_ack(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    first = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 10000)
    second = link.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 10000)
    assert [m.param1 for m in autopilot.commands(autopilot.receive())] == [30]
    autopilot.ack(M.MAV_CMD_SET_MESSAGE_INTERVAL)
    link.poll()
    assert first.accepted and not second.done
    assert [m.param1 for m in autopilot.commands(autopilot.receive())] == [32]


# ---- connection, silence, streams ---------------------------------------------------------------


def test_streams_are_configured_on_connect_and_again_after_silence(clock):
    intervals = {M.MAVLINK_MSG_ID_ATTITUDE: 10000.0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10000.0}
    link, port = make_link(clock, stream_intervals_us=intervals, silence_timeout_s=1.0)
    autopilot = FakeAutopilot(port)
    try:
        for round_ in range(2):
            autopilot.heartbeat()
            link.poll()
            assert link.connected and link.connects == round_ + 1
            asked = []
            for _ in intervals:
                for m in autopilot.commands(autopilot.receive(), M.MAV_CMD_SET_MESSAGE_INTERVAL):
                    asked.append((int(m.param1), m.param2))
                    autopilot.ack(m.command)
                link.poll()
            assert sorted(asked) == sorted(intervals.items())
            clock.advance(0.9)
            link.poll()
            assert link.connected               # 0.9 s of silence: still up
            clock.advance(0.2)
            link.poll()
            assert not link.connected           # 1.1 s: lost
    finally:
        link.close()
        autopilot.close()


def test_companion_sends_a_heartbeat_every_second(pair, clock):
    link, autopilot = pair
    link.poll()
    clock.advance(0.5)
    link.poll()
    clock.advance(0.6)
    link.poll()
    beats = [m for m in autopilot.receive() if m.get_type() == "HEARTBEAT"]
    assert len(beats) == 0       # udpin: nothing goes out before the autopilot is heard
    connect(link, autopilot)
    clock.advance(1.01)
    link.poll()
    beats = [m for m in autopilot.receive() if m.get_type() == "HEARTBEAT"]
    assert len(beats) == 1 and beats[0].type == M.MAV_TYPE_ONBOARD_CONTROLLER


# ---- signing ------------------------------------------------------------------------------------


def test_signing_accepts_only_frames_signed_with_our_key(clock):
    link, port = make_link(clock, key=KEY)
    autopilot = FakeAutopilot(port, key=KEY)
    unsigned = M.MAVLink(None, srcSystem=1, srcComponent=1)
    wrong = M.MAVLink(None, srcSystem=1, srcComponent=1)
    MessageSigning(OTHER_KEY).configure_sender(wrong)
    try:
        heartbeat = M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
        autopilot.send(heartbeat, unsigned)
        autopilot.send(heartbeat, wrong)
        link.poll()
        assert not link.connected
        assert (link.counters.unsigned, link.counters.bad_signature) == (1, 1)
        autopilot.heartbeat()
        link.poll()
        assert link.connected and link.counters.accepted == 1
        # What the link sends is signed with the key (the autopilot's verifier accepts it).
        link.send_attitude_target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5)
        autopilot.receive()
        now = signing_clock_now()
        assert autopilot.frames and all(
            autopilot.verifier.verify(f, 1, COMPANION_COMPONENT, now) is None for f in autopilot.frames)
    finally:
        link.close()
        autopilot.close()


def test_replayed_signed_frame_is_dropped(clock):
    link, port = make_link(clock, key=KEY)
    autopilot = FakeAutopilot(port, key=KEY)
    try:
        frame = autopilot.send(M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
        link.poll()
        autopilot.sock.sendto(frame, autopilot.link_address)
        link.poll()
        assert link.counters.accepted == 1 and link.counters.replayed == 1
    finally:
        link.close()
        autopilot.close()


# ---- tlog ---------------------------------------------------------------------------------------


def test_tlog_of_both_directions_is_read_by_mavlogdump(clock, tmp_path):
    tlog = tmp_path / "link.tlog"
    link, port = make_link(clock, tlog_path=tlog)
    autopilot = FakeAutopilot(port)
    autopilot.heartbeat()
    autopilot.send(M.MAVLink_local_position_ned_message(10, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    autopilot.send(M.MAVLink_attitude_message(10, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    link.poll()
    link.send_attitude_target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.25)
    link.close()
    autopilot.close()
    script = Path(sys.executable).with_name("mavlogdump.py")
    dump = subprocess.run([sys.executable, str(script), "--no-bad-data", str(tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    kinds = [line.split()[2] for line in dump.stdout.splitlines() if line.count(" ") > 2]
    for kind in ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "SET_ATTITUDE_TARGET"):
        assert kind in kinds, dump.stdout
    assert "thrust : 0.25" in dump.stdout


# ---- offboard state machine ---------------------------------------------------------------------


def run_offboard(link, autopilot, clock, offboard, steps, offboard_needs_stream=True, dt=0.05):
    """Loop like the companion: poll, stream when asked, update; the autopilot answers."""
    for _ in range(steps):
        link.poll()
        if offboard.streaming:
            link.send_attitude_target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5)
        offboard.update()
        autopilot.serve(autopilot.receive(), clock.now, offboard_needs_stream)
        clock.advance(dt)
    link.poll()
    return offboard.update()


def test_offboard_streams_then_arms_then_switches_and_hands_back(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    offboard = Offboard(link, clock)
    offboard.engage()
    assert offboard.streaming and offboard.state is OffboardState.STREAMING
    assert run_offboard(link, autopilot, clock, offboard, 40) is OffboardState.ENGAGED
    assert autopilot.armed and (autopilot.main, autopilot.sub) == (PX4_OFFBOARD, 0)
    # The fake denies OFFBOARD without 3 setpoints in the last second: it was accepted at once.
    assert autopilot.mode_requests == [(PX4_OFFBOARD, M.MAV_RESULT_ACCEPTED)]
    offboard.hold()
    assert not offboard.streaming
    assert run_offboard(link, autopilot, clock, offboard, 5) is OffboardState.HELD
    assert px4_mode((autopilot.main << 16) | (autopilot.sub << 24)) == (PX4_AUTO, PX4_AUTO_LOITER)


def test_offboard_denied_every_time_fails_with_the_reason(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    offboard = Offboard(link, clock)
    offboard.engage()
    # An autopilot that never sees the stream (setpoints lost on the way).
    for _ in range(80):
        link.poll()
        if offboard.streaming:
            link.send_attitude_target((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.5)
        offboard.update()
        autopilot.serve(autopilot.receive(), clock.now)
        autopilot.setpoint_times.clear()
        clock.advance(0.05)
    assert offboard.state is OffboardState.FAILED
    # A denial is an answer: no retransmission, but a new request after more streaming.
    assert autopilot.mode_requests == [(PX4_OFFBOARD, M.MAV_RESULT_DENIED)] * OFFBOARD_REQUESTS
    assert "OFFBOARD rejected" in offboard.failure and not offboard.streaming


def test_leaving_offboard_is_noticed(pair, clock):
    link, autopilot = pair
    connect(link, autopilot)
    offboard = Offboard(link, clock)
    offboard.engage()
    assert run_offboard(link, autopilot, clock, offboard, 40) is OffboardState.ENGAGED
    autopilot.main = PX4_POSCTL          # a pilot takes over
    autopilot.heartbeat()
    assert run_offboard(link, autopilot, clock, offboard, 1) is OffboardState.FAILED
    assert "left OFFBOARD" in offboard.failure and "POSCTL" in offboard.failure
