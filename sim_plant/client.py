"""A minimal companion-side MAVLink 2 client for sim_plant vehicles (tests, benchmarks, scripts).

Each :class:`VehicleClient` owns one UDP socket on the vehicle's companion port (127.0.0.1:
14540+i by default, or any port you give the plant as ``--companion-port-base``). It learns the
vehicle's address from the first datagram it receives, like pymavlink's ``udpin:``, keeps the
latest message of every type, and can stream a setpoint at a fixed wall-clock rate while you
wait for something. Everything is synchronous and bounded by explicit timeouts.
"""
from __future__ import annotations

import contextlib
import os
import select
import struct
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterable, Iterator

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from sim_plant.endpoint import signing_clock_now

GCS_SYSTEM_ID = 245       # what MAVSDK calls itself
GCS_COMPONENT_ID = 190


class VehicleClient:
    """Talks to one simulated vehicle (MAVLink system ``target_system``, component 1)."""

    def __init__(self, port: int = 0, target_system: int = 1, signing_key: bytes | None = None,
                 system_id: int = GCS_SYSTEM_ID, component_id: int = GCS_COMPONENT_ID,
                 sock: socket.socket | None = None):
        if sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", port))
        sock.setblocking(False)
        self.sock = sock
        self.port = sock.getsockname()[1]
        self.target_system = target_system
        self.plant_address: tuple[str, int] | None = None
        self.tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        if signing_key is not None:
            for mav in (self.tx, self.rx):
                mav.signing.secret_key = signing_key
                mav.signing.timestamp = signing_clock_now()
            self.tx.signing.sign_outgoing = True
            self.rx.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
        self.latest: dict[str, mavlink.MAVLink_message] = {}
        self.history: dict[str, list] = defaultdict(list)   # types listed in ``record``
        self.record: set[str] = {"COMMAND_ACK", "STATUSTEXT", "HEARTBEAT", "NAMED_VALUE_INT"}
        self.received: dict[str, int] = defaultdict(int)
        self.bad_data = 0
        self.sent = 0
        self._stream: tuple[Callable[[], mavlink.MAVLink_message], float] | None = None
        self._next_stream_s = 0.0

    # ---- receiving ---------------------------------------------------------------------------
    def handle(self, data: bytes, address) -> None:
        self.plant_address = address
        for msg in self.rx.parse_buffer(data) or []:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad_data += 1
                continue
            if msg.get_srcSystem() != self.target_system:
                continue
            self.latest[kind] = msg
            self.received[kind] += 1
            if kind in self.record:
                self.history[kind].append(msg)

    def drain(self) -> None:
        """Handle every datagram already waiting; send a streamed setpoint if one is due."""
        while True:
            try:
                data, address = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            self.handle(data, address)
        if self._stream is not None and time.monotonic() >= self._next_stream_s:
            factory, interval = self._stream
            self._next_stream_s = max(self._next_stream_s + interval, time.monotonic())
            item = factory()
            if isinstance(item, bytes):
                self.send_raw(item)
                self.sent += 1
            else:
                self.send(item)

    # ---- sending -----------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack and send ``msg`` (once the vehicle's address is known); returns the frame."""
        frame = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) & 0xFF
        self.send_raw(frame)
        self.sent += 1
        return frame

    def send_raw(self, data: bytes) -> None:
        if self.plant_address is None:
            raise RuntimeError("vehicle address unknown: wait_for() something first")
        self.sock.sendto(data, self.plant_address)

    def command_message(self, command: int, *params: float) -> mavlink.MAVLink_command_long_message:
        p = list(params) + [0.0] * (7 - len(params))
        return mavlink.MAVLink_command_long_message(self.target_system, 1, command, 0, *p)

    def command(self, command: int, *params: float, timeout: float = 5.0) -> mavlink.MAVLink_message:
        """Send a COMMAND_LONG and return its COMMAND_ACK (TimeoutError if none)."""
        acks_before = len(self.history["COMMAND_ACK"])
        self.send(self.command_message(command, *params))
        return wait_until([self], lambda: next(
            (a for a in self.history["COMMAND_ACK"][acks_before:] if a.command == command), None),
            timeout, f"COMMAND_ACK for command {command}")

    def set_mode(self, main_mode: int, sub_mode: int = 0, timeout: float = 5.0):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                            main_mode, sub_mode, timeout=timeout)

    def attitude_target(self, q=(1.0, 0.0, 0.0, 0.0), thrust: float = 0.0, type_mask: int = 7,
                        body_rates=(0.0, 0.0, 0.0), target_system: int | None = None):
        """A SET_ATTITUDE_TARGET message for this vehicle (q: NED→FRD, w first)."""
        return mavlink.MAVLink_set_attitude_target_message(
            0, self.target_system if target_system is None else target_system, 1, type_mask,
            list(q), *body_rates, thrust)

    def attitude_target_thrust_body(self, q, thrust_body_frd, type_mask: int = 7 | 32) -> bytes:
        """A SET_ATTITUDE_TARGET frame with the MAVLink 2 extension field thrust_body (3D thrust,
        FRD, −1..1; used when type_mask bit 32 is set), which the installed pymavlink's common
        dialect lacks: the base payload plus three floats, CRC recomputed. Unsigned."""
        msg = self.attitude_target(q=q, thrust=0.0, type_mask=type_mask)
        payload = msg.unpacker.pack(msg.time_boot_ms, *msg.q, msg.body_roll_rate, msg.body_pitch_rate,
                                    msg.body_yaw_rate, msg.thrust, msg.target_system, msg.target_component,
                                    msg.type_mask) + struct.pack("<3f", *thrust_body_frd)
        header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, self.tx.seq, self.tx.srcSystem,
                             self.tx.srcComponent, msg.id & 0xFFFF, msg.id >> 16)
        self.tx.seq = (self.tx.seq + 1) & 0xFF
        crc = x25crc(header[1:] + payload)
        crc.accumulate(bytes([msg.crc_extra]))
        return header + payload + struct.pack("<H", crc.crc)

    def stream(self, factory: Callable[[], mavlink.MAVLink_message | bytes] | None, rate_hz: float = 20.0) -> None:
        """Send ``factory()`` (a message, or a ready frame) every 1/rate_hz s of wall time from
        now on (None: stop)."""
        self._stream = None if factory is None else (factory, 1.0 / rate_hz)
        self._next_stream_s = time.monotonic()

    @property
    def streaming(self) -> bool:
        return self._stream is not None

    # ---- state shortcuts ------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        hb = self.latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def main_sub_mode(self) -> tuple[int, int] | None:
        """PX4 (main mode, sub mode) from the latest HEARTBEAT."""
        hb = self.latest.get("HEARTBEAT")
        return None if hb is None else ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)

    def close(self) -> None:
        self.sock.close()


