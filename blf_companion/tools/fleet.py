"""``blf-fleet run``: one command flies a whole fleet through the SITL (or external autopilots).

It starts, in this order, each as its own process with its log in the run folder:

1. the Zenoh side: for up to ``MESH_MAX_VEHICLES`` vehicles every companion listens on its own
   loopback endpoint and connects to the others (a full mesh of peers); larger fleets get a Zenoh
   router process (``blf_companion.tools.router``) that every companion joins as a client;
2. ``sim-plant --config MISSION`` (unless the mission's ``autopilots`` is ``external``);
3. one ``blf-companion`` per vehicle.

While they fly it shows a live status built from the vehicles' own Zenoh state records (phase,
position error, smallest barrier margin, state age, neighbours heard), and stops everything
cleanly at the end or on Ctrl-C: companions first (they hold or land, flush their logs and exit),
then the plant, then the router; a child that does not stop in time is killed, and children are
tied to this process (PR_SET_PDEATHSIG) so none outlives it (the plant by at most 3 s: it runs
until the companions' Holds are confirmed, see sim_plant.cli).  run.json is written before the
first child starts and refreshed every second (status "running", progress, the children's
pids), so a killed launcher leaves a folder ``blf-fleet report`` reads.  Then it writes the final
run.json and the report (plus, by default, the offline simulation of the same file in ``variants/offline`` for
comparison).  Exit status: 0 when every companion completed the mission, 1 otherwise, 2 for bad
input, 130 when interrupted.
"""
from __future__ import annotations

import ctypes
import functools
import json
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
import zenoh

from .. import assembly
from ..bus import BusConfig, NeighbourState, StatusFlags, build_zenoh_config, state_key
from ..flight import EXIT_FAILED, EXIT_OK, NEVER_FLEW_EXITS
from ..mission import FaultKind, Mission
from ..neighbours import DecodeError
from ..protocol import COMPANION_PORT_BASE, GCS_PORT
from ..record_seal import RecordSeal, load_fleet_key, new_key_file
from ..runlog import (CONFIG_FILE, EventKind, FlightStatus, controller_log_path, figure, fleet_outcome,
                      last_logged_time, live_events, make_event, read_json_or_none, write_run_info)
from . import netns

MESH_MAX_VEHICLES = 5          # above this, a router instead of a full mesh of peers
STOP_GRACE_S = 20.0            # wall time a companion gets to hold/land and exit after SIGINT
STATUS_PERIOD_S = 1.0          # live status refresh [s; wall]
ROUTER_START_TIMEOUT_S = 15.0  # the router must accept connections within this [s; wall]
EXIT_INTERRUPTED = 130
KEY_FILE = "fleet.key"          # the run's key in the run folder (mode 0600)


class PortsTaken(RuntimeError):
    """A port the fleet needs is bound by another process (another fleet on the same
    --port-base?): nothing has been started."""


def taken_udp_ports(ports) -> list[int]:
    """Which of ``ports`` cannot be bound on 127.0.0.1 right now (UDP, exclusively)."""
    taken = []
    for port in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                taken.append(port)
    return taken


def gcs_port(port_base: int, vehicles: int) -> int:
    """The ground station port the plant streams to: PX4's 14550 beside the default base (i.e.
    port_base + 10, free while the fleet has at most 10 companion ports), else just above the
    plant's listen ports. Moves with --port-base, so two fleets never share one."""
    if vehicles <= GCS_PORT - COMPANION_PORT_BASE:
        return port_base + GCS_PORT - COMPANION_PORT_BASE
    return _plant_listen_base(port_base, vehicles) + vehicles


def _plant_listen_base(port_base: int, vehicles: int) -> int:
    # PX4 SITL layout: companions on port_base+i, the plant on port_base+40+i (above 40
    # vehicles the two ranges would overlap, so the plant's moves up).
    return port_base + max(40, vehicles)


