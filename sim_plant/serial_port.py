"""A simulated vehicle's companion link on a serial device file: a pseudo-terminal pair, as a
flight controller on USB or a UART appears to the companion board (``/dev/ttyACM0``).

:class:`SerialPort` opens a pty pair, puts the slave side in raw mode at the configured baud
rate and links ``path`` (a symlink) to it, so a companion opens ``serial://PATH:921600`` as it
would open the real device. It bridges the master side to the vehicle's UDP endpoint the way a
serial-to-UDP router (mavlink-router, MAVProxy) would: it listens where the plant sends that
vehicle's companion stream and sends what the companion writes to the vehicle's listen address.

A serial line carries bytes, not datagrams, so the bridge reassembles the companion's byte
stream into whole MAVLink frames before each datagram (sim_plant's endpoints take datagrams of
whole frames). The plant-to-companion direction is paced at the line rate (10 bits per byte:
8N1), so the companion sees the timing a 921600-baud UART gives; bytes beyond
``MAX_BACKLOG_BYTES`` queued on the line are dropped (a UART overrun) and counted.

The bridge runs on its own thread (:meth:`start` / :meth:`close`); the plant's loop is untouched.
"""
from __future__ import annotations

import logging
import os
import select
import socket
import termios
import threading
import time
import tty
from pathlib import Path

log = logging.getLogger("sim_plant.serial_port")

MAX_BACKLOG_BYTES = 16384        # plant -> companion bytes waiting for the line before drops
BITS_PER_BYTE = 10               # 8N1: start bit, 8 data bits, stop bit
_MAGIC_V2, _MAGIC_V1 = 0xFD, 0xFE
_SIGNED = 0x01                   # MAVLink 2 incompat flag: a 13-byte signature follows


def split_frames(buffer: bytearray) -> tuple[list[bytes], int]:
    """Whole MAVLink frames at the front of ``buffer`` (a serial byte stream).

    Returns (frames, junk bytes skipped); removes both from ``buffer`` and leaves a trailing
    partial frame in it. Bytes before a start marker (line noise) are skipped.
    """
    frames: list[bytes] = []
    skipped = 0
    while buffer:
        magic = buffer[0]
        if magic not in (_MAGIC_V2, _MAGIC_V1):
            start = min((i for i in (buffer.find(_MAGIC_V2), buffer.find(_MAGIC_V1)) if i >= 0),
                        default=len(buffer))
            del buffer[:start]
            skipped += start
            continue
        if len(buffer) < 3:
            break
        if magic == _MAGIC_V2:
            size = 12 + buffer[1] + (13 if buffer[2] & _SIGNED else 0)
        else:
            size = 8 + buffer[1]
        if len(buffer) < size:
            break
        frames.append(bytes(buffer[:size]))
        del buffer[:size]
    return frames, skipped


class SerialPort:
    """One vehicle's companion link on a pty, bridged to its UDP endpoint (see the module doc).

    ``path``: where the device file appears (a symlink to the pty slave, replaced if present);
    ``baud`` [bit/s]: the line rate set on the slave and used for pacing; ``plant_address``: the
    vehicle endpoint's listen address; ``companion_address``: where the plant sends this
    vehicle's companion stream (the bridge binds it). Loopback addresses only in the tests.
    """

    def __init__(self, path: str | os.PathLike, baud: int, plant_address: tuple[str, int],
                 companion_address: tuple[str, int]):
        self.path = Path(path)
        self.baud = int(baud)
        self.plant_address = plant_address
        self.counters = {"to_companion_bytes": 0, "from_companion_frames": 0, "overrun_bytes": 0,
                         "junk_bytes": 0}
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        speed = getattr(termios, f"B{self.baud}", None)
        if speed is None:
            self.close()
            raise ValueError(f"serial pty: {baud} is not a baud rate termios knows")
        attributes = termios.tcgetattr(self._slave)
        attributes[4] = attributes[5] = speed          # ispeed, ospeed
        termios.tcsetattr(self._slave, termios.TCSANOW, attributes)
        os.set_blocking(self._master, False)
        self.device = os.ttyname(self._slave)
        """the pty slave's own name (/dev/pts/N)"""
        if self.path.is_symlink() or self.path.exists():
            self.path.unlink()
        self.path.symlink_to(self.device)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(companion_address)
        self._sock.setblocking(False)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"serial {self.path}", daemon=True)
        log.info("serial link %s -> %s at %d baud, bridged to the vehicle at %s:%d", self.path,
                 self.device, self.baud, *plant_address)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        backlog = bytearray()          # plant -> companion, waiting for the line
        inbound = bytearray()          # companion -> plant, partial frames
        line_free_s = time.monotonic()
        byte_time_s = BITS_PER_BYTE / self.baud
        while not self._stop.is_set():
            now = time.monotonic()
            wait_s = 0.05 if not backlog else max(0.0, line_free_s - now)
            readable, _, _ = select.select([self._sock, self._master], [], [], min(wait_s, 0.05))
            if self._sock in readable:
                while True:
                    try:
                        data = self._sock.recv(65535)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    backlog += data
                overflow = len(backlog) - MAX_BACKLOG_BYTES
                if overflow > 0:
                    del backlog[:overflow]
                    self.counters["overrun_bytes"] += overflow
            if self._master in readable:
                try:
                    inbound += os.read(self._master, 65535)
                except (BlockingIOError, OSError):
                    pass
                frames, skipped = split_frames(inbound)
                self.counters["junk_bytes"] += skipped
                if frames:
                    self.counters["from_companion_frames"] += len(frames)
                    try:
                        self._sock.sendto(b"".join(frames), self.plant_address)
                    except OSError as error:
                        log.debug("serial bridge send: %s", error)
            now = time.monotonic()
            if backlog and now >= line_free_s:
                # What the line carries until the next wake-up (at most 5 ms of bytes at a time).
                chunk = max(1, int(0.005 / byte_time_s))
                try:
                    written = os.write(self._master, bytes(backlog[:chunk]))
                except BlockingIOError:
                    written = 0
                del backlog[:written]
                self.counters["to_companion_bytes"] += written
                line_free_s = max(line_free_s, now) + written * byte_time_s

    def close(self) -> None:
        """Stop the bridge, close the pty and the socket, remove the symlink (idempotent)."""
        if hasattr(self, "_stop"):
            self._stop.set()
            if self._thread.is_alive():
                self._thread.join(timeout=2.0)
            self._sock.close()
            if self.path.is_symlink():
                self.path.unlink()
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1
        log.info("serial link %s closed: %s", self.path, getattr(self, "counters", {}))
