"""Benchmark: how many vehicles sim-plant runs in real time (speed 1, 100 Hz telemetry).

For each fleet size N it starts ``sim-plant --vehicles N`` as a process on loopback and plays N
companions itself: it listens on the N companion ports, answers every ``--answer-every``-th
ATTITUDE of each vehicle with a SET_ATTITUDE_TARGET stamped with that sample's time_boot_ms, as
a companion does (1: at the telemetry rate; the plant matches it to the sample for its loop
latency; hover thrust, so the vehicles stay on the ground and the run stays bounded), arms
every vehicle and switches it to OFFBOARD. The client is light (frames found by their headers,
only HEARTBEAT and ATTITUDE read, the setpoint packed by blf_companion.fast_mavlink), so that
it leaves the plant its core. Then, over ``--window`` seconds of wall time, it measures

* the real-time factor: advance of the vehicles' time_boot_ms / wall time (1.00 = real time);
* the plant's CPU time (user + system, from /proc/<pid>/stat) per wall second, and per vehicle;
* the plant's CPU per vehicle-second of plant time [ms] (CPU / (N x plant time advanced)): the
  cost figure that does not change when a busy machine slows the plant below real time;
* the ATTITUDE rate received and the setpoint rate sent per vehicle [Hz of wall time];
* the load client's own CPU [cores] and the plant's wake-ups per wall second (voluntary context
  switches: each wait that slept).

Goal (issue: sim_plant): 100 vehicles in real time on one core. Run:

    .venv/bin/python bench/plant_scale.py            # N = 1, 10, 50, 100
    .venv/bin/python bench/plant_scale.py --sizes 100 --window 20
    .venv/bin/python bench/plant_scale.py --sizes 50 100 --repeat 3   # alternate sizes, 3 rounds

The benchmark's own client runs in this process (the machine's other core); loopback only.
"""
from __future__ import annotations

import argparse
import os
import selectors
import struct
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from blf_companion.fast_mavlink import AttitudeTargetEncoder  # noqa: E402
from sim_plant.cli import DEFAULT_VEHICLE  # noqa: E402
from sim_plant.client import clients_for_fleet, start_plant  # noqa: E402

HOVER_THRUST = DEFAULT_VEHICLE["mass_kg"] * 9.81 / DEFAULT_VEHICLE["max_thrust_n"]
CLK_TCK = os.sysconf("SC_CLK_TCK")
OFFBOARD = 6
ATTITUDE_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE
HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_HEARTBEAT_HEAD = struct.Struct("<IBBB")      # custom_mode, type, autopilot, base_mode (wire order)


def wakeups(pid: int) -> int:
    """Voluntary context switches of process ``pid``'s threads so far (each wait that slept)."""
    total = 0
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/status") as f:
            total += sum(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))
    return total


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


