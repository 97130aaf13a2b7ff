"""Termination signals handled like Ctrl-C: SIGINT, SIGTERM and SIGHUP all become an
`Interrupted` (a `KeyboardInterrupt`), so every path that lands the vehicles on Ctrl-C
(`groundstation.fly.GroundStation.run`, `coopmav agent`) also runs when a service manager
stops the ground station or its terminal goes away.

Only the first signal interrupts, and never inside `deferred()`: the landing and the run's
logs must not themselves be cut short, so a signal that arrives there is recorded (the
block's owner reports it) and later ones are reported and ignored while the shutdown runs
(it is bounded; SIGKILL still ends the process at once). The exit status is the shell's
128 + signal number (130 SIGINT, 143 SIGTERM, 129 SIGHUP).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupted(KeyboardInterrupt):
    """A termination signal arrived: `signum`, its `name` ("SIGTERM") and `exit_code`."""

    def __init__(self, signum: int = signal.SIGINT) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


def describe(exc: BaseException) -> str:
    """'SIGTERM' / 'Ctrl-C' for an interrupt (a bare KeyboardInterrupt is Python's SIGINT)."""
    if isinstance(exc, Interrupted) and exc.signum != signal.SIGINT:
        return exc.name
    return "Ctrl-C"


def exit_code(exc: BaseException) -> int:
    return exc.exit_code if isinstance(exc, Interrupted) else 128 + signal.SIGINT


@dataclass
class Deferral:
    """What arrived inside a `deferred()` block: the first signal number, or None."""

    signum: int | None = None


_deferrals: list[Deferral] = []


@contextlib.contextmanager
def deferred() -> Iterator[Deferral]:
    """A block that termination signals never interrupt (landing the fleet, writing its
    logs): the first one arriving is recorded in the yielded `Deferral`, not raised."""
    d = Deferral()
    _deferrals.append(d)
    try:
        yield d
    finally:
        _deferrals.remove(d)


class ShutdownSignals:
    """Context manager (main thread): the first of `SIGNALS` raises `Interrupted`, later
    ones print a line on stderr naming `program` and are otherwise ignored. Restores the
    previous handlers on exit. Outside the main thread it does nothing (Python delivers
    signals to the main thread only)."""

    def __init__(self, program: str) -> None:
        self.program = program
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> ShutdownSignals:
        if threading.current_thread() is threading.main_thread():
            for signum in SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: object) -> None:
        if self.received is None:
            self.received = signum
            if _deferrals:
                _deferrals[-1].signum = signum
                return
            raise Interrupted(signum)
        try:
            print(f"{self.program}: {signal.Signals(signum).name} again: still landing the "
                  "vehicles and writing the run (SIGKILL abandons them)", file=sys.stderr,
                  flush=True)
        except OSError:  # the terminal that sent SIGHUP is gone
            pass
