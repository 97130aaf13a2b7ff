"""One vehicle's source of virtual time γ: the `Coordinator` protocol the agent calls, the
null `OpenLoopCoordinator`, and `ConsensusCoordinator` — law (6.5) over the γ transport.

The agent calls `start(t, gamma0)` once when tracking begins, then `update(t, e_p_enu,
pd_prime_enu)` once per cycle with its last tracking error e_p = p_d − p ((5.3); the one
sign of `e_p_enu` in every package) and p_d'(γ) = dp_d/dγ, the ingredients of ᾱ in (6.5).

On the wire each vehicle reports its schedule-aligned virtual time ξ = γ − offset, so a
vehicle can change its own offset on line (phase changes, chapter 7, `OffsetSchedule`)
without the others knowing offsets at all. Every update is recorded in `history` (t, γ, γ̇,
γ̈, neighbour ids, ‖e_p‖, offset) for the run report's γ plots and the μ̂(t) estimate.

`gamma_limits_for_plan` gives the bounds (2.16) from the vehicle's own speed/acceleration
capability and the plan's certified maxima via (2.19).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from coordination.law import (
    CoordinationGains,
    CoordinationLaw,
    CoordinationState,
    GammaLimits,
    OneStep,
    alpha_bar_one,
)
from coordination.transport import GammaEndpoint
from planner import extrema
from planner.bernstein import Bernstein

#: Flight-test coordination gains of the thesis (a = 3, b = 5, δ = 5), the default here.
FLIGHT_GAINS = CoordinationGains(a=3.0, b=5.0, delta=5.0)


@dataclass(frozen=True)
class GammaState:
    """Virtual time γ (s) and its rates γ̇ (–), γ̈ (1/s) at one instant."""

    gamma: float
    gamma_dot: float
    gamma_ddot: float


class Coordinator(Protocol):
    """Source of γ for one vehicle (see the module docstring for the call order and signs)."""

    def start(self, t: float, gamma0: float) -> None: ...

    def update(self, t: float, e_p_enu: np.ndarray, pd_prime_enu: np.ndarray) -> GammaState: ...

    def resume(self, t: float) -> None: ...


class OpenLoopCoordinator:
    """γ̇ ≡ 1: γ(t) = γ0 + (t − t_start), the null coordinator (no neighbours)."""

    def __init__(self) -> None:
        self._t0 = math.nan
        self._gamma0 = 0.0
        self._gamma = 0.0

    def start(self, t: float, gamma0: float) -> None:
        self._t0, self._gamma0 = float(t), float(gamma0)
        self._gamma = self._gamma0

    def update(self, t: float, e_p_enu: np.ndarray, pd_prime_enu: np.ndarray) -> GammaState:
        if math.isnan(self._t0):
            raise RuntimeError("OpenLoopCoordinator.update called before start")
        self._gamma = self._gamma0 + (t - self._t0)
        return GammaState(self._gamma, 1.0, 0.0)

    def resume(self, t: float) -> None:
        """Go on from the last γ at t: the time since the last update did not pass for γ."""
        self.start(t, self._gamma)


@dataclass(frozen=True)
class OffsetSchedule:
    """Piecewise-constant schedule offsets of one vehicle: from virtual-clock time
    `times[k]` (s since tracking began) on, the offset is `offsets[k]` (s). Phase-on-orbit
    (thesis ch. 7): offset = phase / ω of the orbit."""

    times: tuple[float, ...]
    offsets: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.times) != len(self.offsets) or not self.times:
            raise ValueError("OffsetSchedule: times and offsets must be non-empty and equal "
                             "in length")
        if not all(math.isfinite(x) for x in (*self.times, *self.offsets)):
            raise ValueError("OffsetSchedule: times and offsets must be finite")
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise ValueError("OffsetSchedule: times must increase")

    def at(self, t_rel: float) -> float:
        """Offset (s) in force t_rel seconds after tracking began (first one before)."""
        k = int(np.searchsorted(np.asarray(self.times), t_rel, side="right")) - 1
        return self.offsets[max(k, 0)]


@dataclass(frozen=True)
class GammaRecord:
    """One coordinator update: clock time t (s), γ (s), γ̇, γ̈ (1/s), the neighbours heard
    (vehicle ids), the position error norm ‖e_p‖ (m) and the offset in force (s)."""

    t: float
    gamma: float
    gamma_dot: float
    gamma_ddot: float
    neighbours: tuple[int, ...]
    e_p_norm: float
    offset: float


class ConsensusCoordinator:
    """Steps (6.5) for one vehicle with neighbours taken from a `GammaEndpoint`.

    law: gains and bounds; transport: an open `GammaEndpoint` (UDP `GammaTransport` or
    `ZenohGammaTransport`) whose peers are set.
    offset: constant schedule offset (s), or schedule: an `OffsetSchedule` (on-line
    offsets; overrides offset). gamma_ref: optional commanded virtual time γ_ref(t) for the
    absolute-time term (its gain is ``law.gains.leader_gain``).
    """

    def __init__(self, law: CoordinationLaw, transport: GammaEndpoint, *,
                 offset: float = 0.0, schedule: OffsetSchedule | None = None,
                 gamma_ref: Callable[[float], float] | None = None) -> None:
        self.law = law
        self.transport = transport
        self.schedule = schedule
        self.gamma_ref = gamma_ref
        self.offset = 0.0
        self.set_offset(schedule.at(0.0) if schedule is not None else offset)
        # The state as plain floats (γ s, γ̇, γ̈ 1/s, saturated): the per-cycle path steps
        # (6.5) with `CoordinationLaw.step_one`; `state` shows it as a `CoordinationState`.
        self._one: OneStep | None = None
        self.neighbour_ids: tuple[int, ...] = ()
        self.history: list[GammaRecord] = []
        self._t_last = 0.0
        self._t_start = math.nan

    @property
    def state(self) -> CoordinationState | None:
        """The law's state (n = 1) after the last update; None before `start`."""
        one = self._one
        if one is None:
            return None
        return CoordinationState(np.array([one.gamma]), np.array([one.gamma_dot]),
                                 np.array([one.gamma_ddot]), np.array([one.saturated]))

    def set_offset(self, offset: float) -> None:
        """Change the schedule offset (s); takes effect at the next `update`."""
        if not np.isfinite(offset):
            raise ValueError(f"offset must be finite, got {offset}")
        self.offset = float(offset)

    def start(self, t: float, gamma0: float) -> None:
        """Begin at clock time t (s) with γ = gamma0 and γ̇ = 1 (thesis: γ(0) = 0, γ̇(0) = 1)."""
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        if not np.isfinite(gamma0):
            raise ValueError(f"gamma0 must be finite, got {gamma0}")
        self._one = OneStep(float(gamma0), 1.0, 0.0, False)
        self._t_last = self._t_start = float(t)

    def resume(self, t: float) -> None:
        """Go on at clock time t (s) after the vehicle held still since the last update (the
        agent's STALE/RESUME): γ is kept, γ̇ restarts from the slowest the bounds (2.16)
        allow — the vehicle is at rest — and the law (6.5) brings it back to the fleet's
        rate; the gap is not integrated (one Euler step over seconds would jump γ ahead)."""
        if self._one is None:
            raise RuntimeError("ConsensusCoordinator.resume called before start")
        gamma_dot_min = self.law.limits.gamma_dot_min
        if not math.isfinite(gamma_dot_min):
            raise ValueError(f"gamma_dot must be finite, got {gamma_dot_min}")
        self._one = OneStep(self._one.gamma, gamma_dot_min, 0.0, False)
        self._t_last = float(t)

    def update(self, t: float, e_p_enu: ArrayLike | None = None,
               pd_prime_enu: ArrayLike | None = None) -> GammaState:
        """Read neighbours, step the law from the previous update to t (s), send ξ(t), γ̇(t).

        e_p_enu = p_d − p (3,) m (5.3) and pd_prime_enu = p_d'(γ) (3,) m/s feed ᾱ, so a
        vehicle behind its target slows it; omit both (or pass a non-finite pair, as the
        agent does after a hold cycle) for ideal tracking: no ᾱ. Returns γ, γ̇, γ̈ at t.
        """
        one = self._one
        if one is None:
            raise RuntimeError("ConsensusCoordinator.update called before start")
        if (e_p_enu is None) != (pd_prime_enu is None):
            raise ValueError("give both e_p_enu and pd_prime_enu, or neither")
        if self.schedule is not None:
            self.set_offset(self.schedule.at(t - self._t_start))
        e_p = _three("e_p_enu", e_p_enu)
        pd_prime = _three("pd_prime_enu", pd_prime_enu)
        neighbours = self.transport.poll()
        self.neighbour_ids = tuple(sorted(neighbours))
        dt = t - self._t_last
        if dt > 0.0:
            t_last = self._t_last
            xi_self = one.gamma - self.offset
            dis = 0.0
            for nb in neighbours.values():
                dis += xi_self - nb.message.predicted_gamma(t_last)
            alpha = 0.0
            # ᾱ when (e_p, p_d') can feed it (finite); otherwise ideal tracking.
            if (e_p is not None and pd_prime is not None
                    and all(map(math.isfinite, (*e_p, *pd_prime)))):
                gd = one.gamma_dot
                alpha = alpha_bar_one((pd_prime[0] * gd, pd_prime[1] * gd, pd_prime[2] * gd),
                                      e_p, self.law.gains.delta)
            ref = self.gamma_ref(t_last) if self.gamma_ref is not None else None
            if ref is not None and not math.isfinite(ref):
                raise ValueError(f"gamma_ref must be finite, got {ref}")
            one = self.law.step_one(one.gamma, one.gamma_dot, dt, dis, alpha, self.offset, ref)
            if not (math.isfinite(one.gamma) and math.isfinite(one.gamma_dot)):
                raise ValueError(f"coordination state must be finite, got {one}")
            self._one = one
            self._t_last = float(t)
        g = GammaState(one.gamma, one.gamma_dot, one.gamma_ddot)
        self.transport.send(g.gamma - self.offset, g.gamma_dot, self._t_last)
        self.history.append(GammaRecord(
            float(t), g.gamma, g.gamma_dot, g.gamma_ddot, self.neighbour_ids,
            math.hypot(*e_p) if e_p is not None else 0.0,
            self.offset))
        return g

    def write_history(self, path: str | Path) -> None:
        """Write `history` as JSON lines (fields of `GammaRecord`)."""
        write_gamma_history(path, self.history)


