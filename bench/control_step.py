"""Benchmark: one vehicle's formation control step with two neighbours, as the companion calls it.

Prints p50 / p99 / mean in µs over many calls on a moving state (the paper's scenario, vehicle 1,
neighbours 2 and 3 with small errors).  The paper reports 53.7 µs per calculation (Table 1).
Usage:  .venv/bin/python bench/control_step.py [--calls N]
"""
import argparse
import math
import statistics
import time
from pathlib import Path

from blf_companion import assembly
from blf_companion.mission import load_mission

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "paper_3quads.yaml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=50_000, help="number of timed steps (default 50000)")
    parser.add_argument("--variant", default=None, help="controller variant (default: the mission's)")
    args = parser.parse_args()
    mission = load_mission(CONFIG)
    ctrl = assembly.formation_controller(mission, 1, args.variant)
    ref = mission.vehicle_reference(1)
    times = []
    for k in range(args.calls):
        t = 0.01 * (k % 6000)
        s = ref.sample(t)
        p, v = s.position_m.tolist(), s.velocity_mps.tolist()
        a, j = s.acceleration_mps2.tolist(), s.jerk_mps3.tolist()
        wobble = 1e-3 * math.sin(0.37 * k)
        pos = [p[0] + wobble, p[1] - wobble, p[2] + 0.5 * wobble]
        vel = [v[0] - wobble, v[1], v[2] + wobble]
        nbs = [(2, (0.5 * wobble, wobble, 0.0), (0.0, 0.1 * wobble, 0.0)),
               (3, (-wobble, 0.0, 0.2 * wobble), (0.1 * wobble, 0.0, 0.0))]
        euler = (0.05, -0.08, 0.0)
        t0 = time.perf_counter_ns()
        ctrl.step(t, pos, vel, euler, p, v, a, j, nbs)
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    us = [x / 1000 for x in times]
    print(f"{ctrl.params.variant}: control step, 1 vehicle + 2 neighbours, {args.calls} calls: "
          f"p50 {us[len(us) // 2]:.2f} µs, p99 {us[int(len(us) * 0.99)]:.2f} µs, "
          f"mean {statistics.fmean(us):.2f} µs  (paper, Table 1: 53.7 µs)")


if __name__ == "__main__":
    main()
