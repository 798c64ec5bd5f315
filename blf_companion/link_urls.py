"""Autopilot link URLs in MAVSDK's forms and pymavlink's, turned into pymavlink connection arguments.

Pure (no I/O): :func:`parse_link_url` reads one URL and returns a :class:`LinkTarget` whose
``device`` goes to ``pymavlink.mavutil.mavlink_connection(device, baud=...)``; the link then
switches RTS/CTS flow control on when ``flow_control`` says so.

Accepted forms (MAVSDK's, https://mavsdk.mavlink.io/main/en/cpp/guide/connections.html, and
pymavlink's ``mavlink_connection`` strings):

    serial:///dev/ttyAMA0:921600          serial port at a baud rate (MAVSDK; default 57600)
    serial_flowcontrol:///dev/ttyUSB0:921600   the same with RTS/CTS hardware flow control
    /dev/ttyACM0,921600   /dev/ttyACM0    serial port (pymavlink; default 57600)
    udpin://0.0.0.0:14540                 listen for the autopilot's datagrams (MAVSDK v2)
    udp://:14540   udp://0.0.0.0:14540    the same, MAVSDK's older form (empty host: 0.0.0.0)
    udpout://192.168.1.12:14550           send to the autopilot (it answers to our port)
    tcpout://127.0.0.1:5760   tcp://127.0.0.1:5760    connect to the autopilot over TCP
    tcpin://0.0.0.0:5760                  listen for one TCP connection from the autopilot
    udpin:127.0.0.1:14540  udpout:h:p  udp:h:p (listen)  tcp:h:p  tcpin:h:p    pymavlink's own

Serial flow control can also be asked for in pymavlink's form with a third field:
``/dev/ttyAMA0,921600,rtscts``. Anything else raises :class:`ValueError` with one line naming
the URL and what is wrong with it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_SERIAL_BAUD = 57600          # MAVSDK's and PX4's TELEM default
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                  1000000, 1152000, 1500000, 2000000, 3000000)
"""rates a Linux UART (termios B* constants) can be set to"""

_HOST_PORT = re.compile(r"^(?P<host>[^:/\s\[\]]*):(?P<port>\d+)$")   # IPv4 or a name: pymavlink splits at ":"
_SCHEMES = {   # MAVSDK scheme -> (pymavlink prefix, kind)
    "udpin": ("udpin:", "udpin"), "udp": ("udpin:", "udpin"), "udpout": ("udpout:", "udpout"),
    "tcpout": ("tcp:", "tcpout"), "tcp": ("tcp:", "tcpout"), "tcpin": ("tcpin:", "tcpin"),
}
_PYMAVLINK_PREFIXES = {"udpin:": "udpin", "udp:": "udpin", "udpout:": "udpout", "tcp:": "tcpout",
                       "tcpin:": "tcpin"}


@dataclass(frozen=True)
class LinkTarget:
    """Where the autopilot is and how to open it (pymavlink's terms)."""

    kind: str
    """'serial', 'udpin' (we listen), 'udpout' (we send first), 'tcpout' (we connect), 'tcpin'"""
    device: str
    """pymavlink connection string: 'udpin:HOST:PORT', 'udpout:HOST:PORT', 'tcp:HOST:PORT',
    'tcpin:HOST:PORT' (one prefix per kind), or a serial device path"""
    baud: int | None = None
    """serial baud rate [bit/s]; None for network links"""
    flow_control: bool = False
    """serial RTS/CTS hardware flow control"""


def parse_link_url(url: str) -> LinkTarget:
    """One autopilot URL (see the module doc) -> :class:`LinkTarget`; ValueError if malformed."""
    if not isinstance(url, str) or not url.strip() or any(c.isspace() for c in url):
        raise ValueError(f"autopilot URL {url!r}: empty or contains spaces")
    scheme, sep, rest = url.partition("://")
    if sep:
        scheme = scheme.lower()
        if scheme in ("serial", "serial_flowcontrol"):
            path, baud = _split_serial(url, rest, ":")
            return LinkTarget("serial", path, baud, scheme == "serial_flowcontrol")
        if scheme not in _SCHEMES:
            raise ValueError(f"autopilot URL {url!r}: unknown scheme {scheme!r} (serial, "
                             f"serial_flowcontrol, udpin, udpout, udp, tcpin, tcpout, tcp)")
        prefix, kind = _SCHEMES[scheme]
        host, port = _host_port(url, rest, default_host="0.0.0.0" if kind in ("udpin", "tcpin") else None)
        return LinkTarget(kind, f"{prefix}{host}:{port}")
    for prefix, kind in _PYMAVLINK_PREFIXES.items():
        if url.startswith(prefix):
            host, port = _host_port(url, url[len(prefix):], default_host=None)
            return LinkTarget(kind, f"{_SCHEMES[kind][0]}{host}:{port}")   # udp: is pymavlink's udpin:
    if url.startswith("/dev/") or re.match(r"^COM\d+(,|$)", url):
        fields = url.split(",")
        if len(fields) > 3 or (len(fields) == 3 and fields[2].lower() != "rtscts"):
            raise ValueError(f"autopilot URL {url!r}: a serial device is PATH[,BAUD[,rtscts]]")
        baud = _baud(url, fields[1]) if len(fields) > 1 else DEFAULT_SERIAL_BAUD
        return LinkTarget("serial", fields[0], baud, len(fields) == 3)
    raise ValueError(f"autopilot URL {url!r}: not a link URL (e.g. serial:///dev/ttyAMA0:921600, "
                     f"udpin://0.0.0.0:14540, tcpout://127.0.0.1:5760, /dev/ttyACM0,921600)")


def _split_serial(url: str, rest: str, separator: str) -> tuple[str, int]:
    """'/dev/ttyAMA0:921600' -> ('/dev/ttyAMA0', 921600); the baud is optional."""
    path, sep, baud_text = rest.rpartition(separator)
    if not sep or "/" in baud_text:
        path, baud_text = rest, ""
    if not path.startswith("/") and not re.match(r"^COM\d+$", path):
        raise ValueError(f"autopilot URL {url!r}: the serial device must be an absolute path "
                         f"(serial:///dev/ttyAMA0:921600)")
    return path, _baud(url, baud_text) if baud_text else DEFAULT_SERIAL_BAUD


def _baud(url: str, text: str) -> int:
    if not text.isdigit() or int(text) not in STANDARD_BAUDS:
        raise ValueError(f"autopilot URL {url!r}: baud rate {text!r} is not one of "
                         f"{', '.join(map(str, STANDARD_BAUDS))}")
    return int(text)


def _host_port(url: str, rest: str, default_host: str | None) -> tuple[str, int]:
    match = _HOST_PORT.match(rest)
    if match is None:
        raise ValueError(f"autopilot URL {url!r}: need HOST:PORT after the scheme")
    host, port = match["host"], int(match["port"])
    if not host:
        if default_host is None:
            raise ValueError(f"autopilot URL {url!r}: an outgoing link needs a host")
        host = default_host
    if not 0 < port < 65536:
        raise ValueError(f"autopilot URL {url!r}: port {port} is not in 1..65535")
    return host, port
