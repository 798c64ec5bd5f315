"""Autopilot URLs in MAVSDK's and pymavlink's forms -> pymavlink connection arguments."""
import pytest

from blf_companion.link_urls import DEFAULT_SERIAL_BAUD, LinkTarget, parse_link_url


@pytest.mark.parametrize("url, expected", [
    ("serial:///dev/ttyAMA0:921600", LinkTarget("serial", "/dev/ttyAMA0", 921600, False)),
    ("serial:///dev/ttyACM0", LinkTarget("serial", "/dev/ttyACM0", DEFAULT_SERIAL_BAUD, False)),
    ("serial_flowcontrol:///dev/ttyUSB0:460800", LinkTarget("serial", "/dev/ttyUSB0", 460800, True)),
    ("serial:///dev/serial/by-id/usb-PX4_FMU_v6X-if00:921600",
     LinkTarget("serial", "/dev/serial/by-id/usb-PX4_FMU_v6X-if00", 921600, False)),
    ("/dev/ttyACM0,921600", LinkTarget("serial", "/dev/ttyACM0", 921600, False)),
    ("/dev/ttyAMA0,921600,rtscts", LinkTarget("serial", "/dev/ttyAMA0", 921600, True)),
    ("/dev/ttyS1", LinkTarget("serial", "/dev/ttyS1", DEFAULT_SERIAL_BAUD, False)),
    ("udpin://0.0.0.0:14540", LinkTarget("udpin", "udpin:0.0.0.0:14540")),
    ("udp://:14540", LinkTarget("udpin", "udpin:0.0.0.0:14540")),
    ("udp://127.0.0.1:14541", LinkTarget("udpin", "udpin:127.0.0.1:14541")),
    ("udpout://127.0.0.1:14580", LinkTarget("udpout", "udpout:127.0.0.1:14580")),
    ("tcpout://127.0.0.1:5760", LinkTarget("tcpout", "tcp:127.0.0.1:5760")),
    ("tcp://localhost:5760", LinkTarget("tcpout", "tcp:localhost:5760")),
    ("tcpin://:5760", LinkTarget("tcpin", "tcpin:0.0.0.0:5760")),
    ("UDPIN://127.0.0.1:14540", LinkTarget("udpin", "udpin:127.0.0.1:14540")),
    ("udpin:127.0.0.1:14540", LinkTarget("udpin", "udpin:127.0.0.1:14540")),
    ("udp:127.0.0.1:14540", LinkTarget("udpin", "udpin:127.0.0.1:14540")),
    ("udpout:127.0.0.1:14580", LinkTarget("udpout", "udpout:127.0.0.1:14580")),
    ("tcp:127.0.0.1:5760", LinkTarget("tcpout", "tcp:127.0.0.1:5760")),
])
def test_forms(url, expected):
    assert parse_link_url(url) == expected


@pytest.mark.parametrize("url, words", [
    ("", "empty"),
    ("serial:///dev/ttyAMA0:921601", "baud rate '921601'"),
    ("serial:///dev/ttyAMA0:fast", "baud rate 'fast'"),
    ("serial://ttyAMA0:921600", "absolute path"),
    ("/dev/ttyACM0,921600,xonxoff", "PATH[,BAUD[,rtscts]]"),
    ("udpout://:14540", "needs a host"),
    ("tcpout://127.0.0.1", "HOST:PORT"),
    ("udpin://127.0.0.1:70000", "1..65535"),
    ("http://127.0.0.1:80", "unknown scheme 'http'"),
    ("ttyACM0", "not a link URL"),
    ("udpin://127.0.0.1: 14540", "spaces"),
])
def test_bad_urls_name_the_problem(url, words):
    with pytest.raises(ValueError) as info:
        parse_link_url(url)
    assert words in str(info.value) and "\n" not in str(info.value)


def test_the_device_string_opens_a_pymavlink_connection_of_the_right_kind():
    """The network targets' device strings are what pymavlink's mavlink_connection understands
    (a listening UDP socket on loopback, opened and closed here)."""
    import socket
    from pymavlink import mavutil
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    target = parse_link_url(f"udpin://127.0.0.1:{port}")
    connection = mavutil.mavlink_connection(target.device)
    try:
        assert isinstance(connection, mavutil.mavudp) and connection.udp_server
    finally:
        connection.close()
