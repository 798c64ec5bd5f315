"""Neighbour bus: wire records, the pure filter, and real zenoh sessions on loopback.

Sessions use explicit tcp/127.0.0.1 endpoints on OS-assigned ports, multicast scouting off;
every wait is on a condition with a bounded timeout.
"""

import dataclasses
import json
import math
import shutil
import struct
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from blf_companion.bus import BusConfig, NeighbourBus, alive_key, build_zenoh_config, mission_start_key, state_key
from blf_companion.neighbours import (
    ACCEPTED,
    MISSED,
    STATE_VERSION,
    DecodeError,
    DropReason,
    LossReason,
    MissionStart,
    NeighbourFilter,
    NeighbourState,
    StatusFlags,
    lost_neighbours,
)
from blf_companion.tools.fleet import free_tcp_ports
from waiting import wait_for

SECURE_EXAMPLE = Path(__file__).resolve().parents[1] / "configs" / "zenoh_secure_example.json5"
WAIT_S = 5.0  # upper bound on any network wait; on a healthy loopback they take milliseconds
STEP_S = 0.01  # control period of the simulated publishers [s]


def make_state(vehicle_id=1, sequence=5, sample_time=10.0, **changes):
    state = NeighbourState(
        vehicle_id=vehicle_id, sequence=sequence, sample_time=sample_time,
        position=(1.0, -2.0, 3.5), velocity=(0.25, 0.5, -0.125),
        error=(0.01, -0.02, 0.03), error_rate=(-0.1, 0.2, -0.3),
        flags=StatusFlags.TRACKING | StatusFlags.BREACH,
    )
    return dataclasses.replace(state, **changes)


def patched(payload: bytes, fmt: str, offset: int, value) -> bytes:
    """payload with one field overwritten (offsets from the NeighbourState layout)."""
    buffer = bytearray(payload)
    struct.pack_into(fmt, buffer, offset, value)
    return bytes(buffer)


# ---------------------------------------------------------------------------------------------
# Wire records

def test_state_layout_matches_its_documentation():
    state = make_state()
    payload = state.encode()
    assert len(payload) == NeighbourState.SIZE == 2 + 2 + 4 + 8 + 13 * 8
    assert struct.unpack_from("<HHIQ", payload, 0) == (STATE_VERSION, 1, 1 | 4, 5)
    assert struct.unpack_from("<d", payload, 16) == (10.0,)
    assert struct.unpack_from("<3d", payload, 24) == state.position
    assert struct.unpack_from("<3d", payload, 48) == state.velocity
    assert struct.unpack_from("<3d", payload, 72) == state.error
    assert struct.unpack_from("<3d", payload, 96) == state.error_rate
    assert NeighbourState.decode(payload) == state


GOOD = make_state().encode()


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", DropReason.WRONG_SIZE),
        (b"\x01", DropReason.WRONG_SIZE),
        (b"not a neighbour state", DropReason.WRONG_VERSION),  # 'no' read as version 0x6f6e
        (GOOD[:-1], DropReason.WRONG_SIZE),
        (GOOD + b"\x00", DropReason.WRONG_SIZE),
        (patched(GOOD, "<H", 0, STATE_VERSION + 1), DropReason.WRONG_VERSION),
        (patched(GOOD, "<H", 0, STATE_VERSION + 1)[:50], DropReason.WRONG_VERSION),
        (patched(GOOD, "<I", 4, 0x100), DropReason.UNKNOWN_FLAGS),
        (patched(GOOD, "<d", 16, math.nan), DropReason.NON_FINITE),
        (patched(GOOD, "<d", 40, math.inf), DropReason.NON_FINITE),
        (patched(GOOD, "<d", 112, -math.inf), DropReason.NON_FINITE),
    ],
)
def test_state_decode_rejects(payload, reason):
    with pytest.raises(DecodeError) as caught:
        NeighbourState.decode(payload)
    assert caught.value.reason == reason


