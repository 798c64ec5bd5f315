"""One VehicleFlight step on fakes: its CPU cost, and a digest of everything it produced.

Flies vehicle 1 of the unit-test mission (tests/test_companion.py: three vehicles, two
neighbours, the regularized law) through the tests' fake link and bus, with delay compensation
on (the fake link reports a round trip of ``--round-trip-ms``), off the symmetric start: the
vehicle and its neighbours wander a few cm off their slots (fixed sinusoids), so every barrier
and pair term is live. Past TRACK it times ``--steps`` iterations
(``finish_iteration(answer_telemetry())`` as the companion runs them), best of ``--repeat``, and
prints µs per step; ``--parts`` also times the delay prediction, the neighbour checks, the
control step, the CSV row and the phase logic (each call wrapped in process_time(): the
wrapper's cost is in every figure alike).

A second, untimed flight of ``--steps`` samples (no stopwatch: the log's timing columns are NaN)
hashes the controller CSV, the setpoints sent, the records published and the events: the same
digest from two checkouts means the same behaviour bit for bit. Compare old and new code in
alternating runs:

    PYTHONPATH=/work/main .venv/bin/python bench/flight_step.py
    PYTHONPATH=.          .venv/bin/python bench/flight_step.py

(the fakes come from tests/test_companion.py of the first checkout on the path: the same in both).
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import math
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT))     # after PYTHONPATH: the checkout compared is the one named there

from blf_companion import flight as F  # noqa: E402
from blf_companion.interfaces import Telemetry  # noqa: E402
from blf_companion.mission import load_mission  # noqa: E402
from blf_companion.neighbours import NeighbourState, StatusFlags  # noqa: E402
from blf_companion.runlog import controller_log_path  # noqa: E402
from tests.test_companion import HOVER, FakeBus, FakeLink, write_mission  # noqa: E402

PERIOD_S = 0.01     # telemetry period [s]


def wander(k: int, phase: float, size_m: float) -> tuple:
    """A smooth, vehicle-specific offset from the slot at sample ``k`` [m; ENU]."""
    return tuple(size_m * math.sin(0.037 * k * (1 + axis) + phase + axis) for axis in range(3))


class Drive:
    """Vehicle 1 and its fakes, stepped one telemetry sample at a time."""

    def __init__(self, folder: Path, round_trip_s: float, duration_s: float, timed: bool):
        def edit(document):
            document["duration_s"] = duration_s
            document["companion"] = {"end_action": "hold"}
        self.mission = load_mission(write_mission(folder, edit))
        self.link = FakeLink()
        self.link.round_trip_s = round_trip_s
        self.bus = FakeBus(self.mission.neighbours(1))
        self.now, self.k = 0.0, 0
        self.flight = F.VehicleFlight(self.mission, 1, self.link, self.bus, log_dir=folder,
                                      duration_s=duration_s, clock=lambda: self.now,
                                      wall_clock=lambda: self.now,
                                      stopwatch=time.perf_counter if timed else None)

    def offer(self) -> None:
        """The next sample and fresh neighbour records (HOLD until we track, then TRACKING)."""
        self.k += 1
        self.now += PERIOD_S
        k, t = self.k, self.flight.mission_time_s
        tracking = self.flight.phase is F.Phase.TRACK
        flags = StatusFlags.TRACKING if tracking else StatusFlags.HOLD
        for j in self.bus.neighbour_ids:
            error = wander(k, j, 0.03)
            self.bus.states[j] = NeighbourState(j, k, t if tracking else 0.0, (j - 1.0, 0.0, 5.0),
                                                (0.0, 0.0, 0.0), error, wander(k, j + 0.5, 0.02), flags)
        offset = wander(k, 0.3, 0.04)
        self.link.samples.append(Telemetry(1.0 + k * PERIOD_S, tuple(HOVER[i] + offset[i] for i in range(3)),
                                           wander(k, 1.1, 0.05), wander(k, 2.2, 0.02), time.perf_counter()))

    def step(self) -> None:
        self.offer()
        self.flight.finish_iteration(self.flight.answer_telemetry(0.0))

    def to_tracking(self) -> None:
        for _ in range(400):
            self.step()
            if self.flight.phase is F.Phase.TRACK:
                return
        raise SystemExit(f"flight_step: stuck in phase {self.flight.phase}")


def timed(steps: int, repeat: int, round_trip_s: float) -> float:
    """Best-of-``repeat`` CPU per iteration in TRACK [µs]."""
    best = math.inf
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as folder:
            drive = Drive(Path(folder), round_trip_s, duration_s=PERIOD_S * steps + 10.0, timed=True)
            drive.to_tracking()
            flight, offer = drive.flight, drive.offer
            cpu = 0.0
            for _ in range(steps):
                offer()
                start = time.process_time()
                flight.finish_iteration(flight.answer_telemetry(0.0))
                cpu += time.process_time() - start
            assert flight.phase is F.Phase.TRACK, flight.phase
            best = min(best, cpu / steps * 1e6)
            flight.close()
    return best


PARTS = (("delay prediction", "flight", "_predict_over_delay"),
         ("neighbour checks", "flight", "_check_engaged_and_neighbours"),
         ("control step", "controller", "step"), ("CSV row", "csv", "write"), ("phase logic", "flight", "advance"))
"""(label, object, method) timed by --parts: VehicleFlight's own, its controller's, its CSV log's"""


