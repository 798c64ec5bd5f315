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
wake-ups (epoll waits that returned events) per vehicle-step, the samples answered per vehicle
and second (100 when it keeps up), and the link counters. The
figure is comparable between two versions of the package in one session (alternate them):

    PYTHONPATH=/work/main .venv/bin/python bench/link_fleet.py --vehicles 25
    PYTHONPATH=.          .venv/bin/python bench/link_fleet.py --vehicles 25

Usage: bench/link_fleet.py [--vehicles 25] [--duration 6] [--slots 10] [--port-base 35540]
"""
from __future__ import annotations

import argparse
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


def plant(vehicles: int, port_base: int, ticks: int, slots: int, ready) -> None:
    """The fake plant: ``ticks`` datagrams per vehicle, every TICK_S, then exits (child process);
    sets ``ready`` when its frames are built and the first tick is about to go."""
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
        for (sock, address, data), offset in zip(senders, schedule):
            due = start + k * TICK_S + offset
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            try:
                sock.sendto(data[k], address)
            except OSError:
                pass
            for _ in range(8):            # drop what the companion sent (bounded)
                try:
                    sock.recv(65535)
                except OSError:
                    break
    for sock, _, _ in senders:
        sock.close()


def companion(vehicles: int, port_base: int, duration_s: float, slots: int, folder: Path) -> dict:
    """K links under one epoll until ``duration_s`` after the warm-up; the measured figures."""
    links = [Link(f"udpin:127.0.0.1:{port_base + i}", i + 1, source_system=i + 1, signing_key=KEY,
                  tlog_path=folder / f"mavlink_{i + 1}.tlog") for i in range(vehicles)]
    poller = select.epoll()
    by_fd = {}
    for link in links:
        poller.register(link.fileno(), select.EPOLLIN)
        by_fd[link.fileno()] = link
    context = multiprocessing.get_context("fork")
    ready = context.Event()
    child = context.Process(target=plant, args=(vehicles, port_base, int((WARMUP_S + duration_s) / TICK_S) + 20,
                                                slots, ready))
    child.start()
    if not ready.wait(timeout=120):
        child.kill()
        fail("the fake plant did not get ready within 120 s")
    steps, wakes, measuring, cpu0, wall0 = 0, 0, False, 0.0, 0.0
    end_s = time.monotonic() + WARMUP_S + duration_s + 0.05
    begin_s = end_s - duration_s
    while True:
        now = time.monotonic()
        if not measuring and now >= begin_s:
            measuring, cpu0, wall0, steps, wakes = True, time.process_time(), now, 0, 0
        if now >= end_s:
            break
        events = poller.poll(0.02)
        wakes += bool(events)
        for fd, _ in events:
            link = by_fd[fd]
            sample = link.poll(0.0)
            if sample is not None:
                link.send_attitude_target((0.01, -0.02, 1.3), (0.1, 0.2, 0.3), 0.55, sample.time_s)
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
    return {"cpu_us_per_step": cpu / max(steps, 1) * 1e6, "wakes_per_step": wakes / max(steps, 1),
            "steps_per_vehicle_s": steps / vehicles / wall, "counters": counters}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, default=25, help="K, links in this process (default 25)")
    parser.add_argument("--duration", type=float, default=6.0, help="measured seconds (default 6)")
    parser.add_argument("--slots", type=int, default=10,
                        help="vehicle i's telemetry offset by (i mod SLOTS) ms (default 10, as sim-plant)")
    parser.add_argument("--port-base", type=int, default=35540, help="vehicle i's udpin port is BASE + i - 1")
    args = parser.parse_args(argv)
    if not 1 <= args.vehicles <= 250:
        fail("--vehicles must be 1..250")
    if not 0.5 <= args.duration <= 600:
        fail("--duration must be 0.5..600 s")
    if not 1 <= args.slots <= 10:
        fail("--slots must be 1..10 (offsets within the 10 ms tick)")
    if not 1024 <= args.port_base <= 65535 - args.vehicles:
        fail("--port-base must leave room for the vehicles' ports in 1024..65535")
    with tempfile.TemporaryDirectory(prefix="link-fleet-") as folder:
        result = companion(args.vehicles, args.port_base, args.duration, args.slots, Path(folder))
    counters = result["counters"]
    if counters["accepted"] == 0:
        fail(f"no frame was accepted (counters {counters}): the benchmark is broken")
    print(f"{os.path.dirname(link_module.__file__)}: K = {args.vehicles}, slots {args.slots}, "
          f"load {os.getloadavg()[0]:.2f}: CPU per vehicle-step {result['cpu_us_per_step']:.1f} us, "
          f"{result['wakes_per_step']:.2f} wake-ups per step, "
          f"{result['steps_per_vehicle_s']:.1f} steps per vehicle-s; counters {counters}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
