"""The sim-plant command line: help, argument and key errors, clean shutdown on SIGTERM/SIGINT."""
import signal
import socket
import subprocess
import sys

import pytest

from sim_plant.cli import build_parser
from sim_plant.client import running_plant, wait_until

def run_cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "sim_plant.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_help_explains_every_flag():
    result = run_cli("--help")
    assert result.returncode == 0
    for action in build_parser()._actions:
        for flag in action.option_strings:
            assert flag in result.stdout
        assert action.help, f"{action.option_strings} has no help text"
    assert "REL_MS" in result.stdout and "BLF_MAVLINK_KEY" in result.stdout


@pytest.mark.parametrize("args, message", [
    (["--vehicles", "1", "--speed", "0"], "--speed"),
    (["--vehicles", "1", "--physics-hz", "1000", "--attitude-hz", "300"], "multiple of attitude_hz"),
    (["--vehicles", "0"], "--vehicles"),
    (["--config", "/nonexistent/mission.yaml"], "mission.yaml"),
    (["--vehicles", "1", "--home", "95,0,0"], "--home"),
])
def test_bad_arguments_exit_2_with_one_line(args, message):
    result = run_cli(*args, "--listen-port-base", "0", "--gcs-port", "0")
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_port_in_use_exits_2():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        result = run_cli("--vehicles", "1", "--listen-port-base", str(busy.getsockname()[1]), "--gcs-port", "0")
    assert result.returncode == 2 and "cannot open the MAVLink sockets" in result.stderr


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_clean_shutdown_on_signal(tmp_path, signum):
    log_path = tmp_path / "plant.log"
    with running_plant(["--vehicles", "2"], 2, log_path) as (proc, clients):
        wait_until(clients, lambda: all("HEARTBEAT" in c.latest for c in clients), 10, "heartbeats")
        proc.send_signal(signum)
        assert proc.wait(10) == 0
    log = log_path.read_text()
    assert "stopping" in log and "stopped at t=" in log and "Traceback" not in log
