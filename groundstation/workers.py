"""The fleet's agents served by worker processes (`AgentWorkers`, `FlyConfig.agent_processes`).

One Python process stepping every agent of a large fleet runs out of its core (and of
Python's GIL): the receive and decode of each vehicle's telemetry and of every neighbour's
γ grows with the fleet. With `agent_processes` = W the ground station, after its
pre-flight checks, hands the vehicles to W spawned workers (contiguous groups in mission
order): each opens its vehicles' links on the same URLs (the ground station closed its own
ports for it), connects them, opens their γ transports and, once every worker told its γ
addresses, builds the same agents as the in-process path (`groundstation.fly.build_agent`)
and serves them with `offboard.agent.run_agents`. Each worker's agents share its
`coordination.transport.GammaHub`, as the in-process agents share the ground station's:
γ passes between them in memory and between workers over UDP on loopback. Every worker
reads the ground station's mission clock (`offboard.clock.ScaledClock.sharing`), writes its
vehicles' cycle logs and γ histories into the run directory and sends back its agents'
reports, γ counters (its endpoints' and its hub's) and PX4's words (STATUSTEXTs) heard
during the flight. While a live view watches (`WorkerJob.live_hz` > 0: the terminal table,
the web view), each worker also reports its vehicles as the ground station's own agents
would show them (`groundstation.snapshot.vehicle_snapshot`, at that rate;
`AgentWorkers.live`), so `groundstation.snapshot.fleet_snapshot` shows the same fleet in
either layout. The reports are made in the agent loop's own idle time, between the
agents' slots (`IdleReports`, the `idle` hook of `run_agents`), not from a second thread:
one that held the GIL when an agent's slot came would delay its setpoint, and the loop's
deadlines come first.

Safety: the ground station watches every worker. One that exits before its agents finished
(killed, crashed) leaves its vehicles without setpoints: the ground station reopens their
links at once and commands every one still armed in the air to land (`on_lost`) — PX4's
offboard-loss failsafe, set to land before arming, is the second path. Ctrl-C at the
terminal reaches the workers too, but they ignore SIGINT and leave the decision to the
ground station, which forwards its interrupt (SIGINT, SIGTERM, SIGHUP) as SIGTERM
(`stop`): each worker then aborts its agents as `run_agents` does on Ctrl-C (NAV_LAND for
those in the air) and reports; the ground station then lands and watches down the fleet
(`groundstation.fly.land_fleet`) on its reopened links.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from statistics import median_high
from typing import TYPE_CHECKING, Any

from groundstation.snapshot import RemoteVehicle, latest_messages, vehicle_snapshot
from offboard.agent import AgentReport, Phase

if TYPE_CHECKING:
    from coordination.coordinator import ConsensusCoordinator
    from coordination.transport import GammaHub, HubEndpoint, TransportStats
    from groundstation.fly import FlyConfig
    from offboard.agent import VehicleAgent
    from offboard.clock import Clock
    from offboard.link import VehicleLink
    from planner.plan import Plan

#: Seconds a worker may take from its spawn to its vehicles connected (imports included).
WORKER_START_TIMEOUT_S = 60.0
#: Seconds a worker told to stop may take to abort its agents and report.
WORKER_STOP_TIMEOUT_S = 10.0
#: How much less nice than the ground station the workers run, if they may (root or
#: CAP_SYS_NICE; else they keep its niceness): their control loops come before its
#: bookkeeping (the tlog, the live views) and other work (CFS weight 3121 against 1024).
#: 32 mock vehicles over 3 workers on 2 cores (bench_mission): the slowest loop at >= 0.98 x
#: 50 Hz in 13 of 15 flights 5 below (45.3-50.0 Hz, jitter p99 7-30 ms), in 5 of 17 at the
#: ground station's niceness (43.9-50.0 Hz, 12-38 ms).
WORKER_PRIORITY = 5


@dataclass(frozen=True)
class WorkerJob:
    """What one worker flies: vehicles `ids` (mission order) at `urls`, of `plan` with
    `config`, on the mission clock that reads 0 at host monotonic time `clock_zero` and runs
    `speed_factor` × real time, logging into `out_dir`; reporting its vehicles' live state
    `live_hz` times a second (0: never)."""

    plan: Plan
    ids: tuple[int, ...]
    urls: tuple[str, ...]
    config: FlyConfig
    clock_zero: float
    speed_factor: float
    out_dir: Path
    live_hz: float = 0.0


@dataclass(frozen=True)
class WorkerResult:
    """A worker's last word: its agents' reports and γ endpoint counters (by vehicle id)
    and its γ hub's, PX4's STATUSTEXTs heard on its links ((t, severity, text) by vehicle
    id), why it stopped early, if it did, and the live reports it made (`live_reports`) and
    their CPU time (`live_cpu_s`: what a watching view cost it), and the niceness it flew
    at (`WORKER_PRIORITY`)."""

    reports: Mapping[int, AgentReport] = field(default_factory=dict)
    gamma_stats: Mapping[int, TransportStats] = field(default_factory=dict)
    hub_stats: TransportStats | None = None
    statustexts: Mapping[int, tuple[tuple[float, int, str], ...]] = field(default_factory=dict)
    error: str | None = None
    live_reports: int = 0
    live_cpu_s: float = 0.0
    niceness: int | None = None


def split_fleet(ids: Sequence[int], processes: int) -> list[tuple[int, ...]]:
    """`processes` contiguous, near-equal groups of `ids` (none empty)."""
    n = len(ids)
    w = max(1, min(processes, n))
    return [tuple(ids[k * n // w:(k + 1) * n // w]) for k in range(w)]


class IdleReports:
    """Reports made in a loop's idle time, `rate_hz` a second of `clock` (mission time), no
    thread of their own: `idle(deadline)` is the hook `offboard.agent.run_agents` calls in
    each gap of its schedule (after an agent's step, before the wait for the next slot or
    round), and does what fits before `deadline`. A report falls due every 1/`rate_hz` s
    (the first at once; more than a period behind, the grid starts again from now: no
    burst); it gathers `n` parts (`part(k)`, k = 0 … n−1, in order) and hands them to
    `send` (False: nobody listens any more, no report after). A part is taken only while
    the gap still holds what a part takes, and the send only while it holds what a send
    takes: the median duration of the recent ones, measured on `work_clock` (default
    `clock`). The workers measure their thread's CPU time (in mission seconds): on the
    mission clock a part preempted by another process — a send above all, which wakes the
    ground station — measures long though the loop would have waited as long without it,
    and on a loaded machine (load 10 on 2 cores) such durations outgrew every gap: no
    report for 1–4 s. Recent: within the last `FORGET_PERIODS` report periods, so
    outliers do not hold reporting off for longer; none yet: it is taken. What does not
    fit waits for a later gap — the loop's deadline comes first, and a late round (no gap)
    gets no report work at all.
    `whole()` makes a whole report at once, without deadline: before the loop (first
    calls' costs — imports, caches — paid out of it) and after it (the agents' final
    phases). `reports`, `parts` and `cpu_s` count the reports sent, the parts taken and the
    thread CPU time spent on them."""

    #: Report periods after which a part's (send's) duration is forgotten.
    FORGET_PERIODS = 10

    def __init__(self, clock: Clock, rate_hz: float, n: int, part: Callable[[int], Any],
                 send: Callable[[list[Any]], bool],
                 work_clock: Callable[[], float] | None = None) -> None:
        if rate_hz <= 0.0 or n < 1:
            raise ValueError(f"IdleReports: rate_hz > 0 and n >= 1 needed, got {rate_hz}, {n}")
        self.clock, self.period, self.n, self.part, self.send = clock, 1.0 / rate_hz, n, part, send
        self.work_clock = work_clock if work_clock is not None else clock.now
        self.reports = self.parts = 0
        self.cpu_s = 0.0
        self._t_due = clock.now()
        self._gathered: list[Any] | None = None  # the report being gathered
        self._part_s: deque[tuple[float, float]] = deque(maxlen=4 * n)  # (t, duration)
        self._send_s: deque[tuple[float, float]] = deque(maxlen=16)
        self._open = True

    def _needs(self, durations: deque[tuple[float, float]], now: float) -> float:
        forget = now - self.FORGET_PERIODS * self.period
        while durations and durations[0][0] < forget:
            durations.popleft()
        return median_high(dt for _, dt in durations) if durations else 0.0

    def idle(self, deadline: float) -> None:
        if not self._open:
            return
        now = self.clock.now()
        if self._gathered is None:
            if now < self._t_due:
                return
            self._gathered = []
            self._t_due += self.period
            if self._t_due <= now:
                self._t_due = now + self.period
        cpu0 = time.thread_time()
        try:
            while (len(self._gathered) < self.n
                   and now + self._needs(self._part_s, now) <= deadline):
                w = self.work_clock()
                self._gathered.append(self.part(len(self._gathered)))
                now = self.clock.now()
                self._part_s.append((now, self.work_clock() - w))
                self.parts += 1
            if (len(self._gathered) == self.n
                    and now + self._needs(self._send_s, now) <= deadline):
                report, self._gathered = self._gathered, None
                w = self.work_clock()
                self._open = self.send(report)
                self._send_s.append((self.clock.now(), self.work_clock() - w))
                self.reports += 1
        finally:
            self.cpu_s += time.thread_time() - cpu0

    def whole(self) -> None:
        """A whole report at once (out of the loop: no deadline)."""
        if self._open:
            cpu0 = time.thread_time()
            self._open = self.send([self.part(k) for k in range(self.n)])
            self.reports += 1
            self.parts += self.n
            self.cpu_s += time.thread_time() - cpu0


class _LiveVehicles:
    """Worker: its vehicles as the ground station's live views would read them, one part
    of an `IdleReports` each — vehicle k's `RemoteVehicle` (`groundstation.snapshot.
    vehicle_snapshot`) with its messages only when they changed since its last part (else
    None: the last ones sent stand) — and their send to the ground station as ("live",
    {vehicle id: RemoteVehicle})."""

    def __init__(self, job: WorkerJob, conn: Connection, agents: Sequence[VehicleAgent],
                 links: Sequence[VehicleLink], coordinators: Sequence[ConsensusCoordinator],
                 clock: Clock) -> None:
        self.conn, self.clock = conn, clock
        self.vehicles = list(zip(job.ids, (job.plan.curve(v) for v in job.ids), agents, links,
                                 coordinators, strict=True))
        self._said: dict[int, tuple[int, object]] = {}  # vid → (count, last) of its messages

    def part(self, k: int) -> tuple[int, RemoteVehicle]:
        vid, curve, agent, link, coord = self.vehicles[k]
        t = self.clock.now()
        snap, messages = vehicle_snapshot(vid, curve, t, agent, link, coord)
        said = (len(messages), messages[-1] if messages else None)
        changed = self._said.get(vid) != said
        self._said[vid] = said
        return vid, RemoteVehicle(t, snap, latest_messages(messages) if changed else None)

    def send(self, parts: list[tuple[int, RemoteVehicle]]) -> bool:
        try:
            self.conn.send(("live", dict(parts)))
        except OSError:  # the ground station went away
            return False
        return True


def _serve(job: WorkerJob, conn: Connection) -> None:
    """Worker: connect the vehicles, open the γ transports, fly the agents, report; at
    `WORKER_PRIORITY` below the ground station's niceness if it may."""
    try:  # before any thread starts: they inherit it
        os.nice(-WORKER_PRIORITY)
    except PermissionError:
        pass
    from groundstation.fly import (
        build_agent,
        connect_links,
        fleet_coordination,
        open_gamma_hub,
        open_vehicle_link,
    )
    from groundstation.shutdown import ShutdownSignals
    from groundstation.staging import mission_origin
    from offboard.agent import run_agents
    from offboard.clock import ScaledClock

    links, agents, coordinators = [], [], []
    transports: list[HubEndpoint] = []
    hub: GammaHub | None = None
    reporter: IdleReports | None = None
    result = WorkerResult()
    with ShutdownSignals("coopmav agent worker"):
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the ground station decides (SIGTERM)
        try:
            cfg = job.config
            clock = ScaledClock.sharing(job.clock_zero, job.speed_factor)
            origin = mission_origin(job.plan)
            for vid, url in zip(job.ids, job.urls, strict=True):
                links.append(open_vehicle_link(vid, url, cfg, clock, origin,
                                               served=len(job.ids)))
            connect_links(job.ids, links, cfg.connect_timeout_s)
            index = [job.plan.ids.index(vid) for vid in job.ids]
            # The envelope depends on start_t, which the ground station fixes once every
            # worker is ready: the transports open now (their addresses), the law later.
            hub, transports = open_gamma_hub(job.ids, cfg, clock, envelope=None)
            conn.send(("ready", dict.fromkeys(job.ids, hub.address)))
            go = conn.recv()
            if go[0] != "go":
                return
            _, start_t, addresses, timeout_s = go
            law, segments, envelope = fleet_coordination(job.plan, cfg, start_t)
            for tr in transports:
                tr.envelope = envelope
            hub.set_peers(addresses)
            for k, vid, link, tr in zip(index, job.ids, links, transports, strict=True):
                coord, agent = build_agent(vid, link, tr, law, segments[k], cfg, clock,
                                           job.out_dir, start_t)
                coordinators.append(coord)
                agents.append(agent)
            if job.live_hz > 0.0:
                live = _LiveVehicles(job, conn, agents, links, coordinators, clock)
                reporter = IdleReports(clock, job.live_hz, len(agents), live.part, live.send,
                                       work_clock=lambda: time.thread_time() * clock.speed_factor)
                reporter.whole()  # the fleet at the start, first calls' costs out of the loop
            reports = run_agents(agents, clock, rate_hz=cfg.agent.rate_hz, timeout_s=timeout_s,
                                 idle=None if reporter is None else reporter.idle)
            result = WorkerResult(reports=dict(zip(job.ids, reports, strict=True)))
        except KeyboardInterrupt as exc:  # SIGTERM from the ground station: run_agents has
            # aborted the agents (those in the air were sent NAV_LAND)
            result = WorkerResult(reports={vid: a.report() for vid, a in
                                           zip(job.ids, agents, strict=False)},
                                  error=f"interrupted ({exc})")
        except Exception as exc:  # noqa: BLE001 - reported to the ground station, which lands
            # (EOFError: the ground station went away before the go)
            for a in agents:
                a.abort(f"agent worker error: {type(exc).__name__}: {exc}")
            result = WorkerResult(reports={vid: a.report() for vid, a in
                                           zip(job.ids, agents, strict=False)},
                                  error=f"{type(exc).__name__}: {exc}")
        finally:
            if reporter is not None:
                reporter.whole()  # the agents' final phases
            for vid, coord in zip(job.ids, coordinators, strict=False):
                coord.write_history(job.out_dir / f"gamma_{vid}.jsonl")
            result = WorkerResult(
                reports=result.reports, error=result.error,
                gamma_stats={tr.vehicle_id: tr.stats for tr in transports},
                hub_stats=None if hub is None else hub.stats,
                statustexts={vid: tuple((st.t, st.severity, st.text)
                                        for st in link.statustexts())
                             for vid, link in zip(job.ids, links, strict=False)},
                live_reports=reporter.reports if reporter is not None else 0,
                live_cpu_s=reporter.cpu_s if reporter is not None else 0.0,
                niceness=os.getpriority(os.PRIO_PROCESS, 0))
            for a in agents:
                a.close()
            for tr in transports:
                tr.close()
            if hub is not None:
                hub.close()
            for link in links:
                link.close()
            try:
                conn.send(("done", result))
            except OSError:
                pass


class AgentWorkers:
    """The fleet's agents in `processes` spawned workers (see the module docstring). The
    constructor does no I/O; `start()` spawns them and returns once every worker has
    connected its vehicles; `go()` starts the flight; `wait()` serves until all finished;
    `stop()` interrupts them; `reports()` in mission order. With `live_hz` > 0 the workers
    report their vehicles' live state at that rate: `live`, the latest `RemoteVehicle` by
    vehicle id (replaced whole on every report: safe to read from any thread)."""

    def __init__(self, plan: Plan, urls: Sequence[str], config: FlyConfig, *,
                 clock_zero: float, speed_factor: float, out_dir: Path, processes: int,
                 start_timeout_s: float = WORKER_START_TIMEOUT_S, live_hz: float = 0.0) -> None:
        by_id = dict(zip(plan.ids, urls, strict=True))
        self.jobs = [WorkerJob(plan, ids, tuple(by_id[v] for v in ids), config, clock_zero,
                               speed_factor, out_dir, live_hz)
                     for ids in split_fleet(plan.ids, processes)]
        self.live: Mapping[int, RemoteVehicle] = {}
        self.plan = plan
        self.start_timeout_s = start_timeout_s
        self.results: dict[int, WorkerResult] = {}  # worker index → its last word
        self.lost: dict[int, str] = {}  # worker index → why it ended without one
        self.flying = False  # go() was sent
        self._procs: list[multiprocessing.process.BaseProcess] = []
        self._conns: list[Connection] = []

    def start(self) -> dict[int, tuple[str, int]]:
        """Spawn the workers; returns every vehicle's γ address once all are ready.
        RuntimeError (workers stopped) if one cannot connect its vehicles."""
        ctx = multiprocessing.get_context("spawn")
        for k, job in enumerate(self.jobs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(job, child), name=f"agents-{k}",
                               daemon=True)
            proc.start()
            child.close()
            self._procs.append(proc)
            self._conns.append(parent)
        addresses: dict[int, tuple[str, int]] = {}
        for k, conn in enumerate(self._conns):
            kind, detail = self._first_word(k, conn)
            if kind != "ready":
                self.stop()
                raise RuntimeError(f"agent worker {k} (vehicles {self._vids(k)}): {detail}")
            addresses.update(detail)
        return addresses

    @property
    def pids(self) -> list[int | None]:
        """Each worker's process id (fault tests)."""
        return [proc.pid for proc in self._procs]

    def _first_word(self, k: int, conn: Connection) -> tuple[str, Any]:
        if not conn.poll(self.start_timeout_s):
            return "error", f"not ready within {self.start_timeout_s:g} s"
        try:
            kind, detail = conn.recv()
        except EOFError:
            return "error", f"exited with code {self._procs[k].exitcode} before it was ready"
        if kind == "done":
            self.results[k] = detail
            return "error", detail.error or "stopped before it was ready"
        return kind, detail

    def _vids(self, k: int) -> str:
        return ", ".join(map(str, self.jobs[k].ids))

    def go(self, start_t: float, addresses: Mapping[int, tuple[str, int]],
           timeout_s: float) -> None:
        """Start every worker's agents: tracking begins at start_t (mission clock)."""
        for conn in self._conns:
            conn.send(("go", start_t, dict(addresses), timeout_s))
        self.flying = True

    def wait(self, on_lost: Callable[[tuple[int, ...], str], None],
             poll_s: float = 0.2) -> None:
        """Serve until every worker has reported or died; `on_lost(ids, why)` at once for
        the vehicles of a worker that died with its agents unfinished."""
        while len(self.results) + len(self.lost) < len(self.jobs):
            pending = [k for k in range(len(self.jobs))
                       if k not in self.results and k not in self.lost]
            ready = set(wait([self._conns[k] for k in pending]
                             + [self._procs[k].sentinel for k in pending], poll_s))
            for k in pending:
                conn, proc = self._conns[k], self._procs[k]
                if conn in ready or proc.sentinel in ready:
                    self._collect(k, block_s=0.0 if conn in ready else 0.5)
                    if k not in self.results and not proc.is_alive():
                        why = (f"agent worker {k} (vehicles {self._vids(k)}) exited with code "
                               f"{proc.exitcode} before its agents finished")
                        self.lost[k] = why
                        on_lost(self.jobs[k].ids, why)

    def _collect(self, k: int, block_s: float) -> None:
        conn = self._conns[k]
        try:
            while conn.poll(block_s):
                kind, detail = conn.recv()
                if kind == "live":
                    self.live = {**self.live, **{
                        vid: r if r.messages is not None or vid not in self.live else
                        dataclasses.replace(r, messages=self.live[vid].messages)
                        for vid, r in detail.items()}}
                elif kind == "done":
                    self.results[k] = detail
                    return
        except (EOFError, OSError):
            return

    def stop(self) -> None:
        """Interrupt the workers still flying (SIGTERM: each aborts its agents, landing
        those in the air) and collect their reports (bounded); then reap every process."""
        for k, proc in enumerate(self._procs):
            if k not in self.results and proc.is_alive():
                proc.terminate()
        for k, proc in enumerate(self._procs):
            if k not in self.results and k not in self.lost:
                self._collect(k, block_s=WORKER_STOP_TIMEOUT_S)
                if k not in self.results:
                    self.lost[k] = (f"agent worker {k} (vehicles {self._vids(k)}) did not "
                                    "report when stopped")
            proc.join(WORKER_STOP_TIMEOUT_S)
            if proc.is_alive():
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()

    def result_of(self, vid: int) -> tuple[WorkerResult | None, str | None]:
        """(the last word of vehicle vid's worker or None, why it is missing)."""
        k = next(k for k, job in enumerate(self.jobs) if vid in job.ids)
        return self.results.get(k), self.lost.get(k)

    def reports(self) -> list[AgentReport]:
        """Every vehicle's agent report, mission order; an ABORTED one saying why for a
        vehicle whose worker gave none."""
        out = []
        for vid in self.plan.ids:
            result, why = self.result_of(vid)
            rep = None if result is None else result.reports.get(vid)
            if rep is None:
                rep = AgentReport(Phase.ABORTED, why or (result.error if result else None)
                                  or "agent worker gave no report", 0, math.nan, ())
            out.append(rep)
        return out
