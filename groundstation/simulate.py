"""In-process closed loop of a whole mission: mock dynamics + VT law + γ law + simulated network.

No sockets, no threads, no wall clock: time advances by the control period 1/rate_hz and a
run is deterministic for a given seed. It reuses the real numeric cores unchanged:

- plant: `sitl_mock.dynamics.QuadrotorSim` (NED/FRD, rate/thrust lag, drag, wind), the
  vehicle model the mock autopilot flies (inner rate loop included);
- controller: `offboard.control.VTController` per vehicle, the VT law (5.11)/(5.12) on the
  virtual target p_d(γ) (2.13)/(2.14), with the mock's linear drag compensated, fed through
  `offboard.frames` exactly as the MAVLink boundary does;
- coordination: `coordination.law.CoordinationLaw` (6.5) with the bounds (2.16)/(2.19)
  vectorised over the fleet, neighbours from `coordination.simulate.SimulatedNetwork`
  (latest-value hold, loss, timeout, link model), μ̂ from `QosEstimator` (Assumption 1).

Vehicles start at rest at their plan's start point (staging is the ground station's job);
the run ends `hold_s` after the last live vehicle reached γ ≥ its curve's end.

Faults (`SimConfig`): γ packet loss, range-limited links, initial γ offsets, a vehicle that
starts late (its γ is held until released, while it broadcasts, so the others wait), wind
on chosen vehicles over a time window, and a vehicle whose link dies (it stops sending and
hovers where it is, as PX4's offboard-loss failsafe would; the others drop it after the
neighbour timeout). Offsets may follow an `OffsetSchedule` (on-line phase changes, ch. 7).

`write_run(result, run_dir)` writes the same files a real flight writes (per-vehicle
`CycleLog` JSON lines, γ histories, run.json), so `groundstation.report` treats both alike.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from coordination.coordinator import (
    FLIGHT_GAINS,
    GammaRecord,
    OffsetSchedule,
    VehicleCapability,
    gamma_limits_for_plan,
    write_gamma_history,
)
from coordination.gamma_sim import SimulatedNetwork
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState, alpha_bar
from coordination.topology import AllToAll, LinkModel, QosEstimator, RangeLimited
from groundstation.report import RunInfo, write_run_info
from offboard import frames
from offboard.control import (
    ControllerConfig,
    TargetState,
    VehicleState,
    VirtualTarget,
    VTController,
)
from offboard.cycle_log import CycleLog
from planner.plan import Plan
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

FloatArray = NDArray[np.float64]

@dataclass(frozen=True)
class Wind:
    """Constant wind wind_enu (3,) m/s on vehicle `vehicle_id` for t_on ≤ t < t_off (s)."""

    vehicle_id: int
    wind_enu: tuple[float, float, float]
    t_on: float = 0.0
    t_off: float = math.inf


@dataclass(frozen=True)
class SimConfig:
    """Closed-loop simulation settings (SI units; vehicle ids are the plan's).

    rate_hz: control and coordination rate. gains / capability: law (6.5) and bounds (2.19).
    send_period_s, loss_probability, timeout_s, range_m (None = all-to-all): the γ network.
    gamma0: initial γ per vehicle id (default the curve start). late_start_s: id → time
    (s) the vehicle's γ is held at its start. link_loss_s: id → time its link dies.
    wind: `Wind` disturbances. schedules: id → `OffsetSchedule`. physics: the airframe.
    use_alpha: include the ᾱ term. hold_s: run on after the last arrival. t_max_s: hard
    stop (default 3 × plan duration + 20 s). seed: network and plant randomness.
    """

    rate_hz: float = 50.0
    gains: CoordinationGains = FLIGHT_GAINS
    capability: VehicleCapability = field(default_factory=VehicleCapability)
    send_period_s: float = 0.01
    loss_probability: float = 0.0
    timeout_s: float = 0.5
    range_m: float | None = None
    gamma0: Mapping[int, float] = field(default_factory=dict)
    late_start_s: Mapping[int, float] = field(default_factory=dict)
    link_loss_s: Mapping[int, float] = field(default_factory=dict)
    wind: tuple[Wind, ...] = ()
    schedules: Mapping[int, OffsetSchedule] = field(default_factory=dict)
    physics: QuadrotorParams = field(default_factory=QuadrotorParams)
    use_alpha: bool = True
    hold_s: float = 2.0
    t_max_s: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 2.0 < self.rate_hz <= 1000.0):
            raise ValueError(f"SimConfig.rate_hz must be in (2, 1000], got {self.rate_hz}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0.0):
            raise ValueError(f"SimConfig.hold_s must be finite and >= 0, got {self.hold_s}")
        if self.t_max_s is not None and not (math.isfinite(self.t_max_s) and self.t_max_s > 0):
            raise ValueError(f"SimConfig.t_max_s must be finite and > 0, got {self.t_max_s}")
        if self.range_m is not None and not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"SimConfig.range_m must be finite and > 0, got {self.range_m}")


@dataclass(frozen=True)
class SimulationResult:
    """Histories of a closed-loop run, indexed [k] or [k, i] (i in plan vehicle order).

    t (K,) s; gamma, gamma_dot, gamma_ddot (K, n); p_enu, v_enu, p_d_enu, v_d_enu (K, n, 3)
    m, m/s; offsets (K, n) s; neighbours (K, n, n) bool (row i: whom i heard); mu_hat (K,);
    alive (K, n) bool; arrival_t (n,) s (NaN = never reached γ ≥ tf); ids (n,).
    """

    plan: Plan
    config: SimConfig
    ids: tuple[int, ...]
    t: FloatArray
    gamma: FloatArray
    gamma_dot: FloatArray
    gamma_ddot: FloatArray
    p_enu: FloatArray
    v_enu: FloatArray
    p_d_enu: FloatArray
    v_d_enu: FloatArray
    offsets: FloatArray
    neighbours: NDArray[np.bool_]
    mu_hat: FloatArray
    alive: NDArray[np.bool_]
    arrival_t: FloatArray
    packets_sent: int
    packets_delivered: int

    @property
    def e_p_norm(self) -> FloatArray:
        """‖p − p_d‖ (K, n), m."""
        return np.linalg.norm(self.p_enu - self.p_d_enu, axis=-1)

    def min_separation(self) -> float:
        """Smallest distance between any two vehicles over the run (m)."""
        d = np.linalg.norm(self.p_enu[:, :, None, :] - self.p_enu[:, None, :, :], axis=-1)
        n = d.shape[1]
        d[:, np.arange(n), np.arange(n)] = np.inf
        return float(d.min()) if n > 1 else math.inf


class _DeadLinks:
    """Link model that removes every link to and from vehicles marked dead."""

    def __init__(self, base: LinkModel, n: int) -> None:
        self.base = base
        self.dead = np.zeros(n, dtype=bool)

    def adjacency(self, t: float, p_enu: FloatArray, rng: np.random.Generator):
        a = np.asarray(self.base.adjacency(t, p_enu, rng), dtype=bool)
        return a & ~self.dead[None, :] & ~self.dead[:, None]


T = TypeVar("T")


def _index_map(plan: Plan, mapping: Mapping[int, T], what: str) -> dict[int, T]:
    ids = plan.ids
    out: dict[int, T] = {}
    for vid, value in mapping.items():
        if vid not in ids:
            raise ValueError(f"SimConfig.{what}: no vehicle {vid} in the plan (ids {ids})")
        out[ids.index(vid)] = value
    return out


def simulate_plan(plan: Plan, config: SimConfig | None = None) -> SimulationResult:
    """Fly `plan` closed loop in process (see the module docstring); returns the histories."""
    cfg = config if config is not None else SimConfig()
    if plan.mission.dim != 3:
        raise ValueError(f"plan: simulate needs 3-D (multirotor) curves, got dim "
                         f"{plan.mission.dim}")
    n, ids = len(plan.curves), plan.ids
    dt = 1.0 / cfg.rate_hz
    targets = [VirtualTarget([c]) for c in plan.curves]
    t_end = np.array([vt.t_end for vt in targets])
    ctrl_cfg = ControllerConfig(mass_kg=cfg.physics.mass_kg,
                                hover_thrust_norm=cfg.physics.hover_thrust_norm,
                                thrust_model_factor=cfg.physics.thrust_model_factor,
                                drag_n_s_per_m=cfg.physics.linear_drag_n_s_per_m)
    controllers = [VTController(ctrl_cfg) for _ in range(n)]
    law = CoordinationLaw(cfg.gains, gamma_limits_for_plan(plan.curves, cfg.capability))
    base = AllToAll() if cfg.range_m is None else RangeLimited(cfg.range_m)
    links = _DeadLinks(base, n)
    network = SimulatedNetwork(n, links, cfg.loss_probability, cfg.send_period_s,
                               cfg.timeout_s, cfg.seed)
    qos = QosEstimator(n, 1.0)
    gamma0_map = _index_map(plan, cfg.gamma0, "gamma0")
    late = _index_map(plan, cfg.late_start_s, "late_start_s")
    loss = _index_map(plan, cfg.link_loss_s, "link_loss_s")
    schedules = _index_map(plan, cfg.schedules, "schedules")
    winds = [(i, w) for w in cfg.wind for i in _index_map(plan, {w.vehicle_id: w}, "wind")]
    gamma0 = np.array([gamma0_map.get(i, vt.t_start) for i, vt in enumerate(targets)])
    state = CoordinationState.initial(gamma0, [0.0 if i in late else 1.0 for i in range(n)])
    sim = QuadrotorSim(n, cfg.physics, seed=cfg.seed)
    for i, c in enumerate(plan.curves):
        sim.reset(i, frames.enu_to_ned(c.start))
    duration = float(max(c.tf - c.t0 for c in plan.curves))
    t_max = cfg.t_max_s if cfg.t_max_s is not None else 3.0 * duration + 20.0
    alive = np.ones(n, dtype=bool)
    hover_at: dict[int, np.ndarray] = {}
    arrival = np.full(n, np.nan)
    wind_on = np.zeros(len(winds), dtype=bool)
    rec: dict[str, list] = {k: [] for k in ("t", "g", "gd", "gdd", "p", "v", "pd", "vd",
                                            "off", "nb", "mu", "alive")}
    k, t_stop = 0, math.inf
    while True:
        t = k * dt
        for w_idx, (i, w) in enumerate(winds):  # switch wind on/off (constant per window)
            on = w.t_on <= t < w.t_off
            if on != wind_on[w_idx]:
                wind_on[w_idx] = on
                wind_ned = frames.enu_to_ned(w.wind_enu) if on else np.zeros(3)
                sim.set_params(i, replace(sim.params(i), wind_ned=tuple(wind_ned)))
        for i, t_loss in loss.items():
            if alive[i] and t >= t_loss:
                alive[i] = False
                links.dead[i] = True
                hover_at[i] = frames.ned_to_enu(sim.p_ned[i])
        obs = sim.observe_all()
        p_enu = frames.ned_to_enu(obs.p_ned)
        v_enu = frames.ned_to_enu(obs.v_ned)
        R_enu_flu = frames.R_enu_flu_from_R_ned_frd(obs.R_ned_frd)
        omega_flu = frames.omega_frd_to_flu(obs.omega_frd)
        offsets = np.array([schedules[i].at(t) if i in schedules else 0.0 for i in range(n)])
        p_d, v_d = np.empty((n, 3)), np.empty((n, 3))
        omega_cmd, thrust_cmd = np.empty((n, 3)), np.empty(n)
        for i in range(n):
            if alive[i]:
                target = targets[i].at(float(state.gamma[i]), float(state.gamma_dot[i]),
                                       float(state.gamma_ddot[i]))
            else:
                target = TargetState.hover(hover_at[i])
            cmd = controllers[i].step(
                VehicleState(p_enu[i], v_enu[i], R_enu_flu[i], omega_flu[i], t), target)
            p_d[i], v_d[i] = target.p_enu, target.v_enu
            omega_cmd[i], thrust_cmd[i] = cmd.omega_flu, cmd.thrust_norm
        newly = alive & np.isnan(arrival) & (state.gamma >= t_end)
        arrival[newly] = t
        xi = state.gamma - offsets
        nbrs = network.exchange(t, xi, state.gamma_dot, p_enu)
        qos.update(t, nbrs)
        for key, value in (("t", t), ("g", state.gamma), ("gd", state.gamma_dot),
                           ("gdd", state.gamma_ddot), ("p", p_enu), ("v", v_enu), ("pd", p_d),
                           ("vd", v_d), ("off", offsets), ("nb", nbrs), ("mu", qos.mu_hat()),
                           ("alive", alive.copy())):
            rec[key].append(value)
        live_arrived = ~alive | ~np.isnan(arrival)
        if math.isinf(t_stop) and live_arrived.all() and alive.any():
            t_stop = t + cfg.hold_s
        if t >= t_stop - 1e-9 or t >= t_max - 1e-9:
            break
        sim.step(dt, frames.omega_flu_to_frd(omega_cmd), thrust_cmd)
        e_p = p_d - p_enu  # the law's (5.3) sign
        alpha = alpha_bar(v_d, e_p, cfg.gains.delta) if cfg.use_alpha else 0.0
        state = law.step(state, dt, network.disagreement(t, xi, nbrs), alpha, offsets)
        held = np.array([i in late and t + dt < late[i] for i in range(n)])
        if held.any():  # a late vehicle's γ waits at its start (it still broadcasts)
            state = CoordinationState(np.where(held, gamma0, state.gamma),
                                      np.where(held, 0.0, state.gamma_dot),
                                      np.where(held, 0.0, state.gamma_ddot), state.saturated)
        k += 1
    return SimulationResult(
        plan=plan, config=cfg, ids=ids, t=np.array(rec["t"]), gamma=np.array(rec["g"]),
        gamma_dot=np.array(rec["gd"]), gamma_ddot=np.array(rec["gdd"]),
        p_enu=np.array(rec["p"]), v_enu=np.array(rec["v"]), p_d_enu=np.array(rec["pd"]),
        v_d_enu=np.array(rec["vd"]), offsets=np.array(rec["off"]),
        neighbours=np.array(rec["nb"]), mu_hat=np.array(rec["mu"]),
        alive=np.array(rec["alive"]), arrival_t=arrival,
        packets_sent=network.sent, packets_delivered=network.delivered)


def write_run(result: SimulationResult, run_dir: str | Path) -> Path:
    """Write plan.json, run.json, vehicle_<id>.jsonl (`CycleLog`) and gamma_<id>.jsonl."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    result.plan.save(run_dir / "plan.json")
    r = result
    zero3 = [0.0, 0.0, 0.0]
    outcomes = {}
    for i, vid in enumerate(r.ids):
        log = CycleLog(run_dir / f"vehicle_{vid}.jsonl")
        history: list[GammaRecord] = []
        phase = "track"
        log.event(float(r.t[0]), "phase", phase)
        for k in range(r.t.size):
            t = float(r.t[k])
            if not r.alive[k, i]:
                log.event(t, "stop", "link lost (simulated): hovering, out of coordination")
                phase = "failsafe"
                log.event(t, "phase", phase)
                break
            if phase == "track" and t >= r.arrival_t[i]:
                phase = "hold"
                log.event(t, "phase", phase)
            e_p = r.p_d_enu[k, i] - r.p_enu[k, i]
            e_v = r.v_d_enu[k, i] - r.v_enu[k, i]
            log.cycle(
                t=t, phase=phase, gamma=float(r.gamma[k, i]), gamma_dot=float(r.gamma_dot[k, i]),
                gamma_ddot=float(r.gamma_ddot[k, i]), mode="OFFBOARD", armed=True,
                p_enu=r.p_enu[k, i], v_enu=r.v_enu[k, i], p_d_enu=r.p_d_enu[k, i],
                v_d_enu=r.v_d_enu[k, i], e_p_enu=e_p, e_v_enu=e_v, psi_R=0.0,
                omega_flu=zero3, thrust_norm=0.0, hold=False, latency_s=0.0, jitter_s=0.0,
                pos_age_s=0.0)
            heard = tuple(int(r.ids[j]) for j in np.flatnonzero(r.neighbours[k, i]))
            history.append(GammaRecord(t, float(r.gamma[k, i]), float(r.gamma_dot[k, i]),
                                       float(r.gamma_ddot[k, i]), heard,
                                       float(np.linalg.norm(e_p)), float(r.offsets[k, i])))
        log.close()
        write_gamma_history(run_dir / f"gamma_{vid}.jsonl", history)
        outcomes[vid] = ("failsafe", "link lost (simulated)") if phase == "failsafe" else (
            ("done", "arrived") if not math.isnan(r.arrival_t[i]) else ("aborted", "not arrived"))
    write_run_info(run_dir, RunInfo(
        kind="simulate", mission=r.plan.mission.name, vehicle_ids=r.ids,
        separation_m=float(r.plan.mission.separation.distance),
        tracking_allowance_m=r.plan.mission.separation.tracking_allowance,
        rate_hz=r.config.rate_hz, gamma_packets_sent=r.packets_sent,
        gamma_packets_lost=r.packets_sent - r.packets_delivered,
        outcomes={vid: {"phase": p, "reason": why} for vid, (p, why) in outcomes.items()}))
    return run_dir
