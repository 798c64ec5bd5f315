"""One model of an imperfect link: loss, latency, jitter, reordering, duplication, outages.

Used by sim-plant for each vehicle's MAVLink link (per datagram, each direction its own
:class:`ImpairedLink`) and by the offline simulator for the neighbour records
(:class:`sim_plant.lockstep.MemoryNetwork`). Pure: values in, values out, no I/O, no clock of
its own; the caller says what time it is, in whatever clock it keeps (sim-plant: UNIX wall time
[s]; the lockstep world: plant time [s]), and the RNG is seeded, so a seed gives the same run.

An item sent at time t is, in this order (a draw is made only for an impairment that is on):

1. lost with probability ``drop_probability`` (and always while an outage covers t);
2. otherwise delivered at t + ``delay_s`` + J, with J uniform in [0, ``jitter_s``] (drawn per
   item, so items less than ``jitter_s`` apart can overtake each other: reordering as a
   consequence of jitter; the delay never falls below ``delay_s``);
3. with probability ``reorder_probability`` held back ``reorder_hold_s`` more, so items sent
   within that hold after it overtake it (explicit reordering, also without jitter);
4. with probability ``duplicate_probability`` delivered a second time, the copy with its own
   jitter draw (a retransmission whose acknowledgement was lost).

At most ``queue_limit`` items wait at once; an item sent when the queue is full is lost
(counted ``overflowed``), as a radio's or a UART driver's buffer would lose it. Items due at the
same time leave in the order they were sent.
"""
from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass, field, fields
from typing import Any

DEFAULT_QUEUE_LIMIT = 4096


@dataclass(frozen=True)
class Impairment:
    """What a link does to what crosses it (see the module doc for the order of the draws)."""

    drop_probability: float = 0.0
    """each item is lost with this probability [-], in [0, 1]"""
    delay_s: float = 0.0
    """fixed one-way latency [s]"""
    jitter_s: float = 0.0
    """extra latency drawn uniform in [0, jitter_s] per item [s]"""
    duplicate_probability: float = 0.0
    """an item is delivered twice with this probability [-], in [0, 1)"""
    reorder_probability: float = 0.0
    """an item is held back ``reorder_hold_s`` more with this probability [-], in [0, 1)"""
    reorder_hold_s: float = 0.02
    """how long a reordered item is held back beyond its delay [s] (> 0)"""
    queue_limit: int = DEFAULT_QUEUE_LIMIT
    """items waiting at once, at most (>= 1)"""

    def __post_init__(self):
        for name in ("drop_probability", "duplicate_probability", "reorder_probability"):
            value = getattr(self, name)
            upper_ok = value <= 1 if name == "drop_probability" else value < 1
            if not (math.isfinite(value) and value >= 0 and upper_ok):
                raise ValueError(f"{name} must be in [0, 1{']' if name == 'drop_probability' else ')'} (got {value})")
        for name in ("delay_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0 (got {value})")
        if not (math.isfinite(self.reorder_hold_s) and self.reorder_hold_s > 0):
            raise ValueError(f"reorder_hold_s must be a number > 0 (got {self.reorder_hold_s})")
        if isinstance(self.queue_limit, bool) or not isinstance(self.queue_limit, int) or self.queue_limit < 1:
            raise ValueError(f"queue_limit must be an integer >= 1 (got {self.queue_limit})")

    @property
    def active(self) -> bool:
        """Whether the link changes anything (off: callers skip it entirely)."""
        return bool(self.drop_probability or self.delay_s or self.jitter_s or self.duplicate_probability
                    or self.reorder_probability)

    @classmethod
    def from_config(cls, config: Any) -> "Impairment":
        """From any object with (some of) these field names as attributes (a mission section)."""
        return cls(**{f.name: getattr(config, f.name) for f in fields(cls) if hasattr(config, f.name)})


@dataclass
class ImpairmentCounters:
    """What one link did, cumulative counts of items."""

    sent: int = 0
    dropped: int = 0          # lost at random (drop_probability)
    silenced: int = 0         # lost to an outage
    overflowed: int = 0       # lost because queue_limit items were waiting
    duplicated: int = 0       # extra copies queued
    reordered: int = 0        # held back reorder_hold_s
    delivered: int = 0        # copies handed out by due()
    delay_sum_s: float = 0.0  # over the queued copies: their delay [s]

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "delay_sum_s"}
        queued = self.sent - self.dropped - self.silenced - self.overflowed + self.duplicated
        out["mean_delay_ms"] = round(1e3 * self.delay_sum_s / queued, 3) if queued else None
        return out


@dataclass
class ImpairedLink:
    """One direction of one link: :meth:`send` items in, :meth:`due` them out when delivered."""

    impairment: Impairment
    seed: int = 0
    outages: list = field(default_factory=list)
    """(from, to) intervals in the caller's clock during which everything sent is lost"""
    silent: bool = False
    """set by the owner: while True everything sent is lost (an outage on the owner's own clock)"""
    counters: ImpairmentCounters = field(default_factory=ImpairmentCounters)

    def __post_init__(self):
        self._random = random.Random(self.seed)
        self._queue: list = []      # heap of (due time, send order, item)
        self._order = 0

    def send(self, t: float, item: Any) -> list[float]:
        """Offer ``item`` sent at time ``t``; returns the times it will be delivered at (empty:
        lost; two: duplicated)."""
        p, rng, counters = self.impairment, self._random, self.counters
        counters.sent += 1
        if self.silent or any(start <= t < end for start, end in self.outages):
            counters.silenced += 1
            return []
        if p.drop_probability and rng.random() < p.drop_probability:
            counters.dropped += 1
            return []
        copies = 2 if p.duplicate_probability and rng.random() < p.duplicate_probability else 1
        times = []
        for copy in range(copies):
            if len(self._queue) >= p.queue_limit:
                counters.overflowed += copy == 0
                break
            delay = p.delay_s + (rng.uniform(0.0, p.jitter_s) if p.jitter_s else 0.0)
            if copy == 0 and p.reorder_probability and rng.random() < p.reorder_probability:
                delay += p.reorder_hold_s
                counters.reordered += 1
            counters.duplicated += copy
            counters.delay_sum_s += delay
            heapq.heappush(self._queue, (t + delay, self._order, item))
            self._order += 1
            times.append(t + delay)
        return times

    @property
    def next_due(self) -> float:
        """When the next queued item is due (inf: none waiting)."""
        return self._queue[0][0] if self._queue else math.inf

    def __len__(self) -> int:
        return len(self._queue)

    def due(self, now: float) -> list[tuple[float, Any]]:
        """Pop every item due by ``now``: (its due time, item), in delivery order."""
        queue, out = self._queue, []
        while queue and queue[0][0] <= now:
            due_t, _, item = heapq.heappop(queue)
            out.append((due_t, item))
        self.counters.delivered += len(out)
        return out
