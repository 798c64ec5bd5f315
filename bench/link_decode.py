"""The companion's MAVLink hot path, per message and per poll: pymavlink against fast_mavlink.

Per message (one frame, CPU only): pymavlink's ``parse_buffer`` against FastDecoder.parse for
ATTITUDE and LOCAL_POSITION_NED; the signature check both paths share (MessageSigning.verify);
SET_ATTITUDE_TARGET packed by pymavlink's ``pack`` against AttitudeTargetEncoder, unsigned and
signed; sim-plant's own codec (MessageEncoder for its streams, MessageDecoder for a setpoint and a
command) against pymavlink's ``pack`` and ``decode``. Per poll: ``Link.poll`` fed, through an in-memory transport, one datagram a call of the
mix sim-plant sends a companion at 100 Hz, with the tlog recorded as in every companion (ATTITUDE + LOCAL_POSITION_NED every 10 ms,
GLOBAL_POSITION_INT and the release announcement (NAMED_VALUE_INT REL_MS) at 10 Hz, GPS_RAW_INT
and EXTENDED_SYS_STATE at 5 Hz, HEARTBEAT and SYS_STATUS at 1 Hz, concatenated per tick like
sim_plant.endpoint), with the fast decoder and
with it switched off (every frame through pymavlink, as before issue 15); then
``send_attitude_target``. Last, the socket reads of a poll on loopback UDP with one datagram
waiting (what sim-plant sends a vehicle per tick): recvfrom until EAGAIN, as the link does,
against a single recvmmsg(2) called through ctypes (the standard library has none).

Each figure is the best of ``--repeat`` rounds of ``--count`` calls [µs per call]: many short
rounds (about a millisecond each), so that on a shared machine some of them run without being
preempted; the ratio columns compare figures of the same run.

    .venv/bin/python bench/link_decode.py [--count 100] [--repeat 100]
    .venv/bin/python bench/link_decode.py --against /work/main/blf_companion --repeat 300

``--against DIR`` instead times poll + setpoint of another checkout's package (imported beside
this one) and of this one, alternating rounds in one process, and prints both with the ratio.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as M

from blf_companion.fast_mavlink import AttitudeTargetEncoder, FastDecoder, FastMessage, MessageDecoder, MessageEncoder
from blf_companion.link import Link
from blf_companion.signing import MessageSigning, signing_clock_now

KEY = bytes(range(32))


def best_us(function, count: int, repeat: int) -> float:
    """The best of ``repeat`` rounds of ``count`` calls [µs per call]."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(count):
            function()
        best = min(best, (time.perf_counter() - start) / count)
    return best * 1e6


def autopilot(signed: bool) -> M.MAVLink:
    """A pymavlink sender as sim-plant's vehicle 1 (system 1, component 1)."""
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    if signed:
        MessageSigning(KEY).configure_sender(mav)
    return mav


def pack(mav: M.MAVLink, message) -> bytes:
    frame = message.pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return frame


def tick_messages(k: int, t_ms: int) -> list:
    """What sim-plant sends vehicle 1 on its k-th 10 ms tick (see sim_plant/telemetry.py)."""
    out = [M.MAVLink_attitude_message(t_ms, 0.01, -0.02, 1.3, 0.001, 0.002, 0.003),
           M.MAVLink_local_position_ned_message(t_ms, 1.5, -2.25, -3.0, 0.1, 0.2, -0.05)]
    if k % 10 == 5:      # sim-plant's release announcement, every 0.1 s once released
        out.append(M.MAVLink_named_value_int_message(t_ms, b"REL_MS", 1000))
    if k % 10 == 0:
        out.append(M.MAVLink_global_position_int_message(t_ms, 473977420, 85455940, 491000, 3000, 10, 20, -5, 9000))
    if k % 20 == 0:
        out.append(M.MAVLink_gps_raw_int_message(t_ms * 1000, 3, 473977420, 85455940, 491000, 100, 100, 20, 9000, 10))
        out.append(M.MAVLink_extended_sys_state_message(0, M.MAV_LANDED_STATE_IN_AIR))
    if k % 100 == 0:
        out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x81, 6 << 16, 4, 3))
        out.append(M.MAVLink_sys_status_message(0, 0, 0, 100, 12000, -1, -1, 0, 0, 0, 0, 0, 0))
    return out


def datagrams(count: int, signed: bool) -> list[bytes]:
    mav = autopilot(signed)
    return [b"".join(pack(mav, m) for m in tick_messages(k, 1000 + 10 * k)) for k in range(count)]


