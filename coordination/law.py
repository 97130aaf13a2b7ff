"""The virtual-time coordination law (thesis eq. 6.5) with the bounds (2.16)/(2.19).

Each vehicle i owns a virtual time γ_i and evaluates its plan at p_d,i(γ_i). The law

    γ̈_i = −b (γ̇_i − 1) − a Σ_{j∈N_i} (ξ_i − ξ_j) − ᾱ_i(e_p,i) − c_i (ξ_i − γ_ref(t)),
    ξ_i = γ_i − offset_i,
    ᾱ_i = ṗ_d,iᵀ e_p,i / (‖ṗ_d,i‖ + δ)                                          (6.5)

drives all ξ_i to agreement and every γ̇_i to 1. The offsets (thesis Remark 15, §8.1.2) let a
fleet keep a schedule (sequential arrival, phase on an orbit) instead of simultaneity; the
last term is the optional absolute-time / virtual-leader term (c_i = 0 by default) that pins
the fleet to a commanded clock so it finishes at a commanded time.

Sign of ᾱ: we use the tracking error of (5.3), e_p = p_d − p (metres, ENU). A vehicle that
lags behind its virtual target has e_p along ṗ_d, so ᾱ > 0 and −ᾱ *slows* that target
(§6.3.3). (2.15) writes the opposite sign, e_p = p − p_d, with which ᾱ would speed a lagging
target up; coopmav's `e_p_enu` is p_d − p in every package (the VT law reports it so).

Integration: semi-implicit (symplectic) Euler with a fixed step dt,
γ̇⁺ = clip(γ̇ + dt·sat(γ̈)), γ⁺ = γ + dt·γ̇⁺. Saturation (2.16) bounds γ̈ to ±γ̈_max and γ̇ to
[γ̇_min, γ̇_max]; γ̇ is the law's only integrator state, and it is clamped *inside* the
integration (conditional integration), so the law cannot wind up: while saturated γ̇ sits
exactly on its bound, and the first step whose command points back inside leaves it.

Three kinds of `GammaLimits`: `unbounded()` is (6.5) as analysed in chapter 6 and simulated
in §6.3.1 — no bound at all, γ̇ may go negative (with the §6.3 initial γ it spans about
[−2.8, 2.7]: the targets that started ahead run *backwards* along their paths to wait);
`monotone()` is the one bound γ̇ ≥ 0 — (2.16) with γ̇_min = 0, the (2.19) value for a vehicle
with v_min = 0 — so a virtual target never reverses along its path, it at most stops;
`from_vehicle_limits(...)` is (2.16)/(2.19) in full, what the ground station flies.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: A float or a float array: the equations below are written once for both (operators only).
_F = TypeVar("_F", float, FloatArray)


def _finite_array(name: str, value: ArrayLike, n: int | None = None) -> FloatArray:
    """Return ``value`` as a read-only float64 1-D array, or raise ValueError naming it."""
    arr = np.array(value, dtype=np.float64, ndmin=1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a scalar or 1-D array, got shape {arr.shape}")
    if n is not None:
        if arr.size == 1 and n != 1:
            arr = np.full(n, arr[0])
        elif arr.size != n:
            raise ValueError(f"{name} must have {n} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class GammaLimits:
    """Admissible virtual-time rate and acceleration (2.16).

    gamma_dot_min ≤ γ̇ ≤ gamma_dot_max (dimensionless), |γ̈| ≤ gamma_ddot_max (1/s).
    gamma_dot_min is ≥ 0 as (2.16) requires, or −inf for no lower bound (`unbounded`).
    """

    gamma_dot_min: float
    gamma_dot_max: float
    gamma_ddot_max: float

    def __post_init__(self) -> None:
        for name in ("gamma_dot_min", "gamma_dot_max", "gamma_ddot_max"):
            if np.isnan(getattr(self, name)):
                raise ValueError(f"{name} must not be NaN")
        if not (self.gamma_dot_min == -np.inf
                or (np.isfinite(self.gamma_dot_min) and self.gamma_dot_min >= 0.0)):
            raise ValueError("gamma_dot_min must be finite and >= 0 (or -inf: no bound), "
                             f"got {self.gamma_dot_min}")
        if not self.gamma_dot_min <= 1.0 <= self.gamma_dot_max:
            raise ValueError(
                "limits must admit the nominal rate 1: need gamma_dot_min <= 1 <= gamma_dot_max, "
                f"got [{self.gamma_dot_min}, {self.gamma_dot_max}]"
            )
        if self.gamma_ddot_max <= 0.0:
            raise ValueError(f"gamma_ddot_max must be > 0, got {self.gamma_ddot_max}")

    @classmethod
    def unbounded(cls) -> GammaLimits:
        """No saturation at all: (6.5) as analysed in chapter 6 (Theorem 5) and simulated in
        §6.3.1; γ̇ may become negative (the target then moves back along its path)."""
        return cls(-np.inf, np.inf, np.inf)

    @classmethod
    def monotone(cls) -> GammaLimits:
        """Only γ̇ ≥ 0: virtual time never runs backwards (a target stops rather than
        reverse); (2.16) with γ̇_min = 0 and no upper or acceleration bound."""
        return cls(0.0, np.inf, np.inf)

    @classmethod
    def from_vehicle_limits(
        cls,
        v_max: float,
        a_max: float,
        v_d_max: float,
        a_d_max: float,
        v_min: float = 0.0,
        v_d_min: float | None = None,
    ) -> GammaLimits:
        """Bounds (2.16) from the vehicle's limits and the plan's margins via (2.19).

        v_max, a_max: what the vehicle can do (m/s, m/s²). v_d_max = max‖p_d'‖ and
        a_d_max = max‖p_d''‖ over the plan (m/s, m/s², derivatives w.r.t. γ); v_min and
        v_d_min = min‖p_d'‖ give a positive γ̇_min (e.g. fixed-wing stall speed).
        Since ṗ_d = p_d'γ̇ and p̈_d = p_d''γ̇² + p_d'γ̈ (2.13)/(2.14):
        γ̇_max = v_max / v_d_max, γ̇_min = v_min / v_d_min, and
        |γ̈| ≤ (a_max − a_d_max γ̇_max²) / v_d_max keeps ‖p̈_d‖ ≤ a_max at any admissible γ̇.
        """
        for name, value in (("v_max", v_max), ("a_max", a_max), ("v_d_max", v_d_max)):
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (np.isfinite(a_d_max) and a_d_max >= 0.0):
            raise ValueError(f"a_d_max must be finite and >= 0, got {a_d_max}")
        if not (np.isfinite(v_min) and v_min >= 0.0):
            raise ValueError(f"v_min must be finite and >= 0, got {v_min}")
        gamma_dot_max = v_max / v_d_max
        if v_min > 0.0:
            if v_d_min is None or not (np.isfinite(v_d_min) and v_d_min > 0.0):
                raise ValueError(f"v_d_min must be finite and > 0 when v_min > 0, got {v_d_min}")
            gamma_dot_min = v_min / v_d_min
        else:
            gamma_dot_min = 0.0
        accel_budget = a_max - a_d_max * gamma_dot_max**2
        if accel_budget <= 0.0:
            raise ValueError(
                f"a_max = {a_max} m/s² leaves no margin for γ̈: the plan needs "
                f"a_d_max·γ̇_max² = {a_d_max * gamma_dot_max**2:.3f} m/s² at γ̇_max = "
                f"{gamma_dot_max:.3f} (2.19)"
            )
        return cls(gamma_dot_min, gamma_dot_max, accel_budget / v_d_max)


@dataclass(frozen=True)
class CoordinationGains:
    """Gains of (6.5): a (1/s², consensus), b (1/s, rate damping), δ (m/s, ᾱ softening).

    leader_gain c (1/s²) weighs the optional absolute-time term; 0 disables it.
    Thesis values: a = 1.5, b = 3.6, δ = 3 (simulation); a = 3, b = 5, δ = 5 (flight).
    """

    a: float = 1.5
    b: float = 3.6
    delta: float = 3.0
    leader_gain: float = 0.0

    def __post_init__(self) -> None:
        for name in ("a", "b", "delta"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if not (np.isfinite(self.leader_gain) and self.leader_gain >= 0.0):
            raise ValueError(f"leader_gain must be finite and >= 0, got {self.leader_gain}")


@dataclass(frozen=True)
class CoordinationState:
    """Virtual times of n vehicles: gamma (n,) s, gamma_dot (n,) —, gamma_ddot (n,) 1/s.

    gamma_ddot is the acceleration applied in the last step (after saturation) and
    saturated flags vehicles whose γ̇ or γ̈ bound was active in that step.
    """

    gamma: FloatArray
    gamma_dot: FloatArray
    gamma_ddot: FloatArray
    saturated: NDArray[np.bool_]

    def __post_init__(self) -> None:
        gamma = _finite_array("gamma", self.gamma)
        n = gamma.size
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "gamma_dot", _finite_array("gamma_dot", self.gamma_dot, n))
        object.__setattr__(self, "gamma_ddot", _finite_array("gamma_ddot", self.gamma_ddot, n))
        saturated = np.array(self.saturated, dtype=bool, ndmin=1)
        if saturated.size == 1 and n != 1:
            saturated = np.full(n, bool(saturated[0]))
        if saturated.shape != (n,):
            raise ValueError(f"saturated must have {n} entries, got {saturated.size}")
        saturated.setflags(write=False)
        object.__setattr__(self, "saturated", saturated)

    @property
    def n(self) -> int:
        return int(self.gamma.size)

    @classmethod
    def initial(cls, gamma0: ArrayLike, gamma_dot0: ArrayLike = 1.0) -> CoordinationState:
        """State with γ(0) = gamma0 and γ̇(0) = gamma_dot0 (thesis: γ(0) = 0, γ̇(0) = 1)."""
        gamma = _finite_array("gamma0", gamma0)
        return cls(gamma, _finite_array("gamma_dot0", gamma_dot0, gamma.size),
                   np.zeros(gamma.size), np.zeros(gamma.size, dtype=bool))


def alpha_bar(p_d_dot_enu: ArrayLike, e_p_enu: ArrayLike, delta: float) -> FloatArray:
    """ᾱ_i = ṗ_d,iᵀ e_p,i / (‖ṗ_d,i‖ + δ) of (6.5), one value per vehicle.

    p_d_dot_enu: (n, 3) or (3,) virtual-target velocity ṗ_d = p_d'(γ)γ̇ (m/s, ENU).
    e_p_enu: same shape, tracking error p_d − p (m, ENU; (5.3) sign, see module docstring).
    Returns (n,) ᾱ in metres; (6.5) adds it to γ̈ with an implicit unit gain of 1/(m·s).

    ṗ_d,i(γ_i) is read as the target's velocity, as in (5.4) and in Appendix B.4.1, which
    bounds ‖ṗ_d‖ by the vehicles' speed limits v_min, v_max — which (2.16) keeps it within,
    γ̇ ≥ 0. Under the unbounded law γ̇ can turn negative (§6.3's initial γ does it); ṗ_d then
    points back along the path and ᾱ changes sign: it brakes the target's reversal instead
    of pulling the target towards its vehicle.
    """
    if not (np.isfinite(delta) and delta > 0.0):
        raise ValueError(f"delta must be finite and > 0, got {delta}")
    v = np.atleast_2d(np.asarray(p_d_dot_enu, dtype=np.float64))
    e = np.atleast_2d(np.asarray(e_p_enu, dtype=np.float64))
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"p_d_dot_enu must be (n, 3) or (3,), got shape {v.shape}")
    if v.shape != e.shape:
        raise ValueError(f"p_d_dot_enu {v.shape} and e_p_enu {e.shape} must have the same shape")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(e))):
        raise ValueError("p_d_dot_enu and e_p_enu must be finite")
    return np.einsum("ij,ij->i", v, e) / (np.linalg.norm(v, axis=1) + delta)


def alpha_bar_one(p_d_dot_enu: tuple[float, float, float],
                  e_p_enu: tuple[float, float, float], delta: float) -> float:
    """ᾱ of (6.5) for one vehicle in plain floats: `alpha_bar` at n = 1, unchecked.

    The per-cycle path of an agent (`coordination.coordinator.ConsensusCoordinator`): the
    caller has validated delta (`CoordinationGains`) and passes finite components; the
    test suite pins it to `alpha_bar` on random inputs.
    """
    v0, v1, v2 = p_d_dot_enu
    e0, e1, e2 = e_p_enu
    return (v0 * e0 + v1 * e1 + v2 * e2) / (math.sqrt(v0 * v0 + v1 * v1 + v2 * v2) + delta)


def disagreement(xi_self: float, xi_neighbours: ArrayLike) -> float:
    """Σ_{j∈N_i} (ξ_i − ξ_j) for one vehicle from the neighbours' ξ_j = γ_j − offset_j (s)."""
    xi_n = np.asarray(xi_neighbours, dtype=np.float64).reshape(-1)
    if not (np.isfinite(xi_self) and np.all(np.isfinite(xi_n))):
        raise ValueError("xi_self and xi_neighbours must be finite")
    return float(xi_n.size * xi_self - xi_n.sum())


class CoordinationLaw:
    """The law (6.5) for n vehicles under `GammaLimits`, stepped with semi-implicit Euler.

    One instance may serve a whole simulated fleet (vectorised over n) or a single agent
    (n = 1); it holds only configuration, the state lives in ``CoordinationState``.
    limits None means `GammaLimits.unbounded()`, (6.5) exactly as printed.
    """

    def __init__(self, gains: CoordinationGains, limits: GammaLimits | None = None) -> None:
        self.gains = gains
        self.limits = limits if limits is not None else GammaLimits.unbounded()

    def gamma_ddot_command(
        self,
        state: CoordinationState,
        disagreement_s: ArrayLike,
        alpha: ArrayLike = 0.0,
        offset: ArrayLike = 0.0,
        gamma_ref: float | None = None,
        leader_gain: ArrayLike | None = None,
    ) -> FloatArray:
        """Unsaturated γ̈ of (6.5), shape (n,), 1/s.

        disagreement_s: (n,) Σ_{j∈N_i}(ξ_i − ξ_j) (s), e.g. L @ (γ − offset).
        alpha: (n,) ᾱ_i from ``alpha_bar``. offset: (n,) schedule offsets (s).
        gamma_ref: commanded virtual time (s) for the absolute-time term, usually t − t0;
        leader_gain: per-vehicle c_i (default gains.leader_gain for every vehicle).
        """
        n = state.n
        dis = _finite_array("disagreement_s", disagreement_s, n)
        alpha_arr = _finite_array("alpha", alpha, n)
        cmd = _command(self.gains, state.gamma_dot, dis, alpha_arr)
        if gamma_ref is not None:
            if not np.isfinite(gamma_ref):
                raise ValueError(f"gamma_ref must be finite, got {gamma_ref}")
            c = _finite_array(
                "leader_gain", self.gains.leader_gain if leader_gain is None else leader_gain, n
            )
            if np.any(c < 0.0):
                raise ValueError("leader_gain must be >= 0")
            cmd = _leader_term(cmd, c, state.gamma - _finite_array("offset", offset, n),
                               gamma_ref)
        return cmd

    def step(
        self,
        state: CoordinationState,
        dt: float,
        disagreement_s: ArrayLike,
        alpha: ArrayLike = 0.0,
        offset: ArrayLike = 0.0,
        gamma_ref: float | None = None,
        leader_gain: ArrayLike | None = None,
    ) -> CoordinationState:
        """Advance (6.5) by dt (s) under the bounds (2.16); arguments as ``gamma_ddot_command``."""
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        cmd = self.gamma_ddot_command(state, disagreement_s, alpha, offset, gamma_ref, leader_gain)
        gamma, gamma_dot, applied, saturated = _euler(
            self.limits, state.gamma, state.gamma_dot, cmd, dt, np.clip)
        return CoordinationState(gamma, gamma_dot, applied, saturated)

    def step_one(
        self,
        gamma: float,
        gamma_dot: float,
        dt: float,
        disagreement_s: float,
        alpha: float = 0.0,
        offset: float = 0.0,
        gamma_ref: float | None = None,
        leader_gain: float | None = None,
    ) -> OneStep:
        """``step`` for a single vehicle (n = 1) in plain floats, for an agent's every cycle.

        The same equations — (6.5) via ``_command``/``_leader_term``, the bounds (2.16) via
        ``_euler`` — on floats instead of (1,) arrays, and unchecked: the caller validates
        at its boundary (`ConsensusCoordinator.start` and the transport's envelope) and
        passes finite values with dt > 0. The test suite pins it to ``step``.
        """
        cmd = _command(self.gains, gamma_dot, disagreement_s, alpha)
        if gamma_ref is not None:
            c = self.gains.leader_gain if leader_gain is None else leader_gain
            cmd = _leader_term(cmd, c, gamma - offset, gamma_ref)
        return OneStep(*_euler(self.limits, gamma, gamma_dot, cmd, dt, _clip_float))


class OneStep(NamedTuple):
    """One vehicle's ``CoordinationState`` fields after ``CoordinationLaw.step_one``."""

    gamma: float
    gamma_dot: float
    gamma_ddot: float
    saturated: bool


def _command(gains: CoordinationGains, gamma_dot: _F, dis: _F, alpha: _F) -> _F:
    """γ̈ of (6.5) without the absolute-time term: −b (γ̇ − 1) − a Σ(ξ_i − ξ_j) − ᾱ."""
    return -gains.b * (gamma_dot - 1.0) - gains.a * dis - alpha


def _leader_term(cmd: _F, c: _F, xi: _F, gamma_ref: float) -> _F:
    """(6.5)'s absolute-time term added to cmd: − c_i (ξ_i − γ_ref(t))."""
    return cmd - c * (xi - gamma_ref)


def _clip_float(x: float, lo: float, hi: float) -> float:
    """``np.clip`` for one finite float (lo ≤ hi)."""
    return lo if x < lo else hi if x > hi else x


def _euler(lim: GammaLimits, gamma: _F, gamma_dot: _F, cmd: _F, dt: float,
           clip: Callable[[_F, float, float], _F]) -> tuple[_F, _F, _F, Any]:
    """Semi-implicit Euler under (2.16) with conditional integration (module docstring):
    γ̇⁺ = clip(γ̇ + dt·sat(γ̈)), γ⁺ = γ + dt·γ̇⁺. Returns γ⁺, γ̇⁺, the γ̈ applied and whether
    a bound was active (bool, or a bool array for arrays: hence Any)."""
    acc = clip(cmd, -lim.gamma_ddot_max, lim.gamma_ddot_max)
    gamma_dot_new = clip(gamma_dot + dt * acc, lim.gamma_dot_min, lim.gamma_dot_max)
    applied = (gamma_dot_new - gamma_dot) / dt
    saturated = (acc != cmd) | (abs(applied - acc) > 1e-12 * (1.0 + abs(acc)))
    return gamma + dt * gamma_dot_new, gamma_dot_new, applied, saturated


def coordination_error(
    gamma: ArrayLike, gamma_dot: ArrayLike, offset: ArrayLike = 0.0
) -> float | FloatArray:
    """‖x_cd‖ with x_cd = [Q ξ; γ̇ − 1] (chapter 6), ξ = γ − offset, over the last axis.

    gamma, gamma_dot: (n,) for one instant (returns a float) or (K, n) histories (returns
    (K,)). ‖Qξ‖ = ‖ξ − mean(ξ)‖ because QᵀQ = I − 11ᵀ/n (Remark 4), so Q is not formed.
    """
    xi = np.asarray(gamma, dtype=np.float64) - np.asarray(offset, dtype=np.float64)
    dev = xi - xi.mean(axis=-1, keepdims=True)
    rate = np.asarray(gamma_dot, dtype=np.float64) - 1.0
    norm = np.sqrt(np.sum(dev**2, axis=-1) + np.sum(rate**2, axis=-1))
    return float(norm) if norm.ndim == 0 else norm
