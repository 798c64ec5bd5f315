"""The in-process lockstep backend: sim_plant's vehicles behind the flight logic's own interfaces.

- :class:`LockstepWorld`: the vehicles (:class:`~sim_plant.fleet_sim.FleetSim`: dynamics and
  autopilots) on a simulated clock, plus one :class:`LockstepLink` and one :class:`MemoryBus`
  per vehicle. Nothing is paced to wall time and nothing is random but the seeded streams, so
  the same mission and seed give the same run.
- :class:`LockstepLink` implements :class:`blf_companion.interfaces.AutopilotLink` without
  MAVLink bytes: telemetry is the plant's measured state at the telemetry rate (as sim-plant
  sends it, without its float32 rounding), commands go to the same :meth:`FleetSim.execute`
  sim-plant runs (answered at once), setpoints to the same ``FleetAutopilot.attitude_target``
  (in the MAVLink frames: quaternion NED→FRD, body rates FRD, normalised thrust), applied at the
  instant of the sample they answer, as sim-plant applies an answer that arrives while it waits.
  With ``simulation.mavlink_link`` the telemetry (downlink) and the setpoints (uplink) go through
  sim_plant.impairment's model as in sim-plant, on plant time (arriving at the next attitude
  period after they are due); commands still pass at once.
- :class:`MemoryBus` implements :class:`blf_companion.interfaces.NeighbourLink`: encoded state
  records travel to each neighbour through sim_plant.impairment's model (loss, delay, jitter,
  reordering, duplication: ``simulation.neighbour_link``) and pass the
  same :class:`~blf_companion.neighbours.NeighbourFilter` as on Zenoh; liveliness is whether
  the sender's flight is running.

Faults a driver injects: :meth:`LockstepLink.silence` (the link carries nothing for a while,
both ways) and :meth:`MemoryBus.close` of a dead companion (its token vanishes).
Times are plant time [s]; frames ENU world / FLU body.
"""
from __future__ import annotations

import dataclasses
import math

from pymavlink.dialects.v20 import common as mavlink

from blf_companion import assembly, frames
from blf_companion.interfaces import AutopilotStatus, Command, CommandResult, LinkCounters, Telemetry
from blf_companion.mission import LinkDirection, Mission
from blf_companion.neighbours import (DEFAULT_STALE_AFTER_S, LossReason, MissionStart, NeighbourFilter,
                                      NeighbourState, Plausibility, StatusFlags, lost_neighbours)
from blf_companion.plans import Plan, PlanFilter, plan_sample_time
from sim_plant import build
from sim_plant.autopilot import ACCEPTED
from sim_plant.dynamics import FleetState
from sim_plant.fleet_sim import FleetSim
from sim_plant.impairment import ImpairedLink, Impairment

M = mavlink


