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

Whatever ends a run — the mission done, a timeout, Ctrl-C / SIGTERM / SIGHUP
(`groundstation.shutdown`), a fault in the ground station itself — `land_fleet` runs before
it lets go: every vehicle still armed in the air is commanded to land where it is and
watched down (bounded), and each one's state at exit is reported (run.json outcomes and the
report's notes): on the ground, landing, PX4's own failsafe engaged (seen on the offboard
link or on the GCS stream), or — only if nothing can be known — why not. Before anything
arms, `run` makes PX4's offboard-loss failsafe land each vehicle (COM_OBL_RC_ACT = 4) if it
would otherwise hover: with the link cut, that is the only command that can bring it down.

`fly_sim(plan, out_dir, ...)` does the same against an in-process `sitl_mock.Fleet`
spawned at the plan's start positions (the `--sim` of `coopmav fly` and `coopmav demo`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20.common import MAV_STATE_UNINIT

from coordination.coordinator import (
    FLIGHT_GAINS,
    ConsensusCoordinator,
    OffsetSchedule,
    VehicleCapability,
    gamma_limits_for_plan,
)
from coordination.law import CoordinationGains, CoordinationLaw
from coordination.transport import GammaEnvelope, GammaTransport, TransportStats
from groundstation.report import RunInfo, build_report, write_run_info
from groundstation.shutdown import Interrupted, deferred, describe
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
from offboard.link import DEFAULT_PARAMS, LandedState, LinkError, Px4Mode, VehicleLink
from offboard.yaw import HoldHeading
from planner.bernstein import Bernstein
from planner.plan import Plan
from sitl_mock.keyfile import SigningKeys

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
    that stream to a GCS there (`TlogRecorder`). live: rich table. signing: MAVLink 2
    keys — each vehicle link signed with its vehicle's key (else the mission key), the γ
    transport with the mission key (`sitl_mock.keyfile.SigningKeys`).
    link_loss: "land" — before arming, set each vehicle's offboard-loss action
    (COM_OBL_RC_ACT) to land if it would leave the vehicle in the air (restored after the
    flight once it is down); "keep" — leave it (the exit report says what PX4 will do).
    land_wait_s: how long the exit path watches vehicles it commanded to land come down.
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
    signing: SigningKeys = field(default_factory=SigningKeys)
    link_loss: str = "land"
    land_wait_s: float = 30.0

    def __post_init__(self) -> None:
        if self.signing.by_vehicle and self.signing.mission is None:
            raise ValueError("--signing-key: vehicle keys given without the mission key "
                             "(--signing-key FILE), which signs the γ transport")
        if self.link_loss not in LINK_LOSS_CHOICES:
            raise ValueError(f"FlyConfig.link_loss must be one of {LINK_LOSS_CHOICES}, got "
                             f"{self.link_loss!r}")
        if not (math.isfinite(self.land_wait_s) and self.land_wait_s >= 0.0):
            raise ValueError(f"FlyConfig.land_wait_s must be finite and >= 0, got "
                             f"{self.land_wait_s}")


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended: per-vehicle agent reports (mission order), the run directory,
    the report summary, whether it was interrupted and by which signal (`signum`: SIGINT
    for Ctrl-C), and where each vehicle was when the ground station let go (`exits`)."""

    reports: tuple[AgentReport, ...]
    run_dir: Path
    summary: dict
    interrupted: bool
    signum: int | None = None
    exits: tuple[ExitState, ...] = ()


#: PX4's offboard-loss actions, parameter COM_OBL_RC_ACT (`src/modules/commander/
#: commander_params.c`); 0, 1, 2 and 5 leave the vehicle in the air.
OFFBOARD_LOSS_ACTIONS = {0: "position hold", 1: "altitude hold", 2: "stabilized", 3: "return",
                         4: "land", 5: "hold", 6: "terminate", 7: "disarm"}
LINK_LOSS_LAND = 4
_HOVERING_ACTIONS = frozenset({0, 1, 2, 5})
LINK_LOSS_CHOICES = ("land", "keep")
_DESCENDING_MODES = frozenset({Px4Mode.LAND, Px4Mode.RTL})
#: A GCS-stream HEARTBEAT older than this (s) says nothing about the vehicle now.
GCS_HEARTBEAT_FRESH_S = 3.0


@dataclass(frozen=True)
class ExitState:
    """Where vehicle `vehicle_id` was when the ground station let go of it: `safe` when it
    is on the ground or coming down under PX4 (our LAND, or PX4's own failsafe, seen),
    with the evidence in `detail`."""

    vehicle_id: int
    safe: bool
    detail: str

    def line(self) -> str:
        return f"vehicle {self.vehicle_id} at exit: {self.detail}"


def offboard_loss_action(params: Mapping[str, float]) -> str:
    """'COM_OBL_RC_ACT = 4 (land)' — what PX4 does when our setpoints stop arriving."""
    value = params.get("COM_OBL_RC_ACT")
    if value is None:
        return "COM_OBL_RC_ACT unknown"
    return f"COM_OBL_RC_ACT = {int(value)} ({OFFBOARD_LOSS_ACTIONS.get(int(value), '?')})"


def secure_link_loss(link: VehicleLink) -> float | None:
    """Before arming: make PX4's offboard-loss failsafe land the vehicle (COM_OBL_RC_ACT =
    4) when its action would leave it in the air (position/altitude hold, stabilized, hold),
    since with the link cut no command of ours can reach it. Returns the previous value
    (to restore once the vehicle is down), or None when it already brings it down."""
    value = link.params.get("COM_OBL_RC_ACT")
    if value is None or int(value) not in _HOVERING_ACTIONS:
        return None
    link.set_param("COM_OBL_RC_ACT", LINK_LOSS_LAND)
    return value


def land_fleet(links: Mapping[int, VehicleLink], clock: Clock, *, wait_s: float,
               ack_timeout_s: float = 3.0,
               gcs: TlogRecorder | None = None) -> list[ExitState]:
    """The exit invariant: no vehicle is left armed in the air without a command that
    brings it down. Every vehicle (id → link) still armed, off the ground and not already
    landing or returning is commanded to land where it is (`VehicleLink.land_now`:
    NAV_LAND, superseding any HOLD in flight); the ACKs are awaited (ack_timeout_s, clock
    seconds) and the vehicles watched until all are on the ground, lost or wait_s passed.
    A vehicle counts as down once disarmed (PX4 disarms a landed vehicle by itself after
    COM_DISARM_LAND). A vehicle lost on its link is judged from the GCS stream (`gcs`, a
    second path) when it shows a fresh HEARTBEAT. Returns each vehicle's `ExitState`."""
    landing: dict[int, Any] = {}
    failed: dict[int, str] = {}
    for vid, link in links.items():
        try:
            link.poll()
            st = link.state()
            if st.armed and st.landed_state is not LandedState.ON_GROUND and (
                    st.mode not in _DESCENDING_MODES):
                landing[vid] = link.land_now()
        except LinkError as exc:
            failed[vid] = f"LAND not sent: {exc}"
    t0 = clock.now()
    while True:
        now = clock.now()
        for link in links.values():
            try:
                link.poll(0.01)
            except LinkError:
                continue
        for vid, pending in list(landing.items()):
            if isinstance(pending, str):
                continue
            try:
                if pending.check():
                    landing[vid] = "accepted"
            except LinkError as exc:
                failed[vid] = str(exc)
                landing[vid] = "refused"
        states = {vid: link.state() for vid, link in links.items()}
        acks_open = any(not isinstance(p, str) for p in landing.values())
        down = all(not st.armed or st.lost for st in states.values())  # landed: disarms
        if (not acks_open or now - t0 >= ack_timeout_s) and (down or now - t0 >= wait_s):
            break
        clock.sleep_until(now + 0.05)
    return [_exit_state(vid, states[vid], links[vid], clock.now(), landing.get(vid),
                        failed.get(vid), gcs) for vid in links]