def _three(name: str, v: ArrayLike | None) -> tuple[float, float, float] | None:
    """A (3,) vector as three Python floats (None stays None), or ValueError naming it."""
    if v is None:
        return None
    if isinstance(v, np.ndarray) and v.shape == (3,):
        x, y, z = v.tolist()
    else:
        arr = np.asarray(v, dtype=np.float64)
        if arr.shape != (3,):
            raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
        x, y, z = arr.tolist()
    return float(x), float(y), float(z)


def write_gamma_history(path: str | Path, records: Sequence[GammaRecord]) -> None:
    """JSON-lines file of `GammaRecord`s (one object per line)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", encoding="utf-8") as f:
        for r in records:
            f.write(json.dumps({"t": r.t, "gamma": r.gamma, "gamma_dot": r.gamma_dot,
                                "gamma_ddot": r.gamma_ddot, "neighbours": list(r.neighbours),
                                "e_p_norm": r.e_p_norm, "offset": r.offset}) + "\n")


def read_gamma_history(path: str | Path) -> list[GammaRecord]:
    """Inverse of `write_gamma_history`."""
    out = []
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            d = json.loads(line)
            out.append(GammaRecord(d["t"], d["gamma"], d["gamma_dot"], d["gamma_ddot"],
                                   tuple(d["neighbours"]), d["e_p_norm"], d["offset"]))
    return out


@dataclass(frozen=True)
class VehicleCapability:
    """What the airframe can do beyond the plan (m/s, m/s²) and the largest γ̇ we allow:
    γ̇_max = min(v_max / v_d_max, gamma_dot_cap)."""

    v_max_mps: float = 15.0
    a_max_mps2: float = 10.0
    gamma_dot_cap: float = 1.25

    def __post_init__(self) -> None:
        for name in ("v_max_mps", "a_max_mps2", "gamma_dot_cap"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"VehicleCapability.{name} must be finite and > 0, got {value}")
        if self.gamma_dot_cap < 1.0:
            raise ValueError("VehicleCapability.gamma_dot_cap must be >= 1 (nominal rate)")


def gamma_limits_for_plan(curves: Sequence[Bernstein],
                          capability: VehicleCapability) -> GammaLimits:
    """Bounds (2.16) valid for every curve, from (2.19): v_d_max, a_d_max are the certified
    maxima of ‖p_d'‖ and ‖p_d''‖ over all curves (`planner.extrema`)."""
    v_d = max(extrema.max_speed(c, 1e-6).upper for c in curves)
    a_d = max(extrema.max_acceleration(c, 1e-6).upper if c.degree >= 2 else 0.0
              for c in curves)
    v_max = min(capability.v_max_mps, capability.gamma_dot_cap * v_d)
    return GammaLimits.from_vehicle_limits(v_max, capability.a_max_mps2, v_d, a_d)
