"""The hostile-input matrix against a flying fleet: real processes on loopback, one signed
3-vehicle `blf-fleet run` of the paper mission from an asymmetric start, attacked while it tracks.

Every attack of issue 11 runs once, bounded in count and time, from an attacker who has no key
(the threat model in the README): records on the Zenoh bus (random bytes, NaN, wrong version,
replays of captured genuine records, a 5 m spoof, a forged huge sequence, a forged HOLD flag, a
ramped spoof, a 10 000-record flood, a forged mission start), a 12 000-source-port flood at a
companion's MAVLink port, an unsigned forced disarm and a stream-rate takeover at the plant, and
a second fleet on the same ports. The fleet must complete as the offline simulation of the
same file flies it unattacked, and every attack must show in the run's counters.
"""
from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from pymavlink.dialects.v20 import common as M

from blf_companion.bus import mission_start_key, state_key
from blf_companion.neighbours import MissionStart, NeighbourState, StatusFlags
from blf_companion.record_seal import RecordSeal
from blf_companion.runlog import load_log
from blf_companion.tools.fleet import taken_udp_ports
from perturbation import Perturbation, load_raw, perturbed_raw
from waiting import wait_for

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"
DURATION_S = 12.0
ATTACK_FROM_S = 3.0          # mission time: after the start's transient
PORT_FLOOD_SOURCES = 12_000
RECORD_FLOOD = 10_000


def free_port_base(vehicles: int) -> int:
    """A port base whose companion and plant ranges (and GCS port) are all free now."""
    for base in range(21000, 30000, 200):
        if not taken_udp_ports([*range(base, base + vehicles), *range(base + 40, base + 40 + vehicles), base + 10]):
            return base
    raise RuntimeError("no free port range")


def fleet_command(mission: Path, out: Path, port_base: int) -> list[str]:
    return [sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
            "--port-base", str(port_base), "--quiet"]


def mission_time(run: Path, vehicle_id: int) -> float:
    path = run / f"controller_{vehicle_id}.csv"
    if not path.is_file():
        return -math.inf
    lines = path.read_text().splitlines()
    return float(lines[-2].split(",")[0]) if len(lines) > 3 else -math.inf   # [-1] may be partial


def zenoh_attacker(endpoints) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def record_attacks(session: zenoh.Session, fleet: str, captured: list[bytes]) -> None:
    """Everything a keyless attacker can put on vehicle 2's state key and the start key."""
    key = state_key(fleet, 2)
    forger = RecordSeal(os.urandom(32))                 # a key, but not the fleet's
    genuine = NeighbourState.decode(captured[-1][:NeighbourState.SIZE])
    rng = np.random.default_rng(5)

    def forged(**changes) -> NeighbourState:
        fields = dict(vehicle_id=2, sequence=genuine.sequence + 1, sample_time=genuine.sample_time,
                      position=genuine.position, velocity=genuine.velocity, error=genuine.error,
                      error_rate=genuine.error_rate, flags=genuine.flags)
        return NeighbourState(**{**fields, **changes})

    spoof = forged(position=(genuine.position[0] + 5.0, *genuine.position[1:]))
    attacks = [bytes(rng.integers(0, 256, int(n), dtype=np.uint8)) for n in rng.integers(0, 200, 30)]
    attacks += [forged(position=(math.nan,) * 3).encode(),                     # NaN, unsigned
                (99).to_bytes(2, "little") + captured[-1][2:],                # wrong version
                spoof.encode(), forger.seal(key, spoof.encode()),            # 5 m spoof
                forger.seal(key, forged(sequence=2**64 - 2).encode()),       # huge sequence
                forger.seal(key, forged(flags=StatusFlags.HOLD).encode()),   # forged HOLD
                captured[-1][:-1] + bytes([captured[-1][-1] ^ 1])]           # tampered genuine
    attacks += captured[:40]                                                  # old replays
    for k in range(100):                                                      # ramped spoof 0 -> 0.4 m
        ramp = forged(sequence=genuine.sequence + 1 + k,
                      position=(genuine.position[0] + 0.004 * k, *genuine.position[1:]))
        attacks.append(forger.seal(key, ramp.encode()))
    for payload in attacks:                                                   # ~1.5 s, bounded
        session.put(key, payload)
        time.sleep(0.01)
    start = MissionStart(1, 0.0, time.time())
    for payload in (start.encode(), forger.seal(mission_start_key(fleet), start.encode())):
        session.put(mission_start_key(fleet), payload)
    deadline = time.monotonic() + 5.0                                         # the flood, bounded
    for k in range(RECORD_FLOOD):
        session.put(key, spoof.encode() if k % 2 else forger.seal(key, spoof.encode()))
        if time.monotonic() > deadline:
            break


def port_flood(port: int) -> list[socket.socket]:
    """One junk byte from each of PORT_FLOOD_SOURCES source ports; returns a sample of the
    senders, kept open to check that nothing is ever sent back to them."""
    kept = []
    deadline = time.monotonic() + 20.0
    for k in range(PORT_FLOOD_SOURCES):
        if k % 20 == 0:
            time.sleep(0.001)        # ~10 000 datagrams/s: the companion's socket buffer keeps up
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.sendto(b"\xfd", ("127.0.0.1", port))
        if k % 120 == 0:
            sock.setblocking(False)
            kept.append(sock)
        else:
            sock.close()
        if time.monotonic() > deadline:
            break
    return kept


