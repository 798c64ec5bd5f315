"""Fuzz: 10 000 random and mutated datagrams at one vehicle of a two-vehicle sim-plant process.

The corpus (seeded) mixes random bytes, bit-flipped / truncated / re-lengthed / re-flagged valid
frames, MAVLink 1 frames, unknown message ids, and well-formed frames full of garbage values
(NaN, inf, huge numbers, random command ids). Afterwards the plant must still be running,
vehicle 1 must still answer commands, both vehicles' telemetry must still flow, vehicle 2's
telemetry must not have stalled during the fuzzing, and no handler may have raised.
"""
import math
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_plant.client import running_plant, wait_until
from sim_plant.endpoint import _ANCILLARY_BYTES, SO_TIMESTAMPNS, _arrival_time

M = mavlink
N_DATAGRAMS = 10_000
BATCH = 100
SEED = 20240715
WEIRD = [0.0, -0.0, 1.0, -1.0, 0.5, 1e-45, 3.4e38, -3.4e38, math.nan, math.inf, -math.inf, 21196.0,
         1.0e9, 6.0, 4.0, 3.0, 31010.0, 511.0, 512.0]


def garbage_frames(rng, mav):
    """Well-formed frames (valid CRC) of messages the plant handles, with garbage field values."""
    def f():
        return float(rng.choice(WEIRD)) if rng.random() < 0.5 else float(rng.normal() * 10 ** rng.integers(0, 8))

    def u(bits):
        return int(rng.integers(0, 2 ** bits))

    kind = rng.integers(0, 6)
    if kind == 0:
        cmd = int(rng.choice([400, 176, 22, 21, 511, 510, 512, 520, 31010, u(16)]))
        msg = M.MAVLink_command_long_message(int(rng.choice([0, 1, 2, u(8)])), int(rng.choice([0, 1, u(8)])),
                                             cmd, u(8), *[f() for _ in range(7)])
    elif kind == 1:
        msg = M.MAVLink_command_int_message(int(rng.choice([0, 1, u(8)])), int(rng.choice([0, 1])), u(8),
                                            int(rng.choice([400, 176, 22, 512, u(16)])), u(8), u(8),
                                            f(), f(), f(), f(), u(31), u(31), f())
    elif kind == 2:
        msg = M.MAVLink_set_attitude_target_message(u(32), int(rng.choice([0, 1, u(8)])), int(rng.choice([0, 1, u(8)])),
                                                    u(8), [f() for _ in range(4)], f(), f(), f(), f())
    elif kind == 3:
        msg = M.MAVLink_timesync_message(int(rng.integers(-2 ** 62, 2 ** 62)), int(rng.integers(-2 ** 62, 2 ** 62)))
    elif kind == 4:
        msg = M.MAVLink_heartbeat_message(u(8), u(8), u(8), u(32), u(8), u(8))
    else:
        msg = M.MAVLink_set_position_target_local_ned_message(u(32), 1, 1, u(8), u(16), *[f() for _ in range(11)])
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def corpus(rng):
    mav = M.MAVLink(None, srcSystem=245, srcComponent=190)
    for k in range(N_DATAGRAMS):
        kind = k % 8
        base = bytearray(garbage_frames(rng, mav))
        if kind == 0:                                        # random bytes, sometimes with the magic
            data = bytearray(rng.integers(0, 256, rng.integers(0, 400), dtype=np.uint8).tobytes())
            if data and rng.random() < 0.5:
                data[0] = 0xFD
        elif kind == 1:                                      # bit flips
            for _ in range(rng.integers(1, 4)):
                pos = rng.integers(0, len(base))
                base[pos] ^= 1 << int(rng.integers(0, 8))
            data = base
        elif kind == 2:                                      # truncated
            data = base[:rng.integers(0, len(base))]
        elif kind == 3:                                      # lying length byte
            base[1] = int(rng.integers(0, 256))
            data = base
        elif kind == 4:                                      # unknown incompat flags / signed flag, no key
            base[2] = int(rng.integers(1, 256))
            data = base + bytes(13)
        elif kind == 5:                                      # unknown message id (24-bit), own CRC
            payload = rng.integers(0, 256, rng.integers(1, 60), dtype=np.uint8).tobytes()
            msg_id = int(rng.integers(20000, 2 ** 24))
            data = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 245, 190, msg_id & 0xFFFF,
                               msg_id >> 16) + payload + b"\x12\x34"
        elif kind == 6:                                      # MAVLink 1 frame + junk + a garbage frame
            v1 = M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav, force_mavlink1=True)
            data = v1 + bytes(rng.integers(0, 256, 7, dtype=np.uint8)) + base
        else:                                                # well-formed garbage, as is
            data = base
        yield bytes(data)


