"""Benchmark: whole fleets through `blf-fleet run` at speed 1 (sim-plant + the companions).

For each fleet size N it writes a mission (N vehicles spawned in flight on a 2 m grid, hovering
in formation, ring graph: two neighbours each), flies it for --duration seconds and prints the
mission status, loop_latency_ms_p99/p50, deadline_miss_ratio, real_time_factor (plant seconds per
wall second in flight: "real time" means 1.00; below it the machine could not keep up and the
latencies are those of a slowed-down fleet), the companions' mean CPU per vehicle-step (every
thread of a companion process in TRACK, shared among its vehicles) and its ratio to the CPython
floor of the control step (bench/control_step.py, floor_step: the law's arithmetic in
straight-line plain floats, p50, measured just before and just after each flight and the two
averaged, so that each row is divided by the speed the shared machine had around it), the plant's
CPU in flight, and the CPU the whole run used (all processes, start-up included, cores = CPU
seconds / wall seconds). The machine (CPUs, model) and its load average before and after are
printed with the table. Goal (issue 15): 50 vehicles (K = 25) and 100 vehicles (K = 50) in real
time on the 2-core machine with p99 <= 5 ms, < 1 % missed deadlines, and companion CPU per
vehicle-step <= 15x the floor.

Each size flies once per --vehicles-per-process value K (default 1, a process per vehicle as on
real vehicles, 25 and 50); K > 1 only applies to fleets behind the router (more than 5 vehicles)
and to K < N, and a run needing more than --max-processes companion processes is left out.
``--readme README.md`` also rewrites the table between the README's ``fleet_scale`` markers.
Usage:  .venv/bin/python bench/fleet_scale.py [--sizes 10 25 50 100] [--vehicles-per-process 1 25 50]
            [--duration 10] [--max-processes 25] [--port-base 34540] [--readme README.md]
"""
import argparse
import json
import math
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from blf_companion.runlog import markdown_table
from blf_companion.tools.fleet import MESH_MAX_VEHICLES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from control_step import floor_us  # noqa: E402  (a sibling bench script)

ROOT = Path(__file__).resolve().parent.parent
README_BEGIN = "<!-- fleet_scale: begin (bench/fleet_scale.py --readme README.md writes this table) -->"
README_END = "<!-- fleet_scale: end -->"


def fail(message: str) -> None:
    """Bad input: one line on stderr, exit 2."""
    print(f"fleet_scale: {message}", file=sys.stderr)
    sys.exit(2)


