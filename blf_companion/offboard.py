"""The offboard hand-over: the sequence that gives the vehicle to the companion (stream
setpoints → arm → optional takeoff → OFFBOARD, each confirmed from HEARTBEAT) and takes it back
(Hold, Land). Runs over any :class:`blf_companion.interfaces.AutopilotLink`.
"""
from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink

from .interfaces import AutopilotLink, Command, CommandResult
from .protocol import PX4_AUTO, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD

log = logging.getLogger("blf_companion.offboard")
M = mavlink




class OffboardState(enum.Enum):
    """Where the hand-over of the vehicle to the companion stands."""

    IDLE = "idle"
    ARMING = "arming"              # arm command sent, waiting for an armed HEARTBEAT
    TAKING_OFF = "taking off"      # NAV_TAKEOFF accepted, climbing
    STREAMING = "streaming"        # setpoints flowing, before asking for OFFBOARD
    ENGAGING = "engaging"          # OFFBOARD requested, waiting for its HEARTBEAT
    ENGAGED = "engaged"            # in OFFBOARD, armed: the companion flies
    HOLDING = "holding"            # Hold requested
    HELD = "held"                  # Hold confirmed
    LANDING = "landing"            # Land requested / landing
    LANDED = "landed"              # disarmed after landing
    FAILED = "failed"              # see ``failure``


STREAM_WARMUP_S = 0.5          # setpoints streamed this long before the OFFBOARD request (> 2 Hz)
STREAM_WARMUP_SETPOINTS = 5
CONFIRM_TIMEOUT_S = 3.0        # a HEARTBEAT must confirm an accepted arm / mode change by then
CONFIRM_REQUEST_S = 0.1        # a HEARTBEAT asked for again this often until one confirms it
OFFBOARD_REQUESTS = 3          # OFFBOARD denials tolerated (the stream may not be seen yet)
ARM_REQUESTS = 3               # arm commands sent at most while none is answered or shown (lossy links)
TAKEOFF_TOLERANCE_M = 0.1      # takeoff done within this height of the target ...
TAKEOFF_SETTLED_MPS = 0.05     # ... and this slow vertically (the join starts at rest)
TAKEOFF_TIMEOUT_S = 30.0


