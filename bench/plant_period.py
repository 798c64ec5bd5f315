"""The sim-plant's cost per attitude period (2 ms of plant time), piece by piece, without sockets
to wait on: N ground vehicles armed, taken off to 2 m and released in OFFBOARD (every setpoint
fresh), flown on past the release's REL_MS burst (RELEASE_BURST_S: until then every vehicle sends
REL_MS every 10 ms in a datagram of its own), plant logs on (a temporary folder), telemetry to
loopback sockets bound on the companion ports and never read, start-up's objects frozen for the garbage collector (as
``Plant.run`` does).

Pieces, each timed over ``--iterations`` calls (best of ``--repeat`` rounds, µs per call):

* ``period``: one loop period as ``Plant.run`` does it, FleetSim.step (autopilots, Eq. 30,
  physics at the checkout's default rates, plant log rows at 100 Hz) + the telemetry due;
* ``step``: FleetSim.step alone; ``telemetry``: the telemetry due each period (from a period
  loop, so the streams come due as in flight);
* ``snapshot``: telemetry.Snapshot + its three state payloads for the whole fleet;
* ``csv``: one plant log row per vehicle (FleetSim._write_csv_rows);
* ``inner``: InnerAttitudeLoop.step; ``convert``: the autopilot's conversion of a fifth of the
  fleet's pending SET_ATTITUDE_TARGETs (FleetAutopilot._convert_pending_setpoints);
* ``setpoints``: the receive path of a fifth of the fleet's SET_ATTITUDE_TARGETs (one datagram
  each from its companion port, stamped with the vehicle's latest sample): ``Plant._serve`` (select,
  recvmsg, decode, handler, loop latency, the setpoints_<id>.csv row), µs per period.

It runs the checkout on ``PYTHONPATH`` (``PYTHONPATH=<checkout>``: this one, or an older one for
before/after ratios on the same machine). On a shared machine the times move 2x with the load;
the instruction counts do not:

    PYTHONPATH=. valgrind --tool=cachegrind --cache-sim=no --cachegrind-out-file=/dev/null \\
        .venv/bin/python bench/plant_period.py --sizes 50 --pieces period --iterations 400 --repeat 1

gives Ir for the set-up plus 400 periods; subtract a ``--iterations 0`` run and divide by 400.

    PYTHONPATH=. .venv/bin/python bench/plant_period.py [--sizes 50 100] [--pieces period snapshot ...]
"""
from __future__ import annotations

import argparse
import gc
import math
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from blf_companion.fast_mavlink import AttitudeTargetEncoder
from pymavlink.dialects.v20 import common as mavlink
from sim_plant.autopilot import FlightMode
from sim_plant.cli import DEFAULT_ATTITUDE, DEFAULT_VEHICLE, ground_fleet
from sim_plant.plant import NetworkConfig, Plant, PlantConfig
from sim_plant.telemetry import Snapshot

PIECES = ("period", "step", "telemetry", "snapshot", "csv", "inner", "convert", "setpoints")
COMPANION_PORT_BASE = 35500       # the plant helper's range (bound, never read: the kernel drops)
ARM, TAKEOFF = 400, 22            # MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF
HOVER = DEFAULT_VEHICLE["mass_kg"] * 9.81 / DEFAULT_VEHICLE["max_thrust_n"]


def flying_plant(n: int, log_dir: Path) -> Plant:
    """N vehicles released in OFFBOARD at 2 m, each with a fresh hover setpoint."""
    fleet, loop, identities = ground_fleet(n, 0, DEFAULT_ATTITUDE)
    config = PlantConfig(network=NetworkConfig(listen_port_base=0, companion_port_base=COMPANION_PORT_BASE,
                                               gcs_port=None), log_dir=log_dir)
    plant = Plant(fleet, loop, identities, config)
    for i in range(n):
        plant.execute(i, ARM, (1, 0, 0, 0, 0, 0, 0))
        plant.execute(i, TAKEOFF, (0, 0, 0, 0, 0, 0, config.home.alt_m + 2.0))
    for _ in range(1500):                                  # 3 s: up and holding
        plant.step()
    for i in range(n):
        set_hover(plant, i)
        plant.autopilot.set_mode(i, plant.t, FlightMode.OFFBOARD)
    plant.step()
    if plant.release_time_s is None:
        raise SystemExit("plant_period: the fleet was not released")
    while plant.t < plant.release_time_s + 1.2:            # past the REL_MS burst, as Plant.run ends it
        plant._send_telemetry(plant.t, period(plant))
    gc.freeze()
    return plant


