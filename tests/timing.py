"""Timing for tests that must hold on a loaded machine.

Events are scheduled at a mission time on the run's own clock (`at`), never after a
wall-clock delay converted with the nominal speed factor: a busy machine slows the mock's
simulated time, and a wall-clock timer would then fire at another point of the flight.
Margins on timing-sensitive results add what the loop measured of its own lateness
(`lateness`, or the run summary's ``loop_jitter_p99_s``) instead of assuming an idle CPU.
A mock fleet in a process of its own must keep real time (the mission clock is real time
then): tests run it at `SIMULATOR_NICE` (as `px4_sitl` runs PX4), so the load slows the
flight's own processes, whose lateness the margins take, not the simulated vehicles.
Failure messages say what the run measured (`flown_under`).
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Sequence

import numpy as np
from px4_sitl import FLEET_NICE

#: `fly_sim`'s mock option for a flight that does not test the vehicles' boot: the mock
#: reports UNINIT for its first `sitl_mock.defaults.BOOT_S` (2 s, as PX4 SITL does for 3-5 s)
#: and the pre-flight checks wait it out (`test_groundstation_preflight` tests that wait).
#: (Its COM_DISARM_LAND stays PX4's 2 s: a vehicle skimming the ground as its transit
#: begins, its estimate a few cm off, touches down again, and 0.2 s disarmed one.)
NO_BOOT = {"mock_boot_s": 0.0}


#: Niceness of a mock fleet's own process in tests (`groundstation.fly.fly_sim`'s
#: mock_nice): PX4's in the PX4 tests.
SIMULATOR_NICE = FLEET_NICE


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


def flown_under(summary: dict) -> str:
    """What a flown run measured of its own pace, for a failure message: the loop's rate
    and p99 jitter, the mock's worst fraction of real time, the load average at the end."""
    mock = summary.get("mock_min_speed_fraction")
    return (f"loop {summary.get('loop_rate_hz') or math.nan:.1f} Hz, p99 jitter "
            f"{summary.get('loop_jitter_p99_s') or math.nan:.3f} s; mock at worst "
            f"{math.nan if mock is None else mock:.2f}x real time; load average "
            f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
