"""In-process fleet simulation of the coordination law over a simulated network.

No sockets and no clock: time advances by a fixed dt, everything is deterministic for a
given seed. The network mimics ``coordination.transport``: every send period each vehicle
broadcasts ξ_j = γ_j − offset_j; a packet reaches i if the link model has the link up and
it survives the loss draw; the receiver holds the latest (ξ_j, γ̇_j, send time) and a
neighbour whose last packet is older than ``timeout_s`` leaves N_i. As an agent fed by the
transport does, the consensus term uses the held value extrapolated to the present,
ξ̂_j(t) = ξ_j(t_s) + γ̇_j(t_s)(t − t_s) (first-order hold): without it every held value lags
by its age and the fleet settles at γ̇ < 1 (a bias of a·Σ age / b).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from coordination.law import CoordinationLaw, CoordinationState, alpha_bar, coordination_error
from coordination.topology import AllToAll, LinkModel, QosEstimator
from planner.bernstein import Bernstein

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class Trajectories(Protocol):
    """Desired paths of n vehicles parameterised by virtual time γ (s)."""

    def position(self, gamma: FloatArray) -> FloatArray:
        """p_d,i(γ_i), (n, 3) m ENU, for gamma (n,)."""
        ...

    def velocity(self, gamma: FloatArray) -> FloatArray:
        """p_d,i'(γ_i) = dp_d/dγ, (n, 3) m/s ENU, for gamma (n,)."""
        ...


@dataclass(frozen=True)
class StraightLines:
    """Constant-speed straight lines start_enu[i] → goal_enu[i] over γ ∈ [0, t_final].

    Outside [0, t_final] the vehicle holds its end point (p_d' = 0).
    """

    start_enu: FloatArray
    goal_enu: FloatArray
    t_final: float

    def __post_init__(self) -> None:
        start = np.asarray(self.start_enu, dtype=np.float64)
        goal = np.asarray(self.goal_enu, dtype=np.float64)
        if start.ndim != 2 or start.shape[1] != 3 or start.shape != goal.shape:
            raise ValueError(
                f"start_enu and goal_enu must both be (n, 3), got {start.shape}, {goal.shape}"
            )
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
            raise ValueError("start_enu and goal_enu must be finite")
        if not (np.isfinite(self.t_final) and self.t_final > 0.0):
            raise ValueError(f"t_final must be finite and > 0, got {self.t_final}")
        object.__setattr__(self, "start_enu", start)
        object.__setattr__(self, "goal_enu", goal)

    def position(self, gamma: FloatArray) -> FloatArray:
        s = np.clip(np.asarray(gamma, dtype=np.float64) / self.t_final, 0.0, 1.0)[:, None]
        return self.start_enu + s * (self.goal_enu - self.start_enu)

    def velocity(self, gamma: FloatArray) -> FloatArray:
        g = np.asarray(gamma, dtype=np.float64)[:, None]
        inside = (g >= 0.0) & (g <= self.t_final)
        return np.where(inside, (self.goal_enu - self.start_enu) / self.t_final, 0.0)


class CurvePaths:
    """The planner's curves p_d,i(γ) (3-D Bernstein, ENU m) as `Trajectories`, one per vehicle.

    Outside a curve's [t0, tf] its vehicle rests at the end point (p_d' = 0), as the agents'
    virtual targets do (`offboard.control.VirtualTarget`).
    """

    def __init__(self, curves: Sequence[Bernstein]) -> None:
        curves = list(curves)
        if not curves:
            raise ValueError("curves must hold at least one curve")
        for k, c in enumerate(curves):
            if c.dim != 3:
                raise ValueError(f"curves[{k}] must be 3-D (ENU), got dim {c.dim}")
        self.curves = curves
        self._velocity = [c.diff() for c in curves]

    def position(self, gamma: FloatArray) -> FloatArray:
        return np.array([c(min(max(float(g), c.t0), c.tf))
                         for c, g in zip(self.curves, gamma, strict=True)])

    def velocity(self, gamma: FloatArray) -> FloatArray:
        return np.array([v(float(g)) if c.t0 <= g <= c.tf else np.zeros(3)
                         for c, v, g in zip(self.curves, self._velocity, gamma, strict=True)])


