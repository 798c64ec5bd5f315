"""Speed of the simulator's inner steps for N = 1, 3, 10, 100 vehicles: prints µs per step.

* QuadcopterFleet.step (one RK4 step of the dynamics, 500 Hz by default in the SITL and the
  offline simulator), plain and with wind + drag + ground;
* InnerAttitudeLoop.step (command filter + Eq. 30, 500 Hz), with the paper mission's gains
  and limits.

Each is timed on the path the fleet size selects (plain floats up to
``sim_plant.dynamics.SCALAR_MAX_VEHICLES`` / ``blf_companion.control.attitude.SCALAR_MAX_VEHICLES``
vehicles, numpy above), and with ``--both`` also on each path forced, to check the crossover.
The SITL budget is 100 vehicles at 500 Hz on well under one core, i.e. well under 2000 µs per
period for dynamics + autopilot + MAVLink together; the offline simulator of the paper mission
(3 vehicles, 60 s) needs 30 000 dynamics steps and 30 000 attitude steps.

    .venv/bin/python bench/dynamics_step.py [--both] [--repeat R]

It also runs against older code (PYTHONPATH=<checkout>), which has the numpy path only.

Timings on a shared VM vary; the figure printed is the best of R repeats (default 3).
"""

import argparse
import contextlib
import math
import time

import numpy as np

import blf_companion.control.attitude as attitude
import sim_plant.dynamics as dynamics
from blf_companion.control.attitude import InnerAttitudeLoop
from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, WindModel

STEPS = 5000
DT_S = 2e-3
ATTITUDE_DT_S = 2e-3
SIZES = (1, 3, 10, 100)
INERTIA = [0.01152, 0.01152, 0.0218]      # paper, Sec. 6
MAX_TORQUE = [3.0, 3.0, 0.75]


def fleet_us_per_step(n_vehicles: int, with_wind_and_ground: bool) -> float:
    extras = {"ground_z_m": 0.0, "drag_n_s_per_m": 0.1} if with_wind_and_ground else {}
    params = FleetParams.uniform(n_vehicles, mass_kg=1.47, inertia_kgm2=INERTIA,
                                 max_thrust_n=30.0, max_torque_nm=MAX_TORQUE, **extras)
    start = FleetState.at_rest(np.column_stack([np.arange(n_vehicles), np.zeros(n_vehicles),
                                                np.full(n_vehicles, 2.0)]))
    wind = WindModel((1.0, 0.0, 0.0), 0.5, 2.0) if with_wind_and_ground else None
    fleet = QuadcopterFleet(params, start, seed=1, wind=wind)
    rng = np.random.default_rng(0)
    thrust = 1.47 * 9.81 + 0.1 * rng.standard_normal(n_vehicles)
    torque = 1e-4 * rng.standard_normal((n_vehicles, 3))
    for _ in range(100):                       # warm-up
        fleet.step(DT_S, thrust, torque)
    t0 = time.perf_counter()
    for _ in range(STEPS):
        fleet.step(DT_S, thrust, torque)
    return (time.perf_counter() - t0) / STEPS * 1e6


def attitude_us_per_step(n_vehicles: int) -> float:
    inertia = np.tile(INERTIA, (n_vehicles, 1))
    loop = InnerAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9,      # configs/paper_3quads.yaml
                             max_rate_rad_s=math.radians(300.0),
                             max_acc_rad_s2=0.9 * np.tile(MAX_TORQUE, (n_vehicles, 1)) / inertia)
    rng = np.random.default_rng(0)
    euler = 0.05 * rng.standard_normal((n_vehicles, 3))
    rate = 0.1 * rng.standard_normal((n_vehicles, 3))
    loop.set_target(slice(None), 0.1 * rng.standard_normal((n_vehicles, 3)),
                    0.2 * rng.standard_normal((n_vehicles, 3)), 0.0)
    steps = STEPS // 2
    for k in range(100):                       # warm-up
        loop.step(ATTITUDE_DT_S, k * ATTITUDE_DT_S, euler, rate)
    t0 = time.perf_counter()
    for k in range(steps):
        loop.step(ATTITUDE_DT_S, k * ATTITUDE_DT_S, euler, rate)
    return (time.perf_counter() - t0) / steps * 1e6


def best(repeat: int, fn, *args) -> float:
    return min(fn(*args) for _ in range(repeat))


@contextlib.contextmanager
def forced(module, scalar: bool | None):
    """Force `module`'s float (True) or numpy (False) path meanwhile; None leaves the default."""
    saved = getattr(module, "SCALAR_MAX_VEHICLES", None)
    if scalar is not None:
        if saved is None:
            raise SystemExit(f"{module.__name__} has a single path (no SCALAR_MAX_VEHICLES): drop --both")
        module.SCALAR_MAX_VEHICLES = 10 ** 9 if scalar else 0
    try:
        yield
    finally:
        if saved is not None:
            module.SCALAR_MAX_VEHICLES = saved


def paths_note(module) -> str:
    """Which path the fleet size selects (code before the float paths had only numpy)."""
    limit = getattr(module, "SCALAR_MAX_VEHICLES", None)
    return "numpy only" if limit is None else f"floats up to {limit} vehicles, numpy above"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--both", action="store_true", help="also time each path forced")
    parser.add_argument("--repeat", type=int, default=3, help="best of R runs (default 3)")
    args = parser.parse_args()
    paths = [("default", None)] + ([("floats", True), ("numpy", False)] if args.both else [])
    print(f"QuadcopterFleet.step, RK4, {STEPS} steps of {DT_S * 1e3:g} ms "
          f"({paths_note(dynamics)})")
    print(f"{'N':>5} {'path':>8} {'plain [us/step]':>16} {'wind+drag+ground [us/step]':>27}")
    for n in SIZES:
        for label, scalar in paths:
            with forced(dynamics, scalar):
                plain = best(args.repeat, fleet_us_per_step, n, False)
                extras = best(args.repeat, fleet_us_per_step, n, True)
            print(f"{n:>5} {label:>8} {plain:>16.1f} {extras:>27.1f}")
    print()
    print(f"InnerAttitudeLoop.step (command filter + Eq. 30), {STEPS // 2} steps of "
          f"{ATTITUDE_DT_S * 1e3:g} ms ({paths_note(attitude)})")
    print(f"{'N':>5} {'path':>8} {'[us/step]':>16}")
    for n in SIZES:
        for label, scalar in paths:
            with forced(attitude, scalar):
                cost = best(args.repeat, attitude_us_per_step, n)
            print(f"{n:>5} {label:>8} {cost:>16.1f}")


if __name__ == "__main__":
    main()
