"""The ground station: plan, connect N vehicles, stage, fly the coordinated mission, report.

The thesis's framework (Figure 2.1) as one object. `GroundStation(plan, urls, out_dir)`
does no I/O; `preflight()` connects one `VehicleLink` per vehicle (mission vehicle order,
MAVLink system id = vehicle id) with every vehicle's own local origin mapped into the
mission frame through the mission origin, and refuses to go on — before anything arms —
when a vehicle does not answer, reports a failed pre-flight (system_status 0), is already
armed, has no origin, or when the staging transits (each vehicle from where it actually
is to its plan start, `offboard.agent.transit_segment`, all ending at one common time)
come closer than the mission's separation E (certified on the Bernstein curves with
`planner.distance.pairwise_temporal_distance`). `run()` then gives every vehicle a
`VehicleAgent` whose γ comes from a `ConsensusCoordinator` over its own UDP
`GammaTransport` on loopback (agents talk only through the transport, so moving one to a
companion computer changes addresses only), serves all agents from one thread
(`run_agents`), optionally shows the live table, and writes the run directory
(`offboard.report`), including a MAVLink telemetry log recorded on the GCS port.

Ctrl-C during a run commands every vehicle still flying to LAND, waits for the command
acknowledgements, closes every socket and still writes the logs.

`fly_sim(plan, out_dir, ...)` does the same against an in-process `sitl_mock.Fleet`
spawned at the plan's start positions (the `--sim` of `coopmav fly` and `coopmav demo`).
"""

from __future__ import annotations

import dataclasses
import math
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coordination.law import CoordinationGains, CoordinationLaw
from coordination.transport import GammaTransport
from offboard.agent import (
    AgentConfig,
    AgentReport,
    CycleLog,
    Phase,
    VehicleAgent,
    run_agents,
    transit_segment,
)
from offboard.clock import Clock, ScaledClock
from offboard.control import ControllerConfig, VirtualTarget, VTController
from offboard.coordinator import (
    FLIGHT_GAINS,
    ConsensusCoordinator,
    OffsetSchedule,
    VehicleCapability,
    gamma_limits_for_plan,
)
from offboard.frames import GeodeticPoint
from offboard.link import DEFAULT_PARAMS, LinkError, VehicleLink, split_frames
from offboard.report import RunInfo, build_report, write_run_info
from planner.bernstein import Bernstein
from planner.distance import pairwise_temporal_distance
from planner.plan import Plan

#: Extra parameters read at connect: the SIH airframe (mass, linear drag) when present,
#: so the VT law compensates the simulated drag; real vehicles simply lack them.
AIRFRAME_PARAMS = ("SIH_MASS", "SIH_KDV")


class EpochClock(ScaledClock):
    """Mission clock shared by processes or hosts: now() = speed_factor × (Unix time −
    epoch_unix), read from the monotonic clock after one Unix-time reading at creation
    (hosts need NTP-synchronised clocks; agents on one machine agree exactly)."""

    def __init__(self, epoch_unix: float, speed_factor: float = 1.0,
                 unix_time: Callable[[], float] = time.time) -> None:
        if not math.isfinite(epoch_unix):
            raise ValueError(f"epoch_unix must be finite, got {epoch_unix}")
        super().__init__(speed_factor)
        self._origin -= unix_time() - epoch_unix  # ScaledClock counts from _origin


def default_agent_config(**overrides) -> AgentConfig:
    """Agent settings of the ground station: `AgentConfig` with faster transits. The agent
    checks transit bounds on the Bernstein hull of the derivatives (P2), which for a
    rest-to-rest quintic over-estimates the peak speed 5/1.875 = 2.7 times and the peak
    acceleration ≈ 1.7 times, so hull bounds 5 m/s, 3 m/s² fly at ≤ 1.9 m/s, 1.8 m/s²."""
    return AgentConfig(**{"transit_speed_mps": 5.0, "transit_accel_mps2": 3.0, **overrides})


class PreflightError(ValueError):
    """A vehicle or the staging is not fit to fly; the message names the vehicle and URL."""


