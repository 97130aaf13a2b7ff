"""The consensus-backed `Coordinator` of the agent: law (6.5) over the UDP γ transport.

`ConsensusCoordinator` adapts `coordination.coordinator.NetworkCoordinator` (which steps
(6.5) for one vehicle with neighbours from a `GammaTransport`) to the agent's
`offboard.agent.Coordinator` protocol:

- `NetworkCoordinator` already speaks the protocol (it converts the agent's e_p = p − p_d
  and p_d' into (6.5)'s ᾱ, and steps from the previous update to t);
- a schedule of offsets (s) can be changed on line (`set_offset`, or an `OffsetSchedule`
  evaluated at each update) — the chapter 7 phase changes.

Every update is recorded in `history` (t, γ, γ̇, γ̈, neighbour ids, ‖e_p‖) for the run
report's γ plots and the μ̂(t) estimate; `write_history` writes it as JSON lines.

`gamma_limits_for_plan` gives the bounds (2.16) from the vehicle's own speed/acceleration
capability and the plan's certified maxima via (2.19).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coordination.coordinator import NetworkCoordinator
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState, GammaLimits
from coordination.transport import GammaTransport
from offboard.agent import GammaState
from planner import extrema
from planner.bernstein import Bernstein

#: Flight-test coordination gains of the thesis (a = 3, b = 5, δ = 5), the default here.
FLIGHT_GAINS = CoordinationGains(a=3.0, b=5.0, delta=5.0)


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
    """(6.5) for one vehicle, its neighbours' γ over `transport` (see module docstring).

    law: gains and bounds; transport: an open `GammaTransport` whose peers are set;
    schedule: optional `OffsetSchedule` (default offset 0).
    """

    def __init__(self, law: CoordinationLaw, transport: GammaTransport, *,
                 schedule: OffsetSchedule | None = None) -> None:
        self.network = NetworkCoordinator(law, transport,
                                          offset=schedule.at(0.0) if schedule else 0.0)
        self.transport = transport
        self.schedule = schedule
        self.history: list[GammaRecord] = []
        self._t_start = math.nan

    @property
    def state(self) -> CoordinationState | None:
        return self.network.state

    def start(self, t: float, gamma0: float) -> None:
        """Begin at clock time t with γ = gamma0, γ̇ = 1."""
        self.network.start(t, gamma0)
        self._t_start = float(t)

    def update(self, t: float, e_p_enu: np.ndarray, pd_prime_enu: np.ndarray) -> GammaState:
        """One step of (6.5) to clock time t; e_p_enu = p − p_d (m), pd_prime_enu = dp_d/dγ
        (m/s), as the agent reports them (a non-finite pair, after a hold cycle, is
        treated as ideal tracking: no ᾱ)."""
        if math.isnan(self._t_start):
            raise RuntimeError("ConsensusCoordinator.update called before start")
        if self.schedule is not None:
            self.network.set_offset(self.schedule.at(t - self._t_start))
        e_p = np.asarray(e_p_enu, dtype=float)
        pd_prime = np.asarray(pd_prime_enu, dtype=float)
        if np.all(np.isfinite(e_p)) and np.all(np.isfinite(pd_prime)):
            s = self.network.update(t, e_p, pd_prime)
        else:
            s = self.network.update(t)
        g = GammaState(s.gamma, s.gamma_dot, s.gamma_ddot)
        self.history.append(GammaRecord(float(t), g.gamma, g.gamma_dot, g.gamma_ddot,
                                        self.network.neighbour_ids,
                                        float(np.linalg.norm(e_p)), self.network.offset))
        return g

    def write_history(self, path: str | Path) -> None:
        """Write `history` as JSON lines (fields of `GammaRecord`)."""
        write_gamma_history(path, self.history)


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