def _exit_state(vid: int, st, link: VehicleLink, now: float, landing, failed: str | None,
                gcs: TlogRecorder | None) -> ExitState:
    ours = " (commanded by the ground station)" if landing == "accepted" else ""
    if st.lost and not st.armed:  # it cannot take off by itself
        return ExitState(vid, True, f"on the ground, disarmed when last heard "
                         f"({st.heartbeat_age(now):.1f} s ago)")
    if st.lost:
        seen = gcs.heartbeats.get(st.sysid or vid) if gcs is not None else None
        action = offboard_loss_action(link.params)
        if seen is not None and time.time() - seen[0] <= GCS_HEARTBEAT_FRESH_S:
            _, base_mode, custom_mode, _ = seen
            mode = Px4Mode.from_custom_mode(custom_mode)
            armed = bool(base_mode & 0x80)
            where = f"offboard link lost; on the GCS stream {time.time() - seen[0]:.1f} s ago"
            if not armed:
                return ExitState(vid, True, f"on the ground, disarmed, in {mode.name} ({where})")
            if mode in _DESCENDING_MODES:
                return ExitState(vid, True, f"PX4's failsafe engaged: {mode.name} ({where}; "
                                 f"{action})")
            return ExitState(vid, False, f"armed in {mode.name} ({where}; {action})")
        return ExitState(vid, False, f"no contact for {st.heartbeat_age(now):.1f} s and no "
                         f"GCS stream: PX4's offboard-loss failsafe ({action}) engages "
                         "COM_OF_LOSS_T after the last setpoint — not observed")
    if not st.armed:
        return ExitState(vid, True, "on the ground, disarmed")
    if st.landed_state is LandedState.ON_GROUND:
        return ExitState(vid, True, "on the ground, armed (PX4 disarms it after landing)")
    if st.mode in _DESCENDING_MODES:
        return ExitState(vid, True, f"{'landing' if st.mode is Px4Mode.LAND else 'returning'}"
                         f" ({st.mode.name}){ours}")
    return ExitState(vid, False, f"armed in the air in {st.mode.name}: "
                     f"{failed or 'LAND not confirmed'}")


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
        self.exits: list[ExitState] = []
        self._tlog: TlogRecorder | None = None
        self._notes: list[str] = []
        self._restore: dict[int, float] = {}  # vehicle id → COM_OBL_RC_ACT before the flight

    # ------------------------------------------------------------------ staging
    def open_links(self) -> None:
        """Bind every link's port (before a local fleet starts sending to it)."""
        origin = mission_origin(self.plan)
        # Receive work per link and poll: a quarter of its agent's slot of the round.
        budget_s = min(0.002, 0.25 / (self.config.agent.rate_hz * len(self.urls)))
        for vid, url in zip(self.plan.ids, self.urls, strict=True):
            link = VehicleLink(url, clock=self.clock, mission_origin=origin, target_system=vid,
                               params=DEFAULT_PARAMS + AIRFRAME_PARAMS,
                               signing_key=self.config.signing.for_vehicle(vid),
                               rx_budget_s=budget_s)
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
        for vid, link, error in zip(self.plan.ids, self.links, errors, strict=True):
            if isinstance(error, LinkError):
                raise PreflightError(f"vehicle {vid} ({link.url}) not answering: "
                                     f"{error}") from error
            if error is not None:
                raise error
        for vid, link in zip(self.plan.ids, self.links, strict=True):
            st = link.state()
            if st.system_status == MAV_STATE_UNINIT:
                raise PreflightError(f"vehicle {vid} ({link.url}): pre-flight checks failed "
                                     "(system_status MAV_STATE_UNINIT)")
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
        segments = [agent_segments(c, cfg.agent.rate_hz) for c in self.plan.curves]
        envelope = gamma_envelope(law, segments, cfg.schedules, self.start_t)
        for vid in self.plan.ids:
            tr = GammaTransport(vid, self.clock.now, timeout_s=cfg.gamma_timeout_s,
                                rx_drop_probability=cfg.gamma_drop, seed=cfg.seed + vid,
                                key=cfg.signing.mission, envelope=envelope,
                                max_rate_hz=2.0 * cfg.agent.rate_hz)
            tr.open()
            self.transports.append(tr)
        addresses = dict(zip(self.plan.ids, (tr.address for tr in self.transports),
                             strict=True))
        for vid, tr in zip(self.plan.ids, self.transports, strict=True):
            tr.set_peers({j: a for j, a in addresses.items() if j != vid})
        for k, (vid, link) in enumerate(zip(self.plan.ids, self.links, strict=True)):
            coord = ConsensusCoordinator(law, self.transports[k],
                                         schedule=cfg.schedules.get(vid))
            self.coordinators.append(coord)
            self.agents.append(VehicleAgent(
                link, segments[k], self.clock, coordinator=coord,
                controller=controller_for(link.params), config=cfg.agent,
                log=CycleLog(self.out_dir / f"vehicle_{vid}.jsonl"), start_t=self.start_t))

    # ------------------------------------------------------------------ flight
    def run(self, timeout_s: float | None = None) -> FlightResult:
        """Fly (after `preflight`), then — however the flight ended — land what is still
        flying (`land_fleet`), close everything and write the logs and the report. An
        interrupt (Ctrl-C, SIGTERM, SIGHUP) returns an interrupted result; any other
        exception is raised again once the vehicles are down and the logs written."""
        if math.isnan(self.start_t):
            raise RuntimeError("GroundStation.run called before preflight")
        if timeout_s is None:
            timeout_s = (self.start_t - self.clock.now()) + 3.0 * self.plan.t_final + 90.0
        live = None
        reports: list[AgentReport] = []
        error: BaseException | None = None
        try:
            self.secure_link_loss()
            self._build_agents()
            if self.config.live:
                from groundstation.live import LiveView

                live = LiveView(self).start()
            reports = run_agents(self.agents, self.clock, rate_hz=self.config.agent.rate_hz,
                                 timeout_s=timeout_s)
        except BaseException as exc:  # Ctrl-C / SIGTERM / SIGHUP, or a fault of our own
            error = exc
        signum = None
        with deferred() as late:  # a signal now must not cut the landing or the logs short
            if error is not None:
                self.interrupted = isinstance(error, KeyboardInterrupt)
                signum = error.signum if isinstance(error, Interrupted) else (
                    signal.SIGINT if self.interrupted else None)
                why = (f"interrupted ({describe(error)})" if self.interrupted else
                       f"ground station error: {type(error).__name__}: {error}")
                self._notes.append(f"{why}: every vehicle still flying commanded to LAND")
                for agent in self.agents:
                    agent.abort(why)  # those in the air are sent NAV_LAND
                reports = [a.report() for a in self.agents]
            self.land_all()
            if live is not None:
                live.stop()
            self.close()
            if late.signum is not None:
                self.interrupted, signum = True, late.signum
                self._notes.append(f"{Interrupted(late.signum).name} during the shutdown: "
                                   "ignored until every vehicle was handled")
            summary = self.write_run(reports)
        if error is not None and not isinstance(error, KeyboardInterrupt):
            raise error
        return FlightResult(tuple(reports), self.out_dir, summary, self.interrupted, signum,
                            tuple(self.exits))

    def secure_link_loss(self) -> None:
        """With `config.link_loss` "land": `secure_link_loss` on every vehicle (noted);
        PreflightError if a vehicle does not take it. With "keep": only noted."""
        for vid, link in zip(self.plan.ids, self.links, strict=True):
            before = offboard_loss_action(link.params)
            if self.config.link_loss == "keep":
                self._notes.append(f"vehicle {vid}: offboard-loss failsafe kept: {before}")
                continue
            try:
                previous = secure_link_loss(link)
            except LinkError as exc:
                raise PreflightError(f"vehicle {vid} ({link.url}): cannot make a lost link "
                                     f"land it: {exc}") from exc
            if previous is not None:
                self._restore[vid] = previous
                self._notes.append(f"vehicle {vid}: {before} would leave it in the air on "
                                   f"a lost link: set to {LINK_LOSS_LAND} (land) for the flight")

    def land_all(self) -> list[ExitState]:
        """`land_fleet` on every vehicle (the GCS stream as the second path), the exit
        states noted; then COM_OBL_RC_ACT restored on the vehicles that are down."""
        if not self.links:
            return []
        self.exits = land_fleet(dict(zip(self.plan.ids, self.links, strict=True)), self.clock,
                                wait_s=self.config.land_wait_s, gcs=self._tlog)
        self._notes.extend(e.line() for e in self.exits if e.detail != "on the ground, "
                           "disarmed")
        if not all(e.safe for e in self.exits):
            self._notes.append("WARNING: not every vehicle is known to be down or coming down")
        for vid, link in zip(self.plan.ids, self.links, strict=True):
            if vid not in self._restore:
                continue
            st = link.state()
            if st.armed or st.lost:
                why = "unreachable" if st.lost else "not down yet"
                self._notes.append(f"vehicle {vid}: COM_OBL_RC_ACT left at {LINK_LOSS_LAND} "
                                   f"(land): the vehicle was {why}")
                continue
            try:
                value = self._restore.pop(vid)
                link.set_param("COM_OBL_RC_ACT", value)
                self._notes.append(f"vehicle {vid}: COM_OBL_RC_ACT restored to {int(value)}")
            except LinkError as exc:
                self._notes.append(f"vehicle {vid}: COM_OBL_RC_ACT not restored: {exc}")
        return self.exits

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
        outcomes: dict[int, dict[str, Any]] = {}
        exits = {e.vehicle_id: e for e in self.exits}
        for vid, rep in zip(self.plan.ids, reports, strict=False):
            outcomes[vid] = {"phase": rep.phase.value, "reason": rep.reason}
            if vid in exits:
                outcomes[vid]["exit"] = exits[vid].detail
                outcomes[vid]["exit_safe"] = exits[vid].safe
            if rep.phase is not Phase.DONE:
                self._notes.append(f"vehicle {vid}: {rep.phase.value}: {rep.reason}")
        write_run_info(self.out_dir, RunInfo(
            kind="fly", mission=self.plan.mission.name, vehicle_ids=self.plan.ids,
            separation_m=float(self.plan.mission.separation.distance),
            rate_hz=self.config.agent.rate_hz,
            **gamma_counts(dict(zip(self.plan.ids, (tr.stats for tr in self.transports),
                                    strict=False))),
            outcomes=outcomes, notes=tuple(self._notes)))
        try:
            return build_report(self.out_dir)
        except ValueError as exc:  # e.g. nothing flew: keep the logs, say why
            return {"error": str(exc)}