def mission(n: int, duration_s: float) -> dict:
    side = math.ceil(math.sqrt(n))
    offsets = [[2.0 * (k % side), 2.0 * (k // side), 0.0] for k in range(n)]
    return {
        "fleet": f"scale{n}", "duration_s": duration_s, "gravity_mps2": 9.81,
        "controller": {
            "gains": {a: {"k_pos": 1.0, "k_vel": 4.0} for a in "xyz"} | {"attitude": {"k_att": 40.0, "k_rate": 40.0}},
            "omega": {a: {"track_m": 0.5, "pair_m": 0.5} for a in "xyz"} | {"attitude_rad": 1.5}},
        "graph": {"edges": [[k + 1, (k + 1) % n + 1] for k in range(n)] if n > 2 else [[1, 2]]},
        "reference": {"type": "hover", "point_m": [0.0, 0.0, 5.0]},
        "vehicle_defaults": {"mass_kg": 1.47, "inertia_kgm2": [0.01152, 0.01152, 0.0218],
                             "max_thrust_n": 30.0, "max_torque_nm": [3.0, 3.0, 0.75]},
        "vehicles": [{"id": k + 1, "offset_m": off, "initial": {"position_m": [off[0], off[1], 5.0]}}
                     for k, off in enumerate(offsets)],
        "companion": {"end_action": "hold", "fleet_timeout_s": 120.0, "connect_timeout_s": 120.0},
    }


def machine() -> str:
    """CPUs and their model (/proc/cpuinfo where there is one)."""
    model = platform.processor() or platform.machine()
    try:
        found = re.search(r"^model name\s*:\s*(.+)$", Path("/proc/cpuinfo").read_text(), re.MULTILINE)
        model = found.group(1).strip() if found else model
    except OSError:
        pass
    return f"{os.cpu_count()} CPUs, {model}"


def load() -> str:
    return "load average " + " / ".join(f"{x:.2f}" for x in os.getloadavg()) + " (1 / 5 / 15 min)"


def fly(n: int, k: int, duration_s: float, port_base: int, tmp: Path, gcs: bool) -> dict:
    """One run through `blf-fleet run` (``gcs``: the plant also streams to a ground-station port):
    its metrics.json (with the run's CPU and wall time)."""
    path = tmp / f"scale{n}.yaml"
    path.write_text(yaml.safe_dump(mission(n, duration_s)))
    out = tmp / f"run{n}-{k}"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.monotonic()
    subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(path), "--out", str(out),
                    "--quiet", "--no-compare", "--port-base", str(port_base),
                    "--vehicles-per-process", str(k), *([] if gcs else ["--no-gcs"])], check=False,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.monotonic() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}
    per_step = [c for c in m.get("companion_cpu_per_step_ms") or [] if c is not None]
    m["companion_cpu_us"] = 1e3 * sum(per_step) / len(per_step) if per_step else None
    m["run_cores"] = ((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)) / wall
    m["wall_s"] = wall
    return m


COLUMNS = (  # header, metrics key, format
    ("N", "n", "d"), ("K", "k", "d"), ("status", "status", "s"), ("real time", "real_time_factor", ".2f"),
    ("loop latency p50 [ms]", "loop_latency_ms_p50", ".2f"), ("p99 [ms]", "loop_latency_ms_p99", ".2f"),
    ("missed deadlines", "deadline_miss_ratio", ".2%"), ("companion CPU per vehicle-step [µs]", "companion_cpu_us", ".0f"),
    ("floor [µs]", "floor_us", ".2f"), ("× floor", "floor_ratio", ".0f"), ("plant CPU [cores]", "plant_cpu_cores", ".2f"),
    ("run CPU [cores]", "run_cores", ".2f"), ("wall [s]", "wall_s", ".0f"))


def cells(m: dict) -> list[str]:
    return [format(m[key], spec) if isinstance(m.get(key), (int, float, str)) else "-" for _, key, spec in COLUMNS]


def write_readme(path: Path, header: list[str], rows: list[list[str]]) -> None:
    """Replace the table between README_BEGIN and README_END of ``path``."""
    text = path.read_text()
    table = "\n".join([*header, markdown_table([h for h, _, _ in COLUMNS], rows)])
    head, rest = text.split(README_BEGIN, 1)
    path.write_text(head + README_BEGIN + "\n" + table + "\n" + README_END + rest.split(README_END, 1)[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 25, 50, 100], metavar="N",
                        help="fleet sizes to fly (default 10 25 50 100)")
    parser.add_argument("--duration", type=float, default=10.0, help="mission length [s] (default 10)")
    parser.add_argument("--vehicles-per-process", type=int, nargs="+", default=[1, 25, 50], metavar="K",
                        help="blf-fleet run --vehicles-per-process values to fly (default 1 25 50)")
    parser.add_argument("--max-processes", type=int, default=25, metavar="P",
                        help="leave out runs needing more than P companion processes (default 25)")
    parser.add_argument("--port-base", type=int, default=34540, metavar="PORT",
                        help="blf-fleet run --port-base (default 34540; another fleet on the machine needs another)")
    parser.add_argument("--gcs", action="store_true",
                        help="let the plant stream to a ground-station port too (blf-fleet run's default; "
                             "the bench flies --no-gcs: no ground station watches 100 vehicles)")
    parser.add_argument("--readme", type=Path, metavar="README.md",
                        help="also write the table into this file, between its fleet_scale markers")
    args = parser.parse_args()
    if min(args.sizes) < 1 or min(args.vehicles_per_process) < 1 or args.duration <= 0 or args.max_processes < 1:
        fail("sizes, K and --max-processes must be >= 1 and --duration > 0")
    if args.readme is not None and not (args.readme.is_file() and README_BEGIN in args.readme.read_text()
                                        and README_END in args.readme.read_text()):
        fail(f"{args.readme}: no such file, or no '{README_BEGIN}' ... '{README_END}' markers in it")
    runs = [(n, k) for n in args.sizes for k in args.vehicles_per_process
            if (k == 1 or MESH_MAX_VEHICLES < n and k < n) and math.ceil(n / k) <= args.max_processes]
    header = [f"Machine: {machine()}; Python {platform.python_version()}; {load()} before the runs; the plant "
              f"streams {'to a ground-station port too' if args.gcs else 'to no ground station (--no-gcs)'}."]
    floors = [floor_us()]      # [µs] before the first run, then after each: a row's own phase of the machine
    print(header[0], f"\nCPython floor of the control step (floor_step): p50 {floors[0]:.2f} µs", flush=True)
    print(" ".join(f"{h:>10}" for h, _, _ in COLUMNS), flush=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, k in runs:
            m = fly(n, k, args.duration, args.port_base, Path(tmp), args.gcs) | {"n": n, "k": k}
            m.setdefault("status", "no run")
            floors.append(floor_us())
            m["floor_us"] = (floors[-2] + floors[-1]) / 2
            if m["companion_cpu_us"] is not None:
                m["floor_ratio"] = m["companion_cpu_us"] / m["floor_us"]
            results.append(m)
            print(" ".join(f"{c:>10}" for c in cells(m)), flush=True)
    rows = [cells(m) for m in results]
    header.append(f"floor: the CPython floor of the control step (bench/control_step.py floor_step, p50), measured "
                  f"just before and just after each row's run, the two averaged (a shared machine's speed drifts; "
                  f"from {min(floors):.2f} to {max(floors):.2f} µs in these runs); × floor divides the companion "
                  f"CPU by it. {load()} after the runs.")
    print(header[1])
    if args.readme is not None:
        write_readme(args.readme, [line + "\n" for line in header], rows)


if __name__ == "__main__":
    main()