class LoadClient:
    """The companions of the run, light enough to leave the plant its core: per vehicle, datagrams
    are split into frames by their headers (unsigned MAVLink 2); HEARTBEAT gives armed and mode,
    every ``every``-th ATTITUDE is answered by a SET_ATTITUDE_TARGET stamped with its
    time_boot_ms (packed by blf_companion.fast_mavlink), the rest is skipped undecoded."""

    def __init__(self, clients, every: int):
        self.clients, self.every = clients, every
        self.encoders = [AttitudeTargetEncoder(c.tx) for c in clients]
        self.count = [0] * len(clients)               # ATTITUDE frames received
        self.time_ms = [0] * len(clients)             # latest ATTITUDE time_boot_ms [ms]
        self.mode = [None] * len(clients)             # (armed, PX4 main mode) from the latest HEARTBEAT
        self.sent = 0                                 # setpoints sent
        self.selector = selectors.DefaultSelector()
        for k, c in enumerate(clients):
            self.selector.register(c.sock, selectors.EVENT_READ, k)

    def serve(self, timeout: float) -> None:
        """Wait up to ``timeout`` s [wall] and handle what arrived."""
        for key, _ in self.selector.select(timeout):
            k = key.data
            client = self.clients[k]
            while True:
                try:
                    data, client.plant_address = client.sock.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                pos, size = 0, len(data)
                while size - pos >= 12 and data[pos] == mavlink.PROTOCOL_MARKER_V2:
                    length = data[pos + 1]
                    msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
                    if msg_id == ATTITUDE_ID:
                        self._answer(k, int.from_bytes(data[pos + 10:pos + 10 + min(length, 4)], "little"))
                    elif msg_id == HEARTBEAT_ID:
                        head = data[pos + 10:pos + 10 + min(length, _HEARTBEAT_HEAD.size)]
                        custom_mode, _, _, base_mode = _HEARTBEAT_HEAD.unpack(head.ljust(_HEARTBEAT_HEAD.size, b"\0"))
                        self.mode[k] = (bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), (custom_mode >> 16) & 0xFF)
                    pos += 12 + length

    def _answer(self, k: int, sample_ms: int) -> None:
        self.time_ms[k] = sample_ms
        self.count[k] += 1
        if self.count[k] % self.every == 0:
            client = self.clients[k]
            client.sock.sendto(self.encoders[k].pack(sample_ms, client.target_system, 1, 7, (1.0, 0.0, 0.0, 0.0),
                                                     (0.0, 0.0, 0.0), HOVER_THRUST), client.plant_address)
            client.tx.seq = (client.tx.seq + 1) & 0xFF
            self.sent += 1

    def command_pending(self) -> bool:
        """Arm, then OFFBOARD, each vehicle not there yet; False when every vehicle is armed in OFFBOARD."""
        pending = False
        for client, mode in zip(self.clients, self.mode):
            if mode is None:
                pending = True
            elif not mode[0]:
                client.send(client.command_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
                pending = True
            elif mode[1] != OFFBOARD:
                client.send(client.command_message(mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD, 0))
                pending = True
        return pending

    def close(self) -> None:
        self.selector.close()


def run_size(n: int, window_s: float, answer_every: int, warmup_s: float, log_path: Path) -> dict:
    clients = clients_for_fleet(n)
    plant = start_plant(["--vehicles", str(n), "--speed", "1", "--telemetry-hz", "100", "--log-level", "WARNING"],
                        clients[0].port, log_path)
    load = LoadClient(clients, answer_every)
    try:
        start = time.monotonic()
        ready_since = None
        while ready_since is None or time.monotonic() - ready_since < warmup_s:
            if plant.poll() is not None:
                raise RuntimeError(f"sim-plant exited: {log_path.read_text()}")
            if time.monotonic() - start > warmup_s + 60:
                raise RuntimeError(f"N={n}: vehicles not all armed and in OFFBOARD after 60 s")
            if ready_since is None and not load.command_pending():      # retried every 0.5 s
                ready_since = time.monotonic()
            until = time.monotonic() + 0.5
            while (now := time.monotonic()) < until:
                load.serve(until - now)
        wall0, cpu0, own0, wake0 = time.monotonic(), cpu_seconds(plant.pid), time.process_time(), wakeups(plant.pid)
        time0, count0, sent0 = list(load.time_ms), list(load.count), load.sent
        end = wall0 + window_s
        while (now := time.monotonic()) < end:
            load.serve(end - now)
        wall, cpu, own = time.monotonic() - wall0, cpu_seconds(plant.pid) - cpu0, time.process_time() - own0
        woken = wakeups(plant.pid) - wake0
        sim = sum(b - a for a, b in zip(time0, load.time_ms)) / n / 1000.0
        rate = sum(b - a for a, b in zip(count0, load.count)) / n / wall
        return dict(n=n, rtf=sim / wall, cpu_core=cpu / wall, cpu_per_vehicle_ms=1000 * cpu / wall / n,
                    cpu_per_vehicle_plant_s_ms=1000 * cpu / (sim * n), attitude_hz=rate,
                    setpoint_hz=(load.sent - sent0) / n / wall, client_core=own / wall, wakeups_hz=woken / wall)
    finally:
        load.close()
        plant.terminate()
        plant.wait(10)
        for c in clients:
            c.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 50, 100])
    p.add_argument("--window", type=float, default=10.0, help="measurement window [s wall]")
    p.add_argument("--warmup", type=float, default=2.0, help="settling time before measuring [s wall]")
    p.add_argument("--answer-every", type=int, default=1,
                   help="in the window, answer every K-th ATTITUDE of a vehicle (1: at the telemetry rate)")
    p.add_argument("--repeat", type=int, default=1, help="rounds over --sizes (alternating sizes)")
    args = p.parse_args()
    if args.answer_every < 1 or args.repeat < 1 or args.window <= 0 or min(args.sizes) < 1:
        p.exit(2, "plant_scale: --answer-every, --repeat, --sizes must be >= 1 and --window > 0\n")
    print(f"sim-plant scale benchmark: speed 1, telemetry 100 Hz, all armed in OFFBOARD, every "
          f"{args.answer_every}. ATTITUDE answered by a SET_ATTITUDE_TARGET; {os.cpu_count()} CPUs; "
          f"window {args.window:g} s; load average {' / '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'N':>5} {'real-time factor':>17} {'plant CPU [cores]':>18} {'CPU per vehicle [ms/s]':>23} "
          f"{'per vehicle-s of plant time [ms]':>33} {'ATTITUDE rx [Hz]':>17} {'setpoints tx [Hz]':>18} "
          f"{'client CPU [cores]':>19} {'plant wake-ups [1/s]':>21}")
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for n in args.sizes:
                r = run_size(n, args.window, args.answer_every, args.warmup,
                             Path(tmp) / f"plant_{n}.log")
                print(f"{r['n']:>5} {r['rtf']:>17.3f} {r['cpu_core']:>18.3f} {r['cpu_per_vehicle_ms']:>23.2f} "
                      f"{r['cpu_per_vehicle_plant_s_ms']:>33.2f} {r['attitude_hz']:>17.1f} "
                      f"{r['setpoint_hz']:>18.1f} {r['client_core']:>19.3f} {r['wakeups_hz']:>21.0f}", flush=True)
    print(f"load average after: {' / '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