def free_tcp_ports(count: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """``count`` distinct TCP (or, with ``kind`` SOCK_DGRAM, UDP) ports on 127.0.0.1 that were
    free a moment ago."""
    sockets = [socket.socket(socket.AF_INET, kind) for _ in range(count)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _die_with_parent(sig: int = signal.SIGTERM) -> None:
    """In the child, before exec: get ``sig`` if the launcher dies (Linux), so nothing is orphaned."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, sig)   # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass(eq=False)
class Child:
    """One child process with its output in ``log_path``."""

    name: str
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None
    gid: int | None = None
    """group id to run with (None: the launcher's); kernel-level neighbour loss tells the
    companions' packets apart by it (netns.vehicle_gid)"""
    death_signal: int = signal.SIGTERM
    """what the child gets when the launcher dies (the plant: SIGUSR1, it outlives the launcher
    until the companions' Holds are confirmed)"""

    def start(self) -> None:
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True,
                                            preexec_fn=functools.partial(_die_with_parent, self.death_signal),
                                            group=self.gid)

    @property
    def returncode(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def signal(self, sig: int) -> None:
        """Send ``sig`` if the child is still running."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(sig)

    def wait_or_kill(self, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for the child to exit, then kill it; returns the exit code."""
        if self.process is None:
            return None
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        return self.process.returncode


@dataclass
class FleetPlan:
    """Every process of a fleet run, and how the launcher itself joins the bus."""

    router: Child | None
    plant: Child | None
    companions: dict[int, Child]
    """vehicle id -> the process flying it (vehicles may share one)"""
    watch_bus: BusConfig
    router_port: int | None = None
    """the router's TCP port on 127.0.0.1 (None: a mesh of peers)"""
    network: dict = field(default_factory=dict)
    """what binds which UDP port on 127.0.0.1: {"companions": {id: port}, "plant": {id: port}},
    plus "gcs" (the port the plant streams to), "zenoh" (id or "router" -> the endpoint of the Zenoh
    session) and, with a multi-link transport, "zenoh_records" (id -> the records' endpoint)"""


    @property
    def companion_processes(self) -> list[Child]:
        """Each companion process once, in vehicle order."""
        return list(dict.fromkeys(self.companions.values()))


class FleetStartError(RuntimeError):
    """A part of the fleet did not come up; nothing has flown."""


def _wait_for_router(plan: FleetPlan, timeout_s: float = ROUTER_START_TIMEOUT_S) -> None:
    """Return once the router accepts TCP connections (companions in client mode cannot open
    their sessions before that); raise FleetStartError if it exits or the timeout passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection(("127.0.0.1", plan.router_port), timeout=0.5).close()
            return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise FleetStartError(f"the Zenoh router did not accept connections within {timeout_s:g} s")
        try:                                  # between two tries, watch the router for an early exit
            code = plan.router.process.wait(0.05)
            raise FleetStartError(f"the Zenoh router exited with {code} (see router.log)")
        except subprocess.TimeoutExpired:
            pass


ZENOH_TRANSPORTS = {
    # --zenoh-transport -> the links from one vehicle to each other: (protocol, endpoint metadata)
    "tcp": (("tcp", ""),),
    "udp": (("udp", ""),),
    "tcp+udp": (("tcp", "?rel=1"), ("udp", "?rel=0")),
}
"""Zenoh's links between the vehicles (see ``blf-fleet run --help``). "tcp+udp" is Zenoh's
multi-link transport: each message takes the link of its reliability (bus.links_per_peer), so
declarations, liveliness, queries and the mission start go over TCP and the neighbour records
(published best effort) over UDP."""
MULTILINK_CONFIG_FILE = "zenoh_multilink.json5"
MULTILINK_ZENOH_CONFIG = {
    # The companions' Zenoh config with a multi-link transport (the run folder's
    # MULTILINK_CONFIG_FILE). A message takes any link when none of its reliability is up, so
    # until a vehicle's UDP links are up its records go over TCP: a vehicle that connects before
    # its neighbour listens retries after 0.1 s, not Zenoh's 1 s doubling to 4 s.
    "connect": {"retry": {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}},   # [ms]
    "scouting": {"multicast": {"enabled": False}},   # explicit loopback endpoints only
}


def transport_refusal(transport: str, mission: Mission) -> str | None:
    """Why ``--zenoh-transport transport`` cannot carry ``mission``'s fleet (one line), or None.
    A multi-link transport needs the mesh of peers (the router's clients hold one link) and
    gives the companions its own Zenoh config (MULTILINK_ZENOH_CONFIG), which must not replace
    a vehicle's (TLS, authentication, access control)."""
    if len(ZENOH_TRANSPORTS[transport]) == 1:
        return None
    if len(mission.vehicles) > MESH_MAX_VEHICLES:
        return (f"--zenoh-transport {transport} needs the mesh of peers (at most {MESH_MAX_VEHICLES} "
                f"vehicles; {len(mission.vehicles)} fly behind a router)")
    configured = [v.id for v in mission.vehicles if v.zenoh.config_file]
    if configured:
        return (f"--zenoh-transport {transport} brings its own Zenoh config; vehicle "
                f"{configured[0]} has zenoh.config_file set")
    return None


def plan_fleet(mission: Mission, mission_path: Path, run_dir: Path, *, speed: float,
               port_base: int, vehicles_per_process: int = 1, key_file: Path | None = None,
               transport: str = "tcp", gcs: bool = True) -> FleetPlan:
    """The processes of a run: Zenoh layout, the plant (SITL missions) and the companions (one
    process per vehicle; with a router, up to ``vehicles_per_process`` vehicles per process).
    ``key_file``: the run's key, signing MAVLink (plant and companions) and authenticating the
    neighbour records (None: unsigned). ``transport``: Zenoh's links on 127.0.0.1, a key of
    ZENOH_TRANSPORTS (a multi-link one only for the mesh: see transport_refusal)."""
    python = sys.executable
    ids = mission.vehicle_ids
    links = ZENOH_TRANSPORTS[transport]
    ports = {protocol: free_tcp_ports(len(ids) + 1, socket.SOCK_DGRAM if protocol == "udp" else socket.SOCK_STREAM)
             for protocol, _ in links}
    session_protocol = links[0][0]
    router = None
    if len(ids) > MESH_MAX_VEHICLES:
        router_endpoint = f"{session_protocol}/127.0.0.1:{ports[session_protocol][-1]}"
        router = Child("router", [python, "-m", "blf_companion.tools.router", "--listen", router_endpoint],
                       run_dir / "router.log")
        zenoh_args = {vid: ["--zenoh-connect", router_endpoint, "--zenoh-mode", "client"] for vid in ids}
        watch = BusConfig(connect=[router_endpoint], mode="client")
        network: dict = {"zenoh": {"router": router_endpoint}}
    else:
        endpoints = {vid: [f"{protocol}/127.0.0.1:{ports[protocol][k]}{tag}" for protocol, tag in links]
                     for k, vid in enumerate(ids)}
        zenoh_args = {vid: [a for e in endpoints[vid] for a in ("--zenoh-listen", e)]
                      + [a for j in ids if j != vid for e in endpoints[j] for a in ("--zenoh-connect", e)]
                      for vid in ids}
        # The launcher only asks (queries: reliable), so it joins over the session's link alone.
        watch = BusConfig(connect=[e[0] for e in endpoints.values()], mode="peer")
        network = {"zenoh": {vid: e[0] for vid, e in endpoints.items()}}
        if len(links) > 1:
            network["zenoh_records"] = {vid: e[1] for vid, e in endpoints.items()}
            config_file = run_dir / MULTILINK_CONFIG_FILE
            config_file.write_text(json.dumps(MULTILINK_ZENOH_CONFIG, indent=2) + "\n")
            zenoh_args = {vid: [*a, "--zenoh-config", str(config_file)] for vid, a in zenoh_args.items()}
    key_args = [] if key_file is None else ["--signing-key-file", str(key_file)]
    plant = None
    urls = {v.id: v.autopilot_url for v in mission.vehicles}
    if mission.autopilots == "sitl":
        listen_base = _plant_listen_base(port_base, len(ids))
        plant = Child("plant", [python, "-m", "sim_plant.cli", "--config", str(mission_path),
                                "--speed", repr(speed), "--companion-port-base", str(port_base),
                                "--listen-port-base", str(listen_base),
                                "--gcs-port", str(gcs_port(port_base, len(ids)) if gcs else 0), "--log-dir", str(run_dir),
                                *key_args],
                      run_dir / "plant.log", death_signal=signal.SIGUSR1)
        urls = {vid: f"udpin:127.0.0.1:{port_base + i}" for i, vid in enumerate(ids)}
        network.update(companions={vid: port_base + i for i, vid in enumerate(ids)},
                         plant={vid: listen_base + i for i, vid in enumerate(ids)},
                         gcs=gcs_port(port_base, len(ids)) if gcs else None)
    if key_file is not None:
        key_args += ["--fleet-key-file", str(key_file)]
    per_process = vehicles_per_process if router is not None else 1
    companions = {}
    for k in range(0, len(ids), per_process):
        group = ids[k:k + per_process]
        name = f"companion {group[0]}" if len(group) == 1 else f"companions {group[0]}-{group[-1]}"
        vehicle_args = [a for vid in group for a in ("--vehicle", str(vid))]
        url_args = ["--autopilot-url", urls[group[0]]] if len(group) == 1 else \
            [a for vid in group for a in ("--autopilot-url", f"{vid}={urls[vid]}")]
        child = Child(name, [python, "-m", "blf_companion.companion_cli", "--config", str(mission_path),
                             *vehicle_args, *url_args, "--log-dir", str(run_dir), *zenoh_args[group[0]],
                             *key_args],
                      run_dir / f"{name.replace(' ', '_')}.out")
        companions.update(dict.fromkeys(group, child))
    return FleetPlan(router, plant, companions, watch, router_port=ports[session_protocol][-1] if router else None,
                     network=network)


@dataclass
class VehicleView:
    """What the launcher last heard from one vehicle."""

    state: NeighbourState | None = None
    received_wall_s: float = math.nan


@dataclass
class StatusBoard:
    """Live fleet status from the vehicles' Zenoh state records (queried once per refresh)."""

    mission: Mission
    seal: RecordSeal | None = None
    """the fleet key's seal: only authentic records are shown (None: unauthenticated fleet)"""
    views: dict[int, VehicleView] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self):
        self.views = {vid: VehicleView() for vid in self.mission.vehicle_ids}

    def on_sample(self, sample: zenoh.Sample) -> None:
        payload = bytes(sample.payload)
        try:
            if self.seal is not None:
                payload = self.seal.verify(str(sample.key_expr), payload, NeighbourState.SIZE)
            state = NeighbourState.decode(payload)
        except DecodeError:
            return
        with self.lock:
            view = self.views.get(state.vehicle_id)
            if view is not None and (view.state is None or state.sequence > view.state.sequence):
                view.state, view.received_wall_s = state, time.monotonic()

    def read(self, replies) -> None:
        """Take every record waiting in ``replies`` (the channel of a zenoh query)."""
        while True:
            try:
                reply = replies.try_recv()
            except zenoh.ZError:                 # the query has ended and every reply was read
                return
            if reply is None:
                return
            if reply.ok is not None:
                self.on_sample(reply.ok)

    def mission_time(self) -> float:
        """Latest mission time any vehicle reported [s] (0 before the first record)."""
        with self.lock:
            times = [v.state.sample_time for v in self.views.values() if v.state is not None]
        return max(times, default=0.0)

    def progress(self) -> dict:
        """run.json ``progress``: the latest mission time [s], each vehicle's phase (as the live
        status shows it; "starting" before its first record) and the wall time of this update [s; UNIX]."""
        with self.lock:
            phases = {str(vid): "starting" if v.state is None else _phase(v.state) for vid, v in self.views.items()}
        return {"mission_time_s": min(self.mission_time(), self.mission.duration_s), "vehicles": phases,
                "updated_unix_s": time.time()}

    def margins(self) -> dict[int, float]:
        """Smallest (Ω − d)/Ω per tracking vehicle over its tracking barriers and its pair
        barriers with tracking neighbours (position axes). A vehicle taking off, holding or
        landing flies no barrier (its error is against a reference it does not follow): none."""
        axes = [self.mission.controller.axes[a] for a in ("x", "y", "z")]
        with self.lock:
            errors = {vid: v.state.error for vid, v in self.views.items()
                      if v.state is not None and _tracking(v.state)}
        margins = {vid: min((ax.omega_track_m - abs(e[k])) / ax.omega_track_m for k, ax in enumerate(axes))
                   for vid, e in errors.items()}
        for i, j in self.mission.edges:
            if i in errors and j in errors:
                pair = min((ax.omega_pair_m - abs(errors[i][k] - errors[j][k])) / ax.omega_pair_m
                           for k, ax in enumerate(axes))
                margins[i], margins[j] = min(margins[i], pair), min(margins[j], pair)
        return margins

    def lines(self, plan: FleetPlan, stale_after_s: float) -> list[str]:
        now = time.monotonic()
        margins = self.margins()
        duration = self.mission.duration_s
        rows = [f"{'vehicle':>7} {'phase':<10} {'|e| [m]':>9} {'margin':>7} {'state age':>10} "
                f"{'neighbours':>10}  process"]
        t_max = -math.inf
        with self.lock:
            for vid, view in self.views.items():
                child = plan.companions[vid]
                rc = child.returncode
                process = "running" if rc is None else f"exited {rc}"
                if view.state is None:
                    rows.append(f"{vid:>7} {'starting':<10} {'-':>9} {'-':>7} {'-':>10} {'-':>10}  {process}")
                    continue
                s = view.state
                t_max = max(t_max, s.sample_time)
                age = now - view.received_wall_s
                heard = sum(1 for j in self.mission.neighbours(vid)
                            if self.views[j].state is not None and now - self.views[j].received_wall_s < stale_after_s)
                err, margin = ((f"{math.sqrt(sum(e * e for e in s.error)):9.4f}", f"{margins[vid]:7.3f}")
                               if vid in margins else (f"{'-':>9}", f"{'-':>7}"))
                rows.append(f"{vid:>7} {_phase(s):<10} {err} {margin} "
                            f"{age * 1e3:8.0f}ms {heard:>4}/{len(self.mission.neighbours(vid)):<5}  {process}")
        clock = min(max(t_max, 0.0), duration)          # past the end, vehicles land: the mission is over
        rows.append(f"mission time {clock:6.1f} / {duration:g} s  [{'#' * int(clock / duration * 30):<30}]")
        return rows


def _tracking(state: NeighbourState) -> bool:
    """The vehicle flies the formation law (started, neither holding nor landing)."""
    return bool(state.flags & StatusFlags.TRACKING) and not state.flags & (StatusFlags.HOLD | StatusFlags.LANDING)


def _phase(state: NeighbourState) -> str:
    """What a vehicle is doing, from its record: BREACH only while it tracks (a vehicle taking
    off, holding or landing computes errors against a reference it does not fly)."""
    flags = state.flags
    if flags & StatusFlags.LANDING:
        return "landing"
    if flags & StatusFlags.HOLD:
        return "hold" if state.sample_time > 0.0 else "ready"
    if flags & StatusFlags.TRACKING:
        return "BREACH" if flags & StatusFlags.BREACH else "tracking"
    return "engaging"


def _show(lines: list[str], previous: int, tty: bool) -> int:
    """Print the status block (in place on a terminal); returns how many lines it took."""
    if tty and previous:
        sys.stdout.write(f"\x1b[{previous}F\x1b[J")
    sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()
    return len(lines)


def _wall_budget_s(mission: Mission, speed: float) -> float:
    """Upper bound on a run's wall time: the companions' own timeouts plus the mission, scaled."""
    c = mission.companion
    mission_s = mission.duration_s + c.join_s + c.land_timeout_s + 30.0
    return c.connect_timeout_s + c.fleet_timeout_s + mission_s / speed + STOP_GRACE_S


def run_key(run_dir: Path, key_file: Path | None, unsigned: bool) -> Path | None:
    """The key file a run signs with: ``key_file`` if given, else a fresh one in the run folder
    (mode 0600); None with ``unsigned`` (said loudly). Raises SigningKeyError for a bad file."""
    if unsigned:
        print("warning: --unsigned: MAVLink and the neighbour records are NOT authenticated; any "
              "process on this machine can command the vehicles and forge their neighbours' states",
              file=sys.stderr)
        return None
    if key_file is not None:
        load_fleet_key(key_file)              # fails here, before anything starts, if unreadable
        return key_file.resolve()
    path = run_dir / KEY_FILE
    path.unlink(missing_ok=True)              # a re-used run folder gets a new key
    new_key_file(path)
    return path.resolve()


def run_fleet(mission: Mission, mission_path: Path, run_dir: Path, *, speed: float = 1.0,
              port_base: int = COMPANION_PORT_BASE, compare_offline: bool = True, quiet: bool = False,
              vehicles_per_process: int = 1, key_file: Path | None = None, unsigned: bool = False,
              transport: str = "tcp", neighbour_loss_kernel: float | None = None, gcs: bool = True) -> int:
    """Fly ``mission`` with real processes; write the run folder and the report; return the exit status.

    Signed by default: MAVLink and the neighbour records use ``key_file``, else a fresh per-run
    key (see run_key). Raises PortsTaken, before starting anything, if a UDP port the fleet
    binds is in use. ``transport``: Zenoh's links ("tcp" or "udp"). ``neighbour_loss_kernel``
    (a probability; needs root and nft, see netns.unavailable): the fleet flies in a private
    network namespace where the kernel drops each vehicle's Zenoh packets with it (netns)."""
    from .report import REAL_TIME_TOLERANCE, write_report
    from .simulate import simulate

    run_dir.mkdir(parents=True, exist_ok=True)
    key_path = run_key(run_dir, key_file, unsigned)
    if neighbour_loss_kernel is not None:
        netns.enter_private_network()        # before any socket: every child is born in it
    plan = plan_fleet(mission, mission_path.resolve(), run_dir.resolve(), speed=speed, port_base=port_base,
                      vehicles_per_process=vehicles_per_process, key_file=key_path, transport=transport, gcs=gcs)
    kernel_loss = None if neighbour_loss_kernel is None else impair_neighbours(plan, neighbour_loss_kernel)
    bound = [*plan.network.get("companions", {}).values(), *plan.network.get("plant", {}).values()]
    taken = taken_udp_ports(bound)
    if taken:
        raise PortsTaken(f"UDP port{'s' if len(taken) > 1 else ''} {', '.join(map(str, taken))} on 127.0.0.1 "
                         f"already in use (another fleet on --port-base {port_base}?); nothing was started")
    (run_dir / CONFIG_FILE).write_text(yaml.safe_dump(mission.raw, sort_keys=False))
    events: list = []

    def note_run(status: str, progress: dict | None = None) -> None:
        """run.json as it stands (fail-soft: a full disk leaves the last one written)."""
        write_run_info(run_dir, {**assembly.run_info(mission, mode="sitl", variant=mission.controller.variant,
                                                     status=status, events=events),
                                 "network": plan.network, "signed": key_path is not None,
                                 "processes": {c.name: c.process.pid for c in children if c.process is not None},
                                 **({"progress": progress} if progress else {}),
                                 **({"neighbour_loss_kernel": {**kernel_loss, "packets": netns.counters()}}
                                    if kernel_loss else {})}, fail_soft=True)

    children = [c for c in (plan.router, plan.plant) if c is not None] + plan.companion_processes
    note_run(FlightStatus.RUNNING.value)
    seal = RecordSeal(load_fleet_key(key_path)) if key_path is not None else None
    board = StatusBoard(mission, seal)
    kills = CompanionKills(mission, plan, events, speed)
    interrupted = False
    tty = sys.stdout.isatty() and not quiet
    session = None
    try:
        for child in children:
            child.start()
            if child is plan.router:
                _wait_for_router(plan)
        session = zenoh.open(build_zenoh_config(plan.watch_bus))
        deadline = time.monotonic() + _wall_budget_s(mission, speed)
        shown, next_line, replies, asked_unix_s = 0, 0.0, None, math.nan
        while True:
            # Once per refresh, ask every vehicle for its latest record (answers arrive while we
            # wait below): a 50-vehicle fleet publishes 5000 records a second, none of them for us.
            if replies is not None:
                board.read(replies)
                kills.schedule(asked_unix_s, board.mission_time())
            asked_unix_s = time.time()
            replies = session.get(state_key(mission.fleet, "*"), zenoh.handlers.FifoChannel(4 * len(plan.companions)),
                                  target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                                  timeout=STATUS_PERIOD_S)
            running = [c for c in plan.companion_processes if c.returncode is None]
            if not running:
                break
            gave_up = [c for c in plan.companion_processes if c.returncode in NEVER_FLEW_EXITS]
            if gave_up and running:           # it never commanded its vehicle: the fleet cannot fly as planned
                events.append(make_event(board.mission_time(), EventKind.ABORTED, None,
                                         f"{gave_up[0].name} exited {gave_up[0].returncode} without flying "
                                         "(see its log): the others are stopped"))
                break
            if plan.plant is not None and plan.plant.returncode is not None:
                events.append(make_event(board.mission_time(), EventKind.ABORTED, None,
                                         f"sim-plant exited with {plan.plant.returncode} (see plant.log)"))
                break
            if time.monotonic() > deadline:
                events.append(make_event(board.mission_time(), EventKind.ABORTED, None,
                                         "the run exceeded its wall-time budget"))
                break
            note_run(FlightStatus.RUNNING.value, board.progress())   # once per refresh: a killed launcher
            now = time.monotonic()                                  # leaves a readable folder
            if not quiet and (tty or now >= next_line):
                shown = _show(board.lines(plan, mission.companion.neighbour_timeout_s * 5), shown, tty)
                next_line = now + 10.0
            try:                                 # wait for a companion to end, refreshing the display
                running[0].process.wait(STATUS_PERIOD_S)
            except subprocess.TimeoutExpired:
                pass
    except FleetStartError as error:
        events.append(make_event(0.0, EventKind.ABORTED, None, str(error)))
    except KeyboardInterrupt:
        interrupted = True
        events.append(make_event(board.mission_time(), EventKind.ABORTED, None,
                                 "interrupted (Ctrl-C): companions told to stop"))
    finally:
        kills.cancel()
        # Every companion at once: one that stops first would look like a lost neighbour
        # (holding) to the others and turn their clean stop into a fail-safe.
        for child in plan.companion_processes:
            child.signal(signal.SIGINT)
        for child in plan.companion_processes:
            child.wait_or_kill(STOP_GRACE_S)
        for child in (plan.plant, plan.router):
            if child is not None:
                child.signal(signal.SIGTERM)
                child.wait_or_kill(10.0)
        if session is not None:
            session.close()
    status = _fleet_status(plan, run_dir, events)
    note_run(status, board.progress())
    if compare_offline:
        simulate(mission, run_dir / "variants" / "offline")
    metrics = write_report(run_dir)
    for name, why in metrics["unwritten"].items():
        print(f"blf-fleet: {run_dir / name}: not written: {why}", file=sys.stderr)
    lost = metrics["log_lost"]
    if lost["controller_rows"] or lost["tlog_frames"] or lost["plant_rows"]:
        print(f"blf-fleet: logs lost (the disk refused them): {lost['controller_rows']} controller rows "
              f"(about {lost['seconds']:.2f} s), {lost['tlog_frames']} tlog frames, {lost['plant_rows']} plant rows",
              file=sys.stderr)
    rtf = metrics.get("real_time_factor")
    if rtf is not None and rtf < REAL_TIME_TOLERANCE * speed:
        remedy = (f"--vehicles-per-process {min(25, len(mission.vehicles))}, "
                  if len(mission.vehicles) > MESH_MAX_VEHICLES and vehicles_per_process == 1 else "")
        print(f"warning: the SITL ran at {rtf:.2f}x wall time instead of {speed:g}x: this machine "
              f"could not keep up with {len(mission.vehicles)} vehicles, so the loop figures are those "
              f"of a slowed-down fleet (try {remedy}--speed {max(rtf * 0.8, 0.01):.2g} or fewer vehicles)",
              file=sys.stderr)
    if not quiet:
        print(f"fleet run: {status}; rmse {figure(metrics.get('rmse_m'))} m, loop latency p99 "
              f"{figure(metrics.get('loop_latency_ms_p99'))} ms, min barrier margin "
              f"{figure(metrics.get('min_barrier_margin'))}")
        print(f"report: {run_dir / 'report.md'}")
    if interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if status is FlightStatus.COMPLETED and not metrics["unwritten"] else EXIT_FAILED


class CompanionKills:
    """The mission's ``companion_dies`` faults (simulation.faults) struck by the launcher, as
    ``blf-fleet simulate`` injects them: SIGKILL to the vehicle's companion process at the fault's
    mission time. The mission clock is read from the status board at each refresh (the latest
    record's mission time and when it was asked for: records are answered at once) and
    extrapolated at the rate it ran since the previous reading (a loaded plant runs slower than
    wall time), so from the second reading on (a kill due before it, about 2 s into the mission,
    strikes late); each kill's timer is re-aimed at every reading; a kill is a ``fault`` event."""

    def __init__(self, mission: Mission, plan: FleetPlan, events: list, speed: float):
        self.pending = {vehicle: at_s for at_s, vehicle in sorted(
            (f.at_s, f.vehicle) for f in mission.simulation.faults if f.kind is FaultKind.COMPANION_DIES)}
        self.plan, self.events, self.speed = plan, events, speed
        self._reading: tuple[float, float] | None = None     # (wall [s; UNIX], mission time [s])
        self._timers: dict[int, threading.Timer] = {}
        self._lock = threading.Lock()

    def schedule(self, asked_unix_s: float, mission_time_s: float) -> None:
        """A reading of the mission clock (``mission_time_s`` as of ``asked_unix_s``): aim a
        timer at each pending kill due within two refreshes."""
        if mission_time_s <= 0.0:
            return
        previous, self._reading = self._reading, (asked_unix_s, mission_time_s)
        if previous is None or asked_unix_s - previous[0] < 0.5 * STATUS_PERIOD_S:
            return                            # the clock's rate is not known yet
        rate = max((mission_time_s - previous[1]) / (asked_unix_s - previous[0]), 0.05 * self.speed)
        with self._lock:
            for vehicle, at_s in self.pending.items():
                due_unix_s = asked_unix_s + (at_s - mission_time_s) / rate
                if due_unix_s < time.time() + 2 * STATUS_PERIOD_S:
                    if vehicle in self._timers:
                        self._timers[vehicle].cancel()
                    timer = threading.Timer(max(due_unix_s - time.time(), 0.0), self._kill, (at_s, vehicle))
                    timer.daemon = True
                    timer.start()
                    self._timers[vehicle] = timer

    def _kill(self, at_s: float, vehicle: int) -> None:
        with self._lock:
            if self.pending.pop(vehicle, None) is None:
                return
        child = self.plan.companions[vehicle]
        if child.returncode is None:
            child.process.kill()
            self.events.append(make_event(at_s, EventKind.FAULT, vehicle, "companion_dies: SIGKILL by the launcher"))

    def cancel(self) -> None:
        with self._lock:
            for timer in self._timers.values():
                timer.cancel()


def impair_neighbours(plan: FleetPlan, probability: float) -> dict:
    """Kernel-level neighbour loss for ``plan`` (already inside its private network namespace):
    each companion runs with its vehicle's group id, and nftables drops that vehicle's Zenoh
    packets with ``probability`` (netns): where the transport has a records' link (tcp+udp), that
    link's data datagrams only (the records; its handshake and keep-alives, and the session's TCP
    link, untouched), else every packet of its only link. Returns run.json's
    ``neighbour_loss_kernel`` (without its counters)."""
    for vid, child in plan.companions.items():
        child.gid = netns.vehicle_gid(vid)
    endpoints = list(plan.network.get("zenoh_records", plan.network["zenoh"]).values())
    protocol = endpoints[0].partition("/")[0]
    ports = [int(endpoint.partition("?")[0].rsplit(":", 1)[1]) for endpoint in endpoints]
    data_only = "zenoh_records" in plan.network
    netns.install(list(plan.companions), ports, probability, protocol=protocol, data_only=data_only)
    return {"probability": probability, "protocol": protocol, "data_only": data_only, "zenoh_ports": ports}


def _fleet_status(plan: FleetPlan, run_dir: Path, events: list) -> str:
    """completed only if every companion exited 0 reporting a completed mission; appends the
    companions' events to ``events``."""
    vehicles = {}
    for vid, child in plan.companions.items():
        vehicles[vid] = (child.returncode, read_json_or_none(run_dir / f"companion_{vid}.json") or {})
    status, events[:] = fleet_outcome(vehicles, events, last_t_s={vid: last_logged_time(controller_log_path(run_dir, vid))
                                                                   for vid in plan.companions},
                                      live_events=live_events(run_dir, plan.companions))
    return status