class MemoryTransport:
    """Hands the link one datagram per poll, then nothing; drops what the link sends."""

    fd = -1

    def __init__(self, data: list[bytes]):
        self.data, self.next, self.pending = data, 0, False

    def recv(self, size: int) -> bytes:
        if self.pending:
            self.pending = False
            datagram = self.data[self.next % len(self.data)]
            self.next += 1
            return datagram
        self.pending = True
        return b""

    def write(self, frame: bytes) -> None:
        pass

    def close(self) -> None:
        pass


def make_link(data: list[bytes], signed: bool, fast: bool, tlog: Path, link_type: type = Link) -> Link:
    """A link (``link_type``) on ``data`` that records its tlog, as every companion does."""
    transport = MemoryTransport(data)
    link = link_type(None, 1, source_system=1, signing_key=KEY if signed else None, transport=transport,
                     tlog_path=tlog)
    if not fast:
        # Every frame through pymavlink's parser and Link._handle: the path before issue 15.
        link._decoder.parse = lambda data: link._rx.parse_buffer(data) or ()
    transport.pending = True
    return link


def per_message(count: int, repeat: int) -> None:
    print("per message [us]                  pymavlink    fast   ratio")
    for signed in (False, True):
        mav = autopilot(signed)
        for message in (M.MAVLink_attitude_message(1000, 0.01, -0.02, 1.3, 0.001, 0.002, 0.003),
                        M.MAVLink_local_position_ned_message(1000, 1.5, -2.25, -3.0, 0.1, 0.2, -0.05)):
            frame = pack(mav, message)
            parser = M.MAVLink(None)
            parser.robust_parsing = True
            decoder = FastDecoder(M.MAVLink(None), [
                FastMessage(type(message), type(message).fieldnames[:4], None)])
            slow = best_us(lambda: parser.parse_buffer(frame), count, repeat)
            fast = best_us(lambda: decoder.parse(frame), count, repeat)
            label = f"decode {message.msgname}{' signed' if signed else ''}"
            print(f"  {label:<31} {slow:8.2f} {fast:8.2f} {slow / fast:6.1f}x")
    signing = MessageSigning(KEY)
    frames = [pack(autopilot(True), M.MAVLink_attitude_message(1000, 0, 0, 0, 0, 0, 0))]
    verify = best_us(lambda: signing.verify(frames[0], 1, 1, signing_clock_now()), count, repeat)
    print(f"  {'signature check (both paths)':<31} {verify:8.2f}   (replay rule trips after the first: same work)")
    for signed in (False, True):
        mav = autopilot(signed)
        message = M.MAVLink_set_attitude_target_message(1234, 1, 1, 0, [0.9, 0.1, -0.2, 0.3], 0.1, 0.2, 0.3, 0.55)
        encoder = AttitudeTargetEncoder(mav)
        slow = best_us(lambda: message.pack(mav), count, repeat)
        fast = best_us(lambda: encoder.pack(1234, 1, 1, 0, (0.9, 0.1, -0.2, 0.3), (0.1, 0.2, 0.3), 0.55),
                       count, repeat)
        label = f"encode SET_ATTITUDE_TARGET{' signed' if signed else ''}"
        print(f"  {label:<31} {slow:8.2f} {fast:8.2f} {slow / fast:6.1f}x")


def plant_codec(count: int, repeat: int) -> None:
    """sim-plant's codec (issue 15 item 3): pymavlink's ``pack`` against MessageEncoder for its
    streams, pymavlink's ``decode`` against MessageDecoder for what companions send it."""
    print("sim-plant per message [us]        pymavlink    fast   ratio")
    for signed in (False, True):
        mav = autopilot(signed)
        for message in (M.MAVLink_attitude_message(1000, 0.01, -0.02, 1.3, 0.001, 0.002, 0.003),
                        M.MAVLink_attitude_quaternion_message(1000, 0.9, 0.1, -0.2, 0.3, 0.001, 0.002, 0.003),
                        M.MAVLink_heartbeat_message(2, 12, 157, 6 << 16, 4, 3)):
            encoder = MessageEncoder.for_type(type(message))
            slow = best_us(lambda: message.pack(mav), count, repeat)
            fast = best_us(lambda: encoder.pack(mav, message), count, repeat)
            label = f"encode {message.msgname}{' signed' if signed else ''}"
            print(f"  {label:<31} {slow:8.2f} {fast:8.2f} {slow / fast:6.1f}x")
    parser = M.MAVLink(None)                 # the plant's: no key (signatures checked apart)
    for message in (M.MAVLink_set_attitude_target_message(1234, 1, 1, 0, [0.9, 0.1, -0.2, 0.3], 0.1, 0.2, 0.3, 0.55),
                    M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)):
        frame = pack(autopilot(True), message)
        decoder = MessageDecoder.for_id(message.id)
        slow = best_us(lambda: parser.decode(bytearray(frame)), count, repeat)
        fast = best_us(lambda: decoder.decode(frame), count, repeat)
        print(f"  {'decode ' + message.msgname + ' signed':<31} {slow:8.2f} {fast:8.2f} {slow / fast:6.1f}x")


