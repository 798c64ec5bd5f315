"""MAVProxy (a test extra) against ``sim-plant --vehicles 1``: heartbeat, the parameter download
(MAVProxy asks MAVLink FTP first; the plant's NAK sends it to the parameter protocol at once),
param show / set, arm and disarm, takeoff below home (raised to MIS_TAKEOFF_ALT, no hang), the
modes it goes through, land and the automatic disarm.

MAVProxy runs as a subprocess reading commands on stdin; its printed lines are collected by a
thread and waited on with bounds. (``mode NAME`` of MAVProxy 1.8 hands pymavlink's PX4 mode
tuple where a name is expected and fails for any PX4, so modes are set with ``long DO_SET_MODE``.)
"""
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("MAVProxy")

from sim_plant.client import start_plant  # noqa: E402
from sim_plant.params import PARAMETERS  # noqa: E402
from test_sim_plant_mavsdk import free_udp_port  # noqa: E402

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
SPEED = 2.0


class Console:
    """MAVProxy's stdin and the lines it printed (collected by a reader thread)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.lines, self._queue = proc, [], queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def wait_line(self, text: str, timeout: float, start: int = 0, repeat: str | None = None) -> int:
        """Index of the first line from ``start`` on containing ``text``; fails after ``timeout`` s.
        ``repeat``: a command sent again every 0.5 s while waiting."""
        deadline = time.monotonic() + timeout
        while True:
            for k in range(start, len(self.lines)):
                if text in self.lines[k]:
                    return k
            if repeat is not None:
                self.send(repeat)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                pytest.fail(f"MAVProxy never printed {text!r}; last lines: {self.lines[-15:]}")
            try:
                self.lines.append(self._queue.get(timeout=min(remaining, 0.5)))
            except queue.Empty:
                pass


@pytest.fixture
def console(tmp_path):
    if not MAVPROXY.exists():
        pytest.skip("mavproxy.py not installed beside this interpreter")
    port = free_udp_port()
    plant = start_plant(["--vehicles", "1", "--speed", str(SPEED), "--takeoff-alt", "1.5"], port,
                        tmp_path / "plant.log")
    proc = subprocess.Popen(
        [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={tmp_path}",
         "--default-modules=link,mode,param,arm,cmdlong,misc,ftp"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    try:
        yield Console(proc)
    finally:
        proc.kill()
        proc.wait(10)
        plant.terminate()
        plant.wait(10)
        print((tmp_path / "plant.log").read_text())


def test_mavproxy_params_arm_takeoff_modes_land(console):
    c = console
    seen = c.wait_line("Detected vehicle 1:1", 15)
    c.wait_line(f"Received {len(PARAMETERS)} parameters", 10, seen)      # after the FTP NAK
    c.send("param show COM_OF_LOSS_T")
    assert c.lines[c.wait_line("COM_OF_LOSS_T ", 5, seen)].split()[-1] == "1.0"
    at = len(c.lines)
    c.send("param set MPC_XY_VEL_MAX 2.5")
    c.wait_line("MPC_XY_VEL_MAX   2.5", 5, at, repeat="param show MPC_XY_VEL_MAX")

    at = c.wait_line("Mode LOITER", 5, seen)                           # PX4 Hold
    c.send("arm throttle")
    at = c.wait_line("ARMED", 5, at)
    c.send("disarm")
    at = c.wait_line("DISARMED", 5, at)
    c.send("arm throttle")
    at = c.wait_line("ARMED", 5, at + 1)
    c.send("takeoff 3")                          # 3 m AMSL: far below home (488 m)
    c.wait_line("minimum takeoff altitude", 5, at)
    at = c.wait_line("Mode TAKEOFF", 5, at)
    at = c.wait_line("Mode LOITER", 20, at)                            # takeoff complete: Hold
    at = len(c.lines)
    c.send("long DO_SET_MODE 1 4 6")                                   # AUTO.LAND
    c.wait_line("Mode LAND", 5, at)
    c.wait_line("DISARMED", 30, at)                                    # landed: disarmed by itself
