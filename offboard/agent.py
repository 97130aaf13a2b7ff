"""The per-vehicle agent: stage, fly p_d(γ) with the VT law over MAVLink, hold, land.

One `VehicleAgent` drives one `VehicleLink` through phases::

    PRESTREAM → OFFBOARD → ARMING → TRANSIT → TRACK → HOLD → LANDING → DONE
                                     (any phase) → FAILSAFE | ABORTED
              TRANSIT | TRACK | HOLD → STALE → RESUME → (back) | LANDING | FAILSAFE

- PRESTREAM: stream setpoints (the VT law holding the current position) for `prestream_s`
  before asking for OFFBOARD, as PX4 requires a live setpoint stream to enter it; a vehicle
  still booting (HEARTBEAT system_status UNINIT/BOOT/CALIBRATING, PX4's state until its
  pre-flight checks first pass) is waited for up to `boot_timeout_s`.
- OFFBOARD / ARMING: DO_SET_MODE(1, 6, 0), then arm, both awaited without blocking the
  setpoint stream (PX4 refuses OFFBOARD/arming without it: ``src/modules/commander/
  HealthAndArmingChecks/checks/offboardCheck.cpp``, timeout ``COM_OF_LOSS_T``).
- TRANSIT: quintic Bernstein segments from where the vehicle is (at rest) to the plan's
  start — from the ground optionally a vertical climb first — matching the plan's position,
  velocity and acceleration there; each duration is the smallest that keeps speed and
  acceleration under the limits by the convex-hull property (P2) of its derivative
  curves; tracked by the same law with γ = t.
- TRACK: the virtual target p_d(γ) of the plan (2.13)/(2.14) with γ, γ̇, γ̈ from the
  `Coordinator` (open loop γ̇ ≡ 1 until the consensus law plugs in), to γ ≥ tf.
- HOLD: hover at the plan's end for `hold_s`, then AUTO.LAND; setpoints stop once PX4
  shows LAND; LANDING waits for the ground.
- STALE: in the air, telemetry older than `telemetry_timeout_s` or a lost heartbeat never
  makes the agent fly blind nor abandon the vehicle: setpoints stop, PX4 is asked to HOLD
  (it holds on its own estimate; if that command is lost too, PX4's offboard-loss failsafe
  engages `COM_OF_LOSS_T` later), and the agent waits up to `telemetry_wait_s`. Fresh
  telemetry with the vehicle still in our HOLD → RESUME: setpoints hovering where it is for
  `prestream_s`, OFFBOARD again, then the interrupted phase goes on (a transit is re-planned
  from there, tracking restarts the coordinator at the γ it stopped at; the final hover
  lands instead). No telemetry within the wait: NAV_LAND is sent; a vehicle that answers
  is seen down in LANDING, one that does not is a FAILSAFE left to PX4's failsafe.
- FAILSAFE: once in OFFBOARD, if the vehicle leaves it on its own (failsafe, pilot) or is
  disarmed, the agent stops sending at once, records why and ends — it never fights the
  autopilot. ABORTED: a staging command was refused, a timeout or Ctrl-C; setpoints stop
  and, if flying, PX4 is asked to land where it is (NAV_LAND): an agent that gives up
  never leaves its vehicle hovering.

`step(t)` runs one cycle and never blocks, so one thread can serve many agents
(`run_agents`); `run()` paces a single agent on its `Clock`. Every cycle is logged (see
`CycleLog`).
"""

from __future__ import annotations

import dataclasses
import enum
import gc
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from coordination.coordinator import Coordinator, GammaState, OpenLoopCoordinator
from offboard.clock import Clock
from offboard.control import (
    AttitudePredictor,
    ConsistentVelocity,
    ControllerConfig,
    RateThrustCommand,
    TargetState,
    VehicleState,
    VirtualTarget,
    VTController,
)
from offboard.cycle_log import LOG_FLUSH_ROUNDS, CycleLog
from offboard.hover_thrust import HoverThrustEstimator
from offboard.link import (
    NAVIGATION_SENSOR_BITS,
    LandedState,
    LinkError,
    LinkEvent,
    LinkState,
    PendingCommand,
    Px4Mode,
    sensor_names,
)
from planner.bernstein import Bernstein


# ------------------------------------------------------------------------------ config
class Phase(enum.Enum):
    PRESTREAM = "prestream"
    OFFBOARD = "offboard"
    ARMING = "arming"
    TRANSIT = "transit"
    TRACK = "track"
    HOLD = "hold"
    LANDING = "landing"
    DONE = "done"
    FAILSAFE = "failsafe"
    ABORTED = "aborted"
    STALE = "stale"
    RESUME = "resume"


PX4_SIH_INNER_LOOP_DELAY_S = (0.042, 0.042, 0.13)
"""`AgentConfig.inner_loop_delay_s` of PX4 SIH (roll, pitch, yaw; s): the step probe's
delays plus the 10 ms mean age of a 50 Hz attitude when the agent polls it."""

HOVER_THRUST_STEP = 2e-4
"""Smallest change of the hover thrust estimate the agent applies: ~0.04 % of the thrust,
a vertical offset of ≤ 0.4 mm at k_p = 6 1/s²; re-building the controller's config costs
~30 µs, so it is not done every cycle for changes that fly the same."""

_TERMINAL = frozenset({Phase.DONE, Phase.FAILSAFE, Phase.ABORTED})
#: HEARTBEAT system_status values (MAV_STATE UNINIT, BOOT, CALIBRATING) of a vehicle that is
#: not ready yet: PX4 SITL reports UNINIT for its first seconds, until its pre-flight checks
#: pass (and for as long as they fail).
BOOTING_STATES = frozenset({0, 1, 2})
_STREAMING = frozenset({Phase.PRESTREAM, Phase.OFFBOARD, Phase.ARMING, Phase.TRANSIT,
                        Phase.TRACK, Phase.HOLD, Phase.RESUME})