@dataclass
class Offboard:
    """Hands the vehicle to the companion and back; call :meth:`update` every loop iteration.

    :meth:`engage`: (no takeoff) stream → arm → OFFBOARD, or (takeoff) arm → NAV_TAKEOFF to
    ``takeoff_height_m`` above the current position → stream → OFFBOARD. ``streaming`` tells the
    companion when to send setpoints. Arm and mode changes count only once a HEARTBEAT shows
    them; one whose COMMAND_ACKs never came (a lossy link) counts too if a HEARTBEAT shows it within
    CONFIRM_TIMEOUT_S of the timeout (an unanswered arm or OFFBOARD request is asked again, as a
    denied OFFBOARD is). Once ENGAGED, leaving OFFBOARD or disarming (autopilot fail-safe, pilot) is FAILED.
    :meth:`hold` / :meth:`land` take the vehicle back (Hold confirmed from HEARTBEAT; Land
    ends LANDED on the disarm).
    """

    link: AutopilotLink
    clock: Callable[[], float] = time.monotonic
    state: OffboardState = OffboardState.IDLE
    failure: str = ""
    """why the state is FAILED"""
    streaming: bool = False
    """the companion should stream setpoints now"""
    takeoff_target_z_m: float = math.nan
    """[m; ENU z] height the takeoff climbs to"""
    _since_s: float = 0.0
    _command: Command | None = None
    _offboard_requests: int = 0
    _arm_requests: int = 0
    _stream_started_s: float = 0.0
    _setpoints_at_stream_start: int = 0
    _takeoff_height_m: float | None = None
    _confirm_request: Command | None = None   # the last HEARTBEAT request made in this state
    _confirm_request_s: float = -math.inf
    _unanswered: tuple[Command, float] | None = None   # (a command that timed out, when it was seen to)
    _shown_unanswered: Command | None = None           # ... and a HEARTBEAT showed it took effect
    _heartbeats_before_release: int = -1               # HEARTBEATs seen when REL_MS showed OFFBOARD

    def engage(self, takeoff_height_m: float | None = None) -> None:
        """Start the hand-over (from IDLE)."""
        self._takeoff_height_m = takeoff_height_m
        if takeoff_height_m is None:
            self._start_streaming()
        else:
            self._arm()

    def hold(self) -> Command:
        """Give the vehicle to the autopilot's Hold (PX4 AUTO.LOITER); returns the command."""
        self.streaming = False
        self._command = self.link.set_mode(PX4_AUTO, PX4_AUTO_LOITER, "hold")
        self._enter(OffboardState.HOLDING)
        return self._command

    def land(self) -> Command:
        """Land where the vehicle is (PX4 AUTO.LAND); returns the command."""
        self.streaming = False
        self._command = self.link.set_mode(PX4_AUTO, PX4_AUTO_LAND, "land")
        self._enter(OffboardState.LANDING)
        return self._command

    @property
    def handed_back(self) -> bool:
        """The autopilot flies the vehicle by itself (Hold/Land confirmed, or landed)."""
        return self.state in (OffboardState.HELD, OffboardState.LANDED)

    def update(self) -> OffboardState:
        """Advance on the link's latest status; returns the state."""
        status, now = self.link.status, self.clock()
        age = now - self._since_s
        state = self.state
        command = self._command
        if (state in (OffboardState.ARMING, OffboardState.ENGAGING, OffboardState.HOLDING) and command.accepted
                and (self._confirm_request is None or (self._confirm_request.done
                                                      and now - self._confirm_request_s >= CONFIRM_REQUEST_S))):
            # Ask for a HEARTBEAT now rather than waiting up to 1 s for the periodic one, and again
            # every CONFIRM_REQUEST_S while none shows the change (a lossy link loses answers).
            self._confirm_request_s = now
            self._confirm_request = self.link.request_message(M.MAVLINK_MSG_ID_HEARTBEAT, "request heartbeat")
        if state is OffboardState.ARMING:
            accepted = self._accepted(command, status.armed, now)
            if command.done and not accepted and not self.awaiting_heartbeat(command, now):
                if command.result is CommandResult.TIMEOUT and self._arm_requests < ARM_REQUESTS:
                    log.info("arm: unanswered and not shown (%d/%d): asking again", self._arm_requests, ARM_REQUESTS)
                    self._arm()
                else:
                    self._fail(f"arm {command.result.value} (MAV_RESULT {command.mav_result})")
            elif accepted and status.armed:
                if self._takeoff_height_m is None:
                    self._request_offboard()
                else:
                    self._take_off()
            elif accepted and age > CONFIRM_TIMEOUT_S:
                self._fail("arm accepted but no HEARTBEAT shows the vehicle armed")
        elif state is OffboardState.TAKING_OFF:
            sample = self.link.latest
            if command.done and not command.accepted:
                self._fail(f"takeoff {command.result.value} (MAV_RESULT {command.mav_result})")
            elif (sample is not None and abs(sample.position_m[2] - self.takeoff_target_z_m) < TAKEOFF_TOLERANCE_M
                  and abs(sample.velocity_mps[2]) < TAKEOFF_SETTLED_MPS):
                log.info("takeoff complete at z = %.2f m", sample.position_m[2])
                self._start_streaming()
            elif age > TAKEOFF_TIMEOUT_S:
                self._fail(f"takeoff did not reach z = {self.takeoff_target_z_m:.2f} m "
                           f"within {TAKEOFF_TIMEOUT_S:g} s")
        elif state is OffboardState.STREAMING:
            sent = self.link.counters.setpoints_sent - self._setpoints_at_stream_start
            if age >= STREAM_WARMUP_S and sent >= STREAM_WARMUP_SETPOINTS:
                if status.armed:
                    self._request_offboard()
                else:
                    self._arm()
        elif state is OffboardState.ENGAGING:
            engaged = status.in_mode(PX4_OFFBOARD) and status.armed
            accepted = self._accepted(command, engaged, now)
            if self.link.release_ms is not None and not engaged:
                # sim_plant releases the fleet (REL_MS) only once every vehicle is armed and in
                # OFFBOARD: that shows it before a HEARTBEAT can (a lossy, slow link delays those
                # by up to a second, and the mission runs meanwhile). HEARTBEATs from before it
                # are stale: ENGAGED checks the mode from the next one on.
                log.info("OFFBOARD shown by the autopilot's release (REL_MS): the companion flies the vehicle")
                self._heartbeats_before_release = status.heartbeats
                self._enter(OffboardState.ENGAGED)
            elif command.done and not accepted and not self.awaiting_heartbeat(command, now):
                if self._offboard_requests < OFFBOARD_REQUESTS and command.result in (CommandResult.REJECTED,
                                                                                     CommandResult.TIMEOUT):
                    log.info("OFFBOARD %s (%d/%d): streaming on and asking again", command.result.value,
                             self._offboard_requests, OFFBOARD_REQUESTS)
                    self._start_streaming()
                else:
                    self._fail(f"OFFBOARD {command.result.value} (MAV_RESULT {command.mav_result})")
            elif accepted and engaged:
                log.info("OFFBOARD confirmed by heartbeat: the companion flies the vehicle")
                self._enter(OffboardState.ENGAGED)
            elif accepted and age > CONFIRM_TIMEOUT_S:
                self._fail("OFFBOARD accepted but no HEARTBEAT shows it")
        elif state is OffboardState.ENGAGED:
            if status.heartbeats > self._heartbeats_before_release and (
                    not status.armed or not status.in_mode(PX4_OFFBOARD)):
                self._fail(f"the autopilot left OFFBOARD ({'armed' if status.armed else 'disarmed'}, "
                           f"mode {status.mode_name})")
        elif state is OffboardState.HOLDING:
            held = status.in_mode(PX4_AUTO, PX4_AUTO_LOITER)
            accepted = self._accepted(command, held, now)
            if command.done and not accepted and not self.awaiting_heartbeat(command, now):
                self._fail(f"hold {command.result.value} (MAV_RESULT {command.mav_result})")
            elif accepted and held:
                log.info("Hold confirmed by heartbeat")
                self._enter(OffboardState.HELD)
            elif accepted and age > CONFIRM_TIMEOUT_S:
                self._fail("hold accepted but no HEARTBEAT shows it")
        elif state is OffboardState.LANDING:
            accepted = self._accepted(command, status.in_mode(PX4_AUTO, PX4_AUTO_LAND) or not status.armed, now)
            if command.done and not accepted and not self.awaiting_heartbeat(command, now):
                self._fail(f"land {command.result.value} (MAV_RESULT {command.mav_result})")
            elif accepted and not status.armed:
                log.info("landed and disarmed")
                self._enter(OffboardState.LANDED)
        return self.state

    def confirmed_without_ack(self, command: Command) -> bool:
        """``command`` got no COMMAND_ACK but a HEARTBEAT showed it took effect (:meth:`_accepted`)."""
        return self._shown_unanswered is command

    def awaiting_heartbeat(self, command: Command, now: float | None = None) -> bool:
        """``command`` timed out and is still within its wait for a HEARTBEAT to show it
        (:meth:`_accepted`); ``now`` [s; this clock] defaults to the clock's."""
        if command.result is not CommandResult.TIMEOUT or self._shown_unanswered is command:
            return False
        if self._unanswered is None or self._unanswered[0] is not command:
            return True                  # not looked at by update() yet
        return (self.clock() if now is None else now) - self._unanswered[1] <= CONFIRM_TIMEOUT_S

    def _accepted(self, command: Command, shown: bool, now: float) -> bool:
        """Whether ``command`` counts as accepted: its COMMAND_ACK said so, or a HEARTBEAT
        ``shown`` what it asked for while no answer had come yet (its retries pending), or none
        came (TIMEOUT: a lossy link lost the command or every answer to it) and within
        CONFIRM_TIMEOUT_S of the timeout a HEARTBEAT showed it (the change happened all the same; a
        HEARTBEAT is requested at the timeout). Once shown, it stays accepted."""
        if command.accepted or self._shown_unanswered is command:
            return True
        if shown and not command.done:
            # Seen before any answer (the ACK lost, its retry pending): the change happened. Waiting
            # for the retry's ACK once flew a vehicle 0.4 s of a released mission on held setpoints.
            log.info("%s: shown by heartbeat before its COMMAND_ACK", command.label)
            self._shown_unanswered = command
            return True
        if command.result is not CommandResult.TIMEOUT:
            return False
        if self._unanswered is None or self._unanswered[0] is not command:
            self._unanswered = (command, now)
            log.info("%s: no COMMAND_ACK; waiting up to %g s for a HEARTBEAT to show whether it took effect",
                     command.label, CONFIRM_TIMEOUT_S)
            self.link.request_message(M.MAVLINK_MSG_ID_HEARTBEAT, "request heartbeat")
        if shown and now - self._unanswered[1] <= CONFIRM_TIMEOUT_S:
            log.info("%s: confirmed by heartbeat (its COMMAND_ACKs were lost)", command.label)
            self._shown_unanswered = command
            return True
        return False

    # ---- transitions ------------------------------------------------------------------------
    def _enter(self, state: OffboardState) -> None:
        if state is not self.state:
            log.info("offboard: %s -> %s", self.state.value, state.value)
        self.state, self._since_s = state, self.clock()
        self._confirm_request = None

    def _fail(self, why: str) -> None:
        self.failure = why
        self.streaming = False
        log.error("offboard: %s", why)
        self._enter(OffboardState.FAILED)

    def _arm(self) -> None:
        self._arm_requests += 1
        self._command = self.link.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, label="arm")
        self._enter(OffboardState.ARMING)

    def _take_off(self) -> None:
        sample, status = self.link.latest, self.link.status
        if sample is None or not math.isfinite(status.altitude_amsl_m):
            self._fail("takeoff needs position and GLOBAL_POSITION_INT altitude telemetry")
            return
        self.takeoff_target_z_m = sample.position_m[2] + self._takeoff_height_m
        target_amsl = status.altitude_amsl_m + self._takeoff_height_m
        self._command = self.link.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                          target_amsl, label=f"takeoff to {target_amsl:.2f} m AMSL")
        self._enter(OffboardState.TAKING_OFF)

    def _start_streaming(self) -> None:
        self.streaming = True
        self._setpoints_at_stream_start = self.link.counters.setpoints_sent
        self._enter(OffboardState.STREAMING)

    def _request_offboard(self) -> None:
        self._offboard_requests += 1
        self.streaming = True
        self._command = self.link.set_mode(PX4_OFFBOARD, 0, "OFFBOARD")
        self._enter(OffboardState.ENGAGING)
