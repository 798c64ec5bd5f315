"""sim-plant's telemetry send path against the plain way it was written (main c88f4dc, before
issue 15's branch plant3): the per-period loop over the due vehicles (Plant._send_telemetry) and the
endpoint's flush (one datagram when everything fits, to the fixed then the learned peers) must
put the same datagrams on the wire, to the same peers, in the same order, and record the same
samples for the loop latency.

`ReferencePlant._send_telemetry` and `reference_flush` are the code before the change, kept
deliberately plain: every vehicle's due column of the (streams, vehicles) mask as a list, a
vehicle sent when any of its streams is due, the frames cut into datagrams by
``endpoint._datagrams`` and sent to ``fixed_peers + learned_peers``.
"""
import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

import sim_plant.endpoint as endpoint_module
from blf_companion.signing import MessageSigning
from sim_plant.cli import DEFAULT_ATTITUDE, ground_fleet
from sim_plant.endpoint import Endpoint, _datagrams
from sim_plant.plant import NetworkConfig, Plant, PlantConfig
from sim_plant.telemetry import STATE_FRAMES, Snapshot
from test_fast_mavlink import KEY

ARM, TAKEOFF, SET_INTERVAL, USER_1 = 400, 22, 511, 31010


class Wire:
    """Stands in for an endpoint's socket: records every (peer, datagram) sent."""

    def __init__(self, sock):
        self.sock, self.sent = sock, []

    def sendto(self, datagram, peer):
        self.sent.append((peer, bytes(datagram)))

    def __getattr__(self, name):          # fileno, close, ... of the real socket
        return getattr(self.sock, name)


def reference_flush(endpoint: Endpoint):
    """Endpoint.flush as it was (no downlink, no signing in the plants here)."""
    queued = endpoint._queued
    if not queued:
        return None
    endpoint._queued = []
    for datagram in _datagrams(queued):
        for peer in list(endpoint.fixed_peers) + endpoint.learned_peers:
            endpoint.sock.sendto(datagram, peer)
    return 0.0


class ReferencePlant(Plant):
    def _send_telemetry(self, t, measured):
        due = self.schedule.pop_due(t)
        if not due.any():
            return
        time_ms, time_us = round(t * 1000), round(t * 1e6)
        if due[self.schedule.state_rows].any():
            self._snapshot = Snapshot(measured.position, measured.velocity, measured.euler,
                                      measured.euler_rate, self.config.home, self.local_frames)
            self._state_payloads = self._snapshot.state_payloads(time_ms)
        snapshot, payloads = self._snapshot, self._state_payloads
        due_t = due.T.tolist()
        for i in np.flatnonzero(due.any(axis=0)).tolist():
            d = dict(zip(self.schedule.message_ids, due_t[i]))
            endpoint = self.endpoints[i]
            for msg_id, frames, payload in zip((M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                                                M.MAVLINK_MSG_ID_LOCAL_POSITION_NED), STATE_FRAMES, payloads):
                if d[msg_id]:
                    size = frames.payload.size
                    endpoint.queue_payload(frames, payload[i * size:(i + 1) * size])
                    if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
                        self._samples_sent[i].append((time_ms, time.time()))
            b = self.builder
            for msg_id, build in ((M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, lambda: b.fill_global_position(i, time_ms, snapshot)),
                                  (M.MAVLINK_MSG_ID_GPS_RAW_INT, lambda: b.fill_gps_raw(i, time_us, snapshot)),
                                  (M.MAVLINK_MSG_ID_HEARTBEAT, lambda: self._heartbeat(i)),
                                  (M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, lambda: b.fill_extended_sys_state(self.autopilot.landed_state(i))),
                                  (M.MAVLINK_MSG_ID_SYS_STATUS, lambda: self._sys_status(i)),
                                  (M.MAVLINK_MSG_ID_HOME_POSITION, lambda: b.fill_home_position(i, time_us))):
                if d[msg_id]:
                    endpoint.queue(build())
            if d[M.MAVLINK_MSG_ID_NAMED_VALUE_INT] and self.release_time_s is not None:
                endpoint.queue(b.fill_release(time_ms, self.release_ms))
            reference_flush(endpoint)