_IN_OFFBOARD = frozenset({Phase.TRANSIT, Phase.TRACK, Phase.HOLD})
_AIRBORNE = _IN_OFFBOARD | {Phase.STALE, Phase.RESUME}  # ours to bring down


@dataclass(frozen=True)
class AgentConfig:
    """Agent timing and limits (SI units).

    rate_hz: control/setpoint rate (PX4 offboard needs > 2 Hz; thesis flights 50 Hz).
    prestream_s: setpoints streamed before OFFBOARD is requested.
    command_timeout_s: how long OFFBOARD/arm/LAND may take to show in the heartbeat.
    transit_speed_mps, transit_accel_mps2: bounds on the transit segment (checked on its
    Bernstein derivative control points, P2); transit_min_s: shortest transit.
    hold_s: hover at the plan's end before landing. land_timeout_s: landing must finish.
    telemetry_timeout_s: no new position/attitude for this long stops the setpoints (on the
    ground the agent aborts; in the air it goes STALE); counted from the agent's first
    cycle at the earliest (what arrived while nobody polled the link — staging, a
    collector pause — is not held against the vehicle).
    telemetry_wait_s: how long a STALE agent waits (PX4 holding) for telemetry to come
    back before it lands the vehicle.
    climb_first: from the ground, climb vertically to the plan start's altitude before
    moving sideways (`staging_segments`); off, one `transit_segment` — what a ground
    station that certifies the staging transits beforehand assumes.
    velocity_blend_rad_s: crossover k (rad/s) of the `ConsistentVelocity` the VT law damps
    (below it the derivative of the reported position, above it the reported velocity);
    0 = the reported velocity as it is. 10: faster drifts of EKF2's v̂ off d/dt p̂ would
    move the vehicle off the path by ≈ (k_v/k_p) × the drift.
    boot_timeout_s: how long a booting vehicle (`BOOTING_STATES`) is waited for.
    inner_loop_delay_s, inner_loop_tau_s: the autopilot's rate loop as the law meets it,
    ω = lag_τ(ω_c(t − d)) per FLU axis (roll, pitch, yaw; d counts from the send and
    includes the attitude's mean age when polled), for an `AttitudePredictor` that feeds
    the law R(t + d) instead of the attitude last received; None (the default) = no
    prediction (`--predict-attitude`: `PX4_SIH_INNER_LOOP_DELAY_S`). The default τ is PX4
    SIH's, as ``bench/step_px4_rates.py`` measured it.
    estimate_hover_thrust: estimate the hover thrust on line (`offboard.hover_thrust`, fed
    with the thrust commanded and the vertical acceleration: PX4's specific force from
    HIGHRES_IMU when the link hears it, `offboard.link.quiet_streams`, else the reported
    velocity's difference) and use it in the law's thrust mapping instead of
    MPC_THR_HOVER once it is valid; fed only in the air (IN_AIR) in TRACK or HOLD
    (`--estimate-hover`).
    Both are off by default: on PX4 SIH neither improved tracking; docs/thesis.md's
    deviations table ((5.11) T_max, (5.12) ω_c, (5.4) e_v) has the A/B figures and reasons.
    hover_thrust_range: an estimate further than this from MPC_THR_HOVER is not used (the
    parameter is kept, and a warning logged once).
    position_prediction_max_s: the law tracks the position at the time it runs: PX4's
    sample moved on by the velocity over the sample's age (`LinkState.t_position_sampled`),
    up to this age (s; 0 = the sample as it is).
    sensor_fault_s: how long (s) the autopilot may report a navigation sensor unhealthy
    (SYS_STATUS, `offboard.link.NAVIGATION_SENSOR_BITS`) while the agent flies the vehicle
    before it lands it where it is (an abort); inf = never: leave it to PX4's failsafes.
    PX4 sends SYS_STATUS at 5 Hz on the offboard link (1 Hz on its GCS link): 1 s is
    five reports in a row.
    min_loop_fraction, loop_window_s: the agent lands the vehicle where it is (an abort)
    when its own control loop ran fewer than min_loop_fraction × rate_hz cycles per second
    over the last loop_window_s while it flew the vehicle (0 = never). A starved loop sends
    late setpoints the vehicle still flies on: 32 mock vehicles kept at real time beside
    agents starved to 5–20 Hz tracked to 2–14 m and came within 0.11 m of each other.
    """

    rate_hz: float = 50.0
    prestream_s: float = 1.0
    command_timeout_s: float = 3.0
    transit_speed_mps: float = 2.0
    transit_accel_mps2: float = 2.0
    transit_min_s: float = 2.0
    hold_s: float = 2.0
    land_timeout_s: float = 60.0
    telemetry_timeout_s: float = 0.5
    telemetry_wait_s: float = 5.0
    climb_first: bool = False
    velocity_blend_rad_s: float = 10.0
    boot_timeout_s: float = 30.0
    estimate_hover_thrust: bool = False
    hover_thrust_range: float = 0.15
    inner_loop_delay_s: tuple[float, float, float] | None = None
    inner_loop_tau_s: tuple[float, float, float] = (0.052, 0.052, 0.325)
    position_prediction_max_s: float = 0.1
    sensor_fault_s: float = 1.0
    min_loop_fraction: float = 0.4
    loop_window_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "prestream_s", "command_timeout_s", "transit_speed_mps",
                     "transit_accel_mps2", "transit_min_s", "hold_s", "land_timeout_s",
                     "telemetry_timeout_s", "telemetry_wait_s", "boot_timeout_s",
                     "loop_window_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"AgentConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("velocity_blend_rad_s", "position_prediction_max_s", "sensor_fault_s"):
            value = getattr(self, name)
            if value == math.inf and name == "sensor_fault_s":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"AgentConfig.{name} must be finite and >= 0, got {value!r}")
        for name in ("inner_loop_delay_s", "inner_loop_tau_s"):
            value = getattr(self, name)
            if value is None and name == "inner_loop_delay_s":
                continue
            if not (isinstance(value, tuple) and len(value) == 3 and all(
                    isinstance(x, (int, float)) and math.isfinite(x) and x >= 0
                    for x in value)):
                raise ValueError(f"AgentConfig.{name} must be 3 finite numbers >= 0, "
                                 f"got {value!r}")
        if not (math.isfinite(self.min_loop_fraction) and 0.0 <= self.min_loop_fraction < 1.0):
            raise ValueError(f"AgentConfig.min_loop_fraction must be in [0, 1), "
                             f"got {self.min_loop_fraction!r}")
        if not (math.isfinite(self.hover_thrust_range) and 0.0 < self.hover_thrust_range < 1.0):
            raise ValueError(f"AgentConfig.hover_thrust_range must be in (0, 1), "
                             f"got {self.hover_thrust_range!r}")
        if not 2.0 < self.rate_hz <= 250.0:
            raise ValueError(f"AgentConfig.rate_hz must be in (2, 250], got {self.rate_hz}")



