"""The ground station: plan, connect N vehicles, stage, fly the coordinated mission, report.

The thesis's framework (Figure 2.1) as one object. `GroundStation(plan, urls, out_dir)`
does no I/O; `preflight()` connects one `VehicleLink` per vehicle (mission vehicle order,
MAVLink system id = vehicle id) with every vehicle's own local origin mapped into the
mission frame through the mission origin, and refuses to go on — before anything arms —
when the mission's origin is left at its default (unless taken from a vehicle,
`FlyConfig.origin_from_vehicle`), the plan leaves the mission's geofence, a vehicle does
not answer (a vehicle heard under another system id is named), stays booting
(system_status UNINIT; a booting vehicle is waited for, and the user told so), is
unhealthy by what PX4 publishes, is already armed, has an EKF origin far from the mission
origin or an offboard-loss failsafe that does nothing useful (what PX4 will do is said),
is too far from its plan start or would transit too fast, or when the staging transits
(each vehicle from where it actually is to its plan start, all ending at one common time)
come closer than the mission's separation E (certified on the Bernstein curves with
`planner.distance.pairwise_temporal_distance`); the checks are `groundstation.staging`'s.
Every refusal carries PX4's own words (its STATUSTEXTs) next to coopmav's. `run()` then
gives every vehicle a
`VehicleAgent` whose γ comes from a `ConsensusCoordinator` over its own γ endpoint on
the process's `GammaHub` (agents in one process hand γ to each other in memory, processes
over UDP on loopback; agents talk only through the endpoint, so moving one to a companion
computer — `coopmav agent`, a `GammaTransport` of its own — changes addresses only),
serves all agents from one thread
(`run_agents`) — or, with `FlyConfig.agent_processes` > 1, hands the vehicles to that
many worker processes flying the same agents (`groundstation.workers`) and takes the
links back afterwards — optionally shows the live table, and writes the run directory
(`groundstation.report`), including a MAVLink telemetry log recorded on the GCS port.

Whatever ends a run — the mission done, a timeout, Ctrl-C / SIGTERM / SIGHUP
(`groundstation.shutdown`), a fault in the ground station itself — `land_fleet` runs before
it lets go: every vehicle still armed in the air is commanded to land where it is and
watched down (bounded), and each one's state at exit is reported (run.json outcomes and the
report's notes): on the ground, landing, PX4's own failsafe engaged (seen on the offboard
link or on the GCS stream), or — only if nothing can be known — why not. Before anything
arms, `run` makes PX4's offboard-loss failsafe land each vehicle (COM_OBL_RC_ACT = 4) if it
would otherwise hover: with the link cut, that is the only command that can bring it down.
What PX4 said during the run (every STATUSTEXT, per vehicle) is kept in run.json for the
report.

`fly_sim(plan, out_dir, ...)` does the same against an in-process `sitl_mock.Fleet`
spawned at the plan's start positions (the `--sim` of `coopmav fly` and `coopmav demo`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from coordination.coordinator import (
    FLIGHT_GAINS,
    ConsensusCoordinator,
    OffsetSchedule,
    VehicleCapability,
    gamma_limits_for_plan,
)
from coordination.law import CoordinationGains, CoordinationLaw
from coordination.transport import (
    GammaEndpoint,
    GammaEnvelope,
    GammaHub,
    HubEndpoint,
    TransportStats,
)
from groundstation.report import RunInfo, build_report, write_run_info
from groundstation.settings import GAMMA_TRANSPORTS, LINK_LOSS_CHOICES
from groundstation.shutdown import Interrupted, deferred, describe
from groundstation.staging import (
    OFFBOARD_LOSS_ACTIONS,
    PreflightError,
    PreflightLimits,
    agent_segments,
    check_ekf_origins,
    check_geofence,
    check_origin,
    check_transit_bounds,
    check_transits,
    health_problems,
    mission_geofence,
    mission_origin,
    offboard_loss_failsafe,
    px4_words,
    staging_transits,
)
from groundstation.tlog import TlogRecorder
from groundstation.workers import AgentWorkers
from offboard.agent import (
    BOOTING_STATES,
    AgentConfig,
    AgentReport,
    Phase,
    VehicleAgent,
    run_agents,
)
from offboard.clock import Clock, ScaledClock
from offboard.control import ControllerConfig, VTController
from offboard.cycle_log import CycleLog
from offboard.link import (
    DEFAULT_PARAMS,
    LandedState,
    LinkError,
    Px4Mode,
    VehicleLink,
    quiet_streams,
    state_name,
)
from offboard.yaw import HoldHeading
from planner.bernstein import Bernstein
from planner.mission import Origin
from planner.plan import Plan
from sitl_mock.keyfile import SigningKeys

if TYPE_CHECKING:
    from groundstation.snapshot import RemoteVehicle
    from sitl_mock.fleet import PaceRecord

#: Extra parameters read at connect: the SIH airframe (mass, linear drag) when present,
#: so the VT law compensates the simulated drag (real vehicles simply lack them), and PX4's
#: yaw attitude gain, which the law's yaw gain follows (`controller_for`).
AIRFRAME_PARAMS = ("SIH_MASS", "SIH_KDV", "MC_YAW_P")
#: PX4's data-link-loss failsafe, read to say what happens when our heartbeat stops.
DATALINK_PARAMS = ("NAV_DLL_ACT", "COM_DL_LOSS_T")
#: Seconds (mission clock) the links are still heard after a vehicle stopped short.
LAST_WORDS_S = 0.5
#: Command round trips of an agent's staging after its pre-stream: OFFBOARD, then arming,
#: each awaited until the vehicle shows it (`offboard.agent`).
STAGING_ROUND_TRIPS = 2
#: The common start's margin, in the worst command round trip the pre-flight checks
#: measured (`StagingBudget`), and its least value (s): it takes what the staging does
#: besides its round trips (the agents built, the collector's full pass before their loop,
#: a thread waiting for a core), which a loaded machine stretches as it stretches the
#: round trips. On a real-time mission clock (a mock or PX4 in a process of its own) the
#: transits of the suite's flights began up to 0.6 s after the budget (load 5-8; never
#: late on the in-process mock's clock, which stalls with the ground station).
START_MARGIN_ROUND_TRIPS = 10.0
START_MARGIN_MIN_S = 1.5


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
    start_margin_s: added to the slowest staging estimate to fix the common start time;
    None: derived from the command round trips the pre-flight checks measured
    (`StagingBudget`).
    schedules: vehicle id → `OffsetSchedule` (on-line offsets). tlog_port: UDP port of the
    vehicles' GCS stream to record as telemetry.tlog (None: no tlog); gcs_forward: relay
    that stream to a GCS there (`TlogRecorder`). live: rich table. signing: MAVLink 2
    keys — each vehicle link signed with its vehicle's key (else the mission key), the γ
    transport with the mission key (`sitl_mock.keyfile.SigningKeys`).
    link_loss: "land" — before arming, set each vehicle's offboard-loss action
    (COM_OBL_RC_ACT) to land if it would leave the vehicle in the air (restored after the
    flight once it is down); "keep" — leave it (the exit report says what PX4 will do).
    land_wait_s: how long the exit path watches vehicles it commanded to land come down.
    preflight: bounds of the pre-flight checks. require_origin: refuse a mission whose
    origin is left at its default (real vehicles; a mock fleet spawned in the mission frame
    needs none). origin_from_vehicle: take the mission origin from this vehicle's EKF
    origin instead. gamma_transport: what carries γ between the agents, "udp" (loopback
    unicast) or "zenoh" (Zenoh peers meshed on loopback, `coordination.zenoh_transport`).
    agent_processes: serve the agents from this many worker processes
    (`groundstation.workers`; UDP γ, a `ScaledClock` mission clock; live views read the
    workers' reports); 1 = all in the ground station's process.
    """

    agent: AgentConfig = field(default_factory=default_agent_config)
    gains: CoordinationGains = FLIGHT_GAINS
    capability: VehicleCapability = field(default_factory=VehicleCapability)
    gamma_timeout_s: float = 0.5
    gamma_drop: float = 0.0
    connect_timeout_s: float = 10.0
    start_margin_s: float | None = None
    schedules: Mapping[int, OffsetSchedule] = field(default_factory=dict)
    tlog_port: int | None = None
    gcs_forward: tuple[str, int] | None = None
    live: bool = False
    seed: int = 0
    signing: SigningKeys = field(default_factory=SigningKeys)
    link_loss: str = "land"
    land_wait_s: float = 30.0
    preflight: PreflightLimits = field(default_factory=PreflightLimits)
    require_origin: bool = True
    origin_from_vehicle: int | None = None
    gamma_transport: str = "udp"
    agent_processes: int = 1

    def __post_init__(self) -> None:
        if not (isinstance(self.agent_processes, int) and self.agent_processes >= 1):
            raise ValueError(f"FlyConfig.agent_processes must be an integer >= 1, got "
                             f"{self.agent_processes!r}")
        if self.agent_processes > 1 and self.gamma_transport != "udp":
            raise ValueError("FlyConfig.agent_processes > 1 carries γ between the workers "
                             f"over UDP: gamma_transport must be 'udp', got "
                             f"{self.gamma_transport!r}")
        if self.gamma_transport not in GAMMA_TRANSPORTS:
            raise ValueError(f"FlyConfig.gamma_transport must be one of {GAMMA_TRANSPORTS}, "
                             f"got {self.gamma_transport!r}")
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