def plant(cls, n, offsets):
    fleet, loop, identities = ground_fleet(n, 0, DEFAULT_ATTITUDE)
    identities = [type(v)(v.vehicle_id, v.system_id, tuple(o)) for v, o in zip(identities, offsets)]
    config = PlantConfig(network=NetworkConfig(listen_port_base=0, companion_port_base=35590, gcs_port=35589))
    p = cls(fleet, loop, identities, config)
    for endpoint in p.endpoints:
        endpoint.sock = Wire(endpoint.sock)
    p.endpoints[1]._learn_peer(("127.0.0.1", 35588))      # a second, learned peer
    return p


def run(p, seconds):
    """Fly as Plant.run does (no waits): take off, release, change intervals on the way."""
    n = p.n
    for i in range(n):
        p.execute(i, ARM, (1, 0, 0, 0, 0, 0, 0))
        p.execute(i, TAKEOFF, (0, 0, 0, 0, 0, 0, p.config.home.alt_m + 1.0 + 0.1 * i))
    changes = {60: [(2, M.MAVLINK_MSG_ID_ATTITUDE, -1), (3, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20000),
                    (4, M.MAVLINK_MSG_ID_HEARTBEAT, 2000)],
               300: [(0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30000), (2, M.MAVLINK_MSG_ID_ATTITUDE, 0)],
               700: [(5, M.MAVLINK_MSG_ID_HOME_POSITION, 10000), (1, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, -1)]}
    p._send_telemetry(p.t, p.measured)
    for k in range(round(seconds / p.dt_attitude)):
        for i, msg_id, interval_us in changes.get(k, ()):
            p._execute(i, SET_INTERVAL, (msg_id, interval_us, 0, 0, 0, 0, 0))
        if k == 100:
            p._execute(3, USER_1, (1, 0, 0, 0, 0, 0, 0))    # release: the REL_MS burst, then 10 Hz
        if k == 400:
            p._requested_message(6, M.MAVLINK_MSG_ID_GPS_RAW_INT)   # a stream due at once
        measured = p.step()
        p._send_notices()
        if p.t >= p._release_burst_until_s:
            p._end_release_burst()
        p._send_telemetry(p.t, measured)


@pytest.mark.parametrize("local", [False, True], ids=["shared_origin", "own_origins"])
def test_telemetry_goes_out_as_the_plain_loop_sends_it(local):
    n = 7
    offsets = np.random.default_rng(5).normal(0.0, 30.0, (n, 3)) if local else np.zeros((n, 3))
    fast, reference = plant(Plant, n, offsets), plant(ReferencePlant, n, offsets)
    try:
        for p in (fast, reference):
            run(p, 2.0)
        assert fast.release_time_s is not None and fast.t > fast.release_time_s + 1.0   # burst over
        for i in range(n):
            got, expected = fast.endpoints[i].sock.sent, reference.endpoints[i].sock.sent
            assert len(got) > 150 and got == expected, f"vehicle {i}"
            assert ([ms for ms, _ in fast._samples_sent[i]] == [ms for ms, _ in reference._samples_sent[i]])
        assert len({peer for peer, _ in fast.endpoints[1].sock.sent}) == 3     # companion, GCS, learned
    finally:
        fast.close()
        reference.close()


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_flush_cuts_and_sends_datagrams_as_before(monkeypatch, key):
    """Few frames (one datagram) and many (PARAM_VALUEs beyond MAX_DATAGRAM_BYTES: cut between
    frames), signed or not, through a held downlink too: the same datagrams as the plain flush."""
    monkeypatch.setattr(endpoint_module, "signing_clock_now", lambda: 5_000_000_000)
    endpoints = [Endpoint(3, ("127.0.0.1", 0), [("127.0.0.1", 35587)], MessageSigning(KEY) if key else None)
                 for _ in range(2)]
    try:
        for endpoint in endpoints:
            endpoint.sock = Wire(endpoint.sock)
            endpoint._learn_peer(("127.0.0.1", 35586))
            endpoint._tx.signing.timestamp = 4_000_000_000        # the same stream of signatures
        held = [[], []]

        class Downlink:
            def __init__(self, k):
                self.k = k

            def send(self, now, datagram):
                held[self.k].append(datagram)
                return [now + 0.01]

        for count in (1, 3, 40, 0, 41):
            for k, endpoint in enumerate(endpoints):
                for j in range(count):
                    endpoint.queue(M.MAVLink_param_value_message(f"P{j}".encode(), float(j), 9, 41, j))
                if k == 0:
                    assert endpoint.flush() == (0.0 if count else None)
                else:
                    if key is not None and count:          # the plain flush's signing step
                        endpoint._tx.signing.timestamp = max(endpoint._tx.signing.timestamp, 5_000_000_000)
                    reference_flush(endpoint)
        assert endpoints[0].sock.sent == endpoints[1].sock.sent
        sizes = [len(d) for _, d in endpoints[0].sock.sent]
        assert max(sizes) <= endpoint_module.MAX_DATAGRAM_BYTES and len(sizes) > 2 * 4
        for k, endpoint in enumerate(endpoints):
            endpoint.downlink = Downlink(k)
            for j in range(41):
                endpoint.queue(M.MAVLink_param_value_message(f"Q{j}".encode(), float(j), 9, 41, j))
        assert math.isclose(endpoints[0].flush(), 0.01, abs_tol=1e-3)
        assert held[0] == list(_datagrams(endpoints[1]._queued)) and len(held[0]) > 1
    finally:
        for endpoint in endpoints:
            endpoint.close()