def gamma_envelope(law: CoordinationLaw, segments: Sequence[Sequence[Bernstein]],
                   schedules: Mapping[int, OffsetSchedule], start_t: float) -> GammaEnvelope:
    """What the fleet's γ reports can be (`GammaEnvelope`): every agent starts coordinating
    at `start_t` with γ = the start of its first segment, within the law's bounds (2.16),
    reporting ξ = γ − offset with the offsets its schedule holds (0 without one)."""
    offsets = [o for sch in schedules.values() for o in sch.offsets]
    if len(schedules) < len(segments):
        offsets.append(0.0)
    return GammaEnvelope.for_fleet(law.limits, start_t, [segs[0].t0 for segs in segments],
                                   offsets, slack_s=0.5)


def gamma_counts(stats: Mapping[int, TransportStats]) -> dict:
    """run.json's γ counts from each receiver's transport stats (by vehicle id): sent, lost
    (sequence gaps never filled), rejected, spoofed (impostors), out of order, and per
    receiver and sender ``gamma_links`` {"rx": {"tx": {accepted, lost, out_of_order,
    implausible, spoofed}}}."""
    every = list(stats.values())
    return {
        "gamma_packets_sent": sum(s.sent for s in every),
        "gamma_packets_lost": sum(s.lost for s in every),
        "gamma_packets_rejected": sum(s.rejected for s in every),
        "gamma_packets_spoofed": sum(s.impostor for s in every),
        "gamma_packets_out_of_order": sum(s.out_of_order for s in every),
        "gamma_links": {str(rx): {str(tx): {"accepted": p.accepted, "lost": p.lost,
                                            "out_of_order": p.out_of_order,
                                            "implausible": p.implausible, "spoofed": p.spoofed}
                                  for tx, p in s.peers.items()}
                        for rx, s in stats.items()},
    }


