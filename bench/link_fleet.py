"""Benchmark: the MAVLink side of one companion process flying K vehicles, on loopback UDP.

A fake plant (a child process, not measured) streams K vehicles the mix sim-plant sends at
100 Hz (ATTITUDE + LOCAL_POSITION_NED every 10 ms, GLOBAL_POSITION_INT and NAMED_VALUE_INT REL_MS
at 10 Hz, GPS_RAW_INT and EXTENDED_SYS_STATE at 5 Hz, HEARTBEAT and SYS_STATUS at 1 Hz: bench/link_decode.py's
``tick_messages``), one datagram per vehicle and tick, signed with one key, vehicle i's ticks
offset by (i mod S) ms, S = ``--slots`` (10: sim-plant's staggered streams at 100 Hz with its 1 ms
step; 1: every vehicle in the same millisecond, so one wake-up serves them all); it reads and
drops what the companions send. This process runs K :class:`blf_companion.link.Link` (udpin, signing and tlog on,
as every companion) under one epoll, as ``companion.run_several`` does: a link whose socket is
readable is polled, and every telemetry sample is answered with a SET_ATTITUDE_TARGET. No
control step, no bus: what remains is Link.poll, send_attitude_target and the loop around them.

Prints the process CPU (every thread) per vehicle-step [µs] over the measured seconds, the
wake-ups (epoll waits that returned events) per vehicle-step, the latency from the plant's
sendto of a tick to the companion's setpoint answering it (p50, p99 [ms]; one monotonic clock
for both processes), the samples answered per vehicle and second (100 when it keeps up), and
the link counters. ``--gather-ms G`` tries the batching of issue 15: after a wake-up that served
telemetry the loop sleeps until G after it, so one wake-up serves the vehicles whose telemetry
came meanwhile (run_several does not: see README "Fleet scale"). The
figure is comparable between two versions of the package in one session (alternate them):

    PYTHONPATH=/work/main .venv/bin/python bench/link_fleet.py --vehicles 25
    PYTHONPATH=.          .venv/bin/python bench/link_fleet.py --vehicles 25

Usage: bench/link_fleet.py [--vehicles 25] [--duration 6] [--slots 10] [--gather-ms 0] [--port-base 35540]
"""
from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import select
import socket
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as M

from blf_companion import link as link_module
from blf_companion.link import Link
from blf_companion.signing import MessageSigning

sys.path.insert(0, str(Path(__file__).resolve().parent))
from link_decode import tick_messages  # noqa: E402  (a sibling bench script)

KEY = bytes(range(32))
TICK_S = 0.01          # the telemetry period [s]
WARMUP_S = 1.0         # not measured: connect, peer lock, stream commands [s]


def fail(message: str) -> None:
    """Bad input: one line on stderr, exit 2."""
    print(f"link_fleet: {message}", file=sys.stderr)
    sys.exit(2)


def plant(vehicles: int, port_base: int, ticks: int, slots: int, ready, sent_s) -> None:
    """The fake plant: ``ticks`` datagrams per vehicle, every TICK_S, then exits (child process);
    sets ``ready`` when its frames are built and the first tick is about to go; records when
    vehicle i's tick k left in ``sent_s[i * ticks + k]`` [s; monotonic, the machine's one clock]."""
    senders, schedule = [], []
    for i in range(vehicles):
        mav = M.MAVLink(None, srcSystem=i + 1, srcComponent=1)
        MessageSigning(KEY).configure_sender(mav)
        data = []
        for k in range(ticks):
            frames = []
            for message in tick_messages(k, 1000 + 10 * k):
                frames.append(message.pack(mav))
                mav.seq = (mav.seq + 1) & 0xFF
            data.append(b"".join(frames))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        senders.append((sock, ("127.0.0.1", port_base + i), data))
        schedule.append((i % slots) * 0.001)
    ready.set()
    start = time.monotonic() + 0.05
    for k in range(ticks):
        for i, ((sock, address, data), offset) in enumerate(zip(senders, schedule)):
            due = start + k * TICK_S + offset
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            try:
                sock.sendto(data[k], address)
            except OSError:
                pass
            sent_s[i * ticks + k] = time.monotonic()
            for _ in range(8):            # drop what the companion sent (bounded)
                try:
                    sock.recv(65535)
                except OSError:
                    break
    for sock, _, _ in senders:
        sock.close()


