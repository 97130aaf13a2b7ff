"""Live terminal view of a flight: a rich table per vehicle and a mission progress bar.

Per vehicle: agent phase, PX4 mode, armed, γ, γ̇, ‖e_p‖, link age (time since the last
autopilot heartbeat), γ packets lost (sequence gaps seen by its transport), neighbours
heard, and what went wrong: coopmav's reason once the agent stopped and the autopilot's
last refusal/failsafe/warning (STATUSTEXT). Below the table, the last `MESSAGES` of those,
fleet-wide, each marked coopmav or PX4. The bar shows mission completion as the fleet's
least γ over the plan's duration.
`LiveView(gs).start()` refreshes from a daemon thread (4 Hz, slower for a fleet whose table
takes more than `LIVE_CPU_SHARE` of a core to draw) reading the ground station's agents,
links and coordinators through `groundstation.snapshot.fleet_snapshot` (the reading the
web view shows too); `stop()` ends it. It only reads, never commands.
"""

from __future__ import annotations

import math
import threading
import time

from rich.console import Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table
from rich.text import Text

from groundstation.snapshot import FleetSnapshot, fleet_snapshot

#: Lines of fleet-wide messages shown under the table.
MESSAGES = 6
#: The most of a core the terminal table may take (its refresh slows down beyond).
LIVE_CPU_SHARE = 0.05


def _f(x: float, fmt: str) -> str:
    return "—" if x is None or not math.isfinite(x) else format(x, fmt)


class LiveView:
    """Rich live table of a `GroundStation` run (see module docstring)."""

    def __init__(self, gs, refresh_hz: float = 4.0) -> None:
        self.gs = gs
        self.refresh_hz = refresh_hz
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._progress = Progress(TextColumn("mission"), BarColumn(),
                                  TextColumn("{task.percentage:>5.1f} %"))
        self._task = self._progress.add_task("mission", total=1.0)

    def table(self, snap: FleetSnapshot | None = None) -> Table:
        snap = snap if snap is not None else fleet_snapshot(self.gs)
        tab = Table(title=f"coopmav — {snap.mission}   t = {snap.t:7.2f} s")
        for col in ("id", "phase", "mode", "armed", "γ", "γ̇", "‖e_p‖ m", "link age s",
                    "γ lost", "nbrs"):
            tab.add_column(col, justify="right", no_wrap=True)
        tab.add_column("coopmav / PX4 says", justify="left", overflow="fold")
        for v in snap.vehicles:
            tab.add_row(str(v.vehicle_id), v.phase, v.mode, "yes" if v.armed else "no",
                        _f(v.gamma, ".2f"), _f(v.gamma_dot, ".3f"), _f(v.e_p_m, ".2f"),
                        _f(v.link_age_s, ".2f"), str(v.gamma_lost),
                        str(v.neighbours) if v.neighbours >= 0 else "—", v.said())
        self._progress.update(self._task, completed=snap.progress)
        return tab

    def messages(self, snap: FleetSnapshot | None = None) -> list[str]:
        """The last MESSAGES refusals/failsafes/warnings, fleet-wide, oldest first."""
        snap = snap if snap is not None else fleet_snapshot(self.gs)
        return [m.line() for m in snap.messages if m.warning][-MESSAGES:]

    def _render(self):
        snap = fleet_snapshot(self.gs)
        lines = self.messages(snap)
        if not lines:
            return Group(self.table(snap), self._progress)
        return Group(self.table(snap), Text("\n".join(lines), style="yellow"), self._progress)

    def start(self) -> LiveView:
        def run() -> None:
            # Refreshed from here only, each render timed: a large fleet's table (≈ 1.5 ms
            # of CPU a row) is drawn less often, so the table never takes more than
            # LIVE_CPU_SHARE of a core from the flight.
            with Live(self._render(), auto_refresh=False, transient=False) as live:
                wait = 1.0 / self.refresh_hz
                while not self._stop.wait(wait):
                    t0 = time.thread_time()
                    live.update(self._render(), refresh=True)
                    wait = max(1.0 / self.refresh_hz,
                               (time.thread_time() - t0) / LIVE_CPU_SHARE)

        self._thread = threading.Thread(target=run, name="live", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