#: PX4's offboard-loss actions (COM_OBL_RC_ACT, `groundstation.staging.OFFBOARD_LOSS_ACTIONS`):
#: 0, 1, 2 and 5 leave the vehicle in the air.
LINK_LOSS_LAND = 4
_HOVERING_ACTIONS = frozenset({0, 1, 2, 5})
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
    name = OFFBOARD_LOSS_ACTIONS[int(value)].name if int(value) in OFFBOARD_LOSS_ACTIONS \
        else "?"
    return f"COM_OBL_RC_ACT = {int(value)} ({name})"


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


def open_vehicle_link(vid: int, url: str, config: FlyConfig, clock: Clock, origin,
                      *, served: int) -> VehicleLink:
    """Vehicle vid's `VehicleLink` at url, opened (its port bound), with the ground
    station's parameters and the receive budget of a process serving `served` links: a
    quarter of one agent's slot of the round. PreflightError if the port cannot open."""
    budget_s = min(0.002, 0.25 / (config.agent.rate_hz * served))
    link = VehicleLink(url, clock=clock, mission_origin=origin, target_system=vid,
                       params=DEFAULT_PARAMS + AIRFRAME_PARAMS + DATALINK_PARAMS,
                       signing_key=config.signing.for_vehicle(vid), rx_budget_s=budget_s,
                       quiet_streams=quiet_streams(imu=config.agent.estimate_hover_thrust))
    try:
        link.open()
    except LinkError as exc:
        raise PreflightError(f"vehicle {vid}: {exc}") from exc
    return link