def per_poll(count: int, repeat: int, folder: Path) -> None:
    print("per Link.poll, 100 Hz datagram mix, tlog on [us]  pymavlink    fast   ratio")
    for signed in (False, True):
        # Fresh frames for every call (signed: the replay rule would drop repeats).
        data = datagrams(count * repeat + 1, signed)
        slow_link, fast_link = (make_link(data, signed, fast, folder / f"{signed}_{fast}.tlog")
                                for fast in (False, True))
        slow = best_us(slow_link.poll, count, repeat)
        fast = best_us(fast_link.poll, count, repeat)
        for link in (slow_link, fast_link):
            if link.counters.accepted < count or link.latest is None:
                sys.exit(f"link_decode: the link accepted {link.counters.accepted} frames "
                         f"(counters {link.counters}): the benchmark is broken")
            link.close()
        label = f"poll{' signed' if signed else ''} (one datagram)"
        print(f"  {label:<47} {slow:8.2f} {fast:8.2f} {slow / fast:6.1f}x")
        link = make_link(data, signed, True, folder / "send.tlog")
        link.poll()
        send = best_us(lambda: link.send_attitude_target((0.01, -0.02, 1.3), (0.1, 0.2, 0.3), 0.55, 1.0),
                       count, repeat)
        link.close()
        print(f"  {'send_attitude_target' + (' signed' if signed else ''):<47} {'':8} {send:8.2f}")


def other_link_type(package_dir: Path) -> type:
    """The Link class of the blf_companion package in ``package_dir`` (another checkout's),
    imported beside this one under another name (its modules import each other relatively)."""
    spec = importlib.util.spec_from_file_location("blf_other", package_dir / "__init__.py",
                                                  submodule_search_locations=[str(package_dir)])
    if spec is None:
        sys.exit(f"link_decode: --against {package_dir}: not a package")
    sys.modules["blf_other"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sys.modules["blf_other"])
    return importlib.import_module("blf_other.link").Link


def poll_against(package_dir: Path, count: int, repeat: int, folder: Path) -> None:
    """Poll + setpoint (signed, tlog on, the 100 Hz mix) of the package in ``package_dir`` and
    of this one in one process, in alternating rounds of ``count`` datagrams: the fair comparison
    of two versions on a shared machine (both see the same moments of load)."""
    data = datagrams(count * repeat + 1, True)
    links = {"other": make_link(data, True, True, folder / "other.tlog", other_link_type(package_dir)),
             "this": make_link(data, True, True, folder / "this.tlog")}
    rounds = {name: [] for name in links}
    for k in range(repeat):
        for name in ("other", "this") if k % 2 else ("this", "other"):
            link = links[name]
            start = time.perf_counter()
            for _ in range(count):
                sample = link.poll()
                if sample is not None:
                    link.send_attitude_target((0.01, -0.02, 1.3), (0.1, 0.2, 0.3), 0.55, sample.time_s)
            rounds[name].append((time.perf_counter() - start) / count * 1e6)
    counters = {name: link.counters.as_dict() for name, link in links.items()}
    for link in links.values():
        link.close()
    if counters["other"] != counters["this"] or counters["this"]["accepted"] < count:
        sys.exit(f"link_decode: the two links disagree or accepted too little ({counters}): the benchmark is broken")
    other, this = (statistics.median(rounds[name]) for name in ("other", "this"))
    print(f"poll + setpoint signed, {package_dir} against this package [us per datagram]")
    print(f"  median {other:8.2f} {this:8.2f}  ratio {this / other:5.3f}")
    print(f"  best   {min(rounds['other']):8.2f} {min(rounds['this']):8.2f}  ratio "
          f"{min(rounds['this']) / min(rounds['other']):5.3f}")


