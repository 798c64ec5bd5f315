"""Benchmark: Monte Carlo campaign throughput (runs per minute) on this machine.

Flies ``--runs`` perturbed offline runs of each mission (``blf-fleet campaign``'s own code, its
default envelope, in the air) with 1 process and with ``--jobs`` processes, and prints runs per
minute, the speed-up, and the breach count (a figure of the law, not of the machine).

Usage:  .venv/bin/python bench/campaign_throughput.py [--missions paper_3quads rings_10quads]
        [--runs N] [--duration S] [--jobs J]
"""
import argparse
import tempfile
from pathlib import Path

from blf_companion.mission import load_mission
from blf_companion.tools.campaign import default_jobs, run_campaign

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--missions", nargs="+", default=["paper_3quads", "rings_10quads"])
    parser.add_argument("--runs", type=int, default=8, help="runs per measurement (default 8)")
    parser.add_argument("--duration", type=float, default=10.0, help="mission time per run [s] (default 10)")
    parser.add_argument("--jobs", type=int, default=default_jobs(), help="processes of the parallel measurement")
    args = parser.parse_args()
    print(f"{'mission':<16} {'vehicles':>8} {'run s':>6} {'jobs':>4} {'runs/min':>9} {'speed-up':>8} {'breaches':>8}")
    for name in args.missions:
        mission = load_mission(CONFIGS / f"{name}.yaml")
        single = None
        for jobs in sorted({1, args.jobs}):
            with tempfile.TemporaryDirectory() as out:
                s = run_campaign(mission, Path(out), runs=args.runs, jobs=jobs, duration_s=args.duration)
            single = single or s["runs_per_minute"]
            print(f"{name:<16} {len(mission.vehicles):>8} {args.duration:>6g} {jobs:>4} {s['runs_per_minute']:>9.1f} "
                  f"{s['runs_per_minute'] / single:>8.2f} {s['breaches']:>8}")


if __name__ == "__main__":
    main()