class LockstepWorld(FleetSim):
    """The mission's vehicles, links and neighbour network in one process.

    Telemetry is due every 1/``control_hz`` (the companions ask for that rate), vehicle i's on a
    grid offset by (i mod k) attitude periods (k per telemetry period) as sim-plant staggers it;
    after each :meth:`step`, :meth:`deliver_telemetry` hands the due samples over and says whose.
    ``log_dir``: plant_<id>.csv as sim-plant writes them.
    """

    def __init__(self, mission: Mission, log_dir=None):
        rates = mission.rates
        super().__init__(build.quadcopter_fleet(mission), build.inner_attitude_loop(mission), mission.vehicle_ids,
                         physics_hz=rates.physics_hz, attitude_hz=rates.attitude_hz, log_dir=log_dir,
                         log_period_s=1.0 / rates.control_hz)
        self.telemetry_period_s = 1.0 / rates.control_hz
        periods = max(int(round(self.telemetry_period_s / self.dt_attitude)), 1)
        self._next_telemetry_s = [(i % periods) * self.dt_attitude for i in range(self.n)]
        self.links = [LockstepLink(self, i, mission.vehicle(vid).mavlink_system_id,
                                   mission.companion.link_timeout_s) for i, vid in enumerate(mission.vehicle_ids)]
        self._impair_links(mission)
        self.network = MemoryNetwork(self.time, Impairment.from_config(mission.simulation.neighbour_link),
                                     seed=mission.simulation.seed)
        self.buses = [self.network.bus(vid, mission.neighbours(vid), mission.companion.neighbour_timeout_s,
                                       assembly.neighbour_plausibility(mission))
                      for vid in mission.vehicle_ids]

    def _impair_links(self, mission: Mission) -> None:
        """``simulation.mavlink_link`` on the chosen links, as sim-plant draws it (vehicle i's
        downlink on seed stream (seed, i, 0), its uplink on (seed, i, 1)), in plant time."""
        config = mission.simulation.mavlink_link
        impairment = Impairment.from_config(config)
        if not impairment.active:
            return
        seed = mission.simulation.seed << 16
        for i, (vid, link) in enumerate(zip(mission.vehicle_ids, self.links)):
            if config.vehicles is None or vid in config.vehicles:
                if config.direction != LinkDirection.UPLINK:
                    link.downlink = ImpairedLink(impairment, seed + (i << 1))
                if config.direction != LinkDirection.DOWNLINK:
                    link.uplink = ImpairedLink(impairment, seed + (i << 1) + 1)

    def step(self) -> FleetState:
        """The setpoints the uplinks held that are due by now reach their autopilots, then one
        attitude period (FleetSim.step)."""
        for link in self.links:
            if link.uplink is not None:
                link.apply_due_setpoints()
        return super().step()

    def announce_release(self) -> None:
        """Every link hears the release at once (sim-plant sends REL_MS the instant it releases)."""
        for link in self.links:
            if not link.silent:
                link.release_ms = self.release_ms

    def deliver_telemetry(self) -> list[int]:
        """Each link whose telemetry is due gets its sample of the state at ``t`` (sensor noise
        included; through an impaired downlink it arrives when due, if at all); returns the
        indices of the links a sample arrived on (mission order)."""
        due = [i for i, next_s in enumerate(self._next_telemetry_s) if self.t >= next_s - 1e-9]
        for i in due:
            self._next_telemetry_s[i] += self.telemetry_period_s
            self.links[i].deliver(self.t, self.measured)
        return [i for i, link in enumerate(self.links)
                if (link.take_due_telemetry() if link.downlink is not None else i in due)]


