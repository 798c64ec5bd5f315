"""The companion's MAVLink port under a source-port flood: setpoint rate and loop latency.

Flies configs/paper_3quads.yaml with `blf-fleet run` (signed, real time, three companions on
loopback). Once the fleet tracks, one junk byte is sent to vehicle 1's companion port from each of
--sources source ports, as fast as this process can; with --flood-s the rounds repeat for that
long (default 0: one round, the attack of issue 11). Vehicle 1's setpoints as the plant received them
(setpoints_1.csv, kernel receive timestamps) give, inside the flood window and outside it: the
setpoint rate [Hz], the loop latency p50/p99 [ms] and the missed deadlines; the companions'
counters give how many datagrams were dropped as `other_address`.

    .venv/bin/python bench/port_flood.py [--sources 12000] [--flood-s 0] [--out DIR]

Goal (issue 11): during the flood, setpoint rate >= 99 Hz and loop latency p99 <= 2 ms.
"""
from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from blf_companion.runlog import load_log
from blf_companion.tools.fleet import taken_udp_ports

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_3quads.yaml"


def tracking_time(run: Path) -> float:
    """Vehicle 1's latest logged mission time [s] (-1 before tracking)."""
    path = run / "controller_1.csv"
    lines = path.read_text().splitlines() if path.is_file() else []
    return float(lines[-2].split(",")[0]) if len(lines) > 3 else -1.0


def flood(port: int, sources: int, repeat_s: float) -> int:
    """Rounds of one byte to ``port`` from each of ``sources`` fresh source ports, until
    ``repeat_s`` have passed (at least one round); returns the datagrams sent."""
    sent, until = 0, time.monotonic() + repeat_s
    while True:
        for _ in range(sources):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.sendto(b"\xfd", ("127.0.0.1", port))
        sent += sources
        if time.monotonic() >= until:
            return sent


def window_figures(setpoints, t0: float, t1: float) -> str:
    inside = (setpoints["t_s"] >= t0) & (setpoints["t_s"] < t1)
    n = int(inside.sum())
    if n < 2:
        return "no setpoints"
    latency = setpoints["latency_ms"][inside]
    span = setpoints["t_s"][inside][-1] - setpoints["t_s"][inside][0]
    return (f"rate {(n - 1) / span:6.1f} Hz, latency p50 {np.percentile(latency, 50):.2f} ms, "
            f"p99 {np.percentile(latency, 99):.2f} ms, missed deadlines {100 * setpoints['late'][inside].mean():.2f} %")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sources", type=int, default=12000, help="source ports per flood round")
    parser.add_argument("--flood-s", type=float, default=0.0, help="repeat the rounds this long [s]")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default: a temp dir)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="port-flood-"))
    run = args.out or work / "run"
    mission = yaml.safe_load(PAPER.read_text())
    mission["duration_s"] = 9.0 + args.flood_s
    mission["companion"]["end_action"] = "hold"
    path = work / "mission.yaml"
    path.write_text(yaml.safe_dump(mission))
    base = next(b for b in range(31000, 40000, 200)
                if not taken_udp_ports([*range(b, b + 3), *range(b + 40, b + 43), b + 10]))
    launcher = subprocess.Popen([sys.executable, "-m", "blf_companion.tools.cli", "run", str(path), "--out",
                                 str(run), "--port-base", str(base), "--quiet", "--no-compare"])
    deadline = time.monotonic() + 60
    while tracking_time(run) < 3.0:
        if time.monotonic() > deadline or launcher.poll() is not None:
            print("the fleet did not start tracking", file=sys.stderr)
            launcher.kill()
            return 1
        time.sleep(0.1)
    port = json.loads((run / "run.json").read_text())["network"]["companions"]["1"]
    t_start = tracking_time(run)
    began = time.monotonic()
    sent = flood(port, args.sources, args.flood_s)
    flood_s = time.monotonic() - began
    t_end = max(tracking_time(run), t_start + 0.5)      # at least half a second after the start
    launcher.wait(timeout=120)
    setpoints = load_log(run / "setpoints_1.csv")
    rejected = json.loads((run / "metrics.json").read_text())["rejected_input"]["companion_mavlink"]
    print(f"port flood at vehicle 1's companion (udp {port}): {sent} datagrams from fresh source ports "
          f"in {flood_s:.2f} s, mission time {t_start:.1f}-{t_end:.1f} s; dropped as other_address: "
          f"{rejected.get('other_address', 0)}")
    print(f"  before the flood (1.0 s to {t_start:.1f} s): {window_figures(setpoints, 1.0, t_start)}")
    print(f"  during the flood:                  {window_figures(setpoints, t_start, t_end)}")
    print(f"  after it:                          {window_figures(setpoints, t_end, mission['duration_s'])}")
    print(f"run folder: {run}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
