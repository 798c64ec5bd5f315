"""Speed of one QuadcopterFleet.step (RK4) for N = 1, 10, 100 vehicles: prints µs per step.

The SITL budget is 100 vehicles at 1 kHz on one core, i.e. well under 1000 µs per fleet step
for dynamics + autopilot + MAVLink together.

    .venv/bin/python bench/dynamics_step.py
"""

import time

import numpy as np

from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, WindModel

STEPS = 5000
DT_S = 1e-3


def microseconds_per_step(n_vehicles: int, with_wind_and_ground: bool) -> float:
    extras = {"ground_z_m": 0.0, "drag_n_s_per_m": 0.1} if with_wind_and_ground else {}
    params = FleetParams.uniform(n_vehicles, mass_kg=1.47, inertia_kgm2=[0.01152, 0.01152, 0.0218],
                                 max_thrust_n=30.0, max_torque_nm=[1.0, 1.0, 0.5], **extras)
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


def main() -> None:
    print(f"QuadcopterFleet.step, RK4, {STEPS} steps of {DT_S * 1e3:g} ms")
    print(f"{'N':>5} {'plain [us/step]':>16} {'wind+drag+ground [us/step]':>27}")
    for n in (1, 10, 100):
        print(f"{n:>5} {microseconds_per_step(n, False):>16.1f} "
              f"{microseconds_per_step(n, True):>27.1f}")


if __name__ == "__main__":
    main()
