"""One vehicle's virtual time, coordinated over the γ transport: law (6.5) + UDP.

``NetworkCoordinator`` is the ``Coordinator`` the per-vehicle agent loop calls once per
cycle (``offboard.agent.Coordinator``: ``start(t, gamma0)``, then ``update(t, e_p_enu,
pd_prime_enu)``). On the wire each vehicle reports its schedule-aligned virtual time
ξ = γ − offset, so a vehicle can change its own offset on line (phase changes, chapter 7)
without the others knowing offsets at all.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from coordination.law import CoordinationLaw, CoordinationState, alpha_bar, disagreement
from coordination.transport import GammaTransport


@dataclass(frozen=True)
class GammaSample:
    """Virtual time γ (s) and its rates γ̇ (—), γ̈ (1/s) at one instant."""

    gamma: float
    gamma_dot: float
    gamma_ddot: float


class NetworkCoordinator:
    """Steps (6.5) for one vehicle with neighbours taken from a ``GammaTransport``.

    offset: schedule offset (s); the vehicle agrees on ξ = γ − offset with the others.
    gamma_ref: optional commanded virtual time γ_ref(t) for the absolute-time term (its
    gain is ``law.gains.leader_gain``). The transport must be open before ``update``.
    """

    def __init__(
        self,
        law: CoordinationLaw,
        transport: GammaTransport,
        offset: float = 0.0,
        gamma_ref: Callable[[float], float] | None = None,
    ) -> None:
        self.law = law
        self.transport = transport
        self.offset = 0.0
        self.set_offset(offset)
        self.gamma_ref = gamma_ref
        self.state: CoordinationState | None = None
        self.neighbour_ids: tuple[int, ...] = ()
        self._t_last = 0.0

    def set_offset(self, offset: float) -> None:
        """Change the schedule offset (s); takes effect at the next ``update``."""
        if not np.isfinite(offset):
            raise ValueError(f"offset must be finite, got {offset}")
        self.offset = float(offset)

    def start(self, t: float, gamma0: float) -> None:
        """Begin at time t (s) with γ = gamma0 and γ̇ = 1 (thesis: γ(0) = 0, γ̇(0) = 1)."""
        if not np.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        self.state = CoordinationState.initial([gamma0], 1.0)
        self._t_last = float(t)

    def update(
        self,
        t: float,
        e_p_enu: ArrayLike | None = None,
        pd_prime_enu: ArrayLike | None = None,
    ) -> GammaSample:
        """Read neighbours, step the law from the previous update to t (s), send ξ(t), γ̇(t).

        e_p_enu = p − p_d (3,) m, the (2.15) sign the agent reports, and pd_prime_enu =
        p_d'(γ) (3,) m/s feed ᾱ (converted here to (5.3)'s p_d − p, so a vehicle behind its
        target slows it); omit both for ideal tracking. Returns γ, γ̇, γ̈ at t.
        """
        if self.state is None:
            raise RuntimeError("NetworkCoordinator.update called before start")
        if (e_p_enu is None) != (pd_prime_enu is None):
            raise ValueError("give both e_p_enu and pd_prime_enu, or neither")
        state = self.state
        neighbours = self.transport.poll()
        self.neighbour_ids = tuple(sorted(neighbours))
        dt = t - self._t_last
        if dt > 0.0:
            xi_self = float(state.gamma[0]) - self.offset
            xi_others = [nb.message.predicted_gamma(self._t_last) for nb in neighbours.values()]
            alpha = 0.0
            if e_p_enu is not None:
                v_d = np.asarray(pd_prime_enu, dtype=np.float64) * state.gamma_dot[0]
                e_p = -np.asarray(e_p_enu, dtype=np.float64)
                alpha = alpha_bar(v_d, e_p, self.law.gains.delta)
            ref = self.gamma_ref(self._t_last) if self.gamma_ref is not None else None
            dis = disagreement(xi_self, xi_others)
            state = self.law.step(state, dt, dis, alpha, self.offset, ref)
            self.state = state
            self._t_last = float(t)
        gamma, gamma_dot = float(state.gamma[0]), float(state.gamma_dot[0])
        self.transport.send(gamma - self.offset, gamma_dot, self._t_last)
        return GammaSample(gamma, gamma_dot, float(state.gamma_ddot[0]))
