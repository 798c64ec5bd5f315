"""The neighbour bus' cost per vehicle-step with K vehicles in one process, as flight.py calls it.

K NeighbourBus instances share one zenoh session (as ``blf-companion`` flies K vehicles) on a
ring graph (vehicle i's neighbours: i - 1 and i + 1 mod K), with a fleet key and plausibility
checks on. As under ``blf-fleet run`` the buses' session is a zenoh client of a router (here a
router session in the same process, on loopback) that stands for the other companion process
too: it subscribes (a zenoh-side ring, no Python) to the state keys ``--remote`` names, so
those records also cross a link: ``boundary`` (default) vehicle 0's only, as in a path graph
split over two processes; ``all``: every vehicle's; ``none``. One step of every vehicle, in turn, is what flight.py does per control step:
``latest_states()``, ``lost()``, ``ages()``, ``publish(...)``. The figure is the calling thread's
CPU time (time.thread_time, read once per run: here it costs a system call) per vehicle-step,
the best and the median of ``--repeats`` runs of ``--steps`` steps (on a shared machine the best
is the figure: other processes only add to it), with a split per call in wall time
(time.perf_counter, cheap; the loop is single-threaded, so wall ~ CPU unless preempted). Run it against another checkout for a ratio:

    .venv/bin/python bench/bus_fleet_step.py [--vehicles 25] [--steps 400] [--repeats 5] [--port-base 36000]
    PYTHONPATH=/work/main .venv/bin/python bench/bus_fleet_step.py   # the same on another checkout
"""

import argparse
import os
import statistics
import sys
import time

import zenoh

from blf_companion.bus import BusConfig, NeighbourBus, build_zenoh_config, state_key
from blf_companion.neighbours import Plausibility

STEP_S = 0.01      # [s; mission time] between two steps of a vehicle
CALLS = ("latest_states", "lost", "ages", "publish")


def fail(message: str) -> None:
    print(f"bus_fleet_step: {message}", file=sys.stderr)
    sys.exit(2)


def run(vehicles: int, steps: int, repeats: int, port: int, remote: str) -> dict[str, list[float]]:
    """Per call name (wall) and "cpu" (the thread's CPU): µs per vehicle-step of each repeat."""
    key = os.urandom(32)
    limits = Plausibility(max_speed_mps=15.0, max_accel_mps2=60.0, position_tolerance_m=0.1,
                          velocity_tolerance_mps=0.5)
    router = zenoh.open(build_zenoh_config(BusConfig(listen=[f"tcp/127.0.0.1:{port}"], mode="router")))
    session = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{port}"], mode="client")))
    remote_keys = {"all": [state_key("bench", "*")], "boundary": [state_key("bench", 0)], "none": []}[remote]
    remotes = [router.declare_subscriber(key, zenoh.handlers.RingChannel(64)) for key in remote_keys]
    buses = [NeighbourBus(BusConfig(), "bench", i, {(i - 1) % vehicles, (i + 1) % vehicles},
                          neighbour_timeout_s=0.5, plausibility=limits, fleet_key=key, session=session)
             for i in range(vehicles)]
    figures = {name: [] for name in (*CALLS, "wall", "cpu")}   # and "warm-up steps" (until all heard)
    try:
        step = 0

        def one_step(timed: dict[str, float] | None) -> None:
            nonlocal step
            t = step * STEP_S
            for bus in buses:
                i = bus.vehicle_id
                marks = [time.perf_counter()]
                bus.latest_states()
                marks.append(time.perf_counter())
                bus.lost()
                marks.append(time.perf_counter())
                bus.ages()
                marks.append(time.perf_counter())
                bus.publish(t, (i, 0.5 * t, 10.0), (0.0, 0.5, 0.0), (0.01, -0.02, 0.0), (0.0, 0.1, 0.0))
                marks.append(time.perf_counter())
                if timed is not None:
                    for name, start, end in zip(CALLS, marks, marks[1:]):
                        timed[name] += end - start
            step += 1

        deadline = time.monotonic() + 10.0
        while not all(bus.neighbours_ready() for bus in buses):    # bounded: 10 s
            if time.monotonic() > deadline:
                fail("the buses never heard their neighbours within 10 s")
            one_step(None)
        figures["warm-up steps"] = [step]
        for _ in range(repeats):
            timed = dict.fromkeys(CALLS, 0.0)
            cpu_start = time.thread_time()
            for _ in range(steps):
                one_step(timed)
            figures["cpu"].append((time.thread_time() - cpu_start) / (steps * vehicles) * 1e6)
            for name in CALLS:
                figures[name].append(timed[name] / (steps * vehicles) * 1e6)
            figures["wall"].append(sum(timed.values()) / (steps * vehicles) * 1e6)
        counts = buses[0].counts()
        dropped = {k: v for k, v in counts.items() if v and k not in ("accepted", "missed")}
        if dropped:
            fail(f"honest records were dropped: {dropped}")
    finally:
        for bus in buses:
            bus.close()
        for subscriber in remotes:
            subscriber.undeclare()
        session.close()
        router.close()
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=25, help="buses on the one session (>= 3)")
    parser.add_argument("--steps", type=int, default=100, help="steps of every vehicle per repeat")
    parser.add_argument("--repeats", type=int, default=20, help="repeats; the best and the median are printed")
    parser.add_argument("--port-base", type=int, default=36000, help="loopback TCP port of the router session")
    parser.add_argument("--remote", choices=("boundary", "all", "none"), default="boundary",
                        help="whose records the router session subscribes to (see above)")
    arguments = parser.parse_args()
    if arguments.vehicles < 3 or arguments.steps < 1 or arguments.repeats < 1:
        fail("--vehicles must be >= 3, --steps and --repeats >= 1")
    figures = run(arguments.vehicles, arguments.steps, arguments.repeats, arguments.port_base, arguments.remote)
    import blf_companion
    print(f"bus per vehicle-step, K = {arguments.vehicles} on one session, ring graph, fleet key, "
          f"remote {arguments.remote} ({blf_companion.__file__}), µs per vehicle-step over "
          f"{arguments.repeats} x {arguments.steps} steps:")
    for name in (*CALLS, "wall", "cpu"):
        values = figures[name]
        print(f"  {name:14s} best {min(values):7.1f}   median {statistics.median(values):7.1f}")
    print(f"  (after {figures['warm-up steps'][0]} warm-up steps until every bus had heard its neighbours)")


if __name__ == "__main__":
    main()