class LockstepLink:
    """Vehicle i's autopilot as :class:`~blf_companion.interfaces.AutopilotLink` (see the module doc)."""

    def __init__(self, world: LockstepWorld, index: int, system_id: int, silence_timeout_s: float):
        self.world, self.index, self.target_system = world, index, system_id
        self.silence_timeout_s = silence_timeout_s
        self.status = AutopilotStatus()
        self.counters = LinkCounters()
        self.connected = False
        self.connects = 0
        self.latest: Telemetry | None = None
        self.release_ms: int | None = None
        self._pending: Telemetry | None = None
        self._last_heard_s = -math.inf
        self._silent_until_s = -math.inf
        self.downlink: ImpairedLink | None = None
        """impairs the telemetry (simulation.mavlink_link; None: delivered at once); commands pass"""
        self.uplink: ImpairedLink | None = None
        """impairs the setpoints (None: applied at once); commands pass"""
        self._downlink_transit_s = 0.0      # the last sample's and setpoint's transit [s] (round_trip_s)
        self._uplink_transit_s = 0.0

    def silence(self, until_s: float) -> None:
        """Nothing passes either way until plant time ``until_s`` (a cable or radio outage)."""
        self._silent_until_s = until_s

    @property
    def silent(self) -> bool:
        return self.world.t < self._silent_until_s

    def deliver(self, t: float, measured: FleetState) -> None:
        """The autopilot's telemetry at plant time ``t`` (what sim-plant streams, its HEARTBEAT
        included): the sample, status, release announcement."""
        if self.silent:
            return
        i = self.index
        time_s = round(t * 1000) / 1000                     # time_boot_ms
        sample = Telemetry(time_s, tuple(measured.position[i].tolist()), tuple(measured.velocity[i].tolist()),
                           tuple(measured.euler[i].tolist()), received_s=t)
        if self.downlink is not None:
            self.downlink.send(t, sample)
            return
        self._pending = sample
        self._heard(t)

    def take_due_telemetry(self) -> bool:
        """The downlink's samples due by now arrive (the newest is polled next); True if any."""
        due = self.downlink.due(self.world.t)
        if not due:
            return False
        sample = due[-1][1]
        self._downlink_transit_s = self.world.t - sample.received_s      # received_s: when it was sent
        self._pending = dataclasses.replace(sample, received_s=self.world.t)
        self._heard(self.world.t)
        return True

    def apply_due_setpoints(self) -> None:
        """The setpoints the uplink held that are due by now reach the autopilot, in order."""
        for _, (sent_s, euler_rad, body_rate_flu_rad_s, thrust_norm) in self.uplink.due(self.world.t):
            self._uplink_transit_s = self.world.t - sent_s
            self._apply_setpoint(euler_rad, body_rate_flu_rad_s, thrust_norm)

    def _heard(self, t: float) -> None:
        """A sample arrived at plant time ``t``: with it, the HEARTBEAT's status."""
        self._refresh_status()
        self.status.heartbeats += 1
        self.status.landed_state = self.world.autopilot.landed_state(self.index)
        self.status.altitude_amsl_m = self.world.home_alt_m + self._pending.position_m[2]   # ENU z -> AMSL
        self.counters.accepted += 1
        self._last_heard_s = t

    # ---- AutopilotLink ---------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> Telemetry | None:
        now = self.world.t
        heard = now - self._last_heard_s <= self.silence_timeout_s
        if heard and not self.connected:
            self.connects += 1
        self.connected = heard
        sample, self._pending = self._pending, None
        if sample is not None:
            self.latest = sample
        return sample

    def command(self, command_id: int, *params: float, label: str | None = None) -> Command:
        """Executed at once; lost (TIMEOUT) while the link is silent."""
        padded = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        now = self.world.t
        command = Command(command_id, padded, label or f"command {command_id}", sends=1, sent_at_s=now)
        if self.silent:
            command.result, command.done_at_s = CommandResult.TIMEOUT, now
            return command
        result = self.world.execute(self.index, command_id, padded)
        mav_result = result[0] if result is not None else self._transport_command(command_id, padded)
        command.mav_result, command.done_at_s = mav_result, now
        command.result = CommandResult.ACCEPTED if mav_result == ACCEPTED else CommandResult.REJECTED
        self._refresh_status()              # the autopilot's next HEARTBEAT shows the change
        return command

    def set_mode(self, main: int, sub: int = 0, label: str | None = None) -> Command:
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, label=label)

    def request_message(self, msg_id: int, label: str | None = None) -> Command:
        return self.command(M.MAV_CMD_REQUEST_MESSAGE, msg_id, label=label)

    def send_attitude_target(self, euler_rad, body_rate_flu_rad_s, thrust_norm: float,
                             sample_time_s: float | None = None) -> None:
        if self.silent:
            return
        self.counters.setpoints_sent += 1
        if self.uplink is not None:
            self.uplink.send(self.world.t, (self.world.t, tuple(euler_rad), tuple(body_rate_flu_rad_s), thrust_norm))
        else:
            self._apply_setpoint(euler_rad, body_rate_flu_rad_s, thrust_norm)

    def _apply_setpoint(self, euler_rad, body_rate_flu_rad_s, thrust_norm: float) -> None:
        self.world.autopilot.attitude_target(
            self.index, self.world.t, 0, list(frames.euler_enu_flu_to_quat_ned_frd_tuple(euler_rad)),
            frames.flu_to_frd_tuple(body_rate_flu_rad_s), thrust_norm, (0.0, 0.0, 0.0))

    @property
    def round_trip_s(self) -> float:
        """The transit of the last sample (downlink) plus that of the last setpoint (uplink) [s]:
        what the delay compensation measures (TIMESYNC's round trip on a real link); 0 unimpaired."""
        return self._downlink_transit_s + self._uplink_transit_s

    def close(self) -> None:
        """Nothing to release (the world owns the vehicles)."""

    # ---- internals -------------------------------------------------------------------------------
    def _transport_command(self, command_id: int, params) -> int:
        """What sim-plant's MAVLink side answers for the commands that are not flight commands."""
        if command_id == M.MAV_CMD_REQUEST_MESSAGE and int(params[0]) == M.MAVLINK_MSG_ID_NAMED_VALUE_INT:
            return ACCEPTED if self.world.release_ms is not None else M.MAV_RESULT_TEMPORARILY_REJECTED
        if command_id in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_SET_MESSAGE_INTERVAL):
            return ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _refresh_status(self) -> None:
        """Arming, mode and release as the autopilot's HEARTBEAT and REL_MS would say them."""
        ap, i = self.world.autopilot, self.index
        self.status.armed = bool(ap.armed[i])
        self.status.main_mode, self.status.sub_mode = ap.flight_mode(i).px4_main_sub
        self.release_ms = self.world.release_ms