class Recvmmsg:
    """recvmmsg(2) through ctypes, for comparison only: the standard library has no recvmmsg.
    Reads up to ``slots`` datagrams in one system call (Linux)."""

    MSG_DONTWAIT = 0x40

    def __init__(self, sock: socket.socket, slots: int = 8, size: int = 65536):
        import ctypes
        import ctypes.util

        class IoVec(ctypes.Structure):
            _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

        class MsgHdr(ctypes.Structure):
            _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.POINTER(IoVec)),
                        ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                        ("flags", ctypes.c_int)]

        class MMsgHdr(ctypes.Structure):
            _fields_ = [("hdr", MsgHdr), ("len", ctypes.c_uint)]

        self._ctypes, self.fd, self.slots = ctypes, sock.fileno(), slots
        self._call = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).recvmmsg
        self._buffers = [ctypes.create_string_buffer(size) for _ in range(slots)]
        self._names = [ctypes.create_string_buffer(28) for _ in range(slots)]   # sockaddr_in6
        self._iov = (IoVec * slots)(*[IoVec(ctypes.cast(b, ctypes.c_void_p), size) for b in self._buffers])
        self._msgs = (MMsgHdr * slots)()
        for i, message in enumerate(self._msgs):
            message.hdr.name = ctypes.cast(self._names[i], ctypes.c_void_p)
            message.hdr.iov, message.hdr.iovlen = ctypes.pointer(self._iov[i]), 1

    def drain(self) -> list[bytes]:
        msgs = self._msgs
        for message in msgs:
            message.hdr.namelen = 28
        count = self._call(self.fd, msgs, self.slots, self.MSG_DONTWAIT, None)
        return [self._ctypes.string_at(self._buffers[i], msgs[i].len) for i in range(max(count, 0))]


def socket_calls(count: int, repeat: int) -> None:
    """The reads of a poll on loopback: one datagram waiting, drained until the socket is empty
    (recvfrom until EAGAIN, as UdpPeerSocket does, against one recvmmsg through ctypes)."""
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        receiver.bind(("127.0.0.1", 0))
        receiver.setblocking(False)
        address = receiver.getsockname()
        datagram = datagrams(1, True)[0]

        def recvfrom_drain():
            read = 0
            while True:
                try:
                    receiver.recvfrom(65535)
                except BlockingIOError:
                    return read
                read += 1

        def timed_drain(drain) -> float:
            best = float("inf")
            for _ in range(repeat):
                spent = 0.0
                for _ in range(count):
                    sender.sendto(datagram, address)
                    start = time.perf_counter()
                    got = drain()
                    spent += time.perf_counter() - start
                    if (got if isinstance(got, int) else len(got)) != 1:
                        sys.exit("link_decode: a drain did not read exactly the one datagram sent")
                best = min(best, spent / count)
            return best * 1e6

        print("socket reads per poll, one datagram waiting [us]")
        print(f"  {'recvfrom until EAGAIN (two calls)':<47} {timed_drain(recvfrom_drain):8.2f}")
        if sys.platform.startswith("linux"):
            print(f"  {'recvmmsg via ctypes (one call)':<47} {timed_drain(Recvmmsg(receiver).drain):8.2f}")
    finally:
        receiver.close()
        sender.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=100, help="calls per round (default 100)")
    parser.add_argument("--repeat", type=int, default=100, help="rounds; the best is reported (default 100)")
    parser.add_argument("--against", type=Path, default=None, metavar="PACKAGE_DIR",
                        help="only compare poll + setpoint with the blf_companion package in this folder "
                             "(e.g. /work/main/blf_companion), alternating rounds in this process")
    args = parser.parse_args(argv)
    if args.count < 1 or args.repeat < 1:
        parser.exit(2, "link_decode: --count and --repeat must be at least 1\n")
    if args.against is not None and not (args.against / "link.py").is_file():
        parser.exit(2, f"link_decode: --against {args.against}: no blf_companion package there (no link.py)\n")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min), {args.repeat} rounds of {args.count} calls")
    if args.against is not None:
        with tempfile.TemporaryDirectory(prefix="link-decode-") as folder:
            poll_against(args.against.resolve(), args.count, args.repeat, Path(folder))
        return 0
    per_message(args.count, args.repeat)
    plant_codec(args.count, args.repeat)
    with tempfile.TemporaryDirectory(prefix="link-decode-") as folder:
        per_poll(args.count, args.repeat, Path(folder))
    socket_calls(args.count, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