def connect_links(ids: Sequence[int], links: Sequence[VehicleLink], timeout_s: float) -> None:
    """Connect all links at once (each waits for its heartbeat, origin, parameters; polled
    by the caller afterwards); PreflightError naming the first vehicle that does not answer."""
    with ThreadPoolExecutor(max_workers=max(1, min(len(links), 32))) as pool:
        futures = [pool.submit(link.connect, timeout_s, background=False) for link in links]
        errors = [f.exception() for f in futures]
    for vid, link, error in zip(ids, links, errors, strict=True):
        if isinstance(error, LinkError):
            raise PreflightError(f"vehicle {vid} ({link.url}) not answering: "
                                 f"{error}") from error
        if error is not None:
            raise error


def fleet_coordination(plan: Plan, config: FlyConfig, start_t: float
                       ) -> tuple[CoordinationLaw, list[list[Bernstein]], GammaEnvelope]:
    """The fleet's γ law (6.5) with its bounds (2.19), each vehicle's agent segments and the
    `GammaEnvelope` of the fleet's γ reports — the same in every process that flies agents."""
    law = CoordinationLaw(config.gains, gamma_limits_for_plan(plan.curves, config.capability))
    segments = [agent_segments(c, config.agent.rate_hz) for c in plan.curves]
    return law, segments, gamma_envelope(law, segments, config.schedules, start_t)


def open_gamma_hub(ids: Sequence[int], config: FlyConfig, clock: Clock,
                   envelope: GammaEnvelope | None) -> tuple[GammaHub, list[HubEndpoint]]:
    """This process's opened UDP `GammaHub` (loopback, ephemeral port: every id's γ
    address) and one opened endpoint on it per vehicle id; peers not set yet
    (`GammaHub.set_peers` once every process's address is known); an envelope of None is
    set later (`GammaEndpoint.envelope`, before any γ flows)."""
    hub = GammaHub(key=config.signing.mission).open()
    return hub, [hub.endpoint(vid, clock.now, timeout_s=config.gamma_timeout_s,
                              rx_drop_probability=config.gamma_drop, seed=config.seed + vid,
                              envelope=envelope, max_rate_hz=2.0 * config.agent.rate_hz).open()
                 for vid in ids]


def build_agent(vid: int, link: VehicleLink, transport: GammaEndpoint, law: CoordinationLaw,
                segments: Sequence[Bernstein], config: FlyConfig, clock: Clock,
                out_dir: Path, start_t: float) -> tuple[ConsensusCoordinator, VehicleAgent]:
    """Vehicle vid's coordinator (γ over `transport`) and agent (the flight VT law,
    `controller_for` its parameters; cycles logged to vehicle_<vid>.jsonl)."""
    coord = ConsensusCoordinator(law, transport, schedule=config.schedules.get(vid))
    return coord, VehicleAgent(link, segments, clock, coordinator=coord,
                               controller=controller_for(link.params), config=config.agent,
                               log=CycleLog(out_dir / f"vehicle_{vid}.jsonl"), start_t=start_t)


@dataclass(frozen=True)
class StagingBudget:
    """How long the ground station gives the agents to stage (mission-clock seconds):
    from the end of the pre-flight checks to every transit's start (`staging_s`), then
    `margin_s` after the slowest transit to the common start. Derived from `round_trip_s`,
    the slowest answer (COMMAND_ACK) of any vehicle to the checks' requests: the staging
    is the agents' pre-stream, then a round trip for each of the `secured` vehicles whose
    offboard-loss action is set before they start (one PARAM_SET after another,
    `secure_link_loss`) and `STAGING_ROUND_TRIPS` per agent, each and a control period
    (an agent sees an answer at its next cycle); the margin
    `START_MARGIN_ROUND_TRIPS` round trips, at least `START_MARGIN_MIN_S` (or
    `FlyConfig.start_margin_s`). Without a measured round trip (a vehicle did not answer in
    time): two thirds of the agents' command timeout for the commands and a margin of 2 s."""

    round_trip_s: float
    staging_s: float
    margin_s: float

    @classmethod
    def derive(cls, round_trip_s: float, secured: int, agent: AgentConfig,
               margin_s: float | None) -> StagingBudget:
        if math.isfinite(round_trip_s):
            commands = (secured + STAGING_ROUND_TRIPS) * (round_trip_s + 1.0 / agent.rate_hz)
            derived = max(START_MARGIN_MIN_S, START_MARGIN_ROUND_TRIPS * round_trip_s)
        else:
            commands, derived = 2.0 * agent.command_timeout_s / 3.0, 2.0
        return cls(round_trip_s, agent.prestream_s + commands,
                   derived if margin_s is None else margin_s)

    def line(self) -> str:
        measured = (f"slowest command round trip {1e3 * self.round_trip_s:.0f} ms"
                    if math.isfinite(self.round_trip_s) else "no command round trip measured")
        return (f"staging: {measured}; the transits start {self.staging_s:.2f} s after the "
                f"checks, the common start {self.margin_s:.2f} s after the slowest")


