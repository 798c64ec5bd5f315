"""Predicted-trajectory records of the ``dmpc`` variant and the pure rules for trusting them.

A vehicle flying the distributed MPC baseline (:mod:`blf_companion.control.dmpc`) broadcasts,
every control step, the tracking errors its last plan predicts over the horizon; its neighbours
use them for the consensus and pair terms of their own QPs (Kuriki & Namerikawa 2015). The record
travels on its own key, ``blf/<fleet>/<id>/plan`` (:mod:`blf_companion.bus`,
:mod:`sim_plant.lockstep`); the transports only move bytes, and everything about reading them is
here: no transport, no threads, no I/O.

- ``Plan``: the wire record (``encode()`` / ``decode()``).
- ``PlanFilter``: the latest good plan per neighbour; drops and counts (per ``PlanDrop``)
  anything malformed, foreign, replayed or stale, with the same rules as
  :class:`blf_companion.neighbours.NeighbourFilter` for states: size, version, finite values,
  vehicle id = the key's, sequence newer, sample time neither older than the latest accepted
  one nor beyond ``stale_after_s`` of the receiver's own mission time.
"""
from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .neighbours import ACCEPTED, DEFAULT_STALE_AFTER_S

PLAN_VERSION = 1
MAX_PLAN_POINTS = 256      # a horizon longer than this is refused (WRONG_SIZE)
MAX_PLAN_STEP_S = 1.0      # prediction step [s] accepted in (0, MAX_PLAN_STEP_S]
MAX_PLAN_ERROR_M = 100.0   # a predicted |error| beyond this is not a plan but garbage [m]


class PlanDrop(enum.StrEnum):
    """Why a received plan was dropped (the keys of ``PlanFilter.counts``)."""

    WRONG_SIZE = "wrong_size"          # shorter than the header, point count 0 or > MAX, length mismatch
    WRONG_VERSION = "wrong_version"    # layout version is not PLAN_VERSION
    NON_FINITE = "non_finite"          # NaN or inf in a float field
    IMPLAUSIBLE = "implausible"        # step outside (0, MAX_PLAN_STEP_S] or |error| > MAX_PLAN_ERROR_M
    UNKNOWN_SENDER = "unknown_sender"  # key's vehicle is not one of our neighbours
    ID_MISMATCH = "id_mismatch"        # record's vehicle id differs from the key's
    REPLAY = "replay"                  # sequence not newer than the latest accepted
    STALE = "stale"                    # older than the latest accepted, or too old for our clock
    FUTURE = "future"                  # too far ahead of our clock