#: Gains of the flights (per unit mass: k_p 1/s², k_v 1/s; attitude k_R 1/s of (5.12) as
#: printed). The thesis's k_p = k_v = 3 leave a slow disturbance d (m/s²) in p̂ as an error
#: ≈ d / k_p, and PX4's EKF2 leaves d ≈ 0.2–0.4 m/s² rms with 1 m/s² peaks (attitude
#: estimate off by 1–2°, velocity estimate errors at the start of a manoeuvre): k_p = 6
#: halves that error; k_v = 4.5 keeps ζ = k_v / (2 √k_p) ≈ 0.9; and k_R = 10 1/s (the
#: B.3.4 reading of (5.12), −2 k_R e_R̃ with the thesis's k_R = 5) keeps the outer loop
#: (√k_p ≈ 2.4 rad/s) 4× below the roll/pitch attitude loop.
FLIGHT_VT_GAINS = {"kp": 6.0, "kv": 4.5, "kR": 10.0}

#: PX4's default MC_YAW_P (1/s): the yaw gain of a vehicle that does not report its own.
PX4_MC_YAW_P = 2.8


def controller_for(params: Mapping[str, float]) -> VTController:
    """VT law (5.11)/(5.12) with `FLIGHT_VT_GAINS`, the vehicle's MPC_THR_HOVER /
    THR_MDL_FAC and, when the autopilot reports its SIH airframe, the linear drag
    compensated per unit mass.

    Yaw: the vehicle keeps its heading (`HoldHeading`: a fleet mission asks for none, and
    a turn to a new course is a large attitude error), and the yaw gain is PX4's own,
    k_R,yaw = MC_YAW_P (2.8 1/s by default, against the roll/pitch k_R = 10 1/s): PX4
    tracks yaw rate far more slowly than roll and pitch rate (SIH: τ ≈ 0.3 s and 0.1 s of
    delay, against 0.05 s), and at 10 1/s the yaw loop is unstable there (a limit cycle
    between the ±200°/s rate limits, whose yaw torque saturates the motors)."""
    mass = params.get("SIH_MASS", 1.0)
    drag = params.get("SIH_KDV", 0.0)
    config = ControllerConfig(
        mass_kg=mass if mass > 0 else 1.0,
        hover_thrust_norm=params.get("MPC_THR_HOVER", 0.5),
        thrust_model_factor=params.get("THR_MDL_FAC", 0.0),
        drag_n_s_per_m=max(drag, 0.0), kp=FLIGHT_VT_GAINS["kp"], kv=FLIGHT_VT_GAINS["kv"],
        kR=FLIGHT_VT_GAINS["kR"])
    yaw_p = params.get("MC_YAW_P", 0.0)
    config = dataclasses.replace(config, kR_yaw=yaw_p if yaw_p > 0.0 else PX4_MC_YAW_P)
    return VTController(config, HoldHeading())


