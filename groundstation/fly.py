"""The ground station: plan, connect N vehicles, stage, fly the coordinated mission, report.

The thesis's framework (Figure 2.1) as one object. `GroundStation(plan, urls, out_dir)`
does no I/O; `preflight()` connects one `VehicleLink` per vehicle (mission vehicle order,
MAVLink system id = vehicle id) with every vehicle's own local origin mapped into the
mission frame through the mission origin, and refuses to go on — before anything arms —
when a vehicle does not answer, reports a failed pre-flight (system_status 0), is already
armed, has no origin, or when the staging transits (each vehicle from where it actually
is to its plan start, `groundstation.staging`, all ending at one common time) come
closer than the mission's separation E (certified on the Bernstein curves with
`planner.distance.pairwise_temporal_distance`). `run()` then gives every vehicle a
`VehicleAgent` whose γ comes from a `ConsensusCoordinator` over its own UDP
`GammaTransport` on loopback (agents talk only through the transport, so moving one to a
companion computer changes addresses only), serves all agents from one thread
(`run_agents`), optionally shows the live table, and writes the run directory
(`groundstation.report`), including a MAVLink telemetry log recorded on the GCS port.

Ctrl-C during a run commands every vehicle still flying to LAND, waits for the command
acknowledgements, closes every socket and still writes the logs.

`fly_sim(plan, out_dir, ...)` does the same against an in-process `sitl_mock.Fleet`
spawned at the plan's start positions (the `--sim` of `coopmav fly` and `coopmav demo`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coordination.coordinator import (
    FLIGHT_GAINS,
    ConsensusCoordinator,
    OffsetSchedule,
    VehicleCapability,
    gamma_limits_for_plan,
)
from coordination.law import CoordinationGains, CoordinationLaw
from coordination.transport import GammaTransport
from groundstation.report import RunInfo, build_report, write_run_info
from groundstation.staging import (
    PreflightError,
    agent_segments,
    check_transits,
    mission_origin,
    staging_transits,
)
from groundstation.tlog import TlogRecorder
from offboard.agent import AgentConfig, AgentReport, Phase, VehicleAgent, run_agents
from offboard.clock import Clock, ScaledClock
from offboard.control import ControllerConfig, VTController
from offboard.cycle_log import CycleLog
from offboard.link import DEFAULT_PARAMS, LinkError, VehicleLink
from offboard.yaw import HoldHeading
from planner.plan import Plan

#: Extra parameters read at connect: the SIH airframe (mass, linear drag) when present,
#: so the VT law compensates the simulated drag (real vehicles simply lack them), and PX4's
#: yaw attitude gain, which the law's yaw gain follows (`controller_for`).
AIRFRAME_PARAMS = ("SIH_MASS", "SIH_KDV", "MC_YAW_P")


def default_agent_config(**overrides) -> AgentConfig:
    """Agent settings of the ground station: `AgentConfig` with faster transits. The agent
    checks transit bounds on the Bernstein hull of the derivatives (P2), which for a
    rest-to-rest quintic over-estimates the peak speed 5/1.875 = 2.7 times and the peak
    acceleration ≈ 1.7 times, so hull bounds 5 m/s, 3 m/s² fly at ≤ 1.9 m/s, 1.8 m/s²."""
    return AgentConfig(**{"transit_speed_mps": 5.0, "transit_accel_mps2": 3.0, **overrides})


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


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended: per-vehicle agent reports (mission order), the run directory,
    the report summary, and whether it was interrupted (Ctrl-C)."""

    reports: tuple[AgentReport, ...]
    run_dir: Path
    summary: dict
    interrupted: bool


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
                from groundstation.live import LiveView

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


#: Translational gains of the flights (per unit mass: k_p 1/s², k_v 1/s; Lemma 1 levels
#: s_p m, s_v m/s). The thesis's k_p = k_v = 3 leave a slow disturbance d (m/s²) in p̂ as an
#: error ≈ d / k_p, and PX4's EKF2 leaves d ≈ 0.2–0.4 m/s² rms with 1 m/s² peaks (attitude
#: estimate off by 1–2°, velocity estimate errors at the start of a manoeuvre): k_p = 6
#: halves that error; k_v = 4.5 keeps ζ = k_v / (2 √k_p) ≈ 0.9, the outer loop
#: (√k_p ≈ 2.4 rad/s) stays 4× below the attitude loop (2 k_R = 10 1/s), and the smaller
#: s_p, s_v keep Lemma 1's bound g − k_p s_p − k_v s_v = 4.1 m/s² (was 3.8) on ‖p̈_d‖.
FLIGHT_VT_GAINS = {"kp": 6.0, "kv": 4.5, "s_p": 0.5, "s_v": 0.6}


def controller_for(params: Mapping[str, float]) -> VTController:
    """VT law (5.11)/(5.12) with `FLIGHT_VT_GAINS`, the vehicle's MPC_THR_HOVER /
    THR_MDL_FAC and, when the autopilot reports its SIH airframe, the linear drag
    compensated per unit mass.

    Yaw: the vehicle keeps its heading (`HoldHeading`: a fleet mission asks for none, and
    a turn to a new course is a large attitude error), and the yaw gain is PX4's own,
    2 k_R,yaw = MC_YAW_P (2.8 1/s by default, against the thesis's 2 k_R = 10 1/s): PX4
    tracks yaw rate far more slowly than roll and pitch rate (SIH: τ ≈ 0.3 s and 0.1 s of
    delay, against 0.05 s), and at 10 1/s the yaw loop is unstable there (a limit cycle
    between the ±200°/s rate limits, whose yaw torque saturates the motors)."""
    mass = params.get("SIH_MASS", 1.0)
    drag = params.get("SIH_KDV", 0.0)
    config = ControllerConfig(
        mass_kg=mass if mass > 0 else 1.0,
        hover_thrust_norm=params.get("MPC_THR_HOVER", 0.5),
        thrust_model_factor=params.get("THR_MDL_FAC", 0.0),
        drag_n_s_per_m=max(drag, 0.0), **FLIGHT_VT_GAINS)
    yaw_p = params.get("MC_YAW_P", 0.0)
    if yaw_p > 0.0:
        config = dataclasses.replace(config, kR_yaw=yaw_p / 2.0)
    return VTController(config, HoldHeading())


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
