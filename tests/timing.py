"""Timing for tests that must hold on a loaded machine.

Events are scheduled at a mission time on the run's own clock (`at`), never after a
wall-clock delay converted with the nominal speed factor: a busy machine slows the mock's
simulated time, and a wall-clock timer would then fire at another point of the flight.
Margins on timing-sensitive results add what the loop measured of its own lateness
(`lateness`, or the run summary's ``loop_jitter_p99_s``) instead of assuming an idle CPU.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np


def at(clock, t: float, action: Callable[[], object]) -> threading.Thread:
    """Run `action` in a daemon thread once `clock` reaches mission time `t`."""
    thread = threading.Thread(target=lambda: (clock.sleep_until(t), action()),
                              name="test-at", daemon=True)
    thread.start()
    return thread


def lateness(steps: Sequence[float], period: float) -> float:
    """A loop's worst lateness: the longest gap between its steps beyond one period (s)."""
    return max(0.0, float(np.max(np.diff(steps))) - period)


def max_speed_mps(plan) -> float:
    """The fastest any vehicle of `plan` is asked to fly (m/s), on a fine time grid."""
    t = np.linspace(0.0, plan.t_final, 400)
    return max(float(np.max(np.linalg.norm(plan.sample(vid, t).v_enu, axis=0)))
               for vid in plan.ids)


def run_allowances(summary: dict, plan) -> tuple[float, float]:
    """(tracking m, timing s) a flown run may add to an idle machine's bounds for the
    lateness its loop measured (p99 jitter τ): a setpoint τ late lets the vehicle run
    v_max τ further, and an arrival is seen up to τ late on either of two vehicles."""
    tau = summary["loop_jitter_p99_s"] or 0.0
    return max_speed_mps(plan) * tau, 2.0 * tau
