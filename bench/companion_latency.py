"""Companion latency: telemetry datagram received -> SET_ATTITUDE_TARGET sent, three vehicles.

Flies configs/paper_3quads.yaml through sim_plant (real time) with three blf-companion processes
on loopback, then reads every setpoint's latency (sample_age_ms) and the control step's wall
time (compute_us) from the controller logs, and prints p50 / p99 per vehicle and overall, with
each companion's CPU per control step in TRACK (every thread of its process; companion_<id>.json
track_cpu).

    .venv/bin/python bench/companion_latency.py [--duration 20] [--speed 1] [--out DIR]

Goal (issue 4): p50 <= 0.2 ms, p99 <= 1 ms on the development machine with three vehicles.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from blf_companion.tools.fleet import free_tcp_ports
from blf_companion.runlog import controller_log_path, load_log
from sim_plant.client import bind_consecutive, start_plant

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_3quads.yaml"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="mission time to fly [s]")
    parser.add_argument("--speed", type=float, default=1.0, help="plant speed-up")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: a temp dir)")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="companion-latency-"))
    out.mkdir(parents=True, exist_ok=True)

    mission = yaml.safe_load(PAPER.read_text())
    udp = bind_consecutive(len(mission["vehicles"]))
    udp_base = udp[0].getsockname()[1]
    for s in udp:
        s.close()
    zenoh_ports = free_tcp_ports(len(mission["vehicles"]))
    for k, vehicle in enumerate(mission["vehicles"]):
        vehicle["autopilot_url"] = f"udpin:127.0.0.1:{udp_base + k}"
        vehicle["zenoh"] = {"listen": [f"tcp/127.0.0.1:{zenoh_ports[k]}"],
                            "connect": [f"tcp/127.0.0.1:{p}" for p in zenoh_ports[:k]]}
    mission["duration_s"] = args.duration
    mission["companion"] = {"end_action": "hold", "log_dir": str(out)}
    config = out / "mission.yaml"
    config.write_text(yaml.safe_dump(mission))

    plant = start_plant(["--config", str(config), "--speed", str(args.speed)], udp_base, out / "plant.log")
    companions = [subprocess.Popen([sys.executable, "-m", "blf_companion.companion_cli", "--config", str(config),
                                    "--vehicle", str(v["id"])], stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL) for v in mission["vehicles"]]
    try:
        deadline = time.monotonic() + args.duration / args.speed + 60.0
        codes = [c.wait(timeout=max(1.0, deadline - time.monotonic())) for c in companions]
    finally:
        for process in companions + [plant]:
            if process.poll() is None:
                process.terminate()
                process.wait(timeout=10)
    print(f"run folder: {out}; companion exit codes {codes}")
    all_latency, all_compute, cpu_per_step_ms = [], [], []
    for v in mission["vehicles"]:
        track_cpu = json.loads((out / f"companion_{v['id']}.json").read_text()).get("track_cpu") or {}
        cpu_per_step_ms.append(track_cpu.get("cpu_per_step_ms", math.nan))
        log = load_log(controller_log_path(out, v["id"]))
        latency, compute = log["sample_age_ms"], log["compute_us"]
        all_latency.append(latency)
        all_compute.append(compute)
        print(f"vehicle {v['id']}: {len(log)} setpoints, latency p50 {np.percentile(latency, 50):.3f} ms "
              f"p99 {np.percentile(latency, 99):.3f} ms max {latency.max():.3f} ms; control step "
              f"p50 {np.percentile(compute, 50):.1f} us p99 {np.percentile(compute, 99):.1f} us; "
              f"CPU per step {cpu_per_step_ms[-1]:.3f} ms")
    latency, compute = np.concatenate(all_latency), np.concatenate(all_compute)
    print(f"all: {latency.size} setpoints, telemetry received -> setpoint sent p50 "
          f"{np.percentile(latency, 50):.3f} ms, p99 {np.percentile(latency, 99):.3f} ms "
          f"(goal p50 <= 0.2 ms, p99 <= 1 ms); control step p50 {np.percentile(compute, 50):.1f} us, "
          f"p99 {np.percentile(compute, 99):.1f} us; companion CPU per step mean {np.mean(cpu_per_step_ms):.3f} ms "
          f"(load average {os.getloadavg()[0]:.2f})")
    return 0 if all(code == 0 for code in codes) else 1


if __name__ == "__main__":
    sys.exit(main())