# ------------------------------------------------------------------------------ link port
class Link(Protocol):
    """What the agent needs of `offboard.link.VehicleLink`."""

    url: str

    @property
    def params(self) -> Mapping[str, float]: ...

    def poll(self, timeout: float = 0.0) -> int: ...

    def state(self) -> LinkState: ...

    def events(self) -> list[LinkEvent]: ...

    def send_rates_thrust(self, omega_flu: np.ndarray, thrust_norm: float) -> None: ...

    def set_mode_command(self, mode: Px4Mode) -> PendingCommand: ...

    def arm_command(self, arm: bool = True, *, force: bool = False) -> PendingCommand: ...

    def land_now(self) -> PendingCommand: ...


def transit_segment(p0_enu: np.ndarray, start: TargetState, t0: float,
                    config: AgentConfig) -> Bernstein:
    """Quintic Bernstein segment on [t0, t0 + T] from rest at p0_enu to the plan start.

    End conditions (P1, P6): p(t0) = p0, ṗ = p̈ = 0; p(t0+T) = start.p, ṗ = start.v,
    p̈ = start.a. T is the smallest of transit_min_s · 1.25^k (k < 40) whose derivative
    control points keep ‖ṗ‖ ≤ transit_speed_mps and ‖p̈‖ ≤ transit_accel_mps2 (convex
    hull, P2); if none does (a fast plan start: the hull of ṗ then spans about 2‖ṗ(T)‖),
    the T with the smallest worst bound ratio.
    """
    p0 = np.asarray(p0_enu, dtype=float)
    p1, v1, a1 = start.p_enu, start.v_enu, start.a_enu
    # All 40 candidate durations at once (one staging step must not stall the loop).
    T = config.transit_min_s * 1.25 ** np.arange(40)[:, None, None]         # (40, 1, 1)
    cpts = np.empty((40, p0.size, 6))
    cpts[:, :, :3] = p0[None, :, None]
    cpts[:, :, 3] = p1 - 2.0 * v1 * T[:, :, 0] / 5.0 + a1 * T[:, :, 0] ** 2 / 20.0
    cpts[:, :, 4] = p1 - v1 * T[:, :, 0] / 5.0
    cpts[:, :, 5] = p1
    d1 = 5.0 / T * np.diff(cpts, axis=2)             # derivative control points (P6)
    d2 = 4.0 / T * np.diff(d1, axis=2)
    ratio = np.maximum(np.linalg.norm(d1, axis=1).max(axis=1) / config.transit_speed_mps,
                       np.linalg.norm(d2, axis=1).max(axis=1) / config.transit_accel_mps2)
    fits = np.flatnonzero(ratio <= 1.0)
    k = int(fits[0]) if fits.size else int(np.argmin(ratio))
    return Bernstein(cpts[k], t0, t0 + float(T[k, 0, 0]))


def staging_segments(p0_enu: np.ndarray, start: TargetState, t0: float, config: AgentConfig,
                     *, climb_first: bool, start_t: float | None = None) -> list[Bernstein]:
    """Joined segments from rest at p0_enu to the plan start (see `transit_segment`).

    From the ground (`climb_first`) with the start above and aside, climb vertically to the
    start's altitude first, so the vehicle never moves sideways at ground level. With
    `start_t`, the last segment is stretched to end then (if that is later).
    """
    p0 = np.asarray(p0_enu, dtype=float)
    p1 = start.p_enu
    segments = []
    if climb_first and p1[2] - p0[2] > 0.3 and math.hypot(*(p1[:2] - p0[:2])) > 0.5:
        top = np.array([p0[0], p0[1], p1[2]])
        segments.append(transit_segment(p0, TargetState.hover(top), t0, config))
        p0, t0 = top, segments[-1].tf
    last = transit_segment(p0, start, t0, config)
    if start_t is not None and start_t > last.tf:
        last = transit_segment(p0, start, t0,
                               dataclasses.replace(config, transit_min_s=start_t - t0))
    return [*segments, last]


# ------------------------------------------------------------------------------ the agent
@dataclass(frozen=True)
class AgentReport:
    """How an agent ended: final phase, why, and what it saw."""

    phase: Phase
    reason: str
    cycles: int
    max_error_track_m: float
    events: tuple[LinkEvent, ...]