def square_swap(
    side_m: float = 40.0, t_final: float = 8.8, altitude_m: float = 10.0
) -> StraightLines:
    """Chapter 6 scenario: 8 vehicles on the perimeter of a side_m square swap places.

    Vehicles sit at the corners and edge midpoints, numbered counter-clockwise from the
    south-west corner, and fly straight through the centre to the diametrically opposite
    point, arriving at t_final (thesis: 40 m square, arrival ≈ 8.8 s).
    """
    h = side_m / 2.0
    xy = np.array([[-h, -h], [0, -h], [h, -h], [h, 0], [h, h], [0, h], [-h, h], [-h, 0]])
    start = np.column_stack([xy, np.full(8, altitude_m)])
    goal = np.column_stack([-xy, np.full(8, altitude_m)])
    return StraightLines(start, goal, t_final)


#: Chapter 6 initial virtual times γ(0) of the 8 vehicles (§6.3).
CH6_GAMMA0 = (2.0, 0.0, 0.0, 3.0, 0.0, 1.0, 0.0, 1.5)


@dataclass
class SimulatedNetwork:
    """Latest-value-hold γ exchange with link model, loss and neighbour timeout.

    send_period_s: each vehicle's broadcast period (0.01 s = 100 Hz as in the flight tests).
    loss_probability: independent drop of each directed packet.
    timeout_s: a neighbour not heard for longer drops out of N_i.
    """

    n: int
    links: LinkModel = field(default_factory=AllToAll)
    loss_probability: float = 0.0
    send_period_s: float = 0.01
    timeout_s: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n < 2:
            raise ValueError(f"n must be >= 2, got {self.n}")
        if not 0.0 <= self.loss_probability <= 1.0:
            raise ValueError(f"loss_probability must be in [0, 1], got {self.loss_probability}")
        for name in ("send_period_s", "timeout_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self._rng = np.random.default_rng(self.seed)
        self._held = np.zeros((self.n, self.n))
        self._held_rate = np.zeros((self.n, self.n))
        self._rx_t = np.full((self.n, self.n), -np.inf)
        self._next_send = 0.0
        self.sent = 0
        self.delivered = 0

    def exchange(
        self, t: float, xi: FloatArray, gamma_dot: FloatArray, p_enu: FloatArray
    ) -> BoolArray:
        """Deliver packets (ξ, γ̇) due by time t; return the neighbour adjacency (n, n)."""
        if t + 1e-12 >= self._next_send:
            up = self.links.adjacency(t, p_enu, self._rng)
            got = up & (self._rng.random((self.n, self.n)) >= self.loss_probability)
            np.fill_diagonal(got, False)
            self._held = np.where(got, xi[None, :], self._held)
            self._held_rate = np.where(got, gamma_dot[None, :], self._held_rate)
            self._rx_t = np.where(got, t, self._rx_t)
            self.sent += self.n * (self.n - 1)
            self.delivered += int(got.sum())
            while self._next_send <= t + 1e-12:
                self._next_send += self.send_period_s
        nbrs = (t - self._rx_t) <= self.timeout_s
        np.fill_diagonal(nbrs, False)
        return nbrs

    def disagreement(self, t: float, xi: FloatArray, nbrs: BoolArray) -> FloatArray:
        """Σ_{j∈N_i}(ξ_i − ξ̂_ij(t)), ξ̂_ij the extrapolated value i holds for j, (n,) s."""
        xi_hat = self._held + self._held_rate * np.where(nbrs, t - self._rx_t, 0.0)
        return nbrs.sum(axis=1) * xi - np.where(nbrs, xi_hat, 0.0).sum(axis=1)


@dataclass(frozen=True)
class FleetRun:
    """Time histories of a simulated run; arrays indexed [k] or [k, i]."""

    t: FloatArray
    gamma: FloatArray
    gamma_dot: FloatArray
    gamma_ddot: FloatArray
    saturated: BoolArray
    p_enu: FloatArray
    mu_hat: FloatArray
    neighbour_count: NDArray[np.int_]
    offsets: FloatArray

    @property
    def xi(self) -> FloatArray:
        """Schedule-aligned virtual times ξ = γ − offset, (K, n) s."""
        return self.gamma - self.offsets[None, :]

    @property
    def spread(self) -> FloatArray:
        """max_ij |ξ_i − ξ_j| at each sample, (K,) s."""
        return self.xi.max(axis=1) - self.xi.min(axis=1)

    @property
    def rate_error(self) -> FloatArray:
        """max_i |γ̇_i − 1| at each sample, (K,)."""
        return np.abs(self.gamma_dot - 1.0).max(axis=1)

    @property
    def x_cd_norm(self) -> FloatArray:
        """‖x_cd‖ = ‖[Qξ; γ̇ − 1]‖ at each sample, (K,)."""
        return np.asarray(coordination_error(self.gamma, self.gamma_dot, self.offsets))

    def coordination_time(self, tol: float = 0.05) -> float:
        """First t after which spread and rate error both stay below tol; inf if never."""
        bad = (self.spread >= tol) | (self.rate_error >= tol)
        if not bad.any():
            return float(self.t[0])
        last_bad = int(np.flatnonzero(bad)[-1])
        return float(self.t[last_bad + 1]) if last_bad + 1 < self.t.size else float("inf")

    def min_separation(self) -> float:
        """Smallest distance between any two vehicles over the run (m)."""
        d = np.linalg.norm(self.p_enu[:, :, None, :] - self.p_enu[:, None, :, :], axis=-1)
        n = d.shape[1]
        d[:, np.arange(n), np.arange(n)] = np.inf
        return float(d.min())


#: Tracking model hook: (t, dt, coordination state at t) -> actual p_enu (n, 3) at t. It is
#: called once per step and may advance its own dynamics by dt after answering; the
#: targets are p_d,i(γ_i) with the rates γ̇_i, γ̈_i of the state (2.13)/(2.14).
Tracker = Callable[[float, float, CoordinationState], FloatArray]


def simulate_fleet(
    law: CoordinationLaw,
    trajectories: Trajectories,
    network: SimulatedNetwork,
    state0: CoordinationState,
    t_final: float,
    dt: float = 0.01,
    offsets: ArrayLike = 0.0,
    tracker: Tracker | None = None,
    use_alpha: bool = True,
    gamma_ref: Callable[[float], float] | None = None,
    qos_window_s: float = 1.0,
) -> FleetRun:
    """Run (6.5) for the fleet from t = 0 to t_final with step dt (semi-implicit Euler).

    tracker None means ideal tracking (p = p_d(γ), e_p = 0, ᾱ = 0). With a tracker, the
    vehicles' actual positions come from it and ᾱ uses e_p = p_d − p unless use_alpha is
    False (the Fig. 6.7 comparison). gamma_ref(t), when given, feeds the absolute-time term.
    """
    n = state0.n
    if network.n != n:
        raise ValueError(f"network is for {network.n} vehicles, state0 for {n}")
    if not (np.isfinite(t_final) and t_final > 0.0):
        raise ValueError(f"t_final must be finite and > 0, got {t_final}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    off = np.broadcast_to(np.asarray(offsets, dtype=np.float64), (n,)).copy()
    steps = int(round(t_final / dt))
    qos = QosEstimator(n, qos_window_s)
    rec: dict[str, list] = {k: [] for k in ("t", "g", "gd", "gdd", "sat", "p", "mu", "nc")}
    state = state0
    for k in range(steps + 1):
        t = k * dt
        p_d = trajectories.position(state.gamma)
        v_d = trajectories.velocity(state.gamma) * state.gamma_dot[:, None]
        p_enu = p_d if tracker is None else tracker(t, dt, state)
        xi = state.gamma - off
        nbrs = network.exchange(t, xi, state.gamma_dot, p_enu)
        qos.update(t, nbrs)
        rec["t"].append(t)
        rec["g"].append(state.gamma)
        rec["gd"].append(state.gamma_dot)
        rec["gdd"].append(state.gamma_ddot)
        rec["sat"].append(state.saturated)
        rec["p"].append(p_enu)
        rec["mu"].append(qos.mu_hat())
        rec["nc"].append(nbrs.sum(axis=1))
        if k == steps:
            break
        alpha = (
            alpha_bar(v_d, p_d - p_enu, law.gains.delta)
            if tracker is not None and use_alpha
            else 0.0
        )
        ref = gamma_ref(t) if gamma_ref is not None else None
        state = law.step(state, dt, network.disagreement(t, xi, nbrs), alpha, off, ref)
    return FleetRun(
        t=np.array(rec["t"]),
        gamma=np.array(rec["g"]),
        gamma_dot=np.array(rec["gd"]),
        gamma_ddot=np.array(rec["gdd"]),
        saturated=np.array(rec["sat"]),
        p_enu=np.array(rec["p"]),
        mu_hat=np.array(rec["mu"]),
        neighbour_count=np.array(rec["nc"]),
        offsets=off,
    )


__all__ = [
    "CH6_GAMMA0",
    "CurvePaths",
    "FleetRun",
    "SimulatedNetwork",
    "StraightLines",
    "Trajectories",
    "simulate_fleet",
    "square_swap",
]