class GroundStation:
    """Fly `plan` on the vehicles at `urls` (one per plan vehicle, same order); see the
    module docstring. The constructor does no I/O."""

    def __init__(self, plan: Plan, urls: Sequence[str], out_dir: str | Path, *,
                 config: FlyConfig | None = None, clock: Clock | None = None,
                 say: Callable[[str], None] | None = None) -> None:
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
        if (self.config.origin_from_vehicle is not None
                and self.config.origin_from_vehicle not in plan.ids):
            raise ValueError(f"origin_from_vehicle: vehicle {self.config.origin_from_vehicle} "
                             f"is not in the plan (ids {plan.ids})")
        self._say = say
        self.clock = clock if clock is not None else ScaledClock(1.0)
        self.links: list[VehicleLink] = []
        self.transports: list[GammaEndpoint] = []
        self.hub: GammaHub | None = None  # the agents' γ hub when they fly in this process
        self.coordinators: list[ConsensusCoordinator] = []
        self.agents: list[VehicleAgent] = []
        self.start_t = math.nan
        self.staging: StagingBudget | None = None  # set by `preflight`
        self._round_trip_s = math.nan  # the checks' slowest COMMAND_ACK (`_check_vehicles`)
        self.interrupted = False
        self.exits: list[ExitState] = []
        self._tlog: TlogRecorder | None = None
        self._notes: list[str] = []
        self._restore: dict[int, float] = {}  # vehicle id → COM_OBL_RC_ACT before the flight
        self.simulator_pace: Callable[[], PaceRecord] | None = None
        """For a mock fleet: returns its `sitl_mock.fleet.PaceRecord` (run.json, report)."""
        self.after_flight: Callable[[], None] | None = None
        """Called once the vehicles are handled and the links closed, before the run is
        written (`fly_sim`: stops the mock, whose pace then covers the flight only and
        which would otherwise fall behind real time beside the report's plots)."""
        self.workers: AgentWorkers | None = None  # with config.agent_processes > 1
        self._workers_ended = False
        self._gamma_stats: dict[int, TransportStats] = {}  # γ counters, by vehicle id
        self._hub_stats: list[TransportStats] = []  # the workers' γ hubs' counters
        self._worker_statustexts: dict[int, tuple[tuple[float, int, str], ...]] = {}
        self.live_hz = 0.0  # live views' rate (`watch`): the workers report at it
        if self.config.agent_processes > 1 and not isinstance(self.clock, ScaledClock):
            raise ValueError("agent_processes > 1: the workers share the mission clock only "
                             f"as a ScaledClock, got {type(self.clock).__name__}")

    def watch(self, rate_hz: float) -> None:
        """A live view reads this ground station `rate_hz` times a second (before `run`):
        agents flown by worker processes then report their vehicles at least that often."""
        self.live_hz = max(self.live_hz, float(rate_hz))

    @property
    def remote(self) -> Mapping[int, RemoteVehicle]:
        """The vehicles flown by worker processes as last reported, by id
        (`groundstation.snapshot.RemoteVehicle`; empty in the one-process layout)."""
        return self.workers.live if self.workers is not None else {}

    # ------------------------------------------------------------------ staging
    def open_links(self) -> None:
        """Bind every link's port (before a local fleet starts sending to it)."""
        origin = mission_origin(self.plan)
        for vid, url in zip(self.plan.ids, self.urls, strict=True):
            self.links.append(open_vehicle_link(vid, url, self.config, self.clock, origin,
                                                served=len(self.urls)))

    def say(self, text: str) -> None:
        """Tell the user (the `say` callback) and keep it for the report's notes."""
        self._notes.append(text)
        if self._say is not None:
            self._say(text)

    def preflight(self) -> None:
        """Check the mission, connect and check every vehicle, fix the common start time,
        check the staging (see the module docstring); PreflightError before anything arms."""
        cfg = self.config
        if cfg.require_origin and cfg.origin_from_vehicle is None:
            check_origin(self.plan.mission)
        check_geofence(mission_geofence(self.plan.mission),
                       {vid: [c] for vid, c in zip(self.plan.ids, self.plan.curves,
                                                   strict=True)})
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
        connect_links(self.plan.ids, self.links, self.config.connect_timeout_s)
        if cfg.origin_from_vehicle is not None:
            self._take_origin_from(cfg.origin_from_vehicle)
        self._wait_for_boot()
        self._check_vehicles()
        for link in self.links:  # drain what arrived while the others connected
            link.poll()
        p0 = np.array([link.state().p_enu for link in self.links])
        if not np.all(np.isfinite(p0)):
            raise PreflightError("staging: a vehicle reports no position")
        t0 = self.clock.now()
        c = cfg.agent
        secured = sum(self._secures(link) for link in self.links)
        self.staging = StagingBudget.derive(self._round_trip_s, secured, c, cfg.start_margin_s)
        staging = self.staging.staging_s
        transits = staging_transits(self.plan, p0, t0 + staging, -math.inf, c)
        lim = cfg.preflight
        check_transit_bounds(self.plan.ids, p0, transits, lim.max_transit_m,
                             lim.max_transit_speed_mps or c.transit_speed_mps)
        self.start_t = max(s.tf for s in transits) + self.staging.margin_s
        self._notes.append(f"{self.staging.line()} (transits from t = {t0 + staging:.2f} s, "
                           f"common start t = {self.start_t:.2f} s)")
        check_transits(self.plan, staging_transits(self.plan, p0, t0 + staging,
                                                   self.start_t, c))

    def _secures(self, link: VehicleLink) -> bool:
        """Whether `secure_link_loss` will set this vehicle's offboard-loss action."""
        action = link.params.get("COM_OBL_RC_ACT")
        return self._flight_params(link.params).get("COM_OBL_RC_ACT") != action

    def _take_origin_from(self, vid: int) -> None:
        """The mission origin := vehicle vid's EKF origin, said and used by every link."""
        link = self.links[self.plan.ids.index(vid)]
        o = link.vehicle_origin
        if o is None:
            raise PreflightError(f"vehicle {vid} ({link.url}): no EKF origin to take the "
                                 "mission origin from (GPS_GLOBAL_ORIGIN / HOME_POSITION)")
        self.plan = dataclasses.replace(self.plan, mission=dataclasses.replace(
            self.plan.mission, origin=Origin(o.lat_deg, o.lon_deg, o.alt_m)))
        for other in self.links:
            other.set_mission_origin(o)
        self.say(f"mission origin: vehicle {vid}'s EKF origin, lat {o.lat_deg:.7f}, lon "
                 f"{o.lon_deg:.7f}, alt {o.alt_m:.2f} m (--origin-from-vehicle {vid})")

    def _poll_all(self, timeout: float = 0.01) -> None:
        for link in self.links:
            link.poll(timeout / len(self.links))

    def _wait_for_boot(self) -> None:
        """Wait (up to the boot timeout, mission clock) while a vehicle reports it is booting
        (system_status UNINIT/BOOT/CALIBRATING: PX4 until its pre-flight checks first
        pass), saying so once per vehicle; PreflightError with PX4's words if it stays."""
        timeout = self.config.preflight.boot_timeout_s
        deadline = self.clock.now() + timeout
        told: set[int] = set()
        while True:
            booting = [(vid, link) for vid, link in zip(self.plan.ids, self.links, strict=True)
                       if link.state().system_status in BOOTING_STATES]
            if not booting:
                return
            for vid, link in booting:
                if vid in told:
                    continue
                told.add(vid)
                st = link.state()
                if st.mode is Px4Mode.OFFBOARD and not st.armed:
                    # Left in OFFBOARD: after "Disarmed by landing" PX4 returns to the last
                    # user mode that allows arming (`src/modules/commander/
                    # UserModeIntention.cpp` onDisarm), OFFBOARD after an offboard flight.
                    # With no setpoints its checks for that mode fail, and they would until
                    # our agents stream. HOLD needs none; the agents ask for OFFBOARD later.
                    self.say(f"vehicle {vid}: disarmed in OFFBOARD with no setpoints, so PX4 "
                             "reports UNINIT: switching it to HOLD")
                    link.set_mode_command(Px4Mode.HOLD)
                    continue
                self.say(f"vehicle {vid}: PX4 still booting (system_status "
                         f"{state_name(st.system_status)}), waiting up to {timeout:g} s")
            if self.clock.now() >= deadline:
                vid, link = booting[0]
                raise PreflightError(
                    f"vehicle {vid} ({link.url}): not ready after {timeout:g} s (system_status "
                    f"{state_name(link.state().system_status)}: PX4 is still booting or its "
                    "pre-flight checks fail)" + px4_words(link.statustexts()))
            self._poll_all()

    def _check_vehicles(self) -> None:
        """Health, armed state, EKF origins and failsafe parameters of every vehicle."""
        lim = self.config.preflight
        sent = self.clock.now()
        # GPS_RAW_INT is off at connect; home may be new since boot. Their answers time
        # the vehicles' command round trips (`StagingBudget`).
        asked = [(link.request_message("GPS_RAW_INT"), link.request_message("HOME_POSITION"))
                 for link in self.links]
        waiting = dict(enumerate(asked))  # link index → its requests not all answered
        answered: list[float] = []
        # PX4 raises the pre-arm bit and its last health bits a moment after it leaves
        # UNINIT: problems count once they outlast the health timeout. The answers are
        # waited for as long as the agents would wait for a command.
        deadline = self.clock.now() + lim.health_timeout_s
        answer_by = sent + self.config.agent.command_timeout_s
        while True:
            now = self.clock.now()
            for k, requests in list(waiting.items()):
                if all(r.done for r in requests):
                    answered.append(now - sent)
                    del waiting[k]
            unhealthy = any(health_problems(link.health(), lim.min_battery_pct)
                            for link in self.links)
            if not ((unhealthy and now < deadline) or (waiting and now < answer_by)):
                break
            self._poll_all()
        self._round_trip_s = max(answered) if answered and not waiting else math.nan
        said: dict[str, list[int]] = {}
        for vid, link in zip(self.plan.ids, self.links, strict=True):
            st = link.state()
            if st.armed:
                raise PreflightError(f"vehicle {vid} ({link.url}): already armed")
            if not st.origin_known:
                raise PreflightError(f"vehicle {vid} ({link.url}): no local origin "
                                     "(GPS_GLOBAL_ORIGIN/HOME_POSITION)")
            problems = health_problems(link.health(), lim.min_battery_pct)
            if problems:
                raise PreflightError(f"vehicle {vid} ({link.url}): not fit to fly: "
                                     + "; ".join(problems) + px4_words(link.statustexts()))
            flight = self._flight_params(link.params)
            text, refused = offboard_loss_failsafe(flight, lim.max_offboard_loss_s)
            if flight.get("COM_OBL_RC_ACT") != link.params.get("COM_OBL_RC_ACT"):
                text += (f", set from {offboard_loss_action(link.params)} for the flight "
                         "(--link-loss land)")
            if refused:
                raise PreflightError(f"vehicle {vid} ({link.url}): {refused} ({text})")
            said.setdefault(text, []).append(vid)
        origins = {vid: link.vehicle_origin for vid, link in zip(self.plan.ids, self.links,
                                                                 strict=True)}
        check_ekf_origins(mission_origin(self.plan),
                          {vid: o for vid, o in origins.items() if o is not None},
                          lim.origin_tolerance_m)
        for text, vids in said.items():
            self.say(f"vehicle{'s' if len(vids) > 1 else ''} "
                     f"{', '.join(map(str, vids))}: {text}")

    def _flight_params(self, params: Mapping[str, float]) -> dict[str, float]:
        """The failsafe parameters the vehicle will fly with: with `link_loss` "land",
        `secure_link_loss` makes a hovering offboard-loss action land before arming."""
        out = dict(params)
        action = out.get("COM_OBL_RC_ACT")
        if (self.config.link_loss == "land" and action is not None
                and int(action) in _HOVERING_ACTIONS):
            out["COM_OBL_RC_ACT"] = LINK_LOSS_LAND
        return out

    def _build_agents(self) -> None:
        cfg = self.config
        law, segments, envelope = fleet_coordination(self.plan, cfg, self.start_t)
        if cfg.gamma_transport == "zenoh":
            self.transports.extend(self._zenoh_transports(envelope))
        else:
            self.hub, udp = open_gamma_hub(self.plan.ids, cfg, self.clock, envelope)
            self.transports.extend(udp)
            self.hub.set_peers(dict.fromkeys(self.plan.ids, self.hub.address))
        for k, (vid, link) in enumerate(zip(self.plan.ids, self.links, strict=True)):
            coord, agent = build_agent(vid, link, self.transports[k], law, segments[k], cfg,
                                       self.clock, self.out_dir, self.start_t)
            self.coordinators.append(coord)
            self.agents.append(agent)

    def _zenoh_transports(self, envelope: GammaEnvelope) -> list[GammaEndpoint]:
        """One Zenoh peer per vehicle, meshed on loopback, each admitting the others' ids
        (the same settings as the UDP transports)."""
        from coordination.zenoh_transport import ZenohGammaTransport, open_zenoh_mesh

        cfg, ids = self.config, self.plan.ids

        def make(vid: int, connect: list[str]) -> ZenohGammaTransport:
            return ZenohGammaTransport(
                vid, self.clock.now, connect=connect, peer_ids=[j for j in ids if j != vid],
                timeout_s=cfg.gamma_timeout_s, rx_drop_probability=cfg.gamma_drop,
                seed=cfg.seed + vid, key=cfg.signing.mission, envelope=envelope,
                max_rate_hz=2.0 * cfg.agent.rate_hz)

        return list(open_zenoh_mesh(ids, make))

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
            if self.config.live:
                from groundstation.live import LiveView

                live = LiveView(self)
                self.watch(live.refresh_hz)
            if self.config.agent_processes > 1:
                if live is not None:
                    live.start()
                reports = self._run_workers(timeout_s)
            else:
                self._build_agents()
                if live is not None:
                    live.start()
                reports = run_agents(self.agents, self.clock,
                                     rate_hz=self.config.agent.rate_hz, timeout_s=timeout_s)
            if any(r.phase is not Phase.DONE for r in reports):
                self._hear_last_words()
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
                if self.workers is not None:  # each worker aborts its agents likewise
                    reports = self._end_workers()
            self.land_all()
            if live is not None:
                live.stop()
            self.close()
            if self.after_flight is not None:
                self.after_flight()
            if late.signum is not None:
                self.interrupted, signum = True, late.signum
                self._notes.append(f"{Interrupted(late.signum).name} during the shutdown: "
                                   "ignored until every vehicle was handled")
            summary = self.write_run(reports)
        if error is not None and not isinstance(error, KeyboardInterrupt):
            raise error
        return FlightResult(tuple(reports), self.out_dir, summary, self.interrupted, signum,
                            tuple(self.exits))

    # ------------------------------------------------------------------ agent workers
    def _run_workers(self, timeout_s: float) -> list[AgentReport]:
        """Fly with the agents in `config.agent_processes` workers (`groundstation.workers`):
        hand the vehicles over (this process's links closed, the schedule shifted by the
        hand-over time), serve until every worker reported, landing the vehicles of a worker
        that dies; then take the links back."""
        assert isinstance(self.clock, ScaledClock)
        t0 = self.clock.now()
        for link in self.links:  # the workers bind the same ports
            link.close()
        self.workers = AgentWorkers(self.plan, self.urls, self.config,
                                    clock_zero=self.clock.monotonic_at_zero,
                                    speed_factor=self.clock.speed_factor, out_dir=self.out_dir,
                                    processes=self.config.agent_processes,
                                    live_hz=self.live_hz)
        addresses = self.workers.start()
        # Connecting took the time it took: staging and start shift together, so the
        # transits checked in preflight are the ones flown; and the agents' timeout counts
        # from their start, as `run_agents` counts it in one process (the schedule it was
        # derived from shifted too).
        handover = self.clock.now() - t0
        self.start_t += handover
        self._notes.append(f"worker hand-over: {handover:.2f} s for the agent workers to take "
                           f"the vehicles over; the staging and the common start moved as much "
                           f"(t = {self.start_t:.2f} s)")
        self.workers.go(self.start_t, addresses, timeout_s)
        self.workers.wait(self._land_lost)
        return self._end_workers()

    def _end_workers(self) -> list[AgentReport]:
        """Stop what still runs, keep the workers' words, take the links back."""
        workers = self.workers
        assert workers is not None
        if self._workers_ended:
            return workers.reports()
        self._workers_ended = True
        workers.stop()
        for why in workers.lost.values():
            self._notes.append(why)
        for result in workers.results.values():
            self._gamma_stats.update(result.gamma_stats)
            if result.hub_stats is not None:
                self._hub_stats.append(result.hub_stats)
            self._worker_statustexts.update(result.statustexts)
            if result.error is not None:
                self._notes.append(f"agent worker: {result.error}")
        self._reopen_links(self.plan.ids)
        return workers.reports()

    def _land_lost(self, ids: tuple[int, ...], why: str) -> None:
        """A worker died with its agents unfinished: its vehicles, whose setpoints stopped,
        are commanded to land from here at once (watched down by `land_all` at the end)."""
        self.say(f"{why}: its vehicles are commanded to LAND")
        links = self._reopen_links(ids)
        land_fleet(links, self.clock, wait_s=0.0, gcs=self._tlog)

    def _reopen_links(self, ids: Sequence[int]) -> dict[int, VehicleLink]:
        """Open the links of vehicles `ids` again (their worker has let go of the ports)
        and wait (bounded by the heartbeat timeout) for a heartbeat heard since: the
        state the link kept is from before the flight."""
        links = {vid: self.links[self.plan.ids.index(vid)] for vid in ids}
        t0 = self.clock.now()
        for vid, link in links.items():
            try:
                link.open()
            except LinkError as exc:
                self._notes.append(f"vehicle {vid}: link not reopened: {exc}")
        waiting = dict(links)
        while waiting:
            for vid, link in list(waiting.items()):
                try:
                    link.poll(0.01 / len(links))
                except LinkError:
                    waiting.pop(vid)
                    continue
                st = link.state()
                if st.heartbeat_age(self.clock.now()) <= self.clock.now() - t0 or st.lost:
                    waiting.pop(vid)
        return links

    def _hear_last_words(self, seconds: float = LAST_WORDS_S) -> None:
        """Keep polling the links a moment after a vehicle stopped short: PX4 sends its
        reasons (STATUSTEXT) just after the refusal or failsafe that ended the agent."""
        deadline = self.clock.now() + seconds
        while self.clock.now() < deadline:
            try:
                self._poll_all()
            except LinkError:
                return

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
        if self.hub is not None:
            self._hub_stats = [self.hub.stats]
            self.hub.close()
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
        pace = self.simulator_pace() if self.simulator_pace is not None else None
        if pace is not None and pace.fell_behind:
            self._notes.append(f"the mock autopilot fell behind real time: {pace.summary()} "
                               "(heartbeats and telemetry came late)")
        write_run_info(self.out_dir, RunInfo(
            kind="fly", mission=self.plan.mission.name, vehicle_ids=self.plan.ids,
            separation_m=float(self.plan.mission.separation.distance),
            tracking_allowance_m=self.plan.mission.separation.tracking_allowance,
            rate_hz=self.config.agent.rate_hz,
            **gamma_counts(self._gamma_stats or dict(zip(
                self.plan.ids, (tr.stats for tr in self.transports), strict=False)),
                self._hub_stats),
            outcomes=outcomes, notes=tuple(self._notes),
            statustexts={vid: tuple(sorted(
                (*((st.t, st.severity, st.text) for st in link.statustexts()),
                 *self._worker_statustexts.get(vid, ()))))
                for vid, link in zip(self.plan.ids, self.links, strict=False)},
            mock_min_speed_fraction=None if pace is None else (
                pace.min_factor if math.isfinite(pace.min_factor) else None)))
        try:
            return build_report(self.out_dir)
        except Exception as exc:  # noqa: BLE001 - the flight is over: a report failure must
            # not hide how it went; the logs stay, the CLI says why and exits non-zero
            return {"error": f"{type(exc).__name__}: {exc}"}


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