def test_finite_fields_whose_sum_overflows_decode_and_flags_keep_their_type():
    """decode tells NaN or inf from finite values by the fields, not by their overflowing sum."""
    big = NeighbourState(2, 7, 1.0, (1e308, 1e308, -1e308), (1e308, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3,
                         StatusFlags.HOLD | StatusFlags.BREACH)
    decoded = NeighbourState.decode(big.encode())
    assert decoded == big and isinstance(decoded.position, tuple)
    assert type(decoded.flags) is StatusFlags and decoded.flags == StatusFlags.HOLD | StatusFlags.BREACH


def test_mission_start_round_trip_and_rejects():
    start = MissionStart(sender_id=3, autopilot_t0_s=12.5, wall_t0_s=1.7e9 + 0.25)
    payload = start.encode()
    assert len(payload) == MissionStart.SIZE == 2 + 2 + 8 + 8
    assert MissionStart.decode(payload) == start
    for bad, reason in [
        (payload[:-1], DropReason.WRONG_SIZE),
        (patched(payload, "<H", 0, 2), DropReason.WRONG_VERSION),
        (patched(payload, "<d", 4, math.nan), DropReason.NON_FINITE),
    ]:
        with pytest.raises(DecodeError) as caught:
            MissionStart.decode(bad)
        assert caught.value.reason == reason


# ---------------------------------------------------------------------------------------------
# NeighbourFilter (pure)

def drops(counts):
    return {reason: n for reason, n in counts.items() if reason != ACCEPTED and n}


def primed_filter():
    """Neighbours 1 and 2; own clock 10.0 s; neighbour 1's latest: seq 5 at 10.0 s (t_rx 100)."""
    neighbour_filter = NeighbourFilter([1, 2], stale_after_s=0.5)
    neighbour_filter.set_own_time(10.0)
    assert neighbour_filter.offer(1, GOOD, receive_time=100.0) is None
    return neighbour_filter


NAN_POSITION = make_state(sequence=6, position=(math.nan, 0.0, 0.0)).encode()
HOSTILE = {
    "garbage": (1, b"\x00\xff" * 7, DropReason.WRONG_VERSION),
    "truncated": (1, make_state(sequence=6).encode()[:-8], DropReason.WRONG_SIZE),
    "nan": (1, NAN_POSITION, DropReason.NON_FINITE),
    "wrong_version": (1, patched(make_state(sequence=6).encode(), "<H", 0, 9), DropReason.WRONG_VERSION),
    "unknown_flags": (1, patched(make_state(sequence=6).encode(), "<I", 4, 0x80), DropReason.UNKNOWN_FLAGS),
    "duplicate": (1, GOOD, DropReason.REPLAY),
    "older_sequence": (1, make_state(sequence=4, sample_time=10.05).encode(), DropReason.REPLAY),
    "time_regression": (1, make_state(sequence=6, sample_time=9.99).encode(), DropReason.STALE),
    "from_the_future": (1, make_state(sequence=6, sample_time=10.0 + 0.5 + 0.01).encode(), DropReason.FUTURE),
    "wrong_sender_id": (1, make_state(vehicle_id=2, sequence=6).encode(), DropReason.ID_MISMATCH),
    "not_a_neighbour": (7, make_state(vehicle_id=7, sequence=6).encode(), DropReason.UNKNOWN_SENDER),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_filter_drops_and_counts_each_hostile_case(case):
    neighbour_filter = primed_filter()
    sender_id, payload, reason = HOSTILE[case]
    assert neighbour_filter.offer(sender_id, payload, receive_time=100.1) == reason
    assert drops(neighbour_filter.counts) == {reason.value: 1}
    assert neighbour_filter.counts[ACCEPTED] == 1
    assert neighbour_filter.latest(1) == make_state()
    assert neighbour_filter.latest(2) is None and neighbour_filter.latest(7) is None
    assert neighbour_filter.ages(100.1) == {1: pytest.approx(0.1), 2: math.inf}


def test_filter_keeps_accepting_honest_samples_after_hostile_ones():
    neighbour_filter = primed_filter()
    for sender_id, payload, _ in HOSTILE.values():
        neighbour_filter.offer(sender_id, payload, receive_time=100.1)
    assert sum(drops(neighbour_filter.counts).values()) == len(HOSTILE)
    honest = make_state(sequence=6, sample_time=10.01)
    assert neighbour_filter.offer(1, honest.encode(), receive_time=100.2) is None
    assert neighbour_filter.latest(1) == honest
    assert neighbour_filter.counts[ACCEPTED] == 2


def test_filter_own_clock_bounds():
    neighbour_filter = primed_filter()
    neighbour_filter.set_own_time(20.0)  # the receiver is 10 s ahead of neighbour 1's samples
    newer_but_old = make_state(sequence=6, sample_time=10.1)
    assert neighbour_filter.offer(1, newer_but_old.encode(), 100.1) == DropReason.STALE
    on_the_edge = make_state(sequence=7, sample_time=20.0 - 0.5)  # "older than 0.5 s" is strict
    assert neighbour_filter.offer(1, on_the_edge.encode(), 100.2) is None
    ahead_on_the_edge = make_state(sequence=8, sample_time=20.0 + 0.5)
    assert neighbour_filter.offer(1, ahead_on_the_edge.encode(), 100.3) is None


def test_filter_without_own_clock_checks_only_ordering():
    neighbour_filter = NeighbourFilter([1], stale_after_s=None)
    neighbour_filter.set_own_time(1000.0)
    assert neighbour_filter.offer(1, GOOD, 100.0) is None  # 990 s behind us: not our business
    assert neighbour_filter.offer(1, make_state(sequence=6, sample_time=9.0).encode(), 100.1) == DropReason.STALE


def test_filter_forget_lets_a_restarted_neighbour_in():
    neighbour_filter = primed_filter()
    restarted = make_state(sequence=0, sample_time=10.02)
    assert neighbour_filter.offer(1, restarted.encode(), 100.1) == DropReason.REPLAY
    neighbour_filter.forget(1)
    assert neighbour_filter.latest(1) is None
    assert neighbour_filter.offer(1, restarted.encode(), 100.2) is None
    assert neighbour_filter.latest(1) == restarted


def test_filter_ages_and_freshness():
    neighbour_filter = primed_filter()  # neighbour 1 received at 100.0, neighbour 2 never
    assert neighbour_filter.ages(100.15) == {1: pytest.approx(0.15), 2: math.inf}
    assert neighbour_filter.fresh(100.15, timeout_s=0.2) == {1: True, 2: False}
    assert neighbour_filter.fresh(100.25, timeout_s=0.2) == {1: False, 2: False}


def test_lost_neighbours_decision():
    ages = {1: 0.05, 2: 0.5, 3: 0.05, 4: math.inf, 5: 0.2}
    alive = {1: True, 2: True, 3: False, 4: True, 5: True}
    assert lost_neighbours(ages, alive, timeout_s=0.2) == {
        2: LossReason.TIMEOUT,
        3: LossReason.TOKEN_GONE,
        4: LossReason.TIMEOUT,  # alive but never heard from
    }
    assert lost_neighbours({6: 0.5}, {}, timeout_s=0.2) == {6: LossReason.TOKEN_GONE}


# ---------------------------------------------------------------------------------------------
# Session config

def test_config_without_file_listens_only_where_told():
    config = build_zenoh_config(BusConfig(connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(config.get_json("listen/endpoints")) == []  # not zenoh's tcp/[::]:0
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_endpoints_with_one_link_per_reliability_get_a_link_each_from_zenoh():
    multi = build_zenoh_config(BusConfig(listen=["tcp/127.0.0.1:7447?rel=1", "udp/127.0.0.1:7447?rel=0"],
                                         connect=["tcp/127.0.0.1:7448?rel=1", "udp/127.0.0.1:7448?prio=0-7;rel=0"]))
    assert json.loads(multi.get_json("transport/unicast/max_links")) == 2
    for endpoints in (["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:7447?rel=1", "tcp/127.0.0.1:7448?rel=1"]):
        single = build_zenoh_config(BusConfig(connect=endpoints))
        assert json.loads(single.get_json("transport/unicast/max_links")) == 1   # zenoh's default, kept


def test_secure_example_is_passed_through():
    original = zenoh.Config.from_file(str(SECURE_EXAMPLE))  # zenoh rejects unknown keys
    overridden = build_zenoh_config(
        BusConfig(connect=["tls/127.0.0.1:7447"], zenoh_config_file=SECURE_EXAMPLE)
    )
    for key in ("transport", "access_control", "listen/endpoints", "mode", "scouting"):
        assert json.loads(overridden.get_json(key)) == json.loads(original.get_json(key)), key
    assert json.loads(overridden.get_json("connect/endpoints")) == ["tls/127.0.0.1:7447"]
    assert json.loads(original.get_json("access_control/enabled")) is True
    assert json.loads(original.get_json("transport/link/tls/enable_mtls")) is True


# ---------------------------------------------------------------------------------------------
# Real sessions on loopback

def free_port() -> int:
    return free_tcp_ports(1)[0]


def open_bus(vehicle_id, neighbour_ids, connect_ports=(), scheme="tcp", config_file=None, fleet="test"):
    """A bus listening on a fresh loopback port (retried if another process took the port
    between probing and binding); returns (bus, port)."""
    for _ in range(3):
        port = free_port()
        config = BusConfig(
            listen=[f"{scheme}/127.0.0.1:{port}"],
            connect=[f"{scheme}/127.0.0.1:{p}" for p in connect_ports],
            zenoh_config_file=config_file,
        )
        try:
            return NeighbourBus(config, fleet, vehicle_id, neighbour_ids, neighbour_timeout_s=0.2), port
        except zenoh.ZError as err:
            last_error = err
    raise last_error


@pytest.fixture
def fleet():
    """Factory of interconnected buses: each new bus connects to all earlier ones."""
    buses, ports = [], []

    def add(vehicle_id, neighbour_ids):
        bus, port = open_bus(vehicle_id, neighbour_ids, connect_ports=list(ports))
        buses.append(bus)
        ports.append(port)
        return bus

    add.ports = ports
    yield add
    for bus in buses:
        bus.close()


def publish_step(bus, k, marker=0.0):
    """Publish a state at step k; position (vehicle id, k, marker) identifies it."""
    return bus.publish(
        sample_time=k * STEP_S, position=(bus.vehicle_id, k, marker), velocity=(0.0, 0.0, 0.0),
        error=(0.01 * bus.vehicle_id, 0.0, -0.01), error_rate=(0.0, 0.1, 0.0),
    )


def exchange_until_ready(buses, max_steps=200):
    """Every bus publishes each step until every bus has every neighbour alive and heard from
    (a publish before the peer's subscription is known is dropped by zenoh). Then one more
    step, waited for exactly: returns (k, records published in it)."""
    for k in range(max_steps):
        for bus in buses:
            publish_step(bus, k)
        if all(bus.wait_for(bus.neighbours_ready, 0.05) for bus in buses):
            break
    else:
        pytest.fail("neighbours never became ready")
    k += 1
    sent = {bus.vehicle_id: publish_step(bus, k) for bus in buses}
    for bus in buses:
        assert bus.wait_for(
            lambda: all(bus.latest(j) == sent[j] for j in bus.neighbour_ids), WAIT_S
        ), f"bus {bus.vehicle_id} did not receive step {k}"
    return k, sent


def test_three_buses_on_a_path_graph_exchange_states(fleet):
    # 0 - 1 - 2: the middle vehicle hears both, the ends hear only the middle.
    buses = [fleet(0, [1]), fleet(1, [0, 2]), fleet(2, [1])]
    k, sent = exchange_until_ready(buses)
    synced = time.monotonic()  # every bus received step k before this instant
    assert buses[1].latest(0) == sent[0] and buses[1].latest(2) == sent[2]
    assert buses[0].latest(1) == sent[1] and buses[2].latest(1) == sent[1]
    assert buses[0].latest(2) is None and buses[2].latest(0) is None
    assert sent[2].position == (2.0, float(k), 0.0) and sent[2].error == (0.02, 0.0, -0.01)
    for bus in buses:
        counts = bus.counts()
        assert drops(counts) == {}, f"bus {bus.vehicle_id} dropped honest samples: {counts}"
        assert counts[ACCEPTED] >= len(bus.neighbour_ids)
        assert bus.lost(now=synced) == {}


def test_wait_for_neighbours_while_they_publish_from_another_thread(fleet):
    listener = fleet(0, [1])
    talker = fleet(1, [0])
    stop = threading.Event()

    def talk():  # a 100 Hz control loop, bounded to 5 s
        for k in range(500):
            publish_step(talker, k)
            if stop.wait(STEP_S):
                return

    thread = threading.Thread(target=talk)
    thread.start()
    try:
        assert listener.wait_for_neighbours(WAIT_S)
        assert listener.alive(1) and listener.latest(1).vehicle_id == 1
    finally:
        stop.set()
        thread.join()


def test_wait_for_neighbours_times_out_on_a_silent_neighbour(fleet):
    listener = fleet(0, [1])
    fleet(1, [0])  # alive, never publishes
    assert listener.wait_for(lambda: listener.alive(1), WAIT_S)
    assert not listener.wait_for_neighbours(0.05)
    assert listener.lost() == {1: LossReason.TIMEOUT}


def test_hostile_raw_publisher_on_a_neighbours_key(fleet):
    receiver = fleet(0, [1])
    honest = fleet(1, [0])
    k, sent = exchange_until_ready([receiver, honest])
    last = sent[1]
    before = receiver.counts()

    forged = [
        (b"not a neighbour state", DropReason.WRONG_VERSION),
        (b"", DropReason.WRONG_SIZE),
        (last.encode()[:-1], DropReason.WRONG_SIZE),
        (patched(last.encode(), "<H", 0, STATE_VERSION + 1), DropReason.WRONG_VERSION),
        (patched(last.encode(), "<I", 4, 0x80), DropReason.UNKNOWN_FLAGS),
        (dataclasses.replace(last, sequence=last.sequence + 1, velocity=(0.0, math.nan, 0.0)).encode(),
         DropReason.NON_FINITE),
        (last.encode(), DropReason.REPLAY),
        (dataclasses.replace(last, sequence=last.sequence - 1).encode(), DropReason.REPLAY),
        (dataclasses.replace(last, sequence=last.sequence + 2, sample_time=last.sample_time - 1.0).encode(),
         DropReason.STALE),
        (dataclasses.replace(last, sequence=last.sequence + 3, sample_time=last.sample_time + 100.0).encode(),
         DropReason.FUTURE),
        (dataclasses.replace(last, vehicle_id=2, sequence=last.sequence + 4).encode(), DropReason.ID_MISMATCH),
    ]
    expected = {}
    for _, reason in forged:
        expected[reason.value] = expected.get(reason.value, 0) + 1

    raw = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{fleet.ports[0]}"])))
    try:
        publisher = raw.declare_publisher(state_key("test", 1))
        matched = threading.Event()
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        assert matched.wait(WAIT_S) or publisher.matching_status
        for payload, _ in forged:
            publisher.put(payload)
        assert receiver.wait_for(lambda: sum(drops(receiver.counts()).values()) == len(forged), WAIT_S)
        listener.undeclare()
    finally:
        raw.close()

    after = receiver.counts()
    assert drops(after) == expected
    assert after[ACCEPTED] == before[ACCEPTED]
    assert receiver.latest(1) == last
    # The honest neighbour still gets through.
    following = publish_step(honest, k + 1)
    assert receiver.wait_for(lambda: receiver.latest(1) == following, WAIT_S)


FLOOD = 400  # forgeries between two reads of the bus: 6x the old 64-deep ring, within STATE_RING_CAPACITY


def test_a_flood_on_a_neighbours_key_does_not_push_its_genuine_record_out():
    """A genuine record followed, before the bus is next read, by FLOOD replays on the same key is
    still read (a 64-deep ring kept only the last 64 replays: the neighbour went unheard)."""
    port = free_port()
    session = zenoh.open(build_zenoh_config(BusConfig(listen=[f"tcp/127.0.0.1:{port}"])))
    receiver = honest = attacker = None
    try:
        receiver = NeighbourBus(BusConfig(), "test", 0, [1], neighbour_timeout_s=0.2, session=session)
        # In the receiver's session: every sample it gets reaches this FIFO and the bus' ring in
        # one dispatch, so the FIFO tells when the whole flood is in without reading the bus.
        arrivals = session.declare_subscriber(state_key("test", 1), zenoh.handlers.FifoChannel(2 * FLOOD))
        honest, _ = open_bus(1, [0], connect_ports=[port])
        k, sent = exchange_until_ready([receiver, honest])
        last = sent[1]
        genuine = dataclasses.replace(last, sequence=last.sequence + 1, sample_time=last.sample_time + STEP_S,
                                      position=(1.0, k + 1, 0.0))
        attacker = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{port}"])))
        # One publisher for the genuine record and the flood: one link, so they arrive in order;
        # BLOCK so that zenoh's send queue does not drop part of the burst.
        publisher = attacker.declare_publisher(state_key("test", 1), congestion_control=zenoh.CongestionControl.BLOCK)
        matched = threading.Event()
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        assert matched.wait(WAIT_S) or publisher.matching_status
        while arrivals.try_recv() is not None:      # what the exchange left
            pass
        before = receiver.counts()
        publisher.put(genuine.encode())
        for _ in range(FLOOD):
            publisher.put(last.encode())
        received = []

        def flood_in() -> bool:
            while (sample := arrivals.try_recv()) is not None:
                received.append(sample)
            return len(received) == FLOOD + 1
        wait_for(flood_in, WAIT_S, "the flood in the receiver's session")
        listener.undeclare()

        assert receiver.latest(1) == genuine
        assert receiver.wait_for(lambda: receiver.counts()[DropReason.REPLAY.value]
                                 == before[DropReason.REPLAY.value] + FLOOD, WAIT_S)
        after = receiver.counts()
        assert after[ACCEPTED] == before[ACCEPTED] + 1
        assert after[MISSED] == before[MISSED]
    finally:
        for closable in (honest, attacker, receiver):
            if closable is not None:
                closable.close()
        session.close()


def test_liveliness_loss_and_restart(fleet):
    buses = [fleet(0, [1, 2]), fleet(1, [0, 2]), fleet(2, [0, 1])]
    k, _ = exchange_until_ready(buses)
    synced = time.monotonic()  # every bus received step k before this instant
    for _ in range(20):  # the old vehicle 2 is well past sequence 20 when it leaves
        publish_step(buses[2], k)
    old_sequence = publish_step(buses[2], k).sequence
    buses[2].close()

    for bus in buses[:2]:
        assert bus.wait_for(lambda: not bus.alive(2), WAIT_S)
        assert bus.latest(2) is None  # forgotten with its session
    assert buses[0].alive(1)
    assert buses[0].lost(now=synced) == {2: LossReason.TOKEN_GONE}
    assert buses[0].lost(now=synced + 1.0) == {1: LossReason.TIMEOUT, 2: LossReason.TOKEN_GONE}

    # Vehicle 2 restarts: a new session whose sequence starts again at 0.
    restarted, _ = open_bus(2, [0, 1], connect_ports=fleet.ports[:2])
    try:
        for step in range(k, k + 200):
            record = publish_step(restarted, step, marker=1.0)
            if buses[0].wait_for(lambda: buses[0].latest(2) is not None, 0.05):
                break
        back = buses[0].latest(2)
        assert back.position[2] == 1.0 and back.sequence <= record.sequence < old_sequence
        assert buses[0].alive(2)
        assert buses[0].counts()[DropReason.REPLAY] == 0
    finally:
        restarted.close()


def test_mission_start_round_trip_and_late_joiner(fleet):
    buses = [fleet(0, [1, 2]), fleet(1, [0, 2]), fleet(2, [0, 1])]
    exchange_until_ready(buses)
    assert buses[1].wait_for_start(0.05) is None

    announced = buses[0].publish_start(autopilot_t0_s=12.5, wall_t0_s=1.7e9 + 0.25)
    assert announced == MissionStart(sender_id=0, autopilot_t0_s=12.5, wall_t0_s=1.7e9 + 0.25)
    for bus in buses:
        assert bus.wait_for_start(WAIT_S) == announced

    # A second, different start and a malformed one change nothing: the first start stands.
    raw = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{p}" for p in fleet.ports])))
    try:
        raw.put(mission_start_key("test"), MissionStart(9, 99.0, 0.0).encode())
        raw.put(mission_start_key("test"), b"junk")
        assert buses[1].wait_for(lambda: buses[1].counts()["rejected_starts"] == 1, WAIT_S)
    finally:
        raw.close()
    assert buses[1].wait_for_start(0.0) == announced

    # A vehicle that joins after the announcement asks the fleet for it.
    late, _ = open_bus(3, [1], connect_ports=fleet.ports)
    try:
        assert late.wait_for_start(WAIT_S) == announced
    finally:
        late.close()


def test_bus_rejects_bad_identities():
    with pytest.raises(ValueError):
        NeighbourBus(BusConfig(), "bad/fleet", 0, [1], neighbour_timeout_s=0.2)
    with pytest.raises(ValueError):
        NeighbourBus(BusConfig(), "test", 0, [0, 1], neighbour_timeout_s=0.2)
    with pytest.raises(ValueError):
        NeighbourBus(BusConfig(), "test", 70000, [1], neighbour_timeout_s=0.2)


def test_key_expressions_follow_the_design():
    assert state_key("demo", 3) == "blf/demo/3/state"
    assert alive_key("demo", 3) == "blf/demo/3/alive"
    assert mission_start_key("demo") == "blf/demo/mission/start"


# ---------------------------------------------------------------------------------------------
# The secure example, live: TLS + user/password + access control on loopback

def make_pki(directory: Path, names):
    """A CA and one certificate per name (CN <name>.demo.blf, SAN IP 127.0.0.1)."""
    def openssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    ca_pem, ca_key = directory / "fleet-ca.pem", directory / "fleet-ca.key"
    openssl("req", "-x509", *ec, "-keyout", ca_key, "-out", ca_pem, "-days", "2",
            "-subj", "/CN=blf-test-ca", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name in names:
        ext = directory / f"{name}.ext"
        ext.write_text("basicConstraints=CA:FALSE\nsubjectAltName=IP:127.0.0.1\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n")
        csr = directory / f"{name}.csr"
        openssl("req", *ec, "-keyout", directory / f"{name}.key", "-out", csr,
                "-subj", f"/CN={name}.demo.blf")
        openssl("x509", "-req", "-in", csr, "-CA", ca_pem, "-CAkey", ca_key, "-CAcreateserial",
                "-out", directory / f"{name}.pem", "-days", "2", "-extfile", ext)


def peer_config(path: Path, tls: Path, name: str, password: str, dictionary: Path):
    """A plain mTLS + user/password config for the other end (no access control)."""
    path.write_text(json.dumps({
        "transport": {
            "link": {"protocols": ["tls"], "tls": {
                "root_ca_certificate": str(tls / "fleet-ca.pem"),
                "listen_certificate": str(tls / f"{name}.pem"),
                "listen_private_key": str(tls / f"{name}.key"),
                "connect_certificate": str(tls / f"{name}.pem"),
                "connect_private_key": str(tls / f"{name}.key"),
                "enable_mtls": True, "verify_name_on_connect": True,
            }},
            "auth": {"usrpwd": {"user": name, "password": password, "dictionary_file": str(dictionary)}},
        },
    }))
    return path


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_secure_example_admits_the_fleet_and_enforces_access_control(tmp_path):
    # The example, with only its placeholder directory /etc/blf/ moved into tmp_path.
    tls, creds = tmp_path / "tls", tmp_path / "zenoh"
    tls.mkdir()
    creds.mkdir()
    make_pki(tls, ["vehicle0", "vehicle1"])
    (creds / "credentials.txt").write_text("vehicle1:pw-vehicle1\n")  # whom vehicle 0 admits
    example = tmp_path / "vehicle0.json5"
    example.write_text(SECURE_EXAMPLE.read_text().replace("/etc/blf/", f"{tmp_path}/"))
    admits_vehicle0 = tmp_path / "admits_vehicle0.txt"
    admits_vehicle0.write_text("vehicle0:change-me-vehicle0\n")
    vehicle1_config = peer_config(tmp_path / "vehicle1.json5", tls, "vehicle1", "pw-vehicle1", admits_vehicle0)

    vehicle1, port1 = open_bus(1, [0], scheme="tls", config_file=vehicle1_config, fleet="demo")
    vehicle0, port0 = open_bus(0, [1, 2], connect_ports=[port1], scheme="tls", config_file=example,
                               fleet="demo")
    try:
        assert vehicle0.wait_for(lambda: vehicle0.alive(1), WAIT_S)
        for k in range(200):
            publish_step(vehicle1, k)
            if vehicle0.wait_for(lambda: vehicle0.latest(1) is not None, 0.05):
                break
        assert vehicle0.latest(1) is not None  # the fleet member gets through

        # A session holding vehicle 1's certificate and password, writing vehicle 2's keys and a
        # mission start: the access control drops all of it, but lets vehicle 1's own key through.
        impostor_config = BusConfig(connect=[f"tls/127.0.0.1:{port0}"], zenoh_config_file=vehicle1_config,
                                    listen=[f"tls/127.0.0.1:{free_port()}"])
        impostor = zenoh.open(build_zenoh_config(impostor_config))
        try:
            token = impostor.liveliness().declare_token(alive_key("demo", 2))
            forged = make_state(vehicle_id=2, sequence=0, sample_time=vehicle0.latest(1).sample_time)
            for sequence in range(5):
                impostor.put(state_key("demo", 2), dataclasses.replace(forged, sequence=sequence).encode())
            impostor.put(mission_start_key("demo"), MissionStart(1, 0.0, 0.0).encode())
            own = dataclasses.replace(vehicle0.latest(1), sequence=10**6, position=(1.0, 2.0, 3.0))
            marker_publisher = impostor.declare_publisher(state_key("demo", 1))
            for _ in range(200):  # until its subscription is known; then all earlier puts are in
                marker_publisher.put(own.encode())
                if vehicle0.wait_for(lambda: vehicle0.latest(1) == own, 0.05):
                    break
            assert vehicle0.latest(1) == own
            assert vehicle0.latest(2) is None and not vehicle0.alive(2)
            assert vehicle0.wait_for_start(0.0) is None
            token.undeclare()
        finally:
            impostor.close()

        # Without the right password the link is refused.
        wrong_password = peer_config(tmp_path / "wrong.json5", tls, "vehicle1", "guess", admits_vehicle0)
        intruder = zenoh.open(build_zenoh_config(BusConfig(
            connect=[f"tls/127.0.0.1:{port0}"], zenoh_config_file=wrong_password,
            listen=[f"tls/127.0.0.1:{free_port()}"])))
        try:
            assert intruder.info.peers_zid() == []
        finally:
            intruder.close()
    finally:
        vehicle0.close()
        vehicle1.close()


def test_a_query_on_the_state_keys_gets_each_vehicles_latest_record(fleet):
    buses = [fleet(0, [1]), fleet(1, [0])]
    exchange_until_ready(buses)                 # both sessions see each other
    latest = {bus.vehicle_id: publish_step(bus, 1000 + bus.vehicle_id, marker=7.0) for bus in buses}
    watcher = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{p}" for p in fleet.ports])))
    try:
        answered = {}
        deadline = time.monotonic() + WAIT_S
        while len(answered) < 2 and time.monotonic() < deadline:   # until both answered (routes settle)
            for reply in watcher.get(state_key("test", "*"), timeout=1.0):
                if reply.ok is not None:
                    record = NeighbourState.decode(reply.ok.payload.to_bytes())
                    answered[record.vehicle_id] = record
        assert answered == latest               # the newest record of each, nothing older
    finally:
        watcher.close()