class VehicleAgent:
    """One vehicle's mission loop (see module docstring).

    Args:
        link: a connected `VehicleLink` (polled by its own thread or by `run_agents`).
        curve: the plan's position curve p_d(·), ENU metres over virtual time [t0, tf],
            or a sequence of joined segments.
        clock: the mission clock (same one the link uses).
        coordinator: γ source for TRACK (default `OpenLoopCoordinator`).
        controller: the VT law; default gains (5.11)/(5.12) with the vehicle's
            MPC_THR_HOVER and THR_MDL_FAC as read by the link.
        config: `AgentConfig`. log: optional `CycleLog`. start_t: clock time at which
            TRACK must begin (the transit is stretched to end then), None = when ready.
    """

    def __init__(self, link: Link, curve: Bernstein | Sequence[Bernstein], clock: Clock, *,
                 coordinator: Coordinator | None = None, controller: VTController | None = None,
                 config: AgentConfig | None = None, log: CycleLog | None = None,
                 start_t: float | None = None) -> None:
        segments = [curve] if isinstance(curve, Bernstein) else list(curve)
        for k, seg in enumerate(segments):
            if seg.dim != 3:
                raise ValueError(f"curve segment {k} must be 3-D (ENU), got dim {seg.dim}")
        self.target = VirtualTarget(segments)
        self.link = link
        self.clock = clock
        self.coordinator = coordinator if coordinator is not None else OpenLoopCoordinator()
        if controller is None:
            params = link.params
            controller = VTController(ControllerConfig(
                mass_kg=1.0,  # thrust_norm depends on m only through m g / MPC_THR_HOVER
                hover_thrust_norm=params.get("MPC_THR_HOVER", 0.5),
                thrust_model_factor=params.get("THR_MDL_FAC", 0.0)))
        self.controller = controller
        self.config = config if config is not None else AgentConfig()
        self._velocity = ConsistentVelocity(self.config.velocity_blend_rad_s)
        delays = self.config.inner_loop_delay_s
        self._attitude = (None if delays is None
                          else AttitudePredictor(delays, self.config.inner_loop_tau_s))
        c = self.controller.config
        self._hover_param = c.hover_thrust_norm  # MPC_THR_HOVER, as the controller has it
        self._hover_est = (HoverThrustEstimator(min(max(
            c.thrust_fraction(c.hover_thrust_norm), 0.1), 0.9))
            if self.config.estimate_hover_thrust else None)
        self._hover_sample = (math.nan, math.nan, math.nan)  # time_boot s, v_up, thrust_up
        self._hover_logged = c.hover_thrust_norm
        self._hover_disagrees = False
        self.log = log
        self.start_t = start_t
        self.phase = Phase.PRESTREAM
        self.reason = ""
        self.stopped_at = math.nan  # clock time of the terminal phase
        self.cycles = 0
        self._t_phase = math.nan
        self._t_first = math.nan  # the first cycle: telemetry ages count from here
        self._pending: PendingCommand | None = None
        self._hover_target: TargetState | None = None  # at rest: PRESTREAM .. ARMING, HOLD
        self._transit: VirtualTarget | None = None
        self._gamma = GammaState(math.nan, 0.0, 0.0)
        self._last_e_p = np.zeros(3)
        self._last_pd_prime = np.zeros(3)
        self._max_error_track = 0.0
        self._events: list[LinkEvent] = []
        self._t_next = math.nan
        self._t_land = math.nan
        self._pending_land = False  # LAND requested: that mode change is ours
        self._t_stale = math.nan  # telemetry went stale in the air (STALE/RESUME) at
        self._t_back = math.nan  # position/attitude telemetry came back (in STALE) at
        self._t_sensor_fault = math.nan  # a navigation sensor reported unhealthy since
        self._flying_steps: deque[float] = deque()  # step times while flying the vehicle
        self._stale_from = Phase.TRACK  # the phase STALE interrupted
        self._resume_t_cmd = math.nan  # RESUME asked for OFFBOARD at

    # -------------------------------------------------------------- public
    @property
    def done(self) -> bool:
        return self.phase in _TERMINAL

    @property
    def next_cycle_t(self) -> float:
        """Clock time the next `step` is due (NaN before the first)."""
        return self._t_next

    def report(self) -> AgentReport:
        return AgentReport(self.phase, self.reason, self.cycles, self._max_error_track,
                           tuple(self._events))

    def run(self, timeout_s: float = math.inf) -> AgentReport:
        """Step at `config.rate_hz` on the clock until a terminal phase (or timeout)."""
        t_end = self.clock.now() + timeout_s
        try:
            while not self.done:
                if self.clock.now() >= t_end:
                    self.abort(f"agent timeout after {timeout_s:g} s")
                    break
                self.step()
                self.clock.sleep_until(self._t_next)
        except KeyboardInterrupt as exc:  # str(exc): the signal's name, if not Ctrl-C
            self.abort(f"interrupted ({exc})" if str(exc) else "interrupted")  # lands it
            raise
        finally:
            self.close()
        return self.report()

    def abort(self, reason: str) -> None:
        """Stop sending setpoints now; in the air, ask PX4 to land where it is."""
        if not self.done:
            self._stop(Phase.ABORTED, reason)

    def close(self) -> None:
        if self.log is not None:
            self.log.close()

    def step(self, t_sched: float | None = None) -> None:
        """One cycle: read events and state, advance the phase, send a setpoint, log.
        `t_sched` is when the cycle was due (for the jitter record)."""
        if self.done:
            return
        t = self.clock.now()
        period = 1.0 / self.config.rate_hz
        if math.isnan(self._t_next):
            self._t_next = t
        jitter = t - (self._t_next if t_sched is None else t_sched)
        self._t_next += period
        if self._t_next < t:  # fell behind by more than a period: do not burst
            self._t_next = t + period
        if math.isnan(self._t_phase):
            self._t_phase = self._t_first = t
        state = self.link.state()
        for event in self.link.events():
            self._events.append(event)
            self._log_event(event.t, event.kind, event.detail)
        stale = self._staleness(t, state)
        if stale and self.phase in _IN_OFFBOARD:  # in the air: never fly blind, never leave
            self._hold_for_telemetry(t, stale)
            return
        self._check_vehicle(t, state)
        if self.done:
            return
        if self.phase is Phase.STALE:
            self._wait_for_telemetry(t, state, stale)
            if self.phase is not Phase.RESUME:
                return
        if self._hover_target is None:  # waiting for the first position and attitude
            if (math.isfinite(state.t_attitude) and np.all(np.isfinite(state.p_enu))
                    and np.all(np.isfinite(state.v_enu))):
                self._hover_target = TargetState.hover(state.p_enu.copy())
                self._t_phase = t  # the pre-stream starts with the first setpoint
            elif t - self._t_phase > self.config.command_timeout_s:
                self._stop(Phase.ABORTED, "no position/attitude telemetry within "
                           f"{self.config.command_timeout_s:g} s")
                return
            else:
                return
        self._advance(t, state)
        if self.done or self.phase not in _STREAMING:
            return
        if stale:
            if self.phase is Phase.RESUME:
                self._hold_for_telemetry(t, stale)
            else:  # on the ground, before the vehicle is ours to bring down
                self._stop(Phase.ABORTED, stale)
            return
        v_enu = self._velocity.update(state.time_boot_ms * 1e-3, state.p_enu, state.v_enu)
        p_enu = self._position_now(t, state, v_enu)
        R_enu_flu = (state.R_enu_flu if self._attitude is None
                     else self._attitude.predict(t, state.R_enu_flu, state.t_attitude,
                                                 0.5 / self.config.rate_hz))
        vs = VehicleState(p_enu, v_enu, R_enu_flu, state.omega_flu, t)
        target = self._target(t, state)
        cmd = self.controller.step(vs, target)
        try:
            self.link.send_rates_thrust(cmd.omega_flu, cmd.thrust_norm)
        except LinkError as exc:
            self._stop(Phase.ABORTED, f"setpoint not sent: {exc}")
            return
        t_sent = self.clock.now()
        if self._attitude is not None:
            self._attitude.sent(t_sent, cmd.omega_flu)
        if self._hover_est is not None:
            self._estimate_hover(t, state, cmd)
        self.cycles += 1
        e_p = cmd.errors.e_p_enu
        if not cmd.hold:
            self._last_e_p = e_p
        if self.phase is Phase.TRACK and not cmd.hold:
            self._max_error_track = max(self._max_error_track, float(np.linalg.norm(e_p)))
        if self.log is not None:
            self._log_cycle(self.log, t, state, vs, target, cmd, t_sent - t, jitter, t_sent)

    def _position_now(self, t: float, state: LinkState, v_enu: np.ndarray) -> np.ndarray:
        """The position at t, the time the law runs at: PX4's sample moved on by the
        velocity over its age (`LinkState.t_position_sampled`), at most
        `AgentConfig.position_prediction_max_s`. A cycle may see a sample 0–1 period old
        and the next one as old or not, which would move e_p by v·period at once."""
        age = t - state.t_position_sampled
        if not age > 0.0:  # NaN: not timed; ≤ 0: taken at t
            return state.p_enu
        return state.p_enu + v_enu * min(age, self.config.position_prediction_max_s)

    def _estimate_hover(self, t: float, state: LinkState, cmd: RateThrustCommand) -> None:
        """Feed the hover thrust estimator one sample and apply its estimate.

        The vertical acceleration: from PX4's specific force (HIGHRES_IMU, when the link
        hears it: `offboard.link.quiet_streams`), a_up = (R f)·e3 − g, else the reported
        velocity's difference over PX4's sample times; the modelled drag k_d v/m is added
        back (so that a climb does not read as a thrust offset), and it is paired with the
        thrust commanded the cycle before the newer sample (what the vehicle flew on in
        between). The IMU is the one to use on PX4: EKF2's v̂ drifts off the truth by
        tenths of m/s over seconds, which a short flight's estimate cannot average away."""
        est = self._hover_est
        assert est is not None
        c = self.controller.config
        v_up = float(state.v_enu[2])
        imu = state.imu_time_usec != 0
        t_sample = state.imu_time_usec * 1e-6 if imu else state.time_boot_ms * 1e-3
        thrust_up = c.thrust_fraction(cmd.thrust_norm) * float(state.R_enu_flu[2, 2])
        t_prev, v_prev, thrust_prev = self._hover_sample
        if t_sample == t_prev:  # no new sample this cycle
            self._hover_sample = (t_prev, v_prev, thrust_up)
            return
        self._hover_sample = (t_sample, v_up, thrust_up)
        if not state.armed:
            est.reset()
            return
        # Tracking or holding only: not on the ground, and not in the staging climb, whose
        # vertical drag (≈ k_d v, 5–10 % of the weight at 0.5–1 m/s) the estimate would
        # carry on its compensation's error (on PX4 SIH it drew the estimate 1 % low).
        airborne = (state.landed_state is LandedState.IN_AIR
                    and self.phase in (Phase.TRACK, Phase.HOLD))
        dt = t_sample - t_prev
        if imu:
            v_mean = v_up
            a_up = float(state.R_enu_flu[2] @ state.f_flu) - c.g_mps2
        else:
            v_mean = 0.5 * (v_up + v_prev)
            a_up = (v_up - v_prev) / dt
        a_up += c.drag_n_s_per_m / c.mass_kg * v_mean
        if not est.update(dt, a_up, thrust_prev, v_mean,
                          math.hypot(state.v_enu[0], state.v_enu[1]), airborne):
            return
        if not est.valid:
            return
        u_h = c.thrust_norm_from_fraction(est.hover_thrust)
        if abs(u_h - self._hover_param) > self.config.hover_thrust_range:
            if not self._hover_disagrees:
                self._hover_disagrees = True
                self._log_event(t, "warning", f"hover thrust estimate {u_h:.3f} is more than "
                                f"{self.config.hover_thrust_range:g} from MPC_THR_HOVER "
                                f"{self._hover_param:.3f}: keeping MPC_THR_HOVER")
            return
        self._hover_disagrees = False
        if abs(u_h - c.hover_thrust_norm) < HOVER_THRUST_STEP:
            return
        self.controller.set_hover_thrust(u_h)
        if abs(u_h - self._hover_logged) >= 0.002:
            self._hover_logged = u_h
            self._log_event(t, "hover", f"hover thrust {u_h:.4f} (MPC_THR_HOVER "
                            f"{self._hover_param:.3f}, std {math.sqrt(est.variance):.4f})")

    # -------------------------------------------------------------- phases
    def _staleness(self, t: float, state: LinkState) -> str:
        """Why the vehicle's state cannot be flown on ('' when it can): heartbeat lost, or
        position/attitude older than telemetry_timeout_s (counted from the first cycle)."""
        if state.lost:
            return "heartbeat lost"
        listened = t - self._t_first
        limit = self.config.telemetry_timeout_s
        if min(state.position_age(t), listened) > limit or min(state.attitude_age(t),
                                                                listened) > limit:
            return f"telemetry stale: position/attitude older than {limit:g} s"
        return ""

    def _hold_for_telemetry(self, t: float, why: str) -> None:
        """STALE: setpoints stop and PX4 is asked to HOLD (unless our LAND is under way)."""
        if math.isnan(self._t_stale):
            self._t_stale = t
        self._t_back = math.nan
        if self.phase in _IN_OFFBOARD:
            self._stale_from = self.phase
        self._log_event(t, "stale", f"{why}: holding, waiting up to "
                        f"{self.config.telemetry_wait_s:g} s")
        self._pending = None
        if not self._pending_land:
            try:
                self.link.set_mode_command(Px4Mode.HOLD)
                self._log_event(t, "command", "HOLD")
            except LinkError as exc:
                self._log_event(t, "warning", f"HOLD not sent: {exc}")
        self._enter(Phase.STALE, t)

    def _wait_for_telemetry(self, t: float, state: LinkState, stale: str) -> None:
        """STALE: resume when the vehicle is back and still in our HOLD; hand over to PX4 if
        it took the vehicle; land it when the wait is over."""
        waited = t - self._t_stale
        if not stale and math.isnan(self._t_back):
            self._t_back = t
        if not stale and state.heartbeat_age(t) >= t - self._t_back:
            # Position telemetry is back but the mode may not be: decide on a heartbeat heard
            # after it came back — one sent during the stall can predate PX4 taking the
            # vehicle (and we would fight it).
            stale = "no heartbeat since telemetry came back"
        if stale:
            if waited > self.config.telemetry_wait_s:
                self._land_now(t, state, f"no usable telemetry for {waited:.1f} s ({stale})")
            return
        if not state.armed:
            self._stop(Phase.FAILSAFE, "vehicle disarmed while its telemetry was stale")
        elif self._pending_land or self._stale_from is Phase.HOLD:
            # The mission was flown: land where it is (LANDING waits for the ground).
            self._land_now(t, state, f"telemetry back after {waited:.1f} s at the end of "
                           "the mission")
        elif state.mode in (Px4Mode.HOLD, Px4Mode.OFFBOARD):
            self._hover_target = TargetState.hover(state.p_enu.copy())
            self._resume_t_cmd = math.nan
            self._log_event(t, "resume", f"telemetry back after {waited:.1f} s")
            self._enter(Phase.RESUME, t)
        else:
            self._stop(Phase.FAILSAFE, f"vehicle left OFFBOARD on its own (now "
                       f"{state.mode.name}) while its telemetry was stale")

    def _land_now(self, t: float, state: LinkState, why: str) -> None:
        """NAV_LAND where the vehicle is; LANDING if it answers, else a FAILSAFE that leaves
        the vehicle to PX4 (its offboard-loss failsafe: no setpoints arrive)."""
        self.reason = why
        try:
            self.link.land_now()
            self._log_event(t, "command", "LAND")
        except LinkError as exc:
            self._log_event(t, "warning", f"LAND not sent: {exc}")
        self._pending = None
        self._pending_land = True
        self._t_stale = math.nan
        if state.lost:
            self._stop(Phase.FAILSAFE, f"{why}: NAV_LAND sent, no answer: PX4's offboard-loss "
                       "failsafe is in charge")
        else:
            self._log_event(t, "stop", f"{why}: landing")
            self._enter(Phase.LANDING, t)

    def _check_vehicle(self, t: float, state: LinkState) -> None:
        """Never fight the autopilot: leave at once if it took the vehicle from us."""
        if self.phase not in _IN_OFFBOARD:
            self._flying_steps.clear()
        if state.lost and self.phase not in _AIRBORNE:
            self._stop(Phase.FAILSAFE, "heartbeat lost")
        elif (self.phase in _IN_OFFBOARD and state.mode is not Px4Mode.OFFBOARD
              and not (self._pending_land and state.mode is Px4Mode.LAND)):
            self._stop(Phase.FAILSAFE, f"vehicle left OFFBOARD on its own (now {state.mode.name})")
        elif self.phase in _IN_OFFBOARD and not state.armed:
            self._stop(Phase.FAILSAFE, "vehicle disarmed during the mission")
        elif self.phase in _IN_OFFBOARD and (rate := self._loop_rate(t)) < (
                self.config.min_loop_fraction * self.config.rate_hz):
            c = self.config
            self._stop(Phase.ABORTED, f"control loop at {rate:.1f} Hz over the last "
                       f"{c.loop_window_s:g} s (fewer than {c.min_loop_fraction * c.rate_hz:g}"
                       f" of {c.rate_hz:g}): landing where it is")
        elif self.phase in _IN_OFFBOARD and self._sensor_fault_too_long(t, state):
            self._stop(Phase.ABORTED, f"PX4 reports "
                       f"{sensor_names(state.unhealthy_sensors & NAVIGATION_SENSOR_BITS)} "
                       f"unhealthy (for {t - self._t_sensor_fault:.1f} s): landing where it is")

    def _loop_rate(self, t: float) -> float:
        """Cycles a second over the last loop_window_s of this step and those before it
        since the agent last took the vehicle (TRANSIT, TRACK, HOLD without a break); NaN
        until it flew the vehicle that long."""
        window, steps = self.config.loop_window_s, self._flying_steps
        steps.append(t)
        if t - steps[0] < window:
            return math.nan
        while steps[0] < t - window:
            steps.popleft()
        return (len(steps) - 1) / window

    def _sensor_fault_too_long(self, t: float, state: LinkState) -> bool:
        """A navigation sensor reported unhealthy without a break for `sensor_fault_s`."""
        if not state.unhealthy_sensors & NAVIGATION_SENSOR_BITS:
            self._t_sensor_fault = math.nan
            return False
        if math.isnan(self._t_sensor_fault):
            self._t_sensor_fault = t
        return t - self._t_sensor_fault >= self.config.sensor_fault_s

    def _advance(self, t: float, state: LinkState) -> None:
        c = self.config
        if self.phase is Phase.PRESTREAM:
            if state.system_status in BOOTING_STATES:
                if t - self._t_phase > c.boot_timeout_s:
                    self._stop(Phase.ABORTED, f"vehicle not ready after {c.boot_timeout_s:g} s "
                               f"(system_status {state.system_status}: booting or failing "
                               "its pre-flight checks)")
            elif t - self._t_phase >= c.prestream_s:
                self._pending = self.link.set_mode_command(Px4Mode.OFFBOARD)
                self._enter(Phase.OFFBOARD, t)
        elif self.phase is Phase.OFFBOARD:
            if self._command_done(t, "OFFBOARD") and state.mode is Px4Mode.OFFBOARD:
                if state.armed:
                    self._begin_transit(t, state)
                else:
                    self._pending = self.link.arm_command(True)
                    self._enter(Phase.ARMING, t)
            elif not self.done and t - self._t_phase > c.command_timeout_s:
                self._stop(Phase.ABORTED, f"OFFBOARD not entered within {c.command_timeout_s:g}"
                           f" s (mode {state.mode.name})")
        elif self.phase is Phase.ARMING:
            if state.mode is not Px4Mode.OFFBOARD:
                self._stop(Phase.FAILSAFE,
                           f"vehicle left OFFBOARD while arming ({state.mode.name})")
            elif self._command_done(t, "arm") and state.armed:
                self._begin_transit(t, state)
            elif not self.done and t - self._t_phase > c.command_timeout_s:
                self._stop(Phase.ABORTED, f"not armed within {c.command_timeout_s:g} s")
        elif self.phase is Phase.TRANSIT:
            if t >= self._planned_transit().t_end:
                self.coordinator.start(t, self.target.t_start)
                self._enter(Phase.TRACK, t)
        elif self.phase is Phase.TRACK:
            if self._gamma.gamma >= self.target.t_end:
                self._hover_target = TargetState.hover(self.target.at(self.target.t_end).p_enu)
                self._enter(Phase.HOLD, t)
        elif self.phase is Phase.HOLD:
            if not self._pending_land and t - self._t_phase >= c.hold_s:
                self._pending = self.link.set_mode_command(Px4Mode.LAND)
                self._pending_land = True
                self._t_land = t
            elif self._pending_land:
                if self._command_done(t, "LAND") and state.mode is Px4Mode.LAND:
                    self._enter(Phase.LANDING, t)  # PX4 flies now: setpoints stop here
                elif not self.done and t - self._t_land > c.command_timeout_s:
                    self._stop(Phase.ABORTED, f"LAND not entered within "
                               f"{c.command_timeout_s:g} s")
        elif self.phase is Phase.RESUME:
            self._advance_resume(t, state)
        elif self.phase is Phase.LANDING:
            if not state.armed or state.landed_state is LandedState.ON_GROUND:
                self._stop(Phase.DONE, f"landed ({self.reason})" if self.reason else "landed")
            elif t - self._t_phase > c.land_timeout_s:
                self._stop(Phase.ABORTED, f"not landed within {c.land_timeout_s:g} s")

    def _advance_resume(self, t: float, state: LinkState) -> None:
        """RESUME: hover setpoints for prestream_s, OFFBOARD, then the interrupted phase."""
        c = self.config
        if math.isnan(self._resume_t_cmd):
            if t - self._t_phase >= c.prestream_s:
                self._pending = self.link.set_mode_command(Px4Mode.OFFBOARD)
                self._resume_t_cmd = t
            return
        try:
            accepted = self._pending is None or self._pending.check()
        except LinkError as exc:
            self._land_now(t, state, f"OFFBOARD refused on resuming: {exc}")
            return
        if accepted and state.mode is Px4Mode.OFFBOARD:
            self._pending = None
            self._t_stale = math.nan
            if self._stale_from is Phase.TRANSIT:
                self._begin_transit(t, state)  # re-planned from where PX4 held it
            else:
                self.coordinator.resume(t)
                self._enter(Phase.TRACK, t)
        elif t - self._resume_t_cmd > c.command_timeout_s:
            self._land_now(t, state, f"OFFBOARD not entered within {c.command_timeout_s:g} s "
                           "on resuming")

    def _command_done(self, t: float, what: str) -> bool:
        """True once the pending command was ACCEPTED; stops the agent on NACK/timeout."""
        if self._pending is None:
            return True
        try:
            accepted = self._pending.check()
        except LinkError as exc:
            self._pending = None
            self._stop(Phase.ABORTED, f"{what} refused: {exc}")
            return False
        if accepted:
            self._pending = None
        return accepted

    def _begin_transit(self, t: float, state: LinkState) -> None:
        start = self.target.at(self.target.t_start + 1e-9)
        self._transit = VirtualTarget(staging_segments(
            self._rest().p_enu, start, t, self.config, start_t=self.start_t,
            climb_first=(self.config.climb_first
                         and state.landed_state is not LandedState.IN_AIR)))
        self._enter(Phase.TRANSIT, t)

    def _target(self, t: float, state: LinkState) -> TargetState:
        if self.phase is Phase.TRANSIT:
            return self._planned_transit().at(t)
        if self.phase is Phase.TRACK:
            self._gamma = self.coordinator.update(t, self._last_e_p, self._last_pd_prime)
            g = self._gamma
            target = self.target.at(g.gamma, g.gamma_dot, g.gamma_ddot)
            self._last_pd_prime = (target.v_enu / g.gamma_dot if abs(g.gamma_dot) > 1e-9
                                   else self.target.at(g.gamma).v_enu)
            return target
        return self._rest()

    def _planned_transit(self) -> VirtualTarget:
        """The staging transit (planned when TRANSIT begins)."""
        if self._transit is None:
            raise RuntimeError(f"agent: no transit planned in phase {self.phase.value}")
        return self._transit

    def _rest(self) -> TargetState:
        """The target at rest (set once the first position and attitude arrived)."""
        if self._hover_target is None:
            raise RuntimeError(f"agent: no rest target yet in phase {self.phase.value}")
        return self._hover_target

    def _enter(self, phase: Phase, t: float) -> None:
        self._log_event(t, "phase", phase.value)
        self.phase = phase
        self._t_phase = t

    def _stop(self, phase: Phase, reason: str) -> None:
        """Terminal phase: no more setpoints from this agent. An abort in the air lands the
        vehicle where it is (NAV_LAND, superseding any HOLD in flight; best effort) rather
        than leave it hovering or wait for PX4's offboard-loss failsafe; a FAILSAFE sends
        nothing at all — the autopilot is in charge."""
        t = self.clock.now()
        flying = self.phase in _AIRBORNE
        self.reason = reason
        self.stopped_at = t
        self._enter(phase, t)
        self._log_event(t, "stop", reason)
        if phase is Phase.ABORTED and flying:
            try:
                self.link.land_now()
                self._log_event(t, "command", "LAND")
            except LinkError as exc:
                self._log_event(t, "warning", f"LAND not sent: {exc}")
        self.close()  # nothing more is logged: the file is complete now

    # -------------------------------------------------------------- logging
    def _log_event(self, t: float, kind: str, detail: str) -> None:
        if self.log is not None:
            self.log.event(t, kind, detail)

    def _log_cycle(self, log: CycleLog, t: float, state: LinkState, vs: VehicleState,
                   target: TargetState, cmd: RateThrustCommand, latency: float,
                   jitter: float, t_sent: float) -> None:
        g = self._gamma
        e = cmd.errors
        log.cycle(
            t=t, phase=self.phase.value, gamma=g.gamma, gamma_dot=g.gamma_dot,
            gamma_ddot=g.gamma_ddot, mode=state.mode.name, armed=state.armed,
            p_enu=vs.p_enu, v_enu=state.v_enu, p_d_enu=target.p_enu, v_d_enu=target.v_enu,
            e_p_enu=e.e_p_enu, e_v_enu=e.e_v_enu, psi_R=float(e.psi_R), omega_flu=cmd.omega_flu,
            thrust_norm=cmd.thrust_norm, hold=cmd.hold, latency_s=latency, jitter_s=jitter,
            pos_age_s=state.position_age(t_sent))