@dataclass(frozen=True)
class FlyConfig:
    """Ground-station settings (SI units).

    agent: per-agent timing (rate, prestream, hold, timeouts). gains / capability: the γ law
    (6.5) and its bounds (2.19). gamma_timeout_s: neighbour expiry. gamma_drop: injected
    loss of received γ packets (fault tests). connect_timeout_s: per vehicle.
    start_margin_s: added to the slowest staging estimate to fix the common start time.
    schedules: vehicle id → `OffsetSchedule` (on-line offsets). tlog_port: UDP port of the
    vehicles' GCS stream to record as telemetry.tlog (None: no tlog); gcs_forward: relay
    that stream to a GCS there (`TlogRecorder`). live: rich table.
    """

    agent: AgentConfig = field(default_factory=default_agent_config)
    gains: CoordinationGains = FLIGHT_GAINS
    capability: VehicleCapability = field(default_factory=VehicleCapability)
    gamma_timeout_s: float = 0.5
    gamma_drop: float = 0.0
    connect_timeout_s: float = 10.0
    start_margin_s: float = 2.0
    schedules: Mapping[int, OffsetSchedule] = field(default_factory=dict)
    tlog_port: int | None = None
    gcs_forward: tuple[str, int] | None = None
    live: bool = False
    seed: int = 0


