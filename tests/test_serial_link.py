"""A companion flying over a serial device file: sim-plant exposes the vehicle on a
pseudo-terminal at 921600 baud (sim_plant.serial_port), the companion opens it with a MAVSDK
``serial://`` URL (blf_companion.link_urls) as it would open /dev/ttyACM0."""
from __future__ import annotations

import os
import termios

import numpy as np
import pytest

from sim_plant.serial_port import SerialPort, split_frames
from test_companion_sitl import error_norm, paper, sitl_factory  # noqa: F401  (fixture)

BAUD = 921600


def test_split_frames_reassembles_a_byte_stream_into_whole_frames():
    from pymavlink.dialects.v20 import common as M
    mav = M.MAVLink(None, srcSystem=1, srcComponent=191)
    heartbeat = M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(mav)
    command = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    stream = bytearray(b"\x00\x17" + heartbeat + command[:7])
    frames, skipped = split_frames(stream)
    assert frames == [heartbeat] and skipped == 2 and bytes(stream) == command[:7]
    stream += command[7:]
    frames, skipped = split_frames(stream)
    assert frames == [command] and skipped == 0 and not stream


def test_the_pty_is_a_raw_serial_device_at_the_baud_rate(tmp_path):
    port = SerialPort(tmp_path / "ttyFC0", BAUD, ("127.0.0.1", 9), ("127.0.0.1", 0))
    try:
        assert os.path.realpath(tmp_path / "ttyFC0") == port.device
        fd = os.open(tmp_path / "ttyFC0", os.O_RDWR | os.O_NOCTTY)
        try:
            attributes = termios.tcgetattr(fd)
            assert attributes[4] == attributes[5] == termios.B921600
            assert not attributes[3] & termios.ECHO and not attributes[3] & termios.ICANON
        finally:
            os.close(fd)
    finally:
        port.close()
    assert not (tmp_path / "ttyFC0").exists()


def test_a_companion_flies_over_a_pseudo_terminal_at_921600_baud(sitl_factory, tmp_path):
    """The paper mission's vehicle 1 alone, 5 s: the whole hand-over (arm, OFFBOARD, the
    release) and the tracking run over the serial link; it completes, inside its barriers,
    converged, at the full telemetry rate."""
    duration = 5.0
    sitl = sitl_factory(paper(vehicle_ids=(1,), duration=duration), speed=1.0,
                        companion={"end_action": "hold"})
    device = tmp_path / "ttyFC0"
    sitl.start_plant("--serial-pty", f"1={device}:{BAUD}")
    from waiting import wait_for
    wait_for(lambda: device.is_symlink(), 20, "the plant's serial device")
    sitl.start_companion(1, "--autopilot-url", f"serial://{device}:{BAUD}")
    assert sitl.wait_companions(timeout=60) == {1: 0}
    summary = sitl.summary(1)
    assert summary["status"] == "completed"
    # The bytes queued on the line before the companion opened it may begin mid-frame (as on a
    # UART): only that first fragment is junk (a few bad-data events at most, for the start
    # markers its payload may hold); every frame after it decodes.
    assert summary["link"]["bad_data"] <= 3
    # ATTITUDE and LOCAL_POSITION_NED at 100 Hz for the whole flight came over the line.
    assert summary["link"]["accepted"] > 2 * 100 * duration
    assert summary["autopilot"] == f"serial://{device}:{BAUD}"        # the link it flew on
    log = sitl.controller(1)
    assert np.all(log["margin_min"] > 0) and not np.any(log["breach"])
    # 100 Hz telemetry over the line: every sample answered (one row per step).
    assert len(log) > 0.95 * 100 * duration
    error = error_norm(log)
    assert error[0] > 0.05 and error[log["t_s"] > duration - 1.0].max() < 0.1 * error[0]