def run_agents(agents: Sequence[VehicleAgent], clock: Clock, *, rate_hz: float | None = None,
               timeout_s: float = math.inf, idle: Callable[[float], None] | None = None
               ) -> list[AgentReport]:
    """Serve many agents from one thread: each cycle polls every agent's link (links
    connected with `background=False`) and steps it, at `rate_hz` (default: the first
    agent's) on `clock`, until all are done or `timeout_s` passes. `idle(deadline)`, if
    given, is the caller's work done in the loop's idle time, in its thread (the agent
    workers' live reports, `groundstation.workers.IdleReports`): called after each agent's
    step when the wait for the next slot or round has not already passed, with the clock
    time that wait ends; it must return by then (what does not fit waits for a later gap),
    and a round running late calls it not at all."""
    if not agents:
        return []
    period = 1.0 / (rate_hz if rate_hz is not None else agents[0].config.rate_hz)
    # Everything built so far (plans, links, solvers) goes to the permanent generation, so
    # the collector's passes in the loop scan only what the loop allocates: an untouched
    # full collection of a planner-sized heap is tens of ms, many periods of jitter.
    gc.collect()
    gc.freeze()
    t_next = clock.now()
    t_end = t_next + timeout_s
    rounds = 0
    # Time-triggered rounds: agent k is served in its own slot, k·period/n after the round
    # starts, so its setpoint period does not depend on how long the agents before it took
    # this round (their cost varies with what arrived); the setpoints are spread evenly.
    # A round that ends late (the process waited for a core, a log flush) is made up by
    # the next one, started at once, so the loop keeps its rate; one more than a period
    # behind, the schedule starts again from now (a stall does not become a burst).
    slot = period / len(agents)

    def wait(t: float) -> None:
        if idle is not None and clock.now() < t:
            idle(t)
        clock.sleep_until(t)

    try:
        while not all(a.done for a in agents):
            if clock.now() >= t_end:
                for a in agents:
                    a.abort(f"agent timeout after {timeout_s:g} s")
                break
            rounds += 1
            for k, a in enumerate(agents):
                t_slot = t_next + k * slot
                if k:
                    wait(t_slot)
                a.link.poll()  # finished agents' links too: heartbeats, HOLD resends
                a.step(t_slot)
                # Its setpoint is out: every LOG_FLUSH_ROUNDS rounds, in its own slot,
                # write its log lines (agents staggered, a tenth of them each round).
                if a.log is not None and (rounds + k) % LOG_FLUSH_ROUNDS == 0:
                    a.log.flush()
            t_next += period
            now = clock.now()
            if t_next < now - period:
                t_next = now
            wait(t_next)
    except KeyboardInterrupt as exc:
        for a in agents:  # those in the air are asked to land
            a.abort(f"interrupted ({exc})" if str(exc) else "interrupted")
        raise
    finally:
        gc.unfreeze()
        for a in agents:
            a.close()
    return [a.report() for a in agents]


__all__ = [
    "BOOTING_STATES", "HOVER_THRUST_STEP", "PX4_SIH_INNER_LOOP_DELAY_S", "AgentConfig",
    "AgentReport", "Phase", "VehicleAgent", "run_agents", "staging_segments", "transit_segment",
]
