"""The Zenoh bus reads a hostile record stream exactly as the pure rules judge it.

A raw session publishes, on neighbour 1's state key, a seeded stream of sealed records: honest
ones on a smooth track, mixed with forged, unsigned, replayed, reordered, re-sequenced, stale,
future, out-of-window, truncated, foreign-id, non-finite and implausible ones (a run of the last
makes the neighbour faulty). The reference is the pure pieces the bus is built on, fed the same
payloads in the same order: RecordSeal.open, then NeighbourFilter.offer at the bus' receive time.
After every step the bus' counts, latest state, ages and losses must equal the reference's. Clocks
are injected (the bus' monotonic one and both wall clocks), so receive times and the replay
window are exact; every wait is on a condition with a bounded timeout.
"""

import math
import random
import threading

import pytest
import zenoh

from blf_companion.bus import BusConfig, NeighbourBus, alive_key, build_zenoh_config, state_key
from blf_companion.neighbours import (ACCEPTED, MISSED, DropReason, NeighbourFilter, NeighbourState,
                                      Plausibility, lost_neighbours)
from blf_companion.record_seal import RecordSeal
from blf_companion.tools.fleet import free_tcp_ports

FLEET = "stream"
KEY = bytes(range(32))
WAIT_S = 5.0            # bound on any network wait; on loopback they take milliseconds
STEP_S = 0.01           # [s] between two honest records
TIMEOUT_S = 0.2         # the bus' neighbour_timeout_s [s]
WALL_T0 = 1_700_000_000.0
LIMITS = Plausibility(max_speed_mps=15.0, max_accel_mps2=60.0, position_tolerance_m=0.1,
                      velocity_tolerance_mps=0.5)


class Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


class Sender:
    """Neighbour 1's honest track and the hostile variants of its records."""

    def __init__(self, wall):
        self.seal = RecordSeal(KEY, clock=wall)
        self.early_seal = RecordSeal(KEY, clock=lambda: wall() + 5.0)   # outside the 1 s window
        self.key = state_key(FLEET, 1)
        self.sequence, self.t, self.sent = 0, 0.0, []

    def state(self, vehicle_id=1, sequence=None, t=None, position_offset=0.0, velocity=(0.0, 1.0, 0.0)):
        t = self.t if t is None else t
        return NeighbourState(vehicle_id, self.sequence if sequence is None else sequence, t,
                              (position_offset, t, 10.0), velocity, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0))

    def honest(self) -> bytes:
        self.sequence += 1
        self.t += STEP_S
        payload = self.seal.seal(self.key, self.state().encode())
        self.sent.append(payload)
        return payload

    def next_sequence(self) -> int:
        self.sequence += 1
        return self.sequence

    def hostile(self, kind: str, rng: random.Random) -> list[bytes]:
        sealed = lambda state: self.seal.seal(self.key, state.encode())
        if kind == "forged":
            payload = bytearray(self.honest_copy())
            payload[rng.randrange(len(payload) - 16)] ^= 0x10
            return [bytes(payload)]
        if kind == "unsigned":
            return [self.state(sequence=self.next_sequence()).encode()]
        if kind == "replayed":
            return [rng.choice(self.sent)]
        if kind == "reordered":
            first, second = self.honest(), self.honest()
            return [second, first]
        if kind == "old_sequence":
            return [sealed(self.state(sequence=self.sequence - 1))]
        if kind == "stale":
            return [sealed(self.state(sequence=self.next_sequence(), t=self.t - 1.0))]
        if kind == "future":
            return [sealed(self.state(sequence=self.next_sequence(), t=self.t + 100.0))]
        if kind == "out_of_window":
            return [self.early_seal.seal(self.key, self.state(sequence=self.next_sequence()).encode())]
        if kind == "truncated":
            return [self.honest_copy()[:-1]]
        if kind == "foreign_id":
            return [sealed(self.state(vehicle_id=2, sequence=self.next_sequence()))]
        if kind == "other_key":
            return [self.seal.seal(state_key(FLEET, 2), self.state(sequence=self.next_sequence()).encode())]
        if kind == "non_finite":
            return [sealed(self.state(sequence=self.next_sequence(), velocity=(0.0, math.nan, 0.0)))]
        if kind == "jump":
            return [sealed(self.state(sequence=self.next_sequence(), position_offset=50.0))]
        raise ValueError(kind)

    def honest_copy(self) -> bytes:
        """A fresh sealed record of the current state (its sequence not advanced)."""
        return self.seal.seal(self.key, self.state().encode())


