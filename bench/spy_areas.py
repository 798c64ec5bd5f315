"""Where a companion's vehicle-step goes: py-spy samples summed into areas, in µs per vehicle-step.

Record a companion process in TRACK (its pid: ``pgrep -f "companion_cli.*--vehicle 1 "``) with

    .venv/bin/py-spy record -p PID --duration 10 --rate 250 --nonblocking --format raw -o spy.txt

then ``.venv/bin/python bench/spy_areas.py spy.txt=0.39 [other.txt=0.47 ...]`` with, after each
file, the run's companion CPU per vehicle-step [ms] (metrics.json companion_cpu_per_step_ms, or
bench/fleet_scale.py's column). py-spy leaves a sleeping thread's samples out by itself (no
``--idle``); a sample on run_several's epoll line is a woken thread waiting for a core, counted
busy, so on a saturated machine "the rest" holds that wait too. Each area's share of the busy
samples (stacks through any of its functions) times the CPU per step is its µs per
vehicle-step; "the rest" is what no area names (the loop itself, the wait above). Prints
one Markdown row per area, a column per file. py-spy is a profiling tool, not a dependency
(``.venv/bin/python -m pip install py-spy``).
"""
import argparse
import collections
import sys
from pathlib import Path

AREAS = (  # (row, functions whose stacks it counts)
    ("MAVLink receive (Link.poll: recv, parse, signature, tlog)", ("Link.poll",)),
    ("setpoint out (Link.send_attitude_target)", ("Link.send_attitude_target",)),
    ("neighbour reads (rings, record open, decode, filter)", ("NeighbourBus.latest_states", "NeighbourBus.latest")),
    ("neighbour checks (lost, ages, stale, stopped)", ("NeighbourBus.lost", "NeighbourBus.ages", "stop_reason")),
    ("delay prediction (VehicleFlight._predict_over_delay)", ("VehicleFlight._predict_over_delay",)),
    ("control step (FormationController.step)", ("FormationController.step",)),
    ("state publish (encode, seal, zenoh put)", ("NeighbourBus.publish",)),
    ("CSV row (controller_row, CsvLog.write)", ("CsvLog.write", "controller_row")),
    ("reference sample (prefetch)", ("VehicleFlight._prefetch_reference", "VehicleFlight._reference_at")),
    ("phase logic (advance, offboard)", ("VehicleFlight.advance",)),
)


def fail(message: str) -> None:
    """Bad input: one line on stderr, exit 2."""
    print(f"spy_areas: {message}", file=sys.stderr)
    sys.exit(2)


def area_us(path: Path, cpu_per_step_ms: float) -> dict[str, float]:
    """µs per vehicle-step of each area (and "the rest") from one py-spy raw file."""
    counts, busy = collections.Counter(), 0
    for line in path.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        functions = {frame.split(" (")[0] for frame in stack.split(";")}
        busy += int(n)
        for row, names in AREAS:
            if functions.intersection(names):
                counts[row] += int(n)
    if busy == 0:
        fail(f"{path}: no busy samples")
    us = {row: 1e3 * cpu_per_step_ms * counts[row] / busy for row, _ in AREAS}
    us["the rest (loop, select, serving)"] = 1e3 * cpu_per_step_ms - sum(us.values())
    return us


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("profiles", nargs="+", metavar="FILE=MS", help="py-spy raw file = CPU per vehicle-step [ms]")
    args = parser.parse_args()
    columns = []
    for item in args.profiles:
        name, sep, ms = item.rpartition("=")
        try:
            cpu_ms = float(ms)
        except ValueError:
            cpu_ms = -1.0
        if not sep or cpu_ms <= 0 or not Path(name).is_file():
            fail(f"{item!r}: want FILE=MS, an existing py-spy raw file and a CPU per step > 0")
        columns.append(area_us(Path(name), cpu_ms))
    for row in columns[0]:
        print(f"| {row} | " + " | ".join(f"{c[row]:.0f}" for c in columns) + " |")


if __name__ == "__main__":
    main()