def parts(steps: int, round_trip_s: float) -> dict[str, float]:
    """CPU per TRACK iteration inside each of PARTS [µs] (each call wrapped in process_time())."""
    spent = dict.fromkeys([label for label, _, _ in PARTS], 0.0)
    with tempfile.TemporaryDirectory() as folder:
        drive = Drive(Path(folder), round_trip_s, duration_s=PERIOD_S * steps + 10.0, timed=True)
        drive.to_tracking()
        owners = {"flight": drive.flight, "controller": drive.flight.controller, "csv": drive.flight.csv}
        for label, owner, name in PARTS:
            target = owners[owner]
            inner = getattr(target, name)

            def timed_call(*args, _inner=inner, _label=label, **kwargs):
                start = time.process_time()
                try:
                    return _inner(*args, **kwargs)
                finally:
                    spent[_label] += time.process_time() - start
            setattr(target, name, timed_call)
        for _ in range(steps):
            drive.step()
        drive.flight.close()
    return {label: cpu / steps * 1e6 for label, cpu in spent.items()}


def digest(steps: int, round_trip_s: float) -> str:
    """SHA-256 of the controller CSV, the setpoints and the bus records of an untimed flight."""
    with tempfile.TemporaryDirectory() as folder:
        drive = Drive(Path(folder), round_trip_s, duration_s=PERIOD_S * steps, timed=False)
        while drive.flight.phase is not F.Phase.DONE and drive.k < steps + 1000:
            drive.step()
        drive.flight.close()
        h = hashlib.sha256(controller_log_path(Path(folder), 1).read_bytes())
        h.update(repr(drive.link.setpoints).encode())
        h.update(repr(drive.bus.published).encode())
        h.update(repr([(e["kind"], e["detail"]) for e in drive.flight.events]).encode())
        return h.hexdigest()[:16]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000, help="timed iterations per repeat")
    parser.add_argument("--repeat", type=int, default=5, help="repeats (the best is printed)")
    parser.add_argument("--round-trip-ms", type=float, default=20.0,
                        help="the fake link's round trip [ms] (>= 10: compensated)")
    parser.add_argument("--parts", action="store_true",
                        help="also print the CPU per iteration in each part (delay prediction, neighbour "
                             "checks, control step, CSV row, phase logic; one flight, each call timed)")
    args = parser.parse_args()
    if args.steps < 1 or args.repeat < 1 or not args.round_trip_ms >= 0.0:
        print("flight_step: --steps and --repeat must be >= 1, --round-trip-ms >= 0", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.ERROR)      # the mission's feasibility warnings are not the point
    round_trip_s = args.round_trip_ms / 1e3
    print(f"package: {Path(F.__file__).parents[1]}")
    print(f"digest (controller CSV, setpoints, bus records, events): {digest(args.steps, round_trip_s)}")
    print(f"CPU per TRACK iteration: {timed(args.steps, args.repeat, round_trip_s):.1f} us "
          f"(best of {args.repeat} x {args.steps})")
    if args.parts:
        runs = [parts(args.steps, round_trip_s) for _ in range(args.repeat)]
        for label in runs[0]:
            print(f"  {label}: {min(run[label] for run in runs):.1f} us (best of {args.repeat})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
