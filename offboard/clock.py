"""Clocks: the one source of mission time for links and agents.

Control and protocol logic never read the wall clock; they take a `Clock`, so the same
agent runs in real time against PX4, faster than real time against `sitl_mock` with a
`speed_factor`, or step by step in unit tests (`ManualClock`).

All times are seconds. `now()` is monotonic (never goes back) and starts near 0 when the
clock is made; only differences and the clock's own scale carry meaning.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Mission time source: `now()` in seconds, `sleep_until(t)` blocks until `now() >= t`."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


def _check_time(name: str, t: float) -> float:
    t = float(t)
    if math.isnan(t):
        raise ValueError(f"{name} must be a number, got NaN")
    return t


class ScaledClock:
    """Monotonic clock running `speed_factor` times faster than real time.

    `now() = speed_factor * (monotonic() - monotonic_at_creation)`; with the mock started at
    the same `speed_factor`, mission seconds equal simulated seconds. `speed_factor = 1` is
    real time (see `MonotonicClock`).
    """

    # Sleeps shorter than this (real seconds) are finished by spinning: the OS timer slack
    # (Linux: 50 us, /proc/self/timerslack_ns; a sleep returns ~80 us late at the median)
    # would otherwise become loop jitter. No more than that: `run_agents` waits once per
    # agent slot, so a fleet of n agents at 50 Hz spins n × 50 times a second — at 200 us,
    # 32 agents spun a third of a core away from the mock and the other agents.
    _SPIN_S = 100e-6

    def __init__(self, speed_factor: float = 1.0) -> None:
        speed_factor = float(speed_factor)
        if not (math.isfinite(speed_factor) and speed_factor > 0.0):
            raise ValueError(f"speed_factor must be finite and > 0, got {speed_factor}")
        self.speed_factor = speed_factor
        self._origin = time.monotonic()

    def now(self) -> float:
        """Mission time in seconds since the clock was made."""
        return (time.monotonic() - self._origin) * self.speed_factor

    @classmethod
    def sharing(cls, monotonic_at_zero: float, speed_factor: float = 1.0) -> ScaledClock:
        """The clock of another process on this host whose `monotonic_at_zero` is given:
        both read the same mission time (the host's monotonic clock is shared)."""
        clock = cls(speed_factor)
        clock._origin = _check_time("monotonic_at_zero", monotonic_at_zero)
        return clock

    @property
    def monotonic_at_zero(self) -> float:
        """This host's `time.monotonic()` (s) at which `now()` is 0: processes on one host
        share the monotonic clock, so equal values mean equal mission clocks."""
        return self._origin

    def sleep_until(self, t: float) -> None:
        """Block until `now() >= t` (returns at once if `t` is past)."""
        t = _check_time("t", t)
        deadline = self._origin + t / self.speed_factor  # in monotonic seconds
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            if remaining > self._SPIN_S:
                time.sleep(remaining - self._SPIN_S)


class MonotonicClock(ScaledClock):
    """Real-time monotonic clock (`time.monotonic`), zero at creation."""

    def __init__(self) -> None:
        super().__init__(1.0)


class ManualClock:
    """Clock that moves only when told: for deterministic unit tests.

    `sleep_until(t)` jumps the time forward to `t` (a simulated sleep); `advance(dt)` moves
    it by `dt`. Thread-safe.
    """

    def __init__(self, t0: float = 0.0) -> None:
        self._t = _check_time("t0", t0)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep_until(self, t: float) -> None:
        t = _check_time("t", t)
        with self._lock:
            self._t = max(self._t, t)

    def advance(self, dt: float) -> None:
        """Move time forward by `dt` >= 0 seconds."""
        dt = _check_time("dt", dt)
        if dt < 0.0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        with self._lock:
            self._t += dt


class EpochClock(ScaledClock):
    """Mission clock shared by processes or hosts: now() = speed_factor × (Unix time −
    epoch_unix), read from the monotonic clock after one Unix-time reading at creation.
    Agents on one machine agree exactly; on separate hosts as well as their `unix_time`s
    do — pass this host's Unix time corrected by the offset to a clock server
    (`coordination.timesync`) rather than trusting the hosts' clocks."""

    def __init__(self, epoch_unix: float, speed_factor: float = 1.0,
                 unix_time: Callable[[], float] = time.time) -> None:
        if not math.isfinite(epoch_unix):
            raise ValueError(f"epoch_unix must be finite, got {epoch_unix}")
        super().__init__(speed_factor)
        self._origin -= unix_time() - epoch_unix  # ScaledClock counts from _origin