def period(plant: Plant):
    """One loop period without the wait, as ``Plant.run`` does it (no outages configured);
    every setpoint kept fresh. Returns the measured state for the telemetry."""
    plant.autopilot.last_setpoint_s[:] = plant.t           # no setpoint-loss fail-safe meanwhile
    measured = plant.step()
    plant._send_notices()
    if plant.t >= plant._release_burst_until_s:
        plant._end_release_burst()
    return measured


def set_hover(plant: Plant, i: int) -> None:
    roll = 0.02 * math.sin(i)                              # vehicles not all alike
    plant.autopilot.attitude_target(i, plant.t, 0, [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0],
                                    (0.0, 0.0, 0.0), HOVER, (0.0, 0.0, 0.0))


def companion_sockets(n: int) -> list[socket.socket]:
    """Sockets on the N companion ports (the plant's fixed peers): they send the setpoints and
    are never read (a small receive buffer; the kernel drops the telemetry)."""
    sockets = []
    try:
        for i in range(n):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sockets.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.bind(("127.0.0.1", COMPANION_PORT_BASE + i))
    except OSError as error:
        for sock in sockets:
            sock.close()
        raise SystemExit(f"plant_period: companion port {COMPANION_PORT_BASE + len(sockets) - 1}: {error}")
    return sockets


def time_piece(plant: Plant, piece: str, iterations: int, companions: list[socket.socket]) -> float:
    """µs per call of ``piece`` over ``iterations`` calls (``companions``: companion_sockets)."""
    ap = plant.autopilot
    m = plant.measured
    start = time.perf_counter()
    if piece == "period":
        for _ in range(iterations):
            plant._send_telemetry(plant.t, period(plant))
    elif piece == "step":
        for _ in range(iterations):
            period(plant)
    elif piece in ("telemetry", "setpoints"):
        spent = 0.0
        encoders = [AttitudeTargetEncoder(mavlink.MAVLink(None, srcSystem=245, srcComponent=190))
                    for _ in plant.endpoints]
        for k in range(iterations):
            measured = period(plant)
            t0 = time.perf_counter()
            plant._send_telemetry(plant.t, measured)
            if piece == "setpoints":
                for i in range(k % 5, plant.n, 5):
                    sample_ms = plant._samples_sent[i][-1][0]
                    companions[i].sendto(encoders[i].pack(sample_ms, plant.vehicles[i].system_id, 1, 0,
                                                      (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), HOVER),
                                     plant.endpoints[i].listen_address)
                t0 = time.perf_counter()
                plant._serve(0.0)
            spent += time.perf_counter() - t0
        return spent / max(iterations, 1) * 1e6
    elif piece == "snapshot":
        for _ in range(iterations):
            Snapshot(m.position, m.velocity, m.euler, m.euler_rate, plant.config.home,
                     plant.local_frames).state_payloads(1000)
    elif piece == "csv":
        for _ in range(iterations):
            plant._write_csv_rows(plant.t)
    elif piece == "inner":
        for _ in range(iterations):
            ap.loop.step(plant.dt_attitude, plant.t, m.euler, m.euler_rate)
    elif piece == "convert":
        for _ in range(iterations):
            ap._sp_pending[::5] = True
            ap._convert_pending_setpoints()
    return (time.perf_counter() - start) / max(iterations, 1) * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 100], help="fleet sizes N")
    p.add_argument("--pieces", nargs="+", default=list(PIECES), choices=PIECES)
    p.add_argument("--iterations", type=int, default=500, help="calls per round (0: set-up only)")
    p.add_argument("--repeat", type=int, default=5, help="rounds; the best is printed")
    args = p.parse_args()
    if min(args.sizes) < 1 or args.iterations < 0 or args.repeat < 1:
        p.exit(2, "plant_period: --sizes and --repeat must be >= 1, --iterations >= 0\n")
    print(f"sim-plant per period, µs per call (best of {args.repeat} x {args.iterations}); "
          f"physics {PlantConfig().physics_hz:g} Hz, attitude {PlantConfig().attitude_hz:g} Hz")
    print(f"{'N':>5} " + " ".join(f"{piece:>10}" for piece in args.pieces))
    for n in args.sizes:
        with tempfile.TemporaryDirectory() as tmp:
            companions = companion_sockets(n)
            plant = flying_plant(n, Path(tmp))
            try:
                best = {piece: min(time_piece(plant, piece, args.iterations, companions) for _ in range(args.repeat))
                        for piece in args.pieces}
                if not np.all(plant.autopilot.mode == int(FlightMode.OFFBOARD)):
                    raise SystemExit("plant_period: a vehicle left OFFBOARD during the run")
            finally:
                for sock in companions:
                    sock.close()
                plant.close()
        print(f"{n:>5} " + " ".join(f"{best[piece]:>10.1f}" for piece in args.pieces), flush=True)


if __name__ == "__main__":
    main()