def pump(clients: Iterable[VehicleClient], timeout: float) -> None:
    """Wait up to ``timeout`` s for datagrams to any client and handle them."""
    clients = list(clients)
    streaming = [c._next_stream_s for c in clients if c._stream is not None]
    if streaming:
        timeout = max(0.0, min(timeout, min(streaming) - time.monotonic()))
    select.select([c.sock for c in clients], [], [], timeout)
    for c in clients:
        c.drain()


def wait_until(clients: Iterable[VehicleClient], condition: Callable[[], object], timeout: float,
               what: str = "condition"):
    """Pump ``clients`` until ``condition()`` is truthy; returns its value. TimeoutError after
    ``timeout`` s of wall time."""
    clients = list(clients)
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        pump(clients, min(remaining, 0.02))


def bind_consecutive(n: int, first: int = 30000, last: int = 60000) -> list[socket.socket]:
    """n UDP sockets bound to consecutive loopback ports (for a plant's --companion-port-base)."""
    # Start from a process-dependent offset so concurrent runs rarely probe the same ports.
    step = 97
    start = first + (os.getpid() * step) % (last - first - n)
    for k in range((last - first) // step):
        base = first + (start - first + k * step) % (last - first - n)
        socks: list[socket.socket] = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                s.bind(("127.0.0.1", base + i))
            return socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no free range of loopback ports")


def clients_for_fleet(n: int, signing_key: bytes | None = None) -> list[VehicleClient]:
    """One client per vehicle 0..n-1 (system ids 1..n) on consecutive free ports."""
    return [VehicleClient(target_system=i + 1, signing_key=signing_key, sock=s)
            for i, s in enumerate(bind_consecutive(n))]


def start_plant(args: list[str], companion_port_base: int, log_path, env: dict | None = None,
                listen_port_base: int = 0) -> subprocess.Popen:
    """Start ``sim-plant`` as a process on loopback: vehicle i listens on ``listen_port_base + i``
    (0: OS-assigned ports), no GCS output, telemetry to ``companion_port_base + i``; its log goes
    to ``log_path``."""
    with open(log_path, "w") as log_file:
        return subprocess.Popen(
            [sys.executable, "-m", "sim_plant.cli", *args, "--listen-port-base", str(listen_port_base),
             "--gcs-port", "0", "--companion-port-base", str(companion_port_base)],
            stdout=log_file, stderr=subprocess.STDOUT, env=env)


@contextlib.contextmanager
def running_plant(args: list[str], n_vehicles: int, log_path: Path, signing_key: bytes | None = None,
                  env: dict | None = None, startup_timeout: float = 20.0
                  ) -> Iterator[tuple[subprocess.Popen, list[VehicleClient]]]:
    """``sim-plant ARGS`` as a process with one client per vehicle; yields (process, clients)
    once every vehicle's telemetry arrives, and stops the process (SIGTERM) afterwards."""
    clients = clients_for_fleet(n_vehicles, signing_key)
    proc = start_plant(args, clients[0].port, log_path, env)

    def started():
        if proc.poll() is not None:
            raise RuntimeError(f"sim-plant exited with {proc.returncode}:\n{Path(log_path).read_text()}")
        return all(c.plant_address is not None for c in clients)

    try:
        wait_until(clients, started, startup_timeout, "telemetry from every vehicle")
        yield proc, clients
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for c in clients:
            c.close()
