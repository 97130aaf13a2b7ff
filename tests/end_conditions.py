"""The boundary conditions of a mission (P1, P6) checked on one vehicle's curve."""

import numpy as np

from planner.bernstein import Bernstein
from planner.guess import end_accelerations
from planner.mission import Mission


def assert_end_conditions(m: Mission, k: int, c: Bernstein, atol: float) -> None:
    """Vehicle k's curve c starts and ends where the mission says (1e-9 m), and with the
    pinned boundary velocities and accelerations (`end_accelerations`) to `atol`."""
    v = m.vehicles[k]
    np.testing.assert_allclose(c.start, v.start, atol=1e-9)
    np.testing.assert_allclose(c.end, v.goal, atol=1e-9)
    if v.start_velocity is not None:
        np.testing.assert_allclose(c.diff().start, v.start_velocity, atol=atol)
    if v.goal_velocity is not None:
        np.testing.assert_allclose(c.diff().end, v.goal_velocity, atol=atol)
    a0, af = end_accelerations(m, k)
    if a0 is not None:
        np.testing.assert_allclose(c.diff(2).start, a0, atol=atol)
    if af is not None:
        np.testing.assert_allclose(c.diff(2).end, af, atol=atol)