class TlogRecorder:
    """Records the vehicles' GCS stream arriving on a UDP port as a MAVLink .tlog (what
    mavlogdump/MAVExplorer read: per frame a big-endian uint64 Unix time in µs, then the
    raw MAVLink bytes), optionally relaying it to a GCS at `forward` (MAVSDK, MAVProxy,
    QGroundControl on 14550): each vehicle gets its own relay socket, so the GCS's replies
    go back to the vehicle they answer and are recorded too. Binds in `start()`; a daemon
    thread does the I/O."""

    def __init__(self, path: str | Path, port: int, host: str = "127.0.0.1",
                 forward: tuple[str, int] | None = None,
                 unix_time: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self.address = (host, port)
        self.forward = forward
        self.unix_time = unix_time
        self.frames = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._sock is None:
            raise RuntimeError("TlogRecorder is not started")
        return self._sock.getsockname()[1]

    def start(self) -> TlogRecorder:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(self.address)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._thread = threading.Thread(target=self._run, name="tlog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        relays: dict[tuple[str, int], socket.socket] = {}
        try:
            with self.path.open("wb") as f:
                while not self._stop.is_set():
                    for key, _ in sel.select(0.1):
                        try:
                            data, addr = key.fileobj.recvfrom(65535)
                        except OSError:  # e.g. ICMP unreachable from an absent GCS
                            continue
                        stamp = struct.pack(">Q", int(self.unix_time() * 1e6))
                        frames, rest = split_frames(data)  # a tlog stamps every frame
                        for frame in frames + ([rest] if rest else []):
                            f.write(stamp + frame)
                            self.frames += 1
                        try:
                            if key.data is not None:  # GCS reply → its vehicle
                                self._sock.sendto(data, key.data)
                            elif self.forward is not None:
                                relay = relays.get(addr)
                                if relay is None:
                                    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                                    relay.bind((self.address[0], 0))
                                    relays[addr] = relay
                                    sel.register(relay, selectors.EVENT_READ, addr)
                                relay.sendto(data, self.forward)
                        except OSError:
                            continue
        finally:
            sel.close()
            for relay in relays.values():
                relay.close()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended: per-vehicle agent reports (mission order), the run directory,
    the report summary, and whether it was interrupted (Ctrl-C)."""

    reports: tuple[AgentReport, ...]
    run_dir: Path
    summary: dict
    interrupted: bool


def mission_origin(plan: Plan) -> GeodeticPoint:
    o = plan.mission.origin
    return GeodeticPoint(o.lat_deg, o.lon_deg, o.alt_m)


def agent_segments(curve: Bernstein, rate_hz: float) -> list[Bernstein]:
    """What the agent tracks for one plan curve: the curve itself, preceded by a hover of
    one setpoint period (1/rate_hz s of virtual time) at its start when the curve leaves
    rest with non-zero acceleration.

    Why a hover: the agent's transit (`offboard.agent.transit_segment`) ends on its target's
    start state (p, ṗ, p̈). Arriving at rest with p̈ = a ≠ 0 forces the quintic to approach
    from the side of a, an excursion of a T²/20 (metres: 18 m for a = 4 m/s² over a 9.5 s
    climb); any path into (p, 0, a) passes p + a τ²/2 just before, so no transit avoids it.
    Ending the transit on a hover instead leaves only a step of a in p̈_d at the plan's
    start, which the VT law absorbs.

    Why one period: the transit needs the hover as the target's start *state*; its length
    does nothing for the transit. What the length does is start this vehicle's virtual
    time that much before the plan, while curves needing no hover start at their t0, so
    the fleet begins TRACK with γ disagreeing by it and law (6.5) spends the start of the
    mission removing that coordination error (targets at unequal γ are not E apart). One
    period is the least the setpoint stream resolves — the first TRACK setpoint is the
    hover, the next is on the plan — and no more than the one-cycle spread of TRACK
    starts among agents that run on their own cycles (`coopmav agent`).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
    d = VirtualTarget([curve]).at(curve.t0)
    if np.linalg.norm(d.v_enu) > 1e-9 or np.linalg.norm(d.a_enu) < 1e-9:
        return [curve]
    p = curve.start
    return [Bernstein(np.column_stack([p, p]), curve.t0 - 1.0 / rate_hz, curve.t0), curve]


def staging_transits(plan: Plan, p0_enu: np.ndarray, t0: float, t_start: float,
                     config: AgentConfig) -> list[Bernstein]:
    """The transit each agent will fly (`transit_segment`), from p0_enu (n, 3) at t0 to
    the start of its `agent_segments`, all stretched to end at t_start when that is later."""
    out = []
    for i, c in enumerate(plan.curves):
        target = VirtualTarget(agent_segments(c, config.rate_hz))
        start = target.at(target.t_start + 1e-9)
        seg = transit_segment(p0_enu[i], start, t0, config)
        if t_start > seg.tf:
            seg = transit_segment(p0_enu[i], start, t0,
                                  dataclasses.replace(config, transit_min_s=t_start - t0))
        out.append(seg)
    return out


def check_transits(plan: Plan, transits: Sequence[Bernstein]) -> None:
    """PreflightError if two staging transits come closer than E (certified, P2)."""
    E = plan.mission.separation.distance
    if len(transits) < 2 or E <= 0.0:
        return
    d = pairwise_temporal_distance(list(transits), 1e-3).lower  # they share [t0, t_start]
    ids = plan.ids
    bad = [(d[a, b], ids[a], ids[b]) for a in range(len(ids)) for b in range(a + 1, len(ids))
           if d[a, b] < E]
    if bad:
        dist, a, b = min(bad)
        raise PreflightError(f"staging: the transits of vehicles {a} and {b} to their plan "
                             f"starts come {dist:.2f} m apart (< E = {E:g} m); move them or "
                             "fly them to their starts one at a time")


class GroundStation:
    """Fly `plan` on the vehicles at `urls` (one per plan vehicle, same order); see the
    module docstring. The constructor does no I/O."""

    def __init__(self, plan: Plan, urls: Sequence[str], out_dir: str | Path, *,
                 config: FlyConfig | None = None, clock: Clock | None = None) -> None:
        if plan.mission.dim != 3:
            raise ValueError(f"plan: flying needs 3-D (multirotor) curves, got dim "
                             f"{plan.mission.dim}")
        if len(urls) != len(plan.curves):
            raise ValueError(f"urls: {len(urls)} given for {len(plan.curves)} vehicles "
                             f"(one --connect per vehicle, in mission order {plan.ids})")
        self.plan = plan
        self.urls = list(urls)
        self.out_dir = Path(out_dir)
        self.config = config if config is not None else FlyConfig()
        self.clock = clock if clock is not None else ScaledClock(1.0)
        self.links: list[VehicleLink] = []
        self.transports: list[GammaTransport] = []
        self.coordinators: list[ConsensusCoordinator] = []
        self.agents: list[VehicleAgent] = []
        self.start_t = math.nan
        self.interrupted = False
        self._tlog: TlogRecorder | None = None
        self._notes: list[str] = []

    # ------------------------------------------------------------------ staging
    def open_links(self) -> None:
        """Bind every link's port (before a local fleet starts sending to it)."""
        origin = mission_origin(self.plan)
        for vid, url in zip(self.plan.ids, self.urls, strict=True):
            link = VehicleLink(url, clock=self.clock, mission_origin=origin, target_system=vid,
                               params=DEFAULT_PARAMS + AIRFRAME_PARAMS)
            self.links.append(link)
            try:
                link.open()
            except LinkError as exc:
                raise PreflightError(f"vehicle {vid}: {exc}") from exc

    def preflight(self) -> None:
        """Connect and check every vehicle, fix the common start time, check the staging."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if not self.links:
            self.open_links()
        if self.config.tlog_port is not None:
            try:
                self._tlog = TlogRecorder(self.out_dir / "telemetry.tlog",
                                          self.config.tlog_port,
                                          forward=self.config.gcs_forward).start()
            except OSError as exc:
                self._notes.append(f"no telemetry.tlog: GCS port {self.config.tlog_port} "
                                   f"busy ({exc})")
        # Connect all vehicles at once (each waits for its heartbeat, origin, parameters).
        with ThreadPoolExecutor(max_workers=min(len(self.links), 32)) as pool:
            futures = [pool.submit(link.connect, self.config.connect_timeout_s,
                                   background=False) for link in self.links]
            errors = [f.exception() for f in futures]
        for vid, link, exc in zip(self.plan.ids, self.links, errors, strict=True):
            if isinstance(exc, LinkError):
                raise PreflightError(f"vehicle {vid} ({link.url}) not answering: {exc}") from exc
            if exc is not None:
                raise exc
        for vid, link in zip(self.plan.ids, self.links, strict=True):
            st = link.state()
            if st.system_status == 0:
                raise PreflightError(f"vehicle {vid} ({link.url}): pre-flight checks failed "
                                     "(system_status 0)")
            if st.armed:
                raise PreflightError(f"vehicle {vid} ({link.url}): already armed")
            if not st.origin_known:
                raise PreflightError(f"vehicle {vid} ({link.url}): no local origin "
                                     "(GPS_GLOBAL_ORIGIN/HOME_POSITION)")
        for link in self.links:  # drain what arrived while the others connected
            link.poll()
        p0 = np.array([link.state().p_enu for link in self.links])
        if not np.all(np.isfinite(p0)):
            raise PreflightError("staging: a vehicle reports no position")
        t0 = self.clock.now()
        c = self.config.agent
        staging = c.prestream_s + 2.0 * c.command_timeout_s / 3.0
        transits = staging_transits(self.plan, p0, t0 + staging, -math.inf, c)
        self.start_t = max(s.tf for s in transits) + self.config.start_margin_s
        check_transits(self.plan, staging_transits(self.plan, p0, t0 + staging,
                                                   self.start_t, c))

    def _build_agents(self) -> None:
        cfg = self.config
        law = CoordinationLaw(cfg.gains, gamma_limits_for_plan(self.plan.curves,
                                                               cfg.capability))
        for vid in self.plan.ids:
            tr = GammaTransport(vid, self.clock.now, timeout_s=cfg.gamma_timeout_s,
                                rx_drop_probability=cfg.gamma_drop, seed=cfg.seed + vid)
            tr.open()
            self.transports.append(tr)
        addresses = [tr.address for tr in self.transports]
        for k, tr in enumerate(self.transports):
            tr.set_peers([a for j, a in enumerate(addresses) if j != k])
        for k, (vid, link) in enumerate(zip(self.plan.ids, self.links, strict=True)):
            coord = ConsensusCoordinator(law, self.transports[k],
                                         schedule=cfg.schedules.get(vid))
            self.coordinators.append(coord)
            self.agents.append(VehicleAgent(
                link, agent_segments(self.plan.curves[k], cfg.agent.rate_hz), self.clock,
                coordinator=coord,
                controller=controller_for(link.params), config=cfg.agent,
                log=CycleLog(self.out_dir / f"vehicle_{vid}.jsonl"), start_t=self.start_t))

    # ------------------------------------------------------------------ flight
    def run(self, timeout_s: float | None = None) -> FlightResult:
        """Fly (after `preflight`), then write logs and the report; always cleans up."""
        if math.isnan(self.start_t):
            raise RuntimeError("GroundStation.run called before preflight")
        if timeout_s is None:
            timeout_s = (self.start_t - self.clock.now()) + 3.0 * self.plan.t_final + 90.0
        live = None
        reports: list[AgentReport] = []
        try:
            self._build_agents()
            if self.config.live:
                from offboard.live import LiveView

                live = LiveView(self).start()
            reports = run_agents(self.agents, self.clock, rate_hz=self.config.agent.rate_hz,
                                 timeout_s=timeout_s)
        except KeyboardInterrupt:
            self.interrupted = True
            self._notes.append("interrupted (Ctrl-C): every flying vehicle commanded to LAND")
            self.emergency_land()
            reports = [a.report() for a in self.agents]
        finally:
            if live is not None:
                live.stop()
            self.close()
        summary = self.write_run(reports)
        return FlightResult(tuple(reports), self.out_dir, summary, self.interrupted)

    def emergency_land(self, timeout_s: float = 3.0) -> None:
        """Stop every agent and land every vehicle still armed where it is; wait (mission
        time) for the ACKs. The agents' own HOLD requests are superseded (`land_now`)."""
        pending = []
        for agent in self.agents:
            agent.abort("ground station: emergency land")
        for link in self.links:
            try:
                link.poll()
                if link.state().armed:
                    pending.append(link.land_now())
            except LinkError as exc:
                self._notes.append(f"LAND not sent: {exc}")
        deadline = self.clock.now() + timeout_s
        while pending and self.clock.now() < deadline:
            for link in self.links:
                try:
                    link.poll(0.01)
                except LinkError:
                    continue
            still = []
            for p in pending:
                try:
                    if not p.check():
                        still.append(p)
                except LinkError as exc:
                    self._notes.append(f"LAND: {exc}")
            pending = still
        self._notes.extend(f"LAND: no answer within {timeout_s:g} s ({p.name})" for p in pending)

    def close(self) -> None:
        """Close logs, transports, links and the tlog recorder (idempotent)."""
        for a in self.agents:
            a.close()
        for tr in self.transports:
            tr.close()
        for link in self.links:
            link.close()
        if self._tlog is not None:
            self._tlog.stop()
            if self._tlog.frames == 0:
                self._notes.append("telemetry.tlog is empty: nothing arrived on the GCS port")

    def write_run(self, reports: Sequence[AgentReport]) -> dict:
        """Coordinator histories, plan.json, run.json; then the report (summary dict)."""
        self.plan.save(self.out_dir / "plan.json")
        for vid, coord in zip(self.plan.ids, self.coordinators, strict=False):
            coord.write_history(self.out_dir / f"gamma_{vid}.jsonl")
        stats = [tr.stats for tr in self.transports]
        sent = sum(s.sent for s in stats)
        accepted = sum(s.accepted for s in stats)
        outcomes = {}
        for vid, rep in zip(self.plan.ids, reports, strict=False):
            outcomes[vid] = {"phase": rep.phase.value, "reason": rep.reason}
            if rep.phase is not Phase.DONE:
                self._notes.append(f"vehicle {vid}: {rep.phase.value}: {rep.reason}")
        write_run_info(self.out_dir, RunInfo(
            kind="fly", mission=self.plan.mission.name, vehicle_ids=self.plan.ids,
            separation_m=float(self.plan.mission.separation.distance),
            rate_hz=self.config.agent.rate_hz, gamma_packets_sent=sent,
            gamma_packets_lost=max(sent - accepted, 0), outcomes=outcomes,
            notes=tuple(self._notes)))
        try:
            return build_report(self.out_dir)
        except ValueError as exc:  # e.g. nothing flew: keep the logs, say why
            return {"error": str(exc)}


def controller_for(params: Mapping[str, float]) -> VTController:
    """VT law (5.11)/(5.12) with the vehicle's MPC_THR_HOVER / THR_MDL_FAC and, when the
    autopilot reports its SIH airframe, the linear drag compensated per unit mass."""
    mass = params.get("SIH_MASS", 1.0)
    drag = params.get("SIH_KDV", 0.0)
    return VTController(ControllerConfig(
        mass_kg=mass if mass > 0 else 1.0,
        hover_thrust_norm=params.get("MPC_THR_HOVER", 0.5),
        thrust_model_factor=params.get("THR_MDL_FAC", 0.0),
        drag_n_s_per_m=max(drag, 0.0)))


def fly_sim(plan: Plan, out_dir: str | Path, *, speed_factor: float = 1.0,
            config: FlyConfig | None = None, physics=None,
            gcs_forward: tuple[str, int] | None = None, free_ports: bool = True,
            on_start: Callable[[GroundStation, object], None] | None = None) -> FlightResult:
    """Start an in-process mock fleet at the plan's start positions and fly `plan` on it.

    speed_factor: mock and mission clock rate (1 = real time). The mock's GCS stream goes
    to the ground station's `TlogRecorder` (telemetry.tlog), which relays it to
    gcs_forward when given (e.g. ("127.0.0.1", 14550) for MAVSDK/MAVProxy/QGC).
    free_ports: random free API ports (tests) instead of PX4's 14540 + i.
    on_start(gs, fleet): called after preflight (fault injection in tests).
    """
    from sitl_mock.dynamics import QuadrotorParams
    from sitl_mock.endpoint import PortPlan, free_udp_ports
    from sitl_mock.fleet import Fleet, FleetConfig
    from sitl_mock.geo import GeoOrigin

    cfg = config if config is not None else FlyConfig()
    n = len(plan.curves)
    o = plan.mission.origin
    spawn = tuple((float(c.start[1]), float(c.start[0])) for c in plan.curves)  # (north, east)
    base = PortPlan.random_free(n, gcs_link=True) if free_ports else PortPlan()
    ports = PortPlan(api_bind_base=base.api_bind_base, api_send_base=base.api_send_base,
                     gcs_bind_base=base.gcs_bind_base, gcs_send_port=free_udp_ports(1)[0],
                     api_send_max_offset=None, gcs_link=True)
    fleet = Fleet(FleetConfig(n_vehicles=n, spawn_ne=spawn, origin=GeoOrigin(
        o.lat_deg, o.lon_deg, o.alt_m), ports=ports, speed_factor=speed_factor,
        physics=physics if physics is not None else QuadrotorParams()))
    cfg = dataclasses.replace(cfg, tlog_port=ports.gcs_send_port, gcs_forward=gcs_forward)
    gs = GroundStation(plan, fleet.urls(), out_dir, config=cfg,
                       clock=ScaledClock(speed_factor))
    try:
        gs.open_links()
        fleet.start()
        gs.preflight()
        if on_start is not None:
            on_start(gs, fleet)
        return gs.run()
    finally:
        gs.close()
        fleet.stop()


# ---------------------------------------------------------------------- mission files
#: Marker of a prescribed-path scenario file (the planner's mission schema plans paths
#: between start and goal; chapter 7's orbits and abreast lines are prescribed instead).
PATHS_FORMAT = "coopmav-paths"


@dataclass(frozen=True)
class FlightPlan:
    """What a ground station flies: the plan and the on-line offset schedules (by id)."""

    plan: Plan
    schedules: Mapping[int, OffsetSchedule] = field(default_factory=dict)


def _path_function(spec: Mapping, where: str) -> tuple[Callable[[float], np.ndarray], float]:
    """(p(t) ENU m, natural duration s) of a prescribed path spec."""
    kind = spec.get("kind")
    try:
        if kind in ("circle", "arc"):
            c = np.asarray(spec["center"], dtype=float)
            r = float(spec["radius"])
            a0 = np.radians(float(spec.get("phase_deg", spec.get("start_deg", 0.0))))
            if kind == "circle":
                period = float(spec["period"])
                sweep, duration = 2.0 * np.pi * float(spec.get("turns", 1.0)), None
            else:
                sweep = np.radians(float(spec["sweep_deg"]))
                duration = float(spec["duration"])
                period = 2.0 * np.pi * duration / abs(sweep)
            w = 2.0 * np.pi / period * np.sign(sweep)
            total = duration if duration is not None else abs(sweep) / abs(w)
            if c.shape != (3,) or r <= 0 or period <= 0:
                raise ValueError("center must be [x, y, z], radius and period > 0")
            return (lambda t: c + r * np.array([np.cos(a0 + w * t), np.sin(a0 + w * t), 0.0]),
                    total)
        if kind == "line":
            a = np.asarray(spec["start"], dtype=float)
            b = np.asarray(spec["goal"], dtype=float)
            T = float(spec["duration"])
            profile = spec.get("profile", "linear")
            if a.shape != (3,) or b.shape != (3,) or T <= 0:
                raise ValueError("start/goal must be [x, y, z] and duration > 0")
            if profile not in ("linear", "cosine"):
                raise ValueError(f"profile must be linear or cosine, got {profile!r}")
            if profile == "cosine":  # rest to rest: the projection of a uniform semicircle
                return (lambda t: a + (b - a) * 0.5 * (1.0 - np.cos(np.pi * t / T))), T
            return (lambda t: a + (b - a) * t / T), T
        if kind == "polyline":
            pts = np.asarray(spec["points"], dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
                raise ValueError("points must be >= 2 [x, y, z]")
            times = np.asarray(spec["times"], dtype=float)
            if times.shape != (len(pts),) or times[0] != 0.0 or np.any(np.diff(times) <= 0):
                raise ValueError("times must start at 0, increase, one per point")
            # piecewise constant velocity between timed points; the fit rounds the corners
            return (lambda t: np.array([np.interp(t, times, pts[:, j]) for j in range(3)]),
                    float(times[-1]))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"scenario: {where}: {exc}") from exc
    raise ValueError(f"scenario: {where}.kind: expected circle, arc, line or polyline, "
                     f"got {kind!r}")


def fit_path(f: Callable[[float], np.ndarray], N: int, duration: float) -> Bernstein:
    """Degree-N Bernstein curve on [0, duration] fitted to f by least squares on 8N
    samples, end points interpolated exactly (P1)."""
    from planner.bernstein_ops import basis_matrix

    tau = np.linspace(0.0, 1.0, 8 * N + 1)
    B = basis_matrix(N, tau)
    Y = np.array([f(duration * s) for s in tau])  # (k, 3)
    inner, *_ = np.linalg.lstsq(B[:, 1:-1], Y - np.outer(B[:, 0], Y[0])
                                - np.outer(B[:, -1], Y[-1]), rcond=None)
    cpts = np.vstack([Y[0], inner, Y[-1]]).T
    return Bernstein(cpts, 0.0, duration)


def plan_from_paths(data: Mapping, source: str = "scenario") -> FlightPlan:
    """Build a `FlightPlan` from a prescribed-path scenario (format `PATHS_FORMAT`).

    Keys: name, origin, separation (E, m), order (degree N), vehicles [{id, path}], with
    path kinds circle {center, radius, period, turns, phase_deg}, arc {center, radius,
    start_deg, sweep_deg, duration}, line {start, goal, duration, profile linear|cosine}
    and polyline {points, times} (reach point k at times[k]; corners rounded by the fit);
    optional
    phase_changes [{t, phase_deg: {id: deg}}] for circles: from t seconds after tracking
    began, vehicle id keeps that phase relative to its nominal one (offset = Δφ P / 360°).
    """
    from planner.mission import mission_from_dict

    allowed = {"format", "name", "origin", "separation", "order", "vehicles", "phase_changes"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"scenario: {source}: {unknown[0]}: unknown key")
    N = int(data.get("order", 24))
    vehicles = data.get("vehicles")
    if not isinstance(vehicles, list) or not vehicles:
        raise ValueError(f"scenario: {source}: vehicles: expected a non-empty list")
    curves, periods = [], {}
    for k, v in enumerate(vehicles):
        if not isinstance(v, Mapping) or "id" not in v or "path" not in v:
            raise ValueError(f"scenario: {source}: vehicles[{k}]: needs id and path")
        f, T = _path_function(v["path"], f"vehicles[{k}].path")
        curves.append(fit_path(f, N, T))
        if v["path"].get("kind") == "circle":
            periods[int(v["id"])] = float(v["path"]["period"])
    t_final = max(c.tf for c in curves)
    curves = [c if abs(c.tf - t_final) < 1e-9 else c.reparam(0.0, t_final) for c in curves]
    E = float(data.get("separation", 0.0))
    mission = mission_from_dict({
        "name": data.get("name", source), "origin": data.get("origin") or {},
        "dynamics": {"model": "multirotor"}, "order": N,
        "separation": {"kind": "temporal" if E > 0 else "none", "distance": E},
        "timing": {"kind": "fixed", "t_final": t_final}, "cost": {"time": 0.0, "energy": 1.0},
        "vehicles": [{"id": int(v["id"]), "start": c.start.tolist(), "goal": c.end.tolist()}
                     for v, c in zip(vehicles, curves, strict=True)]})
    plan = Plan(mission=mission, curves=tuple(curves), t_final=t_final)
    changes = data.get("phase_changes") or []
    schedules: dict[int, OffsetSchedule] = {}
    for vid, period in periods.items():
        times, offsets = [0.0], [0.0]
        for j, ch in enumerate(changes):
            phases = {int(a): float(b) for a, b in (ch.get("phase_deg") or {}).items()}
            if vid in phases:
                times.append(float(ch["t"]))
                offsets.append(phases[vid] / 360.0 * period)
            if set(phases) - set(periods):
                raise ValueError(f"scenario: {source}: phase_changes[{j}]: phase changes "
                                 "apply to circle paths only")
        if len(times) > 1:
            schedules[vid] = OffsetSchedule(tuple(times), tuple(offsets))
    return FlightPlan(plan, schedules)


def load_flight_plan(mission_path: str | Path | None, plan_path: str | Path | None = None,
                     *, require_certified: bool = True, progress=None) -> FlightPlan:
    """The plan to fly: plan.json if given (checked against the mission file's vehicles
    when both are given), else a prescribed-path scenario, else the planner's solution of
    the mission (`planner.planning.plan`: flat or general per `solver.method`). With
    require_certified, a planned mission whose certificates fail raises ValueError naming
    the worst constraint."""
    import yaml

    from planner.mission import load_mission

    data = None
    if mission_path is not None:
        path = Path(mission_path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ValueError(f"mission: {path}: cannot read: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ValueError(f"mission: {path}: not valid YAML: {exc}") from exc
    if plan_path is not None:
        try:
            plan = Plan.load(plan_path)
        except OSError as exc:
            raise ValueError(f"plan: {plan_path}: cannot read: {exc}") from exc
        if isinstance(data, Mapping) and data.get("format") != PATHS_FORMAT:
            ids = tuple(load_mission(mission_path).vehicles[k].id
                        for k in range(len(plan.curves)))
            if ids != plan.ids:
                raise ValueError(f"plan: {plan_path}: vehicles {plan.ids} do not match the "
                                 f"mission's {ids}")
        schedules = {}
        if isinstance(data, Mapping) and data.get("format") == PATHS_FORMAT:
            schedules = plan_from_paths(data, str(mission_path)).schedules
        return FlightPlan(plan, schedules)
    if data is None:
        raise ValueError("mission: give a mission file or --plan plan.json")
    if isinstance(data, Mapping) and data.get("format") == PATHS_FORMAT:
        return plan_from_paths(data, str(mission_path))
    from planner.planning import plan as plan_mission

    plan = plan_mission(load_mission(mission_path), progress=progress)
    if require_certified and not plan.certified:
        worst = plan.failures()
        why = f"{worst[0].kind} {worst[0].subject}: margin {worst[0].margin:.3g}" if worst \
            else "no certificates"
        raise ValueError(f"plan: {mission_path}: the plan is not certified ({why})")
    return FlightPlan(plan)