def test_loop_latency_bookkeeping_matches_the_plain_rule(tmp_path):
    """Plant._record_loop_latency against the rule as it was written: the newest sent sample with
    the setpoint's time_boot_ms, late when any newer sample left before the setpoint arrived;
    the same counters and setpoints_<id>.csv bytes, for answers to the newest, older, duplicated
    and unknown samples."""
    from blf_companion.runlog import SETPOINT_COLUMNS, CsvLog
    fleet, loop, identities = ground_fleet(2, 0, DEFAULT_ATTITUDE)
    p = Plant(fleet, loop, identities, PlantConfig(network=NetworkConfig(listen_port_base=0, gcs_port=None),
                                                   log_dir=tmp_path / "fast"))
    reference = CsvLog(tmp_path / "reference.csv", SETPOINT_COLUMNS)
    rng = np.random.default_rng(11)
    received = late_count = 0
    try:
        p.release(0.5, "test")
        sent = p._samples_sent[1]
        for k in range(400):
            sent.append((int(rng.integers(500, 520)), 100.0 + 0.01 * k + rng.normal(0.0, 0.003)))
            sample_ms = sent[-1 - int(rng.integers(0, min(len(sent), 6)))][0] if k % 7 else 999
            p._arrival_s = arrival_s = sent[-1][1] + rng.normal(0.0, 0.01)
            p._record_loop_latency(1, sample_ms)
            received += 1
            for j in range(len(sent) - 1, -1, -1):                       # the plain rule
                if sent[j][0] == sample_ms:
                    late = any(sent[m][1] < arrival_s for m in range(j + 1, len(sent)))
                    late_count += late
                    reference.write((sample_ms / 1000 - 0.5, (arrival_s - sent[j][1]) * 1e3, late))
                    break
        assert (p.setpoints_received[1], p.setpoints_late[1]) == (received, late_count)
        assert 50 < late_count < received
    finally:
        p.close()
        reference.close()
    got = (tmp_path / "fast" / "setpoints_2.csv").read_bytes()
    assert got == (tmp_path / "reference.csv").read_bytes() and got.count(b"\n") > 300


def test_release_burst_rides_in_the_state_datagrams():
    """After the release's immediate REL_MS, the burst's REL_MS (100 Hz for RELEASE_BURST_S) goes
    out on each vehicle's stagger grid, in the datagram of its 100 Hz state streams: no vehicle
    sends a datagram of REL_MS alone after its first (the burst used to double the datagrams of
    every vehicle off the release instant's phase, just when the fleet starts)."""
    n = 7
    p = plant(Plant, n, np.zeros((n, 3)))
    try:
        run(p, 2.0)
        parser = M.MAVLink(None)
        parser.robust_parsing = True
        burst_seen = 0
        for i in range(n):
            companion = p.endpoints[i].fixed_peers[0]
            with_release = [{m.get_msgId() for m in parser.parse_buffer(datagram) or []}
                            for peer, datagram in p.endpoints[i].sock.sent if peer == companion]
            with_release = [ids for ids in with_release if M.MAVLINK_MSG_ID_NAMED_VALUE_INT in ids]
            assert len(with_release) > 90, f"vehicle {i}: the burst's REL_MS"
            burst_seen += len(with_release)
            alone = [ids for ids in with_release[1:]
                     if not ids & {M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED}]
            assert not alone, f"vehicle {i}: {len(alone)} REL_MS datagrams off its state grid"
        assert burst_seen > n * 90
    finally:
        p.close()