def plant_attacks(port: int) -> None:
    """Unsigned forced disarm of vehicle 2 and a stream takeover (ATTITUDE turned off)."""
    rogue = M.MAVLink(None, srcSystem=255, srcComponent=190)
    disarm = M.MAVLink_command_long_message(2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    silence = M.MAVLink_command_long_message(2, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                             M.MAVLINK_MSG_ID_ATTITUDE, -1, 0, 0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for k in range(20):                                                   # 0.2 s, bounded
            sock.sendto((disarm if k % 2 else silence).pack(rogue), ("127.0.0.1", port))
            time.sleep(0.01)


def nothing_came_back(sockets: list[socket.socket]) -> bool:
    for sock in sockets:
        try:
            sock.recv(65535)
            return False
        except BlockingIOError:
            pass
    return True


@pytest.fixture(scope="module")
def attacked_fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    raw = perturbed_raw(load_raw(PAPER), np.random.default_rng(11), Perturbation(track_frac=0.3, pair_frac=0.5))
    raw["duration_s"] = DURATION_S
    raw["companion"]["end_action"] = "hold"
    mission = tmp / "mission.yaml"
    mission.write_text(yaml.safe_dump(raw))
    run, second_run = tmp / "run", tmp / "second"
    port_base = free_port_base(3)
    launcher = subprocess.Popen(fleet_command(mission, run, port_base), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    kept, second = [], None
    try:
        wait_for(lambda: (run / "run.json").is_file(), 30, "run.json")
        network = json.loads((run / "run.json").read_text())["network"]
        with zenoh_attacker(network["zenoh"].values()) as session:
            captured = []
            subscriber = session.declare_subscriber(state_key(raw["fleet"], 2),
                                                    lambda s: captured.append(s.payload.to_bytes()))
            wait_for(lambda: min(mission_time(run, v) for v in (1, 2, 3)) > ATTACK_FROM_S and len(captured) > 60,
                     60, "the fleet tracking")
            second = subprocess.run(fleet_command(mission, second_run, port_base), capture_output=True,
                                    text=True, timeout=60)
            record_attacks(session, raw["fleet"], captured)
            kept = port_flood(network["companions"]["1"])
            plant_attacks(network["plant"]["2"])
            subscriber.undeclare()
        out, err = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    result = {"run": run, "code": launcher.returncode, "stderr": err, "second": second,
              "second_run": second_run, "quiet_senders": nothing_came_back(kept)}
    for sock in kept:
        sock.close()
    return result


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def test_the_attacked_fleet_completes_without_a_fail_safe(attacked_fleet):
    run = attacked_fleet["run"]
    assert attacked_fleet["code"] == 0, attacked_fleet["stderr"][-2000:]
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "completed" and info["signed"]
    kinds = {event["kind"] for event in info["events"]}
    assert not kinds & {"failsafe", "breach", "neighbour_lost", "link_lost", "aborted"}, kinds


def test_no_saturated_or_breached_step_while_attacked(attacked_fleet):
    run = attacked_fleet["run"]
    for vehicle in (1, 2, 3):
        log = load_log(run / f"controller_{vehicle}.csv")
        attacked = log["t_s"] >= ATTACK_FROM_S
        assert attacked.sum() > 100
        assert not log["sat_tilt"][attacked].any() and not log["sat_thrust"][attacked].any()
        assert not log["breach"].any()


def test_margins_match_the_unattacked_offline_flight(attacked_fleet):
    run = attacked_fleet["run"]
    attacked, offline = metrics(run), metrics(run / "variants" / "offline")
    assert attacked["min_barrier_margin"] >= offline["min_barrier_margin"] - 0.05


def test_every_attack_shows_in_the_counters(attacked_fleet):
    run = attacked_fleet["run"]
    rejected = metrics(run)["rejected_input"]
    records = rejected["neighbour_records"]
    for reason in ("wrong_size", "unsigned", "bad_mac", "old_stamp"):
        assert records[reason] > 0, (reason, records)
    assert rejected["mission_starts"] >= 2
    # (datagrams the kernel dropped from a full socket buffer never reach the counter)
    assert rejected["companion_mavlink"]["other_address"] >= PORT_FLOOD_SOURCES // 2
    assert rejected["plant_mavlink"]["unsigned"] >= 20
    report = (run / "report.md").read_text()
    assert f"bad_mac {records['bad_mac']}" in report
    assert f"other_address {rejected['companion_mavlink']['other_address']}" in report


def test_the_port_flood_got_nothing_back(attacked_fleet):
    assert attacked_fleet["quiet_senders"]


def test_a_second_fleet_on_the_same_ports_refuses_to_start(attacked_fleet):
    second = attacked_fleet["second"]
    assert second.returncode == 2
    assert len(second.stderr.strip().splitlines()) == 1, second.stderr
    assert not (attacked_fleet["second_run"] / "plant.log").exists()