class MemoryNetwork:
    """The neighbour network of one lockstep run: delivery queue, liveliness, the mission start.

    A record published at plant time t reaches each neighbour as ``impairment`` says
    (sim_plant.impairment: lost, delayed by ``delay_s`` plus jitter, held back, duplicated; one
    seeded stream for the whole network), readable from the next read on.
    """

    def __init__(self, clock, impairment: Impairment = Impairment(), *, seed: int = 0):
        self.clock = clock
        self.link = ImpairedLink(impairment, seed)     # items: (receiver id, sender id, record, is a plan)
        self.alive: set[int] = set()
        self.buses: dict[int, MemoryBus] = {}
        self.start: MissionStart | None = None
        self.silent_until_s: dict[int, float] = {}   # vehicle -> its link carries nothing until then [s]
        self.silenced = 0                             # records lost to a silent link

    def silence(self, vehicle_id: int, until_s: float) -> None:
        """Nothing to or from ``vehicle_id`` passes until plant time ``until_s`` (a radio out of
        range: its liveliness stays)."""
        self.silent_until_s[vehicle_id] = until_s

    def bus(self, vehicle_id: int, neighbour_ids, neighbour_timeout_s: float,
            plausibility: Plausibility | None = None) -> MemoryBus:
        bus = MemoryBus(self, vehicle_id, neighbour_ids, neighbour_timeout_s, plausibility)
        self.buses[vehicle_id] = bus
        self.alive.add(vehicle_id)
        return bus

    def send(self, sender_id: int, record: bytes, receivers, plan: bool = False) -> None:
        """Queue ``record`` (a state record, or with ``plan`` a plans.Plan record) to ``receivers``."""
        now = self.clock()
        silent = self.silent_until_s
        for receiver in receivers:
            if silent and (now < silent.get(sender_id, -math.inf) or now < silent.get(receiver, -math.inf)):
                self.silenced += 1
                continue
            self.link.send(now, (receiver, sender_id, record, plan))

    def deliver_due(self) -> None:
        now = self.clock()
        for _, (receiver, sender, record, plan) in self.link.due(now):
            bus = self.buses.get(receiver)
            if bus is not None and receiver in self.alive:
                if plan:
                    bus.plans.offer(sender, record)
                else:
                    bus.filter.offer(sender, record, now)


