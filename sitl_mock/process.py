"""A mock fleet in a process of its own (`FleetProcess`): the same `sitl_mock.fleet.Fleet`,
stepped by a child process, so a large fleet's physics and MAVLink I/O do not share a core
(and Python's GIL) with the ground station that flies it — one process holds the 32 agents,
the other the 32 vehicles.

Unlike an in-process fleet, whose `SimClock` lets the mission run on the mock's simulated
time (a slow machine slows both together), a fleet in another process runs at
speed_factor × real time and the mission clock must be a real-time one
(`offboard.clock.ScaledClock`): a machine that cannot hold the pace makes the mock fall
behind the mission, and the mock says so (`pace`, and its STATUSTEXT warnings). A
`nice` below 0 gives the child priority over other work (CFS weight 9548 against 1024 at
-10; it needs root or CAP_SYS_NICE, else the child runs at its parent's): on a loaded
machine the simulated vehicles then keep real time, as a vehicle's autopilot on its own
hardware would, and the load slows the ground station and its agents instead.
"""

from __future__ import annotations

import multiprocessing
import os
from multiprocessing.connection import Connection

from sitl_mock.fleet import Fleet, FleetConfig, PaceRecord


def _serve(config: FleetConfig, conn: Connection, nice: int | None = None) -> None:
    """Child: at niceness `nice` if it may (None: its parent's), run the fleet until told
    to stop, answering pace requests."""
    if nice is not None:
        try:  # before the fleet's thread starts: it inherits the niceness
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except PermissionError:
            pass
    fleet = Fleet(config)
    try:
        fleet.start()
    except OSError as exc:
        conn.send(("error", f"cannot bind the mock's ports: {exc}"))
        return
    conn.send(("ready", os.getpriority(os.PRIO_PROCESS, 0)))
    try:
        while fleet.error is None:
            if not conn.poll(0.2):
                continue
            if conn.recv() == "stop":
                break
            conn.send(("pace", (fleet.pace, fleet.realtime_factor)))
    finally:
        fleet.stop()
        error = None if fleet.error is None else f"{type(fleet.error).__name__}: {fleet.error}"
        conn.send(("stopped", (fleet.pace, fleet.realtime_factor, error)))


class FleetProcess:
    """`Fleet(config)` served by a child process (spawned: nothing of the parent's threads or
    sockets is inherited), at niceness `nice` if it may (None: the parent's; `niceness`:
    the one it runs at, once started). `start()` returns once its ports are bound; `pace`
    and `realtime_factor` are asked of the child while it runs and kept from its last word
    after `stop()`; `error` holds what stopped it, if anything did."""

    def __init__(self, config: FleetConfig, start_timeout_s: float = 60.0,
                 nice: int | None = None) -> None:
        self.config = config
        self.n = config.n_vehicles
        self.start_timeout_s = start_timeout_s
        self.nice = nice
        self.niceness: int | None = None
        self.error: str | None = None
        self._conn: Connection | None = None
        self._proc: multiprocessing.process.BaseProcess | None = None
        self._last: tuple[PaceRecord, float | None] = (PaceRecord(), None)

    def urls(self) -> list[str]:
        """Client connection URL of each vehicle (as `Fleet.urls`)."""
        return [self.config.ports.client_url(i) for i in range(self.n)]

    def start(self) -> FleetProcess:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(self.config, child, self.nice),
                           name="sitl_mock", daemon=True)
        proc.start()
        child.close()
        self._conn, self._proc = parent, proc
        if not parent.poll(self.start_timeout_s):
            self.stop()
            raise RuntimeError(f"sitl_mock process: not serving within {self.start_timeout_s:g} s")
        try:
            kind, detail = parent.recv()
        except EOFError:  # the child died before a word (spawn needs a __main__ guard)
            kind, detail = "error", f"exited with code {proc.exitcode} before serving"
        if kind != "ready":
            self.stop()
            raise RuntimeError(f"sitl_mock process: {detail}")
        self.niceness = detail
        return self

    def _ask(self) -> tuple[PaceRecord, float | None]:
        conn = self._conn
        if conn is not None:
            try:
                conn.send("pace")
                if conn.poll(5.0):
                    kind, detail = conn.recv()
                    if kind == "pace":
                        self._last = detail
                    elif kind == "stopped":
                        self._last, self.error = detail[:2], detail[2]
            except (OSError, EOFError):
                pass
        return self._last

    @property
    def pace(self) -> PaceRecord:
        """What the child's fleet measured of its own pace (`Fleet.pace`)."""
        return self._ask()[0]

    @property
    def realtime_factor(self) -> float | None:
        """As `Fleet.realtime_factor`, of the child's run."""
        return self._ask()[1]

    def stop(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = None
        if conn is not None:
            try:
                conn.send("stop")
                while conn.poll(10.0):
                    kind, detail = conn.recv()
                    if kind == "stopped":
                        self._last, self.error = detail[:2], detail[2]
                        break
            except (OSError, EOFError):
                pass
            conn.close()
        if proc is not None:
            proc.join(10.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
            self._proc = None
