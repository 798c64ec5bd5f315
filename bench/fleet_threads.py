"""Benchmark: where a saturated fleet's CPU and latency go, per process thread (Linux /proc).

Flies bench/fleet_scale.py's mission (N vehicles hovering in formation, ring graph) through
`blf-fleet run --no-gcs --vehicles-per-process K` at speed 1 and, over ``--window`` seconds of
wall time starting ``--after`` seconds after the launch (in TRACK), reads /proc/<pid>/task/* of
the plant and of the companion process flying vehicle 1. Prints per thread (by its name: zenoh's
are ``app-0``, ``rx-0``, ``tx-0``, ...) its CPU [cores] (and the system part) and its voluntary (sleeps) and involuntary
(preemptions) context switches per second, then, from the run's logs, the two views of the loop
latency: inside the companions (telemetry read -> setpoint sent, companion_<id>.json, p50 / p99
of the vehicles' figures) and from the plant (its send -> the setpoint's arrival, metrics.json),
and how the plant-side samples above the p99 group in 10 ms ticks (many per tick: processes off
their cores, not single slow vehicles). ``--plant-nice N`` renices the plant once it runs.

    .venv/bin/python bench/fleet_threads.py [--vehicles 50] [--vehicles-per-process 25]
        [--duration 25] [--after 14] [--window 4] [--plant-nice 0] [--port-base 33540]

Environment passes through to the run (e.g. ``ZENOH_RUNTIME`` for zenoh's thread pools).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from blf_companion.runlog import load_log, setpoint_log_path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_scale import mission  # noqa: E402  (a sibling bench script)

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def fail(message: str) -> None:
    """Bad input: one line on stderr, exit 2."""
    print(f"fleet_threads: {message}", file=sys.stderr)
    sys.exit(2)


def find_process(*needles: str) -> int | None:
    """The pid of the first process whose command line holds every one of ``needles``."""
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if all(needle in cmdline for needle in needles):
                return int(entry)
    return None


def threads(pid: int) -> dict[int, tuple[str, int, int, int]]:
    """Per thread id: (name, CPU ticks user, system, voluntary, involuntary context switches)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        base = f"/proc/{pid}/task/{tid}"
        try:
            fields = Path(f"{base}/stat").read_text().rsplit(")", 1)[1].split()
            status = dict(line.split(":\t", 1) for line in Path(f"{base}/status").read_text().splitlines()
                          if ":\t" in line)
            out[int(tid)] = (Path(f"{base}/comm").read_text().strip(), int(fields[11]), int(fields[12]),
                             int(status["voluntary_ctxt_switches"]), int(status["nonvoluntary_ctxt_switches"]))
        except (OSError, KeyError, IndexError):
            pass                                    # a thread that ended meanwhile
    return out


def print_threads(label: str, before: dict, after: dict, window_s: float) -> None:
    for tid, (name, user, system, vol, invol) in sorted(after.items()):
        if tid in before:
            _, user0, system0, vol0, invol0 = before[tid]
            cores = (user - user0 + system - system0) / TICKS_PER_S / window_s
            print(f"  {label:10s} {name:16s} CPU {cores:5.2f} cores "
                  f"(system {(system - system0) / TICKS_PER_S / window_s:4.2f})   "
                  f"sleeps {(vol - vol0) / window_s:6.0f}/s   preemptions {(invol - invol0) / window_s:6.0f}/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, default=50)
    parser.add_argument("--vehicles-per-process", type=int, default=25, metavar="K")
    parser.add_argument("--duration", type=float, default=25.0, help="mission length [s]")
    parser.add_argument("--after", type=float, default=14.0, help="start of the window after the launch [s]")
    parser.add_argument("--window", type=float, default=4.0, help="measured window [s of wall time]")
    parser.add_argument("--plant-nice", type=int, default=0, help="niceness given to the plant (default 0)")
    parser.add_argument("--port-base", type=int, default=33540)
    args = parser.parse_args()
    if args.vehicles < 1 or args.vehicles_per_process < 1 or args.window <= 0 or args.after < 0:
        fail("--vehicles and --vehicles-per-process must be >= 1, --window > 0, --after >= 0")
    if args.after + args.window >= args.duration:
        fail("the window must end before the mission (--after + --window < --duration)")
    with tempfile.TemporaryDirectory() as tmp:
        path, out = Path(tmp) / "fleet.yaml", Path(tmp) / "run"
        path.write_text(yaml.safe_dump(mission(args.vehicles, args.duration)))
        launched = time.monotonic()
        run = subprocess.Popen([sys.executable, "-m", "blf_companion.tools.cli", "run", str(path), "--out", str(out),
                                "--quiet", "--no-compare", "--no-gcs", "--port-base", str(args.port_base),
                                "--vehicles-per-process", str(args.vehicles_per_process)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            plant = companion = None
            deadline = launched + args.after
            while time.monotonic() < deadline and run.poll() is None:
                plant = plant or find_process("sim_plant.cli", str(path))
                if plant and args.plant_nice and os.getpriority(os.PRIO_PROCESS, plant) != args.plant_nice:
                    os.setpriority(os.PRIO_PROCESS, plant, args.plant_nice)
                companion = companion or find_process("companion_cli", str(path), "--vehicle 1 ")
                time.sleep(0.1)                     # polling for processes to appear, bounded by the deadline
            if run.poll() is not None or plant is None or companion is None:
                fail(f"the run ended or its processes were not found within {args.after:g} s")
            before = {"plant": threads(plant), "companion": threads(companion)}
            time.sleep(args.window)                 # the measured window itself
            after = {"plant": threads(plant), "companion": threads(companion)}
        finally:
            run.wait(timeout=args.duration + 120)
        print(f"{args.vehicles} vehicles, K = {args.vehicles_per_process}, window {args.window:g} s from "
              f"{args.after:g} s after the launch; load average {os.getloadavg()[0]:.2f} (1 min) after")
        for label in ("plant", "companion"):
            print_threads(label, before[label], after[label], args.window)
        metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}
        inside = [json.loads(p.read_text())["latency"] for p in sorted(out.glob("companion_*.json"))]
        p50 = [s["p50_ms"] for s in inside if s.get("count")]
        p99 = [s["p99_ms"] for s in inside if s.get("count")]
        def figure(key: str) -> str:
            return f"{metrics[key]:.2f}" if isinstance(metrics.get(key), (int, float)) else "-"
        print(f"status {metrics.get('status')}, real time {figure('real_time_factor')}")
        if p50:
            print(f"latency inside the companions (read -> sent; median of the vehicles' figures): "
                  f"p50 {np.median(p50):.2f} ms, p99 {np.median(p99):.2f} ms")
        print(f"loop latency from the plant (its send -> the setpoint's arrival): "
              f"p50 {figure('loop_latency_ms_p50')} ms, p99 {figure('loop_latency_ms_p99')} ms")
        rows = [load_log(setpoint_log_path(out, v)) for v in range(1, args.vehicles + 1)]
        t = np.concatenate([r["t_s"][r["t_s"] > 1.0] for r in rows if len(r)])
        latency = np.concatenate([r["latency_ms"][r["t_s"] > 1.0] for r in rows if len(r)])
        if len(latency):
            above = latency > np.percentile(latency, 99)
            ticks = np.unique(np.round(t[above] * 100).astype(int))
            print(f"samples above the p99: {int(above.sum())} in {len(ticks)} distinct 10 ms ticks")


if __name__ == "__main__":
    main()