class MemoryBus:
    """One vehicle's end of a :class:`MemoryNetwork` (a :class:`~blf_companion.interfaces.NeighbourLink`)."""

    def __init__(self, network: MemoryNetwork, vehicle_id: int, neighbour_ids, neighbour_timeout_s: float,
                 plausibility: Plausibility | None = None):
        self.network, self.vehicle_id = network, vehicle_id
        self.neighbour_ids = frozenset(neighbour_ids)
        self.neighbour_timeout_s = neighbour_timeout_s
        self.filter = NeighbourFilter(self.neighbour_ids, DEFAULT_STALE_AFTER_S, plausibility)
        self.plans = PlanFilter(self.neighbour_ids, DEFAULT_STALE_AFTER_S)   # dmpc variant
        self._sequence = 0
        self._seen_alive: set[int] = set()

    def _read(self) -> None:
        self.network.deliver_due()
        alive = self.network.alive & self.neighbour_ids
        for gone in self._seen_alive - alive:        # its session ended: a new one starts afresh
            self.filter.forget(gone)
            self.plans.forget(gone)
        self._seen_alive = alive

    # ---- NeighbourLink ---------------------------------------------------------------------------
    def publish(self, sample_time, position, velocity, error, error_rate,
                flags: StatusFlags = StatusFlags.TRACKING) -> NeighbourState:
        state = NeighbourState(self.vehicle_id, self._sequence, sample_time, tuple(position), tuple(velocity),
                               tuple(error), tuple(error_rate), flags)
        self._sequence += 1
        self.filter.set_own_time(sample_time)
        if self.vehicle_id in self.network.alive:
            self.network.send(self.vehicle_id, state.encode(),
                              [j for j, bus in self.network.buses.items() if self.vehicle_id in bus.neighbour_ids])
        return state

    def publish_plan(self, record: bytes) -> None:
        """As NeighbourBus.publish_plan: an encoded plans.Plan to every vehicle that listens to us."""
        self.plans.set_own_time(plan_sample_time(record))
        if self.vehicle_id in self.network.alive:
            self.network.send(self.vehicle_id, record,
                              [j for j, bus in self.network.buses.items() if self.vehicle_id in bus.neighbour_ids],
                              plan=True)

    def latest_plans(self) -> dict[int, Plan | None]:
        self._read()
        return self.plans.latest()

    def plan_counts(self) -> dict[str, int]:
        self._read()
        return dict(self.plans.counts)

    def publish_start(self, autopilot_t0_s: float, wall_t0_s: float) -> MissionStart:
        start = MissionStart(self.vehicle_id, autopilot_t0_s, wall_t0_s)
        if self.network.start is None:
            self.network.start = start
        return start

    def wait_for_start(self, timeout_s: float) -> MissionStart | None:
        return self.network.start

    def latest(self, vehicle_id: int) -> NeighbourState | None:
        self._read()
        return self.filter.latest(vehicle_id)

    def latest_states(self) -> dict[int, NeighbourState | None]:
        self._read()
        return {j: self.filter.latest(j) for j in self.neighbour_ids}

    def alive(self, vehicle_id: int) -> bool:
        return vehicle_id in self.network.alive

    def ages(self) -> dict[int, float]:
        self._read()
        return self.filter.ages(self.network.clock())

    def lost(self) -> dict[int, LossReason]:
        self._read()
        alive = {j: j in self.network.alive for j in self.neighbour_ids}
        return lost_neighbours(self.filter.ages(self.network.clock()), alive, self.neighbour_timeout_s,
                               self.filter.faulty)

    def neighbours_ready(self) -> bool:
        self._read()
        return self.neighbour_ids <= self.network.alive and all(
            self.filter.latest(j) is not None for j in self.neighbour_ids)

    def counts(self) -> dict[str, int]:
        self._read()
        return dict(self.filter.counts, rejected_starts=0)

    def close(self) -> None:
        """This vehicle's session ends: its neighbours see its token disappear."""
        self.network.alive.discard(self.vehicle_id)
