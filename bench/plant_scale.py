"""Benchmark: how many vehicles sim-plant runs in real time (speed 1, 100 Hz telemetry).

For each fleet size N it starts ``sim-plant --vehicles N`` as a process on loopback and plays N
companions itself (sim_plant.client): it listens on the N companion ports, arms every vehicle,
streams SET_ATTITUDE_TARGET to each at ``--setpoint-hz`` like a companion (hover thrust, so the
vehicles stay on the ground and the run stays bounded) and switches them to OFFBOARD. Then,
over ``--window`` seconds of wall time, it measures

* the real-time factor: advance of the vehicles' time_boot_ms / wall time (1.00 = real time);
* the plant's CPU time (user + system, from /proc/<pid>/stat) per wall second, and per vehicle;
* the ATTITUDE rate received per vehicle (should be the 100 Hz telemetry rate).

Goal (issue: sim_plant): 100 vehicles in real time on one core. Run:

    .venv/bin/python bench/plant_scale.py            # N = 1, 10, 50, 100
    .venv/bin/python bench/plant_scale.py --sizes 100 --window 20

The benchmark's own client runs in this process (the machine's other core); loopback only.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_plant.cli import DEFAULT_VEHICLE  # noqa: E402
from sim_plant.client import clients_for_fleet, pump, start_plant  # noqa: E402

HOVER_THRUST = DEFAULT_VEHICLE["mass_kg"] * 9.81 / DEFAULT_VEHICLE["max_thrust_n"]
CLK_TCK = os.sysconf("SC_CLK_TCK")
OFFBOARD = 6


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def sample(clients) -> tuple[list[int], list[int], int]:
    """(time_boot_ms per vehicle, ATTITUDE count per vehicle, messages sent to all vehicles)."""
    return ([c.latest["ATTITUDE"].time_boot_ms for c in clients], [c.received["ATTITUDE"] for c in clients],
            sum(c.sent for c in clients))


def run_size(n: int, window_s: float, setpoint_hz: float, warmup_s: float, log_path: Path) -> dict:
    clients = clients_for_fleet(n)
    plant = start_plant(["--vehicles", str(n), "--speed", "1", "--telemetry-hz", "100", "--log-level", "WARNING"],
                        clients[0].port, log_path)
    try:
        start = time.monotonic()
        next_command = start
        measuring = None
        while True:
            if plant.poll() is not None:
                raise RuntimeError(f"sim-plant exited: {log_path.read_text()}")
            pump(clients, 0.01)
            now = time.monotonic()
            known = [c for c in clients if c.plant_address is not None]
            for c in known:
                if not c.streaming:
                    c.stream(lambda c=c: c.attitude_target(thrust=HOVER_THRUST), setpoint_hz)
            if now >= next_command:                  # arm, then OFFBOARD, retried every 0.5 s
                next_command = now + 0.5
                for c in known:
                    if not c.armed:
                        c.send(c.command_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1))
                    elif c.main_sub_mode != (OFFBOARD, 0):
                        c.send(c.command_message(mavlink.MAV_CMD_DO_SET_MODE, 1, OFFBOARD, 0))
            ready = len(known) == n and all(c.armed and c.main_sub_mode == (OFFBOARD, 0) for c in clients)
            if measuring is None and ready and now - start > warmup_s:
                measuring = (now, cpu_seconds(plant.pid), *sample(clients))
            if measuring is not None and now - measuring[0] >= window_s:
                wall = now - measuring[0]
                cpu = cpu_seconds(plant.pid) - measuring[1]
                sim_ms, count, sent = sample(clients)
                sim = sum(b - a for a, b in zip(measuring[2], sim_ms)) / n / 1000.0
                rate = sum(b - a for a, b in zip(measuring[3], count)) / n / wall
                return dict(n=n, rtf=sim / wall, cpu_core=cpu / wall, cpu_per_vehicle_ms=1000 * cpu / wall / n,
                            attitude_hz=rate, setpoint_hz=(sent - measuring[4]) / n / wall)
            if now - start > warmup_s + 60:
                raise RuntimeError(f"N={n}: vehicles not all armed and in OFFBOARD after 60 s")
    finally:
        plant.terminate()
        plant.wait(10)
        for c in clients:
            c.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 50, 100])
    p.add_argument("--window", type=float, default=10.0, help="measurement window [s wall]")
    p.add_argument("--warmup", type=float, default=2.0, help="settling time before measuring [s wall]")
    p.add_argument("--setpoint-hz", type=float, default=50.0, help="companion setpoint rate per vehicle")
    args = p.parse_args()
    print(f"sim-plant scale benchmark: speed 1, telemetry 100 Hz, SET_ATTITUDE_TARGET {args.setpoint_hz:g} Hz "
          f"per vehicle, all armed in OFFBOARD; {os.cpu_count()} CPUs; window {args.window:g} s")
    print(f"{'N':>5} {'real-time factor':>17} {'plant CPU [cores]':>18} {'CPU per vehicle [ms/s]':>23} "
          f"{'ATTITUDE rx [Hz]':>17} {'setpoints tx [Hz]':>18}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            r = run_size(n, args.window, args.setpoint_hz, args.warmup, Path(tmp) / f"plant_{n}.log")
            print(f"{r['n']:>5} {r['rtf']:>17.3f} {r['cpu_core']:>18.3f} {r['cpu_per_vehicle_ms']:>23.2f} "
                  f"{r['attitude_hz']:>17.1f} {r['setpoint_hz']:>18.1f}", flush=True)


if __name__ == "__main__":
    main()
