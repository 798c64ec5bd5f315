"""Benchmark: whole fleets through `blf-fleet run` at speed 1 (sim-plant + one companion per vehicle).

For each fleet size N it writes a mission (N vehicles spawned in flight on a 2 m grid, hovering
in formation, ring graph: two neighbours each), flies it for --duration seconds and prints the
mission status, loop_latency_ms_p99/p50, deadline_miss_ratio, real_time_factor (plant seconds per
wall second in flight: "real time" means 1.00; below it the machine could not keep up and the
latencies are those of a slowed-down fleet), the companions' mean CPU per control step, the
plant's CPU in flight, and the CPU the whole run used (all processes, start-up included,
cores = CPU seconds / wall seconds).  Goal: 50 vehicles in real time on the 2-core machine with
p99 <= 5 ms and < 1 % missed deadlines.

Each size flies once per --vehicles-per-process value K (default: 1, a process per vehicle as on
real vehicles, and 25); K > 1 only applies to fleets behind the router (more than 5 vehicles).
Usage:  .venv/bin/python bench/fleet_scale.py [--sizes 3 10 25 50] [--vehicles-per-process 1 25]
                                              [--duration 10]
"""
import argparse
import json
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from blf_companion.tools.fleet import MESH_MAX_VEHICLES

ROOT = Path(__file__).resolve().parent.parent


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[3, 10, 25, 50])
    parser.add_argument("--duration", type=float, default=10.0, help="mission length [s] (default 10)")
    parser.add_argument("--vehicles-per-process", type=int, nargs="+", default=[1, 25], metavar="K",
                        help="blf-fleet run --vehicles-per-process values to fly (default 1 25)")
    args = parser.parse_args()
    print(f"{'N':>4} {'K':>3} {'status':>10} {'p99 [ms]':>9} {'p50 [ms]':>9} {'missed':>8} {'real time':>9} "
          f"{'comp. CPU/step [ms]':>19} {'plant CPU':>9} {'run CPU [cores]':>15} {'wall [s]':>9}")
    runs = [(n, k) for n in args.sizes for k in args.vehicles_per_process if k == 1 or n > MESH_MAX_VEHICLES]
    with tempfile.TemporaryDirectory() as tmp:
        for n, k in runs:
            path = Path(tmp) / f"scale{n}.yaml"
            path.write_text(yaml.safe_dump(mission(n, args.duration)))
            out = Path(tmp) / f"run{n}-{k}"
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            start = time.monotonic()
            subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(path), "--out", str(out),
                            "--quiet", "--no-compare", "--port-base", "34540",
                            "--vehicles-per-process", str(k)], check=False,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.monotonic() - start
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").is_file() else {}

            def fmt(key, spec):
                value = m.get(key)
                return format(value, spec) if isinstance(value, (int, float)) else "-"

            per_step = [c for c in m.get("companion_cpu_per_step_ms") or [] if c is not None]
            m["companion_cpu_mean"] = sum(per_step) / len(per_step) if per_step else None
            print(f"{n:>4} {k:>3} {m.get('status', 'no run'):>10} {fmt('loop_latency_ms_p99', '9.2f')} "
                  f"{fmt('loop_latency_ms_p50', '9.2f')} {fmt('deadline_miss_ratio', '8.4f')} "
                  f"{fmt('real_time_factor', '9.2f')} {fmt('companion_cpu_mean', '19.3f')} "
                  f"{fmt('plant_cpu_cores', '9.2f')} {cpu / wall:15.2f} {wall:9.1f}", flush=True)


if __name__ == "__main__":
    main()