HOSTILE = ("forged", "unsigned", "replayed", "reordered", "old_sequence", "stale", "future",
           "out_of_window", "truncated", "foreign_id", "other_key", "non_finite", "jump")


def stream(sender: Sender, rng: random.Random, steps: int) -> list[list[bytes]]:
    """Per step the payloads sent: an honest record, then up to three hostile ones; a run of
    implausible jumps two thirds in (the neighbour becomes faulty)."""
    chunks = []
    for step in range(steps):
        chunk = [sender.honest()]
        if step == 2 * steps // 3:
            chunk += [p for _ in range(LIMITS.faulty_after) for p in sender.hostile("jump", rng)]
        else:
            for kind in rng.sample(HOSTILE, rng.randrange(4)):
                chunk += sender.hostile(kind, rng)
        chunks.append(chunk)
    return chunks


@pytest.fixture
def receiver_and_raw():
    """Bus 0 (neighbour 1, fleet key, plausibility, injected clocks) and a raw session that holds
    neighbour 1's liveliness token and publishes on its state key."""
    port = free_tcp_ports(1)[0]
    clock, wall = Clock(100.0), Clock(WALL_T0)
    bus = NeighbourBus(BusConfig(listen=[f"tcp/127.0.0.1:{port}"]), FLEET, 0, [1], neighbour_timeout_s=TIMEOUT_S,
                       plausibility=LIMITS, fleet_key=KEY, clock=clock, wall_clock=wall)
    raw = zenoh.open(build_zenoh_config(BusConfig(connect=[f"tcp/127.0.0.1:{port}"])))
    try:
        token = raw.liveliness().declare_token(alive_key(FLEET, 1))
        publisher = raw.declare_publisher(state_key(FLEET, 1))
        matched = threading.Event()
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        assert matched.wait(WAIT_S) or publisher.matching_status
        assert bus.wait_for(lambda: bus.alive(1), WAIT_S)
        yield bus, publisher, clock, wall
        listener.undeclare()
        token.undeclare()
    finally:
        bus.close()
        raw.close()


def received(counts: dict) -> int:
    return sum(n for reason, n in counts.items() if reason not in (MISSED, "rejected_starts"))


def test_the_bus_judges_a_hostile_stream_as_the_pure_rules_do(receiver_and_raw):
    bus, publisher, clock, wall = receiver_and_raw
    reference_seal = RecordSeal(KEY, clock=wall)
    reference = NeighbourFilter([1], plausibility=LIMITS)
    key = state_key(FLEET, 1)
    sender = Sender(wall)
    for step, chunk in enumerate(stream(sender, random.Random(15), steps=60)):
        clock.t += STEP_S          # the bus reads this step's records at clock.t
        wall.t += STEP_S
        own_time = sender.t - 0.5 * STEP_S
        bus.publish(own_time, (0.0, 0.0, 10.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        reference.set_own_time(own_time)
        for payload in chunk:
            publisher.put(payload)
            try:
                record = reference_seal.open(key, payload, NeighbourState.SIZE)
            except Exception as error:         # DecodeError: counted by its reason
                reference.reject(error.reason.value)
            else:
                reference.offer(1, record, clock.t)
        expected = dict(reference.counts, rejected_starts=0)
        assert bus.wait_for(lambda: received(bus.counts()) >= received(expected), WAIT_S), f"step {step}"
        assert bus.counts() == expected, f"step {step}"
        assert bus.latest(1) == reference.latest(1)
        now = clock.t + 0.05
        assert bus.ages(now) == reference.ages(now)
        assert bus.lost(now) == lost_neighbours(reference.ages(now), {1: True}, TIMEOUT_S, reference.faulty)

    # The stream exercised every rule (else the comparison above proves little).
    every_reason = {DropReason.BAD_MAC, DropReason.UNSIGNED, DropReason.OLD_STAMP, DropReason.REPLAY,
                    DropReason.STALE, DropReason.FUTURE, DropReason.OUT_OF_WINDOW, DropReason.WRONG_SIZE,
                    DropReason.ID_MISMATCH, DropReason.NON_FINITE, DropReason.IMPLAUSIBLE}
    assert {reason for reason in every_reason if reference.counts[reason.value] == 0} == set()
    assert reference.counts[ACCEPTED] >= 40 and reference.counts[MISSED] > 0
    assert set(reference.faulty) == {1} and bus.lost(clock.t) == lost_neighbours(
        reference.ages(clock.t), {1: True}, TIMEOUT_S, reference.faulty)
