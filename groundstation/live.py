"""Live terminal view of a flight: a rich table per vehicle and a mission progress bar.

Per vehicle: agent phase, PX4 mode, armed, γ, γ̇, ‖e_p‖, link age (time since the last
autopilot heartbeat), γ packets lost (sequence gaps seen by its transport), neighbours
heard, and what went wrong: coopmav's reason once the agent stopped and the autopilot's
last refusal/failsafe/warning (STATUSTEXT). Below the table, the last `MESSAGES` of those,
fleet-wide, each marked coopmav or PX4. The bar shows mission completion as the fleet's
least γ over the plan's duration.
`LiveView(gs).start()` refreshes from a daemon thread (4 Hz) reading the ground station's
agents, links and coordinators; `stop()` ends it. It only reads, never commands.
"""

from __future__ import annotations

import math
import threading

from rich.console import Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table
from rich.text import Text

from offboard.link import WARNING_SEVERITY, severity_name

#: Lines of fleet-wide messages shown under the table.
MESSAGES = 6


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

    def table(self) -> Table:
        gs = self.gs
        t = gs.clock.now()
        tab = Table(title=f"coopmav — {gs.plan.mission.name}   t = {t:7.2f} s")
        for col in ("id", "phase", "mode", "armed", "γ", "γ̇", "‖e_p‖ m", "link age s",
                    "γ lost", "nbrs"):
            tab.add_column(col, justify="right", no_wrap=True)
        tab.add_column("coopmav / PX4 says", justify="left", overflow="fold")
        lows = []
        for vid, agent, link, coord in zip(gs.plan.ids, gs.agents, gs.links, gs.coordinators,
                                           strict=False):
            st = link.state()
            last = coord.history[-1] if coord.history else None
            gamma = last.gamma if last else math.nan
            c = gs.plan.curve(vid)
            if last:
                lows.append(min(max((gamma - c.t0) / (c.tf - c.t0), 0.0), 1.0))
            tab.add_row(str(vid), agent.phase.value, st.mode.name, "yes" if st.armed else "no",
                        _f(gamma, ".2f"), _f(last.gamma_dot if last else math.nan, ".3f"),
                        _f(last.e_p_norm if last else math.nan, ".2f"),
                        _f(st.heartbeat_age(t), ".2f"), str(coord.transport.stats.lost),
                        str(len(last.neighbours)) if last else "—",
                        self._said(agent, link))
        self._progress.update(self._task, completed=min(lows) if lows else 0.0)
        return tab

    @staticmethod
    def _said(agent, link) -> str:
        """coopmav's reason (once stopped) and the autopilot's last warning, if any."""
        parts = [f"coopmav: {agent.reason}"] if agent.done and agent.reason else []
        warnings = [st for st in link.statustexts() if st.severity <= WARNING_SEVERITY]
        if warnings:
            parts.append(f"PX4: {warnings[-1].text}")
        return " — ".join(parts)

    def messages(self) -> list[str]:
        """The last MESSAGES refusals/failsafes/warnings, fleet-wide, oldest first."""
        gs = self.gs
        out = []
        for vid, agent, link in zip(gs.plan.ids, gs.agents, gs.links, strict=False):
            for st in link.statustexts():
                if st.severity <= WARNING_SEVERITY:
                    out.append((st.t, f"vehicle {vid} PX4 {severity_name(st.severity)}: "
                                      f"{st.text}"))
            if agent.done and agent.phase.value != "done":
                out.append((agent.stopped_at, f"vehicle {vid} coopmav {agent.phase.value}: "
                                              f"{agent.reason}"))
        return [text for _, text in sorted(out)[-MESSAGES:]]

    def _render(self):
        lines = self.messages()
        if not lines:
            return Group(self.table(), self._progress)
        return Group(self.table(), Text("\n".join(lines), style="yellow"), self._progress)

    def start(self) -> LiveView:
        def run() -> None:
            with Live(self._render(), refresh_per_second=self.refresh_hz,
                      transient=False) as live:
                while not self._stop.wait(1.0 / self.refresh_hz):
                    live.update(self._render())

        self._thread = threading.Thread(target=run, name="live", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