def fly_sim(plan: Plan, out_dir: str | Path, *, speed_factor: float = 1.0,
            config: FlyConfig | None = None, physics=None,
            gcs_forward: tuple[str, int] | None = None, free_ports: bool = True,
            on_start: Callable[[GroundStation, object], None] | None = None) -> FlightResult:
    """Start an in-process mock fleet at the plan's start positions and fly `plan` on it.

    speed_factor: mock rate (1 = real time); the mission clock is the mock's simulated
    time (`sitl_mock.fleet.SimClock`). The mock's GCS stream goes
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
    keys = cfg.signing
    fleet = Fleet(FleetConfig(n_vehicles=n, spawn_ne=spawn, origin=GeoOrigin(
        o.lat_deg, o.lon_deg, o.alt_m), ports=ports, speed_factor=speed_factor,
        physics=physics if physics is not None else QuadrotorParams(),
        signing_key=keys.mission, signing_keys=tuple(
            (k + 1, keys.by_vehicle[vid]) for k, vid in enumerate(plan.ids)
            if vid in keys.by_vehicle)))
    cfg = dataclasses.replace(cfg, tlog_port=ports.gcs_send_port, gcs_forward=gcs_forward)
    # Mission time is the mock's simulated time: a machine too busy to keep the mock at
    # speed_factor × real time slows the mission with it (loop jitter still shows).
    gs = GroundStation(plan, fleet.urls(), out_dir, config=cfg, clock=fleet.clock())
    try:
        gs.open_links()
        fleet.start()
        gs.preflight()
        if on_start is not None:
            on_start(gs, fleet)
        result = gs.run()
    finally:
        gs.close()
        fleet.stop()
    # How well the machine kept the mock at speed_factor (the run's load, for its reader).
    result.summary["mock_realtime_factor"] = fleet.realtime_factor
    (result.run_dir / "summary.json").write_text(json.dumps(result.summary, indent=1))
    return result
