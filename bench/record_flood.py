"""A flood of forged records on a neighbour's key: how fast one Python client pushes it through a
router, and what a read of the bus costs when the flood has filled its ring.

In one process, on loopback: a zenoh router session, the receiving vehicle's NeighbourBus (vehicle
0, neighbour 1, a fleet key) on a client session of it, and an attacker client session putting
records sealed with another key (each one an HMAC failure: ``bad_mac``) on vehicle 1's state key.
A FIFO subscriber on the receiver's session counts arrivals without reading the bus. Prints

- the attacker's put rate and the rate the receiver's session got them (``--seconds`` of flood);
- the read cost: STATE_RING_CAPACITY forgeries in the ring, then one ``latest_states()`` (what a
  control step does first), best and median of ``--repeats`` [ms], and per record [µs].

    .venv/bin/python bench/record_flood.py [--seconds 1] [--repeats 5] [--port 36900]
"""

import argparse
import os
import statistics
import time

import zenoh

from blf_companion.bus import STATE_RING_CAPACITY, BusConfig, NeighbourBus, build_zenoh_config, state_key
from blf_companion.neighbours import NeighbourState, StatusFlags
from blf_companion.record_seal import RecordSeal

FLEET = "bench"


def forged_record(forger: RecordSeal, sequence: int) -> bytes:
    state = NeighbourState(1, sequence, 1.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                           (0.0, 0.0, 0.0), StatusFlags.TRACKING)
    return forger.seal(state_key(FLEET, 1), state.encode())


def drain(fifo) -> int:
    n = 0
    while fifo.try_recv() is not None:
        n += 1
    return n


def wait_arrivals(fifo, count: int, timeout_s: float = 10.0) -> int:
    """Count arrivals until ``count`` or the timeout (a bounded wait; returns what came)."""
    seen, deadline = 0, time.monotonic() + timeout_s
    while seen < count and time.monotonic() < deadline:
        seen += drain(fifo)
        if seen < count:
            time.sleep(0.001)
    return seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="length of the rate flood [s]")
    parser.add_argument("--repeats", type=int, default=5, help="full-ring reads timed")
    parser.add_argument("--port", type=int, default=36900, help="loopback TCP port of the router")
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{args.port}"
    router = zenoh.open(build_zenoh_config(BusConfig(listen=[endpoint], mode="router")))
    session = zenoh.open(build_zenoh_config(BusConfig(connect=[endpoint], mode="client")))
    attacker = zenoh.open(build_zenoh_config(BusConfig(connect=[endpoint], mode="client")))
    try:
        bus = NeighbourBus(BusConfig(), FLEET, 0, [1], neighbour_timeout_s=0.2, fleet_key=os.urandom(32),
                           session=session)
        fifo = session.declare_subscriber(state_key(FLEET, 1), zenoh.handlers.FifoChannel(1 << 20))
        forger = RecordSeal(os.urandom(32))
        records = [forged_record(forger, k) for k in range(4096)]
        publisher = attacker.declare_publisher(state_key(FLEET, 1))
        for _ in range(1000):                   # until the router routes the key to the receiver
            publisher.put(records[0])
            if wait_arrivals(fifo, 1, 0.01):
                break
        bus.latest_states()

        # 1. The rate: as fast as the attacker's Python puts them (zenoh's default: drop when congested).
        sent, start = 0, time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            for record in records[:256]:
                publisher.put(record)
            sent += 256
        put_s = time.perf_counter() - start
        got = wait_arrivals(fifo, sent, 2.0)
        bus.latest_states()
        print(f"flood: {sent} records put in {put_s:.2f} s = {sent / put_s:,.0f}/s by the attacker; "
              f"{got} reached the receiver's session ({got / put_s:,.0f}/s)")

        # 2. The read of a full ring.
        blocking = attacker.declare_publisher(state_key(FLEET, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        reads = []
        for _ in range(args.repeats):
            for record in records[:STATE_RING_CAPACITY]:
                blocking.put(record)
            if wait_arrivals(fifo, STATE_RING_CAPACITY) < STATE_RING_CAPACITY:
                raise SystemExit("record_flood: the forgeries did not all arrive within 10 s")
            start = time.perf_counter()
            bus.latest_states()
            reads.append(time.perf_counter() - start)
        rejected = bus.counts()["bad_mac"]
        best, median = min(reads), statistics.median(reads)
        print(f"read of a full ring ({STATE_RING_CAPACITY} forgeries): best {best * 1e3:.2f} ms, median "
              f"{median * 1e3:.2f} ms over {args.repeats} ({best / STATE_RING_CAPACITY * 1e6:.2f} µs per "
              f"record); bad_mac counted {rejected}")
        bus.close()
    finally:
        attacker.close()
        session.close()
        router.close()


if __name__ == "__main__":
    main()