class PlanDecodeError(ValueError):
    """A payload is not a valid plan record; ``reason`` says why."""

    def __init__(self, reason: PlanDrop, detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


# version u16 | vehicle_id u16 | points u16 | reserved u16 | sequence u64 | sample_time f64 | step_s f64
_HEADER = struct.Struct("<HHHHQdd")
_VERSION = struct.Struct("<H")
_POINT_BYTES = 3 * 8


@dataclass(frozen=True, slots=True)
class Plan:
    """A vehicle's predicted tracking errors over its MPC horizon.

    Wire layout (little endian, 32 + 24·points bytes)::

        offset  type          field
             0  u16           version (PLAN_VERSION)
             2  u16           vehicle_id
             4  u16           points (horizon steps + 1), 1..MAX_PLAN_POINTS
             6  u16           reserved (0)
             8  u64           sequence
            16  f64           sample_time
            24  f64           step_s
            32  points x 3 f64  errors, point k at sample_time + k·step_s, (x, y, z) each
    """

    vehicle_id: int         # fleet vehicle index, 0..65535
    sequence: int           # publisher's counter, +1 per plan, u64
    sample_time: float      # [s; mission clock] time of point 0 (the state the plan starts from)
    step_s: float           # prediction step [s]
    errors: np.ndarray      # (points, 3) predicted e = p − p_d [m; ENU world]

    def encode(self) -> bytes:
        """The wire record. Values are not checked: receivers drop bad records."""
        errors = np.ascontiguousarray(self.errors, dtype="<f8")
        return _HEADER.pack(PLAN_VERSION, self.vehicle_id, errors.shape[0], 0, self.sequence,
                            self.sample_time, self.step_s) + errors.tobytes()

    @classmethod
    def decode(cls, payload: bytes) -> Plan:
        """Parse a wire record; raise PlanDecodeError if it is not a valid one."""
        if len(payload) < _VERSION.size:
            raise PlanDecodeError(PlanDrop.WRONG_SIZE, f"{len(payload)} bytes")
        (version,) = _VERSION.unpack_from(payload)
        if version != PLAN_VERSION:
            raise PlanDecodeError(PlanDrop.WRONG_VERSION, f"version {version}")
        if len(payload) < _HEADER.size:
            raise PlanDecodeError(PlanDrop.WRONG_SIZE, f"{len(payload)} bytes, header is {_HEADER.size}")
        _, vehicle_id, points, _, sequence, sample_time, step_s = _HEADER.unpack_from(payload)
        want = _HEADER.size + points * _POINT_BYTES
        if not 1 <= points <= MAX_PLAN_POINTS or len(payload) != want:
            raise PlanDecodeError(PlanDrop.WRONG_SIZE, f"{len(payload)} bytes for {points} points")
        errors = np.frombuffer(payload, dtype="<f8", offset=_HEADER.size).reshape(points, 3)
        if not (math.isfinite(sample_time) and math.isfinite(step_s) and np.isfinite(errors).all()):
            raise PlanDecodeError(PlanDrop.NON_FINITE, "NaN or inf field")
        if not 0.0 < step_s <= MAX_PLAN_STEP_S or np.abs(errors).max() > MAX_PLAN_ERROR_M:
            raise PlanDecodeError(PlanDrop.IMPLAUSIBLE, f"step {step_s!r} s, max |e| {np.abs(errors).max():.3g} m")
        return cls(vehicle_id, sequence, sample_time, step_s, errors)

    def errors_at(self, times_s: np.ndarray) -> np.ndarray:
        """Predicted errors (len(times), 3) [m] at mission times ``times_s`` [s], linear between
        the points and held at the first/last point outside the horizon."""
        last = self.errors.shape[0] - 1
        index = np.clip((np.asarray(times_s, dtype=float) - self.sample_time) / self.step_s, 0.0, last)
        below = np.minimum(index.astype(int), max(last - 1, 0))
        frac = (index - below)[:, None]
        above = np.minimum(below + 1, last)
        return self.errors[below] * (1.0 - frac) + self.errors[above] * frac


def plan_sample_time(record: bytes) -> float | None:
    """The sample time of an own, well-formed record [s] (None if it is not one)."""
    try:
        return Plan.decode(record).sample_time
    except PlanDecodeError:
        return None


class PlanFilter:
    """Latest good Plan per neighbour; drops and counts everything else (see the module doc).

    Pure: no I/O, no threads, no locks (the bus serialises calls). Rejected plans change nothing
    but ``counts``.
    """

    def __init__(self, neighbour_ids: Iterable[int], stale_after_s: float | None = DEFAULT_STALE_AFTER_S):
        self.neighbour_ids = frozenset(neighbour_ids)
        self.stale_after_s = stale_after_s
        self.counts: dict[str, int] = {reason.value: 0 for reason in PlanDrop} | {ACCEPTED: 0}
        self._latest: dict[int, Plan] = {}
        self._own_time: float | None = None

    def set_own_time(self, sample_time: float | None) -> None:
        """The receiver's own mission time [s] (None: unknown, no clock checks)."""
        self._own_time = sample_time

    def offer(self, sender_id: int, payload: bytes) -> PlanDrop | None:
        """Offer a payload received on ``sender_id``'s plan key; None if accepted, else why not."""
        reason = self._rejection(sender_id, payload)
        self.counts[reason.value if reason else ACCEPTED] += 1
        return reason

    def reject(self, reason: str) -> None:
        """Count a payload the transport dropped before the filter (record_seal's reasons:
        unsigned, bad_mac, old_stamp, out_of_window)."""
        self.counts[reason] = self.counts.get(reason, 0) + 1

    def _rejection(self, sender_id: int, payload: bytes) -> PlanDrop | None:
        if sender_id not in self.neighbour_ids:
            return PlanDrop.UNKNOWN_SENDER
        try:
            plan = Plan.decode(payload)
        except PlanDecodeError as err:
            return err.reason
        if plan.vehicle_id != sender_id:
            return PlanDrop.ID_MISMATCH
        previous = self._latest.get(sender_id)
        if previous is not None:
            if plan.sequence <= previous.sequence:
                return PlanDrop.REPLAY
            if plan.sample_time < previous.sample_time:
                return PlanDrop.STALE
        if self._own_time is not None and self.stale_after_s is not None:
            if plan.sample_time < self._own_time - self.stale_after_s:
                return PlanDrop.STALE
            if plan.sample_time > self._own_time + self.stale_after_s:
                return PlanDrop.FUTURE
        self._latest[sender_id] = plan
        return None

    def forget(self, vehicle_id: int) -> None:
        """Drop a neighbour's plan (its session ended; a new one restarts at sequence 0)."""
        self._latest.pop(vehicle_id, None)

    def latest(self) -> dict[int, Plan | None]:
        """Every neighbour's latest accepted plan (None if none yet)."""
        return {j: self._latest.get(j) for j in self.neighbour_ids}
