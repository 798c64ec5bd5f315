"""The shipped secure Zenoh example (configs/zenoh_secure_example.json5) exercised for real: TLS
with mutual authentication, user/password admission and the access-control rules, enforced by a
router that two companions fly through (certificates made by this test with openssl).

Its TLS, admission and access-control sections are taken from the example file as shipped; only
the paths, endpoints and credentials are this test's. The router enforces the example's rules
(a vehicle may write only its own keys); the companions are its clients.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from blf_companion.bus import state_key
from blf_companion.neighbours import NeighbourState
from blf_companion.record_seal import RecordSeal
from blf_companion.tools.fleet import free_tcp_ports
from test_companion_sitl import paper, sitl_factory  # noqa: F401 (a fixture)
from waiting import wait_for

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "configs" / "zenoh_secure_example.json5"
FLEET = "demo"                                    # the example's rules name fleet "demo"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


def openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_certificates(folder: Path, names) -> None:
    """A fleet CA and, per name, an EC P-256 certificate 'name.demo.blf' for 127.0.0.1."""
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=blf test fleet CA", cwd=folder)
    (folder / "leaf.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n"
                                     "extendedKeyUsage=serverAuth,clientAuth\n")
    for name in names:
        openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout",
                f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}.demo.blf", cwd=folder)
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.ext", cwd=folder)


def example_section(key: str) -> dict:
    return json.loads(zenoh.Config.from_file(str(EXAMPLE)).get_json(key))


def session_config(folder: Path, name: str, *, mode: str, listen=(), connect=(), acl: bool) -> dict:
    """The example's TLS / admission / access-control sections with this test's files."""
    tls = example_section("transport/link/tls")
    tls.update(root_ca_certificate=str(folder / "ca.pem"),
               listen_certificate=str(folder / f"{name}.pem"), listen_private_key=str(folder / f"{name}.key"),
               connect_certificate=str(folder / f"{name}.pem"), connect_private_key=str(folder / f"{name}.key"))
    assert tls["enable_mtls"] and tls["verify_name_on_connect"]           # as shipped
    usrpwd = example_section("transport/auth/usrpwd")
    usrpwd.update(user=name, password=f"pw-{name}", dictionary_file=str(folder / "credentials.txt"))
    access = example_section("access_control")
    access["enabled"] = acl
    return {"mode": mode, "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": example_section("transport/link/protocols"), "tls": tls},
                          "auth": {"usrpwd": usrpwd}},
            "access_control": access}


def write_config(path: Path, config: dict) -> Path:
    path.write_text(json.dumps(config, indent=1))
    return path


def test_companions_fly_through_a_tls_router_that_enforces_the_example_rules(sitl_factory, tmp_path):
    certs = tmp_path / "tls"
    certs.mkdir()
    names = ("router", "vehicle1", "vehicle2")
    make_certificates(certs, names)
    (certs / "credentials.txt").write_text("".join(f"{n}:pw-{n}\n" for n in names))
    endpoint = f"tls/127.0.0.1:{free_tcp_ports(1)[0]}"
    router_config = write_config(tmp_path / "router.json5", session_config(
        certs, "router", mode="router", listen=[endpoint], acl=True))
    key_file = tmp_path / "fleet.key"
    key_file.write_text(os.urandom(32).hex())

    mission = paper(vehicle_ids=(1, 2), duration=5.0)
    mission["fleet"] = FLEET
    sitl = sitl_factory(mission, speed=1.0, companion={"end_action": "hold", "fleet_key_file": str(key_file)})
    for vehicle in sitl.mission["vehicles"]:
        name = f"vehicle{vehicle['id']}"
        config = write_config(tmp_path / f"{name}.json5", session_config(
            certs, name, mode="client", connect=[endpoint], acl=False))
        vehicle["zenoh"] = {"config_file": str(config)}
    sitl.config.write_text(yaml.safe_dump(sitl.mission))

    router = subprocess.Popen([sys.executable, "-m", "blf_companion.tools.router", "--listen", endpoint,
                               "--zenoh-config", str(router_config)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: router.poll() is not None or _tls_port_open(endpoint), 20, "the router listening")
        assert router.poll() is None, router.stderr.read()
        sitl.start_all()
        wait_for(lambda: sitl.tracking(1) and sitl.tracking(2), 40, "both tracking through the router")
        # Vehicle 1's own identity, certificate and password, writing vehicle 2's state (the
        # example's rules deny it) and its own (allowed), both sealed with a wrong fleet key.
        intruder = zenoh.Config.from_file(str(write_config(tmp_path / "intruder.json5", session_config(
            certs, "vehicle1", mode="client", connect=[endpoint], acl=False))))
        forger = RecordSeal(os.urandom(32))
        with zenoh.open(intruder) as session:
            for k in range(100):                                   # 1 s, bounded
                for target in (1, 2):
                    key = state_key(FLEET, target)
                    record = NeighbourState(target, 10**9 + k, 0.0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3)
                    session.put(key, forger.seal(key, record.encode()))
                time.sleep(0.01)
        assert sitl.wait_companions(timeout=40) == {1: 0, 2: 0}
    finally:
        router.terminate()
        router.wait(timeout=10)
    bus_1, bus_2 = sitl.summary(1)["bus"], sitl.summary(2)["bus"]
    assert bus_1["accepted"] > 300 and bus_2["accepted"] > 300    # the records crossed the router
    assert bus_2["bad_mac"] >= 50          # the allowed writes (vehicle 1's key) arrived, refused
    assert bus_1["bad_mac"] == 0           # the denied ones (vehicle 2's key) never got through


def _tls_port_open(endpoint: str) -> bool:
    import socket
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    try:
        socket.create_connection((host, int(port)), timeout=0.2).close()
        return True
    except OSError:
        return False
