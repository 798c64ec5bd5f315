"""Neighbour bus costs on loopback: publish() call, publish -> receive latency, receive path.

Two NeighbourBus sessions in one process (tcp/127.0.0.1, multicast scouting off). Vehicle 0
publishes one state at a time; the time until vehicle 1's bus returns it from latest() (it has
reached vehicle 1's zenoh-side ring and been read and accepted, as a control step would read it;
polled without pause, bounded by 1 s) is one latency sample. The receive-path figure is the
Python work per sample (decode + filter, plausibility on), timed without the network; the seal
figures are the record authentication each way (record_seal: HMAC-SHA256 seal on the sender,
open = MAC + stamp checks on the receiver; the MAC is skipped for a payload this process sealed,
so open is timed both ways), and the round trip is measured both unauthenticated
and with a fleet key, so their difference is the whole cost of authentication on the path.

    .venv/bin/python bench/bus_roundtrip.py [--count 2000]
"""

import argparse
import os
import statistics
import time

from blf_companion.bus import BusConfig, NeighbourBus, NeighbourFilter, NeighbourState
from blf_companion.neighbours import Plausibility
from blf_companion.record_seal import RecordSeal
from blf_companion.tools.fleet import free_tcp_ports

KEY_EXPR = "blf/bench/1/state"


def free_port() -> int:
    return free_tcp_ports(1)[0]


def percentiles_us(samples_s):
    ordered = sorted(samples_s)
    pick = lambda q: ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e6
    return f"p50 {pick(0.50):7.1f} us   p99 {pick(0.99):7.1f} us   max {ordered[-1] * 1e6:7.1f} us"


def publish(bus, k):
    return bus.publish(k * 0.01, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.01, 0.02, 0.03), (0.0, 0.0, 0.0))


def roundtrip(count: int, warmup: int, fleet_key: bytes | None) -> tuple[list[float], list[float]]:
    """(publish call durations, publish -> accepted latencies) [s]."""
    port0, port1 = free_port(), free_port()
    with NeighbourBus(BusConfig(listen=[f"tcp/127.0.0.1:{port0}"]), "bench", 0, [1], neighbour_timeout_s=0.2,
                      fleet_key=fleet_key) as sender, \
         NeighbourBus(BusConfig(listen=[f"tcp/127.0.0.1:{port1}"], connect=[f"tcp/127.0.0.1:{port0}"]),
                      "bench", 1, [0], neighbour_timeout_s=0.2, fleet_key=fleet_key) as receiver:
        for k in range(1000):  # until the receiver hears the sender (bounded)
            publish(sender, k)
            if receiver.wait_for(lambda: receiver.latest(0) is not None, 0.01):
                break
        else:
            raise RuntimeError("receiver never heard the sender")
        calls, latencies = [], []
        first_step = k + 1
        for i in range(warmup + count):
            start = time.perf_counter()
            sequence = publish(sender, first_step + i).sequence
            published = time.perf_counter()
            while receiver.latest(0).sequence != sequence:      # as a control step reads it
                if time.perf_counter() - published > 1.0:
                    raise RuntimeError(f"sample {sequence} not received within 1 s")
            received = time.perf_counter()
            if i >= warmup:
                calls.append(published - start)
                latencies.append(received - start)
        return calls, latencies


def receive_path(count: int) -> list[float]:
    """Per-sample decode + filter time [s], no network."""
    limits = Plausibility(max_speed_mps=15.0, max_accel_mps2=60.0, position_tolerance_m=0.1,
                          velocity_tolerance_mps=0.5)
    neighbour_filter = NeighbourFilter([1], stale_after_s=0.5, plausibility=limits)
    neighbour_filter.set_own_time(0.0)
    durations = []
    for payload in records(count):
        start = time.perf_counter()
        neighbour_filter.offer(1, payload, start)
        durations.append(time.perf_counter() - start)
    assert neighbour_filter.counts["accepted"] == count
    return durations


def records(count: int) -> list[bytes]:
    return [NeighbourState(1, k, 0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).encode()
            for k in range(count)]


def seal_costs(count: int) -> tuple[list[float], list[float], list[float]]:
    """Per record [s]: seal durations, open durations of records sealed in another process (the
    tag is computed: here all are sealed before the first is opened, so none is the last payload
    this process knows authentic on the key), and of records a vehicle of this process sealed
    (their tag is known: record_seal's in-process memo)."""
    key = os.urandom(32)
    sender, receiver = RecordSeal(key), RecordSeal(key)
    seal_s, sealed = [], []
    for record in records(count):
        start = time.perf_counter()
        sealed.append(sender.seal(KEY_EXPR, record))
        seal_s.append(time.perf_counter() - start)
    elsewhere_s = []
    for payload in sealed[:-1]:
        start = time.perf_counter()
        receiver.open(KEY_EXPR, payload, NeighbourState.SIZE)
        elsewhere_s.append(time.perf_counter() - start)
    here_s = []
    for record in records(count):
        payload = sender.seal(KEY_EXPR, record)
        start = time.perf_counter()
        receiver.open(KEY_EXPR, payload, NeighbourState.SIZE)
        here_s.append(time.perf_counter() - start)
    return seal_s, elsewhere_s, here_s


def main(count: int = 2000, warmup: int = 100) -> None:
    for label, key in (("unauthenticated", None), ("authenticated (fleet key)", os.urandom(32))):
        calls, latencies = roundtrip(count, warmup, key)
        print(f"bus roundtrip on loopback, {label}, {len(latencies)} samples (after {warmup} warm-up)")
        print(f"  publish() call            {percentiles_us(calls)}")
        print(f"  publish -> read, accepted {percentiles_us(latencies)}")
        print(f"  mean latency {statistics.fmean(latencies) * 1e6:.1f} us")
    print(f"receive path (decode + filter with plausibility, no network) {percentiles_us(receive_path(count))}")
    seal_s, elsewhere_s, here_s = seal_costs(count)
    print(f"record seal (sender)                          {percentiles_us(seal_s)}")
    print(f"record open (receiver), sealed elsewhere      {percentiles_us(elsewhere_s)}")
    print(f"record open (receiver), sealed in the process {percentiles_us(here_s)}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=100)
    arguments = parser.parse_args()
    main(arguments.count, arguments.warmup)
