"""MAVLink 2 signing against a real sim-plant process started with --signing-key-file.

Only correctly signed commands are acted on; unsigned, forged (other key) and replayed ones are
dropped and counted (SYS_STATUS.errors_count2), and everything the plant sends is signed (the
client's decoder rejects unsigned frames). Ordering is the barrier: a signed command sent after
a dropped one is answered only once the dropped one has been handled.
"""
import os
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_plant.client import VehicleClient, running_plant, wait_until

M = mavlink
KEY = bytes(range(100, 132))


@pytest.fixture(scope="module")
def signed_plant(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("signing")
    key_file = tmp / "mavlink.key"
    key_file.write_text(KEY.hex() + "\n")
    os.chmod(key_file, 0o600)
    with running_plant(["--vehicles", "1", "--speed", "4", "--signing-key-file", str(key_file)], 1, tmp / "plant.log",
                       signing_key=KEY) as (proc, clients):
        c = clients[0]
        c.record.add("SYS_STATUS")
        wait_until([c], lambda: "HEARTBEAT" in c.latest, 10, "a signed HEARTBEAT")
        yield c


def signing_failures(c):
    """errors_count2 of a fresh SYS_STATUS (signing failures seen by the plant)."""
    before = len(c.history["SYS_STATUS"])
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYS_STATUS).result == M.MAV_RESULT_ACCEPTED
    return wait_until([c], lambda: c.history["SYS_STATUS"][before:], 5, "SYS_STATUS")[0].errors_count2


def other_sender(c, key=None):
    """A client on another socket with another (or no) key, aimed at the same vehicle."""
    other = VehicleClient(signing_key=key)
    other.plant_address = c.plant_address
    return other


def test_telemetry_is_signed_and_decoded_with_the_key(signed_plant):
    c = signed_plant
    assert c.rx.signing.goodsig_count > 0
    assert c.rx.signing.reject_count == 0 and c.bad_data == 0


def test_unsigned_and_forged_commands_are_dropped_signed_accepted(signed_plant):
    c = signed_plant
    failures = signing_failures(c)
    acks = len(c.history["COMMAND_ACK"])
    for key in (None, b"\x01" * 32):
        intruder = other_sender(c, key)
        intruder.send(intruder.command_message(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        intruder.close()
    assert signing_failures(c) == failures + 2          # both handled (and dropped) by now
    assert all(a.command == M.MAV_CMD_REQUEST_MESSAGE for a in c.history["COMMAND_ACK"][acks:])
    wait_until([c], lambda: len(c.history["HEARTBEAT"]) >= 2, 5, "a HEARTBEAT")
    assert not c.armed
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    wait_until([c], lambda: c.armed, 5, "armed by the signed command")


def test_replayed_command_is_dropped(signed_plant):
    c = signed_plant
    wait_until([c], lambda: c.armed, 5, "armed")
    failures = signing_failures(c)
    disarm = c.send(c.command_message(M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    wait_until([c], lambda: not c.armed, 5, "disarmed")
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    c.send_raw(disarm)                                  # the captured signed disarm, again
    assert signing_failures(c) == failures + 1
    heartbeats = len(c.history["HEARTBEAT"])
    wait_until([c], lambda: len(c.history["HEARTBEAT"]) > heartbeats, 5, "a later HEARTBEAT")
    assert c.armed


def test_plant_refuses_a_malformed_key_file(tmp_path):
    bad = tmp_path / "bad.key"
    bad.write_text("not hex")
    result = subprocess.run([sys.executable, "-m", "sim_plant.cli", "--vehicles", "1", "--signing-key-file",
                             str(bad), "--listen-port-base", "0", "--gcs-port", "0"],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "signing key file" in result.stderr