def companion(vehicles: int, port_base: int, duration_s: float, slots: int, gather_s: float, folder: Path) -> dict:
    """K links under one epoll until ``duration_s`` after the warm-up; the measured figures.
    ``gather_s`` > 0: after a wake-up that served telemetry the loop sleeps until ``gather_s``
    after it before it waits again, so that one wake-up serves the vehicles whose telemetry came
    meanwhile (fewer wake-ups, each sample up to ``gather_s`` later)."""
    links = [Link(f"udpin:127.0.0.1:{port_base + i}", i + 1, source_system=i + 1, signing_key=KEY,
                  tlog_path=folder / f"mavlink_{i + 1}.tlog") for i in range(vehicles)]
    poller = select.epoll()
    by_fd = {}
    for link in links:
        poller.register(link.fileno(), select.EPOLLIN)
        by_fd[link.fileno()] = link
    context = multiprocessing.get_context("fork")
    ready = context.Event()
    ticks = int((WARMUP_S + duration_s) / TICK_S) + 20
    sent_s = context.Array("d", vehicles * ticks, lock=False)
    child = context.Process(target=plant, args=(vehicles, port_base, ticks, slots, ready, sent_s))
    child.start()
    if not ready.wait(timeout=120):
        child.kill()
        fail("the fake plant did not get ready within 120 s")
    steps, wakes, measuring, cpu0, wall0 = 0, 0, False, 0.0, 0.0
    answered_s = {}            # (vehicle index, tick) -> when its setpoint left [s; monotonic]
    served_s = -math.inf       # the last wake-up that served telemetry [s; monotonic]
    end_s = time.monotonic() + WARMUP_S + duration_s + 0.05
    begin_s = end_s - duration_s
    while True:
        now = time.monotonic()
        if not measuring and now >= begin_s:
            measuring, cpu0, wall0, steps, wakes = True, time.process_time(), now, 0, 0
        if now >= end_s:
            break
        if now < served_s + gather_s:
            time.sleep(served_s + gather_s - now)
        events = poller.poll(0.02)
        wakes += bool(events)
        if events:
            served_s = time.monotonic()
        for fd, _ in events:
            link = by_fd[fd]
            sample = link.poll(0.0)
            if sample is not None:
                link.send_attitude_target((0.01, -0.02, 1.3), (0.1, 0.2, 0.3), 0.55, sample.time_s)
                if measuring:
                    answered_s[link.target_system - 1, round(sample.time_s * 100) - 100] = time.monotonic()
                steps += 1
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    child.join(timeout=10)
    if child.is_alive():
        child.kill()
    counters = {}
    for link in links:
        for name, value in link.counters.as_dict().items():
            counters[name] = counters.get(name, 0) + value
        link.close()
    poller.close()
    # The plant's tick k carries time_boot_ms 1000 + 10 k (link_decode.tick_messages).
    latencies = sorted(answer - sent_s[i * ticks + k] for (i, k), answer in answered_s.items()
                       if 0 <= k < ticks and sent_s[i * ticks + k] > 0)
    return {"cpu_us_per_step": cpu / max(steps, 1) * 1e6, "wakes_per_step": wakes / max(steps, 1),
            "steps_per_vehicle_s": steps / vehicles / wall, "counters": counters,
            "latency_ms": [latencies[int(q * (len(latencies) - 1))] * 1e3 for q in (0.5, 0.99)]
            if latencies else [math.nan, math.nan]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, default=25, help="K, links in this process (default 25)")
    parser.add_argument("--duration", type=float, default=6.0, help="measured seconds (default 6)")
    parser.add_argument("--slots", type=int, default=10,
                        help="vehicle i's telemetry offset by (i mod SLOTS) ms (default 10, as sim-plant)")
    parser.add_argument("--port-base", type=int, default=35540, help="vehicle i's udpin port is BASE + i - 1")
    parser.add_argument("--gather-ms", type=float, default=0.0,
                        help="after a wake-up that served telemetry, sleep until this long after it before "
                             "waiting again (default 0: serve each datagram at once, as run_several does)")
    args = parser.parse_args(argv)
    if not 1 <= args.vehicles <= 250:
        fail("--vehicles must be 1..250")
    if not 0.5 <= args.duration <= 600:
        fail("--duration must be 0.5..600 s")
    if not 1 <= args.slots <= 10:
        fail("--slots must be 1..10 (offsets within the 10 ms tick)")
    if not 1024 <= args.port_base <= 65535 - args.vehicles:
        fail("--port-base must leave room for the vehicles' ports in 1024..65535")
    if not 0 <= args.gather_ms <= TICK_S * 1e3:
        fail(f"--gather-ms must be 0..{TICK_S * 1e3:g} ms")
    with tempfile.TemporaryDirectory(prefix="link-fleet-") as folder:
        result = companion(args.vehicles, args.port_base, args.duration, args.slots, args.gather_ms / 1e3,
                           Path(folder))
    counters = result["counters"]
    if counters["accepted"] == 0:
        fail(f"no frame was accepted (counters {counters}): the benchmark is broken")
    print(f"{os.path.dirname(link_module.__file__)}: K = {args.vehicles}, slots {args.slots}, "
          f"gather {args.gather_ms:g} ms, load {os.getloadavg()[0]:.2f}: "
          f"CPU per vehicle-step {result['cpu_us_per_step']:.1f} us, "
          f"{result['wakes_per_step']:.2f} wake-ups per step, "
          "plant send to setpoint p50 {:.2f} ms p99 {:.2f} ms, ".format(*result["latency_ms"]) +
          f"{result['steps_per_vehicle_s']:.1f} steps per vehicle-s; counters {counters}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
