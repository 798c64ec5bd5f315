"""Benchmark: how fast ``blf-fleet simulate`` flies a mission offline, on one core.

For each mission: wall time of one run (the companions' flight logic over the lockstep backend,
logs written; flown s: mission time until the last vehicle ended, its landing included), the
real-time factor (mission seconds per wall second; the goal for the paper
mission is >= 20), runs per minute on one core, and where the time goes (cProfile's top
functions, with ``--profile``).

Usage:  .venv/bin/python bench/simulate_speed.py [--missions paper_3quads ground_helix_3quads ...]
        [--duration S] [--repeat N] [--profile]
"""
import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

from blf_companion.mission import load_mission
from blf_companion.tools.simulate import simulate

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--missions", nargs="+", default=["paper_3quads", "ground_helix_3quads", "rings_10quads"])
    parser.add_argument("--duration", type=float, default=None, help="mission time per run [s] (default: each file's)")
    parser.add_argument("--repeat", type=int, default=2, help="runs per mission; the fastest counts (default 2)")
    parser.add_argument("--profile", action="store_true", help="print the 12 most expensive functions of one run")
    args = parser.parse_args()
    print(f"{'mission':<22} {'vehicles':>8} {'mission s':>9} {'flown s':>8} {'wall s':>7} {'x real time':>11} "
          f"{'runs/min':>8}")
    for name in args.missions:
        mission = load_mission(CONFIGS / f"{name}.yaml")
        best, result = float("inf"), None
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as out:
                start = time.perf_counter()
                result = simulate(mission, out, duration_s=args.duration)
                best = min(best, time.perf_counter() - start)
        mission_s = args.duration or mission.duration_s
        print(f"{name:<22} {len(mission.vehicles):>8} {mission_s:>9.1f} {result.end_time_s:>8.1f} {best:>7.2f} "
              f"{mission_s / best:>11.1f} {60.0 / best:>8.1f}   ({result.status})")
        if args.profile:
            profiler = cProfile.Profile()
            with tempfile.TemporaryDirectory() as out:
                profiler.runcall(simulate, mission, out, duration_s=args.duration)
            pstats.Stats(profiler).sort_stats("tottime").print_stats(12)


if __name__ == "__main__":
    main()
