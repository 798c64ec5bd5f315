"""Neighbour bus costs on loopback: publish() call, publish -> receive latency, receive path.

Two NeighbourBus sessions in one process (tcp/127.0.0.1, multicast scouting off). Vehicle 0
publishes one state at a time; the time until vehicle 1's bus returns it from latest() (it has
reached vehicle 1's zenoh-side ring and been read and accepted, as a control step would read it;
polled without pause, bounded by 1 s) is one latency sample. The receive-path figure is the
Python work per sample (decode + filter), timed without the network.

    .venv/bin/python bench/bus_roundtrip.py [--count 2000]
"""

import argparse
import statistics
import time

from blf_companion.bus import BusConfig, NeighbourBus, NeighbourFilter, NeighbourState
from blf_companion.tools.fleet import free_tcp_ports


def free_port() -> int:
    return free_tcp_ports(1)[0]


def percentiles_us(samples_s):
    ordered = sorted(samples_s)
    pick = lambda q: ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e6
    return f"p50 {pick(0.50):7.1f} us   p99 {pick(0.99):7.1f} us   max {ordered[-1] * 1e6:7.1f} us"


def publish(bus, k):
    return bus.publish(k * 0.01, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.01, 0.02, 0.03), (0.0, 0.0, 0.0))


def roundtrip(count: int, warmup: int) -> tuple[list[float], list[float]]:
    """(publish call durations, publish -> accepted latencies) [s]."""
    port0, port1 = free_port(), free_port()
    with NeighbourBus(BusConfig(listen=[f"tcp/127.0.0.1:{port0}"]), "bench", 0, [1], neighbour_timeout_s=0.2) as sender, \
         NeighbourBus(BusConfig(listen=[f"tcp/127.0.0.1:{port1}"], connect=[f"tcp/127.0.0.1:{port0}"]),
                      "bench", 1, [0], neighbour_timeout_s=0.2) as receiver:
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
    neighbour_filter = NeighbourFilter([1], stale_after_s=0.5)
    neighbour_filter.set_own_time(0.0)
    payloads = [
        NeighbourState(1, k, 0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)).encode()
        for k in range(count)
    ]
    durations = []
    for payload in payloads:
        start = time.perf_counter()
        neighbour_filter.offer(1, payload, start)
        durations.append(time.perf_counter() - start)
    assert neighbour_filter.counts["accepted"] == count
    return durations


def main(count: int = 2000, warmup: int = 100) -> None:
    calls, latencies = roundtrip(count, warmup)
    print(f"bus roundtrip on loopback, {len(latencies)} samples (after {warmup} warm-up)")
    print(f"  publish() call            {percentiles_us(calls)}")
    print(f"  publish -> read, accepted {percentiles_us(latencies)}")
    print(f"  receive path (decode+filter, no network) {percentiles_us(receive_path(count))}")
    print(f"  mean latency {statistics.fmean(latencies) * 1e6:.1f} us")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=100)
    arguments = parser.parse_args()
    main(arguments.count, arguments.warmup)
