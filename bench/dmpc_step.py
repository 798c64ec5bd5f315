"""Benchmark: the DMPC baseline's control step (one OSQP solve) against the BLF law's, in one run.

The mission's three vehicles each run the ``dmpc`` step on a moving state near their references
(the paper's helix, small wobbling errors), exchanging their plans as the bus would (each step
reads the neighbours' latest plans, decoded from their records); vehicle 1's step is timed, and,
interleaved with it on the same inputs, the step of the mission's BLF law (``--blf-variant``,
default the mission's own or ``compensated``), with the same stopwatch (time.perf_counter, as
the companion's). Prints per-step time p50/p99/mean [µs], OSQP's solve time and iterations
(p50/p99/max), the solver outcomes (any fallback is counted) and the BLF : DMPC ratio of the
medians and of the means. The paper quotes 53.7 µs (BLF) and 5 ms (DMPC) per step.

Usage:  .venv/bin/python bench/dmpc_step.py [--config MISSION] [--calls N] [--blf-variant V]
"""
import argparse
import math
import statistics
import time
from pathlib import Path

import numpy as np

from blf_companion import assembly
from blf_companion.control.dmpc import DMPC
from blf_companion.control.formation import COMPENSATED
from blf_companion.mission import load_mission
from blf_companion.plans import Plan
from blf_companion.tools.simulate import with_variant

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "paper_3quads.yaml"


def percentiles(values) -> str:
    a = np.asarray(values, dtype=float)
    return f"p50 {np.percentile(a, 50):.1f}, p99 {np.percentile(a, 99):.1f}, mean {a.mean():.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=CONFIG, help="mission file (default: the paper's)")
    parser.add_argument("--calls", type=int, default=5000, help="timed steps of vehicle 1 (default 5000)")
    parser.add_argument("--blf-variant", default=None,
                        help="BLF law timed beside it (default: the mission's, or compensated if that is dmpc)")
    args = parser.parse_args()
    if args.calls < 1:
        parser.error("--calls must be >= 1")
    base = load_mission(args.config)
    blf_variant = args.blf_variant or (COMPENSATED if base.controller.variant == DMPC else base.controller.variant)
    mission = with_variant(base, DMPC)
    ids = mission.vehicle_ids
    me = ids[0]
    dmpc = {vid: assembly.formation_controller(mission, vid) for vid in ids}
    blf = assembly.formation_controller(mission, me, blf_variant)
    refs = {vid: mission.vehicle_reference(vid) for vid in ids}
    records = {vid: dmpc[vid].plan_record(0.0) for vid in ids}
    neighbours = {vid: mission.neighbours(vid) for vid in ids}
    dmpc_us, blf_us, solve_us, iterations = [], [], [], []
    euler = (0.05, -0.08, 0.0)
    for k in range(args.calls):
        t = 0.01 * k
        errors = {vid: (1e-2 * math.sin(0.37 * k + vid), -1e-2 * math.cos(0.23 * k + vid), 5e-3 * math.sin(0.11 * k))
                  for vid in ids}
        rates = {vid: (1e-2 * math.cos(0.37 * k + vid), 0.0, 0.0) for vid in ids}
        for vid in ids:
            p, v, a, j = refs[vid].sample_one(t)
            pos = [p[i] + errors[vid][i] for i in range(3)]
            vel = [v[i] + rates[vid][i] for i in range(3)]
            nbs = [(n, errors[n], rates[n]) for n in neighbours[vid]]
            plans = {n: Plan.decode(records[n]) for n in neighbours[vid]}     # what latest_plans() returns
            t0 = time.perf_counter()
            dmpc[vid].step(t, pos, vel, euler, p, v, a, j, nbs, plans=plans)
            elapsed = time.perf_counter() - t0
            if vid == me:
                dmpc_us.append(1e6 * elapsed)
                iterations.append(dmpc[vid].last_iterations)
                solve_us.append(1e6 * dmpc[vid].last_solve_s)
                t0 = time.perf_counter()
                blf.step(t, pos, vel, euler, p, v, a, j, nbs)
                blf_us.append(1e6 * (time.perf_counter() - t0))
        records = {vid: dmpc[vid].plan_record(t) for vid in ids}
    n_nb = len(neighbours[me])
    print(f"{args.config.name}: vehicle {me} with {n_nb} neighbours, {args.calls} steps, horizon "
          f"{dmpc[me].params.horizon_steps} x {dmpc[me].params.step_s:g} s")
    print(f"dmpc step [µs]: {percentiles(dmpc_us)}  (paper, Table 1: 5000)")
    print(f"  OSQP solve [µs]: {percentiles(solve_us)}; iterations p50 {np.percentile(iterations, 50):.0f}, "
          f"p99 {np.percentile(iterations, 99):.0f}, max {max(iterations)}")
    print(f"  outcomes: {dmpc[me].counters}")
    print(f"{blf_variant} step [µs]: {percentiles(blf_us)}  (paper, Table 1: 53.7)")
    print(f"ratio BLF : DMPC (same run): medians 1 : {statistics.median(dmpc_us) / statistics.median(blf_us):.1f}, "
          f"means 1 : {statistics.fmean(dmpc_us) / statistics.fmean(blf_us):.1f}  (paper: 1 : 93)")


if __name__ == "__main__":
    main()
