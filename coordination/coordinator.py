"""One vehicle's virtual time, coordinated over the γ transport: law (6.5) + UDP.

This is the ``Coordinator`` an agent loop calls once per cycle. On the wire each vehicle
reports its schedule-aligned virtual time ξ = γ − offset, so a vehicle can change its own
offset on line (phase changes, chapter 7) without the others knowing offsets at all.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from coordination.law import CoordinationLaw, CoordinationState, alpha_bar, disagreement
from coordination.transport import GammaTransport


class NetworkCoordinator:
    """Steps (6.5) for one vehicle with neighbours taken from a ``GammaTransport``.

    offset: schedule offset (s); the vehicle agrees on ξ = γ − offset with the others.
    gamma_ref: optional commanded virtual time γ_ref(t) for the absolute-time term (its
    gain is ``law.gains.leader_gain``). state0: initial state (default γ = 0, γ̇ = 1).
    """

    def __init__(
        self,
        law: CoordinationLaw,
        transport: GammaTransport,
        offset: float = 0.0,
        state0: CoordinationState | None = None,
        gamma_ref: Callable[[float], float] | None = None,
    ) -> None:
        self.law = law
        self.transport = transport
        self.state = state0 if state0 is not None else CoordinationState.initial(0.0)
        if self.state.n != 1:
            raise ValueError(f"state0 must describe one vehicle, got n = {self.state.n}")
        self.offset = 0.0
        self.set_offset(offset)
        self.gamma_ref = gamma_ref
        self.neighbour_ids: tuple[int, ...] = ()

    def set_offset(self, offset: float) -> None:
        """Change the schedule offset (s); takes effect at the next ``update``."""
        if not np.isfinite(offset):
            raise ValueError(f"offset must be finite, got {offset}")
        self.offset = float(offset)

    def update(
        self,
        t: float,
        dt: float,
        p_d_dot_enu: ArrayLike | None = None,
        e_p_enu: ArrayLike | None = None,
    ) -> CoordinationState:
        """Read neighbours, send our ξ(t), γ̇(t), then step the law from t to t + dt (s).

        p_d_dot_enu (3,) m/s and e_p_enu = p_d − p (3,) m feed ᾱ; omit both for ideal
        tracking. Returns the new state (γ to evaluate the plan at, γ̇, γ̈).
        """
        neighbours = self.transport.poll()
        self.neighbour_ids = tuple(sorted(neighbours))
        xi_self = float(self.state.gamma[0]) - self.offset
        xi_others = [nb.message.predicted_gamma(t) for nb in neighbours.values()]
        if (p_d_dot_enu is None) != (e_p_enu is None):
            raise ValueError("give both p_d_dot_enu and e_p_enu, or neither")
        alpha = 0.0 if e_p_enu is None else alpha_bar(p_d_dot_enu, e_p_enu, self.law.gains.delta)
        ref = self.gamma_ref(t) if self.gamma_ref is not None else None
        self.transport.send(xi_self, float(self.state.gamma_dot[0]), t)
        self.state = self.law.step(
            self.state, dt, disagreement(xi_self, xi_others), alpha, self.offset, ref
        )
        return self.state