def gamma_counts(stats: Mapping[int, TransportStats],
                 hubs: Sequence[TransportStats] = ()) -> dict:
    """run.json's γ counts from each receiver's transport stats (by vehicle id) and what
    the processes' γ hubs rejected before any receiver saw it (`GammaHub.stats`): sent,
    lost (sequence gaps never filled), rejected, spoofed (impostors), out of order, and per
    receiver and sender ``gamma_links`` {"rx": {"tx": {accepted, lost, out_of_order,
    implausible, spoofed}}}."""
    every = list(stats.values())
    return {
        "gamma_packets_sent": sum(s.sent for s in every),
        "gamma_packets_lost": sum(s.lost for s in every),
        "gamma_packets_rejected": sum(s.rejected for s in [*every, *hubs]),
        "gamma_packets_spoofed": sum(s.impostor for s in [*every, *hubs]),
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


#: How much less nice than the ground station a mock fleet in a process of its own runs,
#: if it may (root or CAP_SYS_NICE; else it keeps the ground station's niceness): more than
#: the agent workers (`groundstation.workers.WORKER_PRIORITY`), so on a busy machine the
#: simulated vehicles keep real time, as autopilots on their own hardware would, and the
#: load slows the agents, whose loops measure it, not the vehicles (CFS weight 9548 at 10
#: below, against 3121 for the workers and 1024 for the ground station). 32 mock vehicles
#: with 3 workers on 2 cores (bench_mission): at the ground station's niceness the mock
#: kept 0.984x real time in 1 of 15 flights.
MOCK_PRIORITY = 10


def mock_priority_line(niceness: int | None, ours: int) -> str:
    """What the user hears of the mock process's priority: the `niceness` it runs at
    against the ground station's (`ours`)."""
    if niceness is not None and niceness < ours:
        return (f"mock process at niceness {niceness} ({ours - niceness} below the ground "
                "station's): the simulated vehicles keep real time before the agents")
    return (f"mock process at the ground station's niceness ({ours}): not permitted to raise "
            "its priority (root or CAP_SYS_NICE); a busy machine may slow it behind real time")


def fly_sim(plan: Plan, out_dir: str | Path, *, speed_factor: float = 1.0,
            config: FlyConfig | None = None, physics=None,
            gcs_forward: tuple[str, int] | None = None, free_ports: bool = True,
            on_start: Callable[[GroundStation, object], None] | None = None,
            say: Callable[[str], None] | None = None,
            fleet_params: Sequence[tuple[str, float]] = (),
            mock_process: bool = False, mock_nice: int | None = None,
            seed: int = 0, mock_boot_s: float | None = None) -> FlightResult:
    """Start an in-process mock fleet at the plan's start positions and fly `plan` on it.

    speed_factor: mock rate (1 = real time); the mission clock is the mock's simulated
    time (`sitl_mock.fleet.SimClock`). The mock's GCS stream goes
    to the ground station's `TlogRecorder` (telemetry.tlog), which relays it to
    gcs_forward when given (e.g. ("127.0.0.1", 14550) for MAVSDK/MAVProxy/QGC).
    free_ports: random free API ports (tests) instead of PX4's 14540 + i.
    on_start(gs, fleet): called after preflight (fault injection in tests).
    say: the ground station's messages to the user, and the mock's when it falls behind
    real time. fleet_params: PX4 parameters of every mock vehicle.
    mock_process: serve the mock from a child process (`sitl_mock.process.FleetProcess`:
    its own core for a large fleet); the mission clock is then real time × speed_factor,
    not the mock's simulated time, and on_start gets that `FleetProcess`. Agents in worker
    processes (`FlyConfig.agent_processes` > 1) need that clock: the mock then runs in
    its own process too. mock_nice: that process's niceness (`sitl_mock.process.
    FleetProcess`); None: `MOCK_PRIORITY` below this one's if it may (else this one's), said
    to `say` — the simulated vehicles come before other work, so a loaded machine does not
    starve the mock behind the mission's clock (tests give their own, `SIMULATOR_NICE`).
    The niceness it ran at is in the summary (`mock_niceness`; None: no mock process).
    seed: the mock's seed (its EKF2-like estimate errors, wind and noise). mock_boot_s:
    how long each mock vehicle reports it is booting (sim s; None: the mock's default,
    `sitl_mock.defaults.BOOT_S`), which the pre-flight checks wait out.
    The mock is spawned in the mission frame, so a mission without an origin flies.
    """
    from sitl_mock.defaults import BOOT_S
    from sitl_mock.dynamics import QuadrotorParams
    from sitl_mock.endpoint import PortPlan, free_udp_ports
    from sitl_mock.fleet import Fleet, FleetConfig
    from sitl_mock.geo import GeoOrigin
    from sitl_mock.process import FleetProcess

    cfg = config if config is not None else FlyConfig()
    mock_process = mock_process or cfg.agent_processes > 1
    n = len(plan.curves)
    o = plan.mission.origin
    spawn = tuple((float(c.start[1]), float(c.start[0])) for c in plan.curves)  # (north, east)
    base = PortPlan.random_free(n, gcs_link=True) if free_ports else PortPlan()
    ports = PortPlan(api_bind_base=base.api_bind_base, api_send_base=base.api_send_base,
                     gcs_bind_base=base.gcs_bind_base, gcs_send_port=free_udp_ports(1)[0],
                     api_send_max_offset=None, gcs_link=True)
    keys = cfg.signing
    fleet_config = FleetConfig(n_vehicles=n, spawn_ne=spawn, origin=GeoOrigin(
        o.lat_deg, o.lon_deg, o.alt_m), ports=ports, speed_factor=speed_factor,
        physics=physics if physics is not None else QuadrotorParams(),
        signing_key=keys.mission, signing_keys=tuple(
            (k + 1, keys.by_vehicle[vid]) for k, vid in enumerate(plan.ids)
            if vid in keys.by_vehicle), params=tuple(fleet_params), seed=seed,
        boot_s=BOOT_S if mock_boot_s is None else mock_boot_s)
    fleet: Fleet | FleetProcess
    clock: Clock
    ours = os.getpriority(os.PRIO_PROCESS, 0)
    if mock_process:
        fleet = FleetProcess(fleet_config, nice=mock_nice if mock_nice is not None
                             else max(ours - MOCK_PRIORITY, -20))
        clock = ScaledClock(speed_factor)
    else:
        fleet = Fleet(fleet_config, on_behind=say)
        # Mission time is the mock's simulated time: a machine too busy to keep the mock
        # at speed_factor × real time slows the mission with it (loop jitter still shows).
        clock = fleet.clock()
    cfg = dataclasses.replace(cfg, tlog_port=ports.gcs_send_port, gcs_forward=gcs_forward,
                              require_origin=False)
    gs = GroundStation(plan, fleet.urls(), out_dir, config=cfg, clock=clock, say=say)
    gs.simulator_pace = lambda: fleet.pace
    gs.after_flight = fleet.stop
    try:
        gs.open_links()
        fleet.start()
        if isinstance(fleet, FleetProcess) and say is not None:
            say(mock_priority_line(fleet.niceness, ours))
        gs.preflight()
        if on_start is not None:
            on_start(gs, fleet)
        result = gs.run()
    finally:
        gs.close()
        fleet.stop()
    # How well the machine kept the mock at speed_factor (the run's load, for its reader).
    result.summary["mock_realtime_factor"] = fleet.realtime_factor
    result.summary["mock_niceness"] = (fleet.niceness if isinstance(fleet, FleetProcess)
                                       else None)
    (result.run_dir / "summary.json").write_text(json.dumps(result.summary, indent=1))
    return result
