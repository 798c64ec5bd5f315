"""Kernel-level neighbour loss (blf-fleet run --neighbour-loss-kernel): the fleet in a private
network namespace where nftables drops each vehicle's Zenoh packets. Skips cleanly where this
machine cannot (not root, no nft)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from blf_companion.mission import load_mission
from blf_companion.runlog import controller_log_path, load_log
from blf_companion.tools import netns
from blf_companion.tools.cli import fleet
from missions import shortened

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_3quads.yaml"
SEPARATION_FLOOR_M = 0.4     # paper formation: closest pair 0.5 m, less Omega_z,pair 0.1 m
needs_kernel_loss = pytest.mark.skipif(netns.unavailable() is not None,
                                       reason=f"kernel-level loss: {netns.unavailable()}")

# Run in a child process (pytest itself must stay in the host's namespace): a receiver on a
# "Zenoh port", 1000 datagrams to it from vehicle 7's group id and 100 from the launcher's.
PROBE = r"""
import json, socket, subprocess, sys
from blf_companion.tools import netns
netns.enter_private_network()
r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
r.setsockopt(socket.SOL_SOCKET, 33, 1 << 23)                  # SO_RCVBUFFORCE: hold them all
r.bind(("127.0.0.1", 0))
port = r.getsockname()[1]
netns.install([7], [port], 0.5, protocol="udp")
send = ("import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "for _ in range({n}): s.sendto(b'{tag}', ('127.0.0.1', %d))" % port)
subprocess.run([sys.executable, "-c", send.format(n=1000, tag="v")], group=netns.vehicle_gid(7), check=True)
subprocess.run([sys.executable, "-c", send.format(n=100, tag="l")], check=True)
r.setblocking(False)
got = {"v": 0, "l": 0}
try:
    for _ in range(2000):
        got[r.recv(8).decode()] += 1
except BlockingIOError:
    pass
print(json.dumps({"received": got, "counters": netns.counters()["7"]}))
"""


@needs_kernel_loss
def test_the_kernel_drops_a_vehicles_packets_with_the_probability_and_counts_them():
    host_rules = subprocess.run(["nft", "list", "ruleset"], capture_output=True, text=True).stdout
    done = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    counters, received = result["counters"], result["received"]
    assert counters["sent"] == 1000                               # every packet of vehicle 7 marked
    assert counters["dropped"] + received["v"] == 1000            # the dropped ones, and only they, are gone
    assert 400 < counters["dropped"] < 600                        # P = 0.5 (binomial: ±5 sigma is ±80)
    assert received["l"] == 100                                   # the launcher's packets untouched
    # The table lived and died with the private namespace: the host's rules are as they were.
    assert subprocess.run(["nft", "list", "ruleset"], capture_output=True, text=True).stdout == host_rules


# data_only: vehicle 7 sends 1000 datagrams that open with a Zenoh FRAME header (id 5; 0x25 with
# its reliable flag set) and 300 that open with a KEEP_ALIVE header (id 4).
PROBE_DATA = r"""
import json, socket, subprocess, sys
from blf_companion.tools import netns
netns.enter_private_network()
r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
r.setsockopt(socket.SOL_SOCKET, 33, 1 << 23)
r.bind(("127.0.0.1", 0))
port = r.getsockname()[1]
netns.install([7], [port], 0.5, protocol="udp", data_only=True)
send = ("import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
        "for k in range(1300): s.sendto((b'\\x05', b'\\x25', b'\\x04')[0 if k < 500 else 1 if k < 1000 else 2] + b'rec',"
        " ('127.0.0.1', %d))" % port)
subprocess.run([sys.executable, "-c", send], group=netns.vehicle_gid(7), check=True)
r.setblocking(False)
got = {"data": 0, "keep_alive": 0}
try:
    for _ in range(2000):
        got["keep_alive" if r.recv(8)[0] == 4 else "data"] += 1
except BlockingIOError:
    pass
print(json.dumps({"received": got, "counters": netns.counters()["7"]}))
"""


@needs_kernel_loss
def test_with_data_only_the_kernel_drops_zenoh_data_datagrams_and_spares_the_links_own_messages():
    done = subprocess.run([sys.executable, "-c", PROBE_DATA], capture_output=True, text=True, timeout=60,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    counters, received = result["counters"], result["received"]
    assert counters["sent"] == 1000                               # the data datagrams, both headers
    assert counters["dropped"] + received["data"] == 1000 and 400 < counters["dropped"] < 600
    assert received["keep_alive"] == 300                          # never marked, never dropped


@needs_kernel_loss
def test_paper_mission_with_a_fifth_of_the_zenoh_packets_dropped_completes_or_holds_confirmed(tmp_path):
    mission = shortened(tmp_path, 6.0)
    out = tmp_path / "run"
    code = subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
                           "--quiet", "--no-compare", "--port-base", "29540", "--neighbour-loss-kernel", "0.2"],
                          capture_output=True, text=True, timeout=240, cwd=ROOT).returncode
    info = json.loads((out / "run.json").read_text())
    packets = info["neighbour_loss_kernel"]["packets"]
    assert all(packets[vid]["dropped"] > 0 for vid in ("1", "2", "3"))      # the loss did happen, per vehicle
    sent, dropped = (sum(p[k] for p in packets.values()) for k in ("sent", "dropped"))
    assert sent > 300 and 0.13 < dropped / sent < 0.27            # at P = 0.2 (±4 sigma at 300 packets)
    metrics = json.loads((out / "metrics.json").read_text())
    if code == 0:                                                 # completed: no breach
        assert metrics["status"] == "completed" and metrics["min_barrier_margin"] > 0
    else:                                                         # or every vehicle held, confirmed
        assert code == 1
        acks = {e["vehicle"]: e["detail"] for e in info["events"] if e["kind"] == "failsafe_ack"}
        lost = {e["vehicle"] for e in info["events"] if e["kind"] == "neighbour_lost"}
        assert lost and all(acks.get(v) == "hold accepted" for v in lost)
    if metrics["min_separation_m"] is not None:                   # it flew
        assert metrics["min_separation_m"] > SEPARATION_FLOOR_M


@needs_kernel_loss
def test_with_records_over_udp_a_fifth_of_them_lost_the_paper_mission_completes(tmp_path):
    # tcp+udp: the session, declarations and liveliness over TCP, the records (best effort) over
    # UDP, and only the UDP packets dropped. The records did take the lossy link (the kernel saw
    # about one packet per record and neighbour), a fifth were lost, and no neighbour was.
    mission_path = shortened(tmp_path, 6.0)
    mission = load_mission(mission_path)
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission_path), "--out", str(out),
                           "--quiet", "--no-compare", "--port-base", "29640", "--zenoh-transport", "tcp+udp",
                           "--neighbour-loss-kernel", "0.2"], capture_output=True, text=True, timeout=240, cwd=ROOT)
    info = json.loads((out / "run.json").read_text())
    assert info["neighbour_loss_kernel"]["protocol"] == "udp" and info["neighbour_loss_kernel"]["data_only"]
    packets = info["neighbour_loss_kernel"]["packets"]
    for vid in mission.vehicle_ids:
        steps = len(load_log(controller_log_path(out, vid)))           # one record per control step
        records = steps * len(mission.neighbours(vid))                  # to each neighbour
        assert packets[str(vid)]["sent"] > 0.9 * records                # they went over UDP, not TCP
    sent, dropped = (sum(p[k] for p in packets.values()) for k in ("sent", "dropped"))
    assert 0.15 < dropped / sent < 0.25                           # P = 0.2 (±0.05: over 6 sigma from 2600 packets)
    assert [e for e in info["events"] if e["kind"] == "neighbour_lost"] == []
    metrics = json.loads((out / "metrics.json").read_text())
    assert done.returncode == 0 and metrics["status"] == "completed", done.stderr
    assert metrics["min_barrier_margin"] > 0 and metrics["min_separation_m"] > SEPARATION_FLOOR_M


def test_kernel_loss_is_refused_in_one_line_where_it_cannot_be_had(tmp_path, capsys, monkeypatch):
    assert fleet(["run", str(PAPER), "--out", str(tmp_path / "a"), "--neighbour-loss-kernel", "1.5"]) == 2
    assert capsys.readouterr().err.strip() == "blf-fleet: --neighbour-loss-kernel must be in [0, 1)"
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert fleet(["run", str(PAPER), "--out", str(tmp_path / "b"), "--neighbour-loss-kernel", "0.2"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["blf-fleet: --neighbour-loss-kernel needs root (a private network namespace and nftables rules)"]


def test_the_multi_link_transport_is_refused_behind_a_router_or_over_a_vehicles_own_zenoh_config(tmp_path, capsys):
    rings = ROOT / "configs" / "rings_10quads.yaml"                # 10 vehicles: a router, not the mesh
    assert fleet(["run", str(rings), "--out", str(tmp_path / "a"), "--zenoh-transport", "tcp+udp"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "blf-fleet: --zenoh-transport tcp+udp needs the mesh of peers (at most 5 vehicles; 10 fly behind a router)"]
    raw = yaml.safe_load(PAPER.read_text())
    raw["vehicles"][1]["zenoh"] = {"config_file": str(ROOT / "configs" / "zenoh_secure_example.json5")}
    secured = tmp_path / "secured.yaml"
    secured.write_text(yaml.safe_dump(raw, sort_keys=False))
    assert fleet(["run", str(secured), "--out", str(tmp_path / "b"), "--zenoh-transport", "tcp+udp"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"blf-fleet: --zenoh-transport tcp+udp brings its own Zenoh config; vehicle {raw['vehicles'][1]['id']} "
        "has zenoh.config_file set"]
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()   # nothing started or written