def drain_with_arrival_times(client, arrivals: list) -> None:
    """``client.drain()``, appending the kernel's receive time [s; CLOCK_REALTIME] of each datagram
    that brought an ATTITUDE to ``arrivals``: when the plant sent it, not when this busy process
    got round to reading it."""
    while True:
        try:
            data, ancillary, _, address = client.sock.recvmsg(65535, _ANCILLARY_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        assert ancillary, "no SO_TIMESTAMPNS on the datagram"      # (_arrival_time would take now)
        count = client.received["ATTITUDE"]
        client.handle(data, address)
        if client.received["ATTITUDE"] != count:
            arrivals.append(_arrival_time(ancillary))


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    log_path = tmp / "plant.log"
    with running_plant(["--vehicles", "2"], 2, log_path) as (proc, clients):
        target, bystander = clients
        wait_until(clients, lambda: all("ATTITUDE" in c.latest for c in clients), 10, "telemetry")
        bystander.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        bystander.drain()                                    # what came before the option
        arrivals = []
        rng = np.random.default_rng(SEED)
        sent = 0
        started = time.monotonic()
        started_unix = time.time()
        for k, datagram in enumerate(corpus(rng)):
            target.sock.sendto(datagram, target.plant_address)
            sent += 1
            if k % BATCH == BATCH - 1:                       # let the plant breathe, read telemetry
                time.sleep(0.002)
                target.drain()
                drain_with_arrival_times(bystander, arrivals)
        drain_with_arrival_times(bystander, arrivals)
        finished_unix = time.time()
        fuzz_s = time.monotonic() - started
        # Afterwards: the target still answers and reports what it dropped.
        target.record.add("SYS_STATUS")
        ack = target.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYS_STATUS, timeout=10)
        status = wait_until([target], lambda: target.history["SYS_STATUS"], 5, "SYS_STATUS")[-1]
        after = {c.target_system: c.received["ATTITUDE"] for c in clients}
        wait_until(clients, lambda: all(c.received["ATTITUDE"] > after[c.target_system] + 50 for c in clients),
                   10, "telemetry after the fuzzing")
        alive = proc.poll() is None
    return dict(sent=sent, ack=ack, status=status, arrivals=[started_unix] + arrivals + [finished_unix], fuzz_s=fuzz_s,
                alive=alive, log=log_path.read_text())


def test_all_datagrams_sent_and_plant_survived(fuzzed):
    assert fuzzed["sent"] == N_DATAGRAMS
    assert fuzzed["alive"]
    assert "Traceback" not in fuzzed["log"] and "error handling" not in fuzzed["log"]


def test_commands_still_answered_and_bad_packets_counted(fuzzed):
    assert fuzzed["ack"].result == M.MAV_RESULT_ACCEPTED
    # Most of the corpus is malformed; the kernel may drop some datagrams, never most of them.
    assert fuzzed["status"].errors_comm > N_DATAGRAMS // 4


def test_other_vehicle_never_stalled(fuzzed):
    gaps = np.diff(fuzzed["arrivals"])
    assert len(gaps) > 0
    assert gaps.max() < 0.25, f"vehicle 2 telemetry stalled for {gaps.max():.3f} s during fuzzing"
