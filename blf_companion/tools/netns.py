"""Kernel-level neighbour loss for ``blf-fleet run --neighbour-loss-kernel P``.

The launcher moves itself into a private network namespace before it starts anything (its own
``lo``, brought up here; the host's interfaces and firewall are never touched), so every child
(sim-plant, the companions, the router) lives on that namespace's loopback addresses only. In it,
one nftables table drops each companion's Zenoh packets with probability P, independently per
vehicle and per packet:

* output hook: a packet sent by vehicle i's companion process (its sockets' group id, set to
  ``vehicle_gid(i)`` before exec) to or from a Zenoh port of the fleet gets mark ``vehicle_gid(i)``
  and is counted (``sent_<i>``); its MAVLink to the plant (other ports) is left alone;
* input hook: a marked packet is dropped with probability P (``numgen random``), counted
  (``dropped_<i>``). Dropping on input, not output, keeps the loss silent to the sender as a radio's
  would be (an output drop returns EPERM to the sending socket).

Over Zenoh's TCP links a lost segment is retransmitted (fast retransmit after three duplicate
ACKs, else after the RTO, 200 ms at least on Linux), so loss turns into late, bunched records;
over UDP links (``--zenoh-transport udp``) a lost datagram is gone, as on a radio, but so are
Zenoh's declarations and liveliness tokens sent over them. With ``--zenoh-transport tcp+udp``
(Zenoh's multi-link: the session and its declarations over TCP, the neighbour records, published
best effort, over UDP) only the UDP link's data datagrams are dropped (``data_only``): the loss
is record loss, and the UDP link itself (handshake, keep-alives) stays up.

Needs root (CAP_SYS_ADMIN for unshare, CAP_NET_ADMIN for nft) and the ``nft`` command;
:func:`unavailable` says why not, in one line.
"""
from __future__ import annotations

import ctypes
import fcntl
import json
import os
import shutil
import socket
import struct
import subprocess

CLONE_NEWNET = 0x40000000
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
GID_BASE = 0x7B1F0000         # vehicle i's companion runs with group id GID_BASE + i (also its packets' mark)
TABLE = "blf_loss"
RESOLUTION = 10000            # the drop probability in steps of 1 / RESOLUTION
ZENOH_DATA_IDS = (0x05, 0x06)  # Zenoh transport message ids FRAME and FRAGMENT (zenoh-protocol transport::id)


class KernelLossError(RuntimeError):
    """The namespace or the rules could not be set up (nothing has been started)."""


def unavailable() -> str | None:
    """Why kernel-level loss cannot be injected here (one line), or None if it can."""
    if os.geteuid() != 0:
        return "needs root (a private network namespace and nftables rules)"
    if shutil.which("nft") is None:
        return "needs nftables' nft command (apt-get install nftables)"
    if not os.path.exists("/proc/self/ns/net"):
        return "needs Linux network namespaces"
    return None


def vehicle_gid(vehicle_id: int) -> int:
    """The group id vehicle ``vehicle_id``'s companion process runs with (and its packets' mark)."""
    return GID_BASE + vehicle_id


def enter_private_network() -> None:
    """Move the calling thread (and every process it starts from now on) into a new network
    namespace and bring its loopback up. Call before any socket or Zenoh session is opened."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        raise KernelLossError(f"unshare(CLONE_NEWNET): {os.strerror(ctypes.get_errno())}")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        flags = struct.unpack("16sh", fcntl.ioctl(s, SIOCGIFFLAGS, struct.pack("16sh", b"lo", 0)))[1]
        fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack("16sh", b"lo", flags | IFF_UP))


def ruleset(vehicle_ids, zenoh_ports, probability: float, *, protocol: str, data_only: bool = False) -> str:
    """The nftables table (``nft -f`` syntax): each vehicle's Zenoh packets (``protocol``, "tcp"
    or "udp", to or from one of ``zenoh_ports``) marked on output and dropped with
    ``probability`` on input; named counters per vehicle.

    ``data_only`` (UDP links): only the datagrams that carry data. A Zenoh UDP datagram is one
    batch, and its first byte the header of its first transport message, the message id in the
    low 5 bits (bits 3-7 after the 8-byte UDP header): FRAME or FRAGMENT (ZENOH_DATA_IDS) is
    data; the link's handshake (INIT, OPEN), KEEP_ALIVE and CLOSE are spared."""
    ports = ", ".join(str(p) for p in sorted(zenoh_ports))
    data = f" @th,67,5 {{ {', '.join(str(i) for i in ZENOH_DATA_IDS)} }}" if data_only else ""
    threshold = round(probability * RESOLUTION)
    lines = [f"table inet {TABLE} {{"]
    lines += [f"  counter sent_{v} {{ }}\n  counter dropped_{v} {{ }}" for v in vehicle_ids]
    lines.append("  chain tag_out { type filter hook output priority 0; policy accept;")
    for v in vehicle_ids:
        gid = vehicle_gid(v)
        for direction in ("dport", "sport"):
            lines.append(f"    meta skgid {gid} meta l4proto {protocol} th {direction} {{ {ports} }}{data} "
                         f"meta mark set {gid} counter name sent_{v}")
    lines.append("  }")
    lines.append("  chain drop_in { type filter hook input priority 0; policy accept;")
    lines += [f"    meta mark {vehicle_gid(v)} numgen random mod {RESOLUTION} < {threshold} counter name dropped_{v} drop"
              for v in vehicle_ids]
    lines.append("  }\n}")
    return "\n".join(lines) + "\n"


def install(vehicle_ids, zenoh_ports, probability: float, *, protocol: str, data_only: bool = False) -> None:
    """Load :func:`ruleset` into this namespace's nftables; raises KernelLossError with nft's message."""
    done = subprocess.run(["nft", "-f", "-"], input=ruleset(vehicle_ids, zenoh_ports, probability, protocol=protocol,
                                                           data_only=data_only),
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise KernelLossError(f"nft refused the rules: {done.stderr.strip().splitlines()[0]}")


def counters() -> dict[str, dict[str, int]]:
    """Per vehicle (id as a string): Zenoh packets sent and dropped so far, from the table's
    named counters ({} if they cannot be read)."""
    done = subprocess.run(["nft", "-j", "list", "counters", "table", "inet", TABLE], capture_output=True, text=True)
    if done.returncode != 0:
        return {}
    out: dict[str, dict[str, int]] = {}
    for item in json.loads(done.stdout).get("nftables", []):
        counter = item.get("counter")
        if counter:
            what, _, vehicle = counter["name"].partition("_")
            out.setdefault(vehicle, {})[what] = counter["packets"]
    return out
