"""Mission benchmark: n = 8, 16, 32 mock vehicles flown in real time by the ground station.

Each row flies a real-time mission over MAVLink/UDP on loopback (γ over UDP): n vehicles
abreast, 3 m apart, fly a 10 m rest-to-rest line in 6 s at 3 m altitude
(`planner.scenarios.abreast` with its defaults), then hold 1 s and land. Layouts: "auto"
(the default) — the one `coopmav fly --sim` chooses for the size on this machine
(`groundstation.layout.choose_layout`, named in the row); "thread" (--thread) — the mock
fleet in the ground station's process, all agents stepped by one thread at 50 Hz;
"process" (--mock-process) — the mock in a process of its own; "workers"
(--agent-processes W) — the mock in its own process and the agents in W worker processes
(`groundstation.workers`). Printed per row: the mock's real-time factor (simulated /
wall seconds) and the niceness its process ran at (`groundstation.fly.MOCK_PRIORITY`;
— in the ground station's process), the control loop rate (median over vehicles of
1/median cycle period, and the slowest vehicle's mean rate, cycles over its logged span,
over the flight and while tracking — when γ flows between all of them), p99 loop jitter,
CPU of the whole run — the ground station and every child process it waited for (mock, workers)
— in cores (CPU seconds per wall second) and per vehicle, measured and scaled to real
time (÷ mock RTF: on a shared machine a starved run does its work slower, so the
measured figure says what it got, the scaled one what the fleet needs), mission success (arrived,
arrival spread, min separation, max tracking error, γ loss), and the ratio of rate, jitter
and CPU per vehicle to the first row of the same run; and the machine's load (`uptime`)
before each row, as the machine is shared.

    .venv/bin/python bench/bench_mission.py [--sizes 8 16 32] [--thread] [--mock-process]
        [--agent-processes 2] [--only] [--out out/bench_mission]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

from groundstation.fly import FlyConfig, default_agent_config, fly_sim
from groundstation.layout import choose_layout
from groundstation.report import load_vehicle
from scenarios.generate import abreast, straight_plan


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def slowest_rate_hz(run_dir: Path, ids, phase: str | None = None) -> float | None:
    """The slowest vehicle's mean loop rate: cycles over the span they were logged in (in
    `phase` only, e.g. "track", when given)."""
    rates = []
    for vid in ids:
        cycles = load_vehicle(run_dir, vid).cycles
        t = cycles.get("t")
        if t is not None and phase is not None:
            t = t[cycles["phase"] == phase]
        if t is not None and t.size > 2:
            rates.append((t.size - 1) / float(t[-1] - t[0]))
    return min(rates) if rates else None


def run(n: int, out: Path, mock_process: bool | None = None,
        agent_processes: int | None = None) -> dict:
    """One row, in the layout `coopmav fly --sim --mock-process/--no-mock-process
    --agent-processes` gives for n (`choose_layout`): neither given (None), the automatic
    one ("auto" in the row)."""
    auto = mock_process is None and agent_processes is None
    chosen = choose_layout(n, 50.0, os.cpu_count(), sim=True, agent_processes=agent_processes,
                           mock_process=mock_process)
    mock_process, agent_processes = chosen.mock_process, chosen.agent_processes
    layout = ("workers" if agent_processes > 1 else "process" if mock_process else "thread")
    cfg = FlyConfig(agent=default_agent_config(hold_s=1.0), agent_processes=agent_processes)
    plan = straight_plan(abreast(n))
    workers = agent_processes if agent_processes > 1 else ""
    run_dir = out / f"n{n}-{'auto-' if auto else ''}{layout}{workers}"
    load = os.getloadavg()
    wall0, cpu0, kids0 = time.perf_counter(), time.process_time(), _children_cpu_s()
    result = fly_sim(plan, run_dir, speed_factor=1.0, config=cfg, mock_process=mock_process)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0 + _children_cpu_s() - kids0
    s = result.summary
    name = layout + (f" ×{agent_processes}" if agent_processes > 1 else "")
    return {"n": n, "mock": f"auto: {name}" if auto else name, "group": "auto" if auto else name,
            "rtf": s.get("mock_realtime_factor"), "nice": s.get("mock_niceness"),
            "wall_s": wall, "cpu": cpu / wall,
            "cpu_vehicle": cpu / wall / n,
            "cpu_vehicle_1x": (cpu / wall / n / s["mock_realtime_factor"]
                               if s.get("mock_realtime_factor") else None),
            "rate": s["loop_rate_hz"],
            "rate_min": slowest_rate_hz(run_dir, plan.ids),
            "rate_min_track": slowest_rate_hz(run_dir, plan.ids, "track"),
            "jitter": s["loop_jitter_p99_s"], "arrived": s["vehicles_arrived"],
            "failsafe": s["vehicles_failsafe"],
            "spread": s["arrival_spread_s"], "sep": s["min_separation_m"],
            "err": s["max_tracking_error_m"],
            "lost": s["gamma_packets_lost"] / max(s["gamma_packets_sent"], 1),
            "load": load[0]}


def fmt(x, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def ratio(a, b) -> float | None:
    return a / b if a is not None and b else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--thread", action="store_true",
                    help="also fly each size with the mock and the agents in the ground "
                         "station's process")
    ap.add_argument("--mock-process", action="store_true",
                    help="also fly each size with the mock in a process of its own")
    ap.add_argument("--agent-processes", type=int, default=1, metavar="W",
                    help="also fly each size with the agents in W worker processes")
    ap.add_argument("--only", action="store_true",
                    help="fly only the layouts asked for (not the automatic one)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_mission_"))
    layouts: list[tuple[bool | None, int | None]] = [] if args.only else [(None, None)]
    if args.thread:
        layouts.append((False, 1))
    if args.mock_process:
        layouts.append((True, 1))
    if args.agent_processes > 1:
        layouts.append((True, args.agent_processes))
    rows = [run(n, out, mock, w) for mock, w in layouts for n in args.sizes]
    print(f"mission benchmark (runs in {out}; {os.cpu_count()} cores); ratios vs the first "
          "row of each layout")
    head = ("n", "layout", "mock RTF", "mock nice", "rate Hz", "slowest Hz", "rate ratio",
            "slowest track Hz", "jitter p99 ms",
            "jitter ratio", "CPU cores", "CPU/vehicle", "CPU/veh ratio", "CPU/veh at 1x",
            "at 1x ratio", "arrived",
            "failsafe", "spread s", "min sep m", "max e_p m", "γ lost", "wall s", "load 1m")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        base = next(b for b in rows if b["group"] == r["group"])
        print(" | ".join([
            str(r["n"]), r["mock"], fmt(r["rtf"], ".3f"), fmt(r["nice"], "d"),
            fmt(r["rate"], ".1f"),
            fmt(r["rate_min"], ".1f"), fmt(ratio(r["rate_min"], base["rate_min"]), ".2f"),
            fmt(r["rate_min_track"], ".1f"),
            fmt(None if r["jitter"] is None else 1e3 * r["jitter"], ".1f"),
            fmt(ratio(r["jitter"], base["jitter"]), ".2f"),
            fmt(r["cpu"], ".2f"), fmt(r["cpu_vehicle"], ".3f"),
            fmt(ratio(r["cpu_vehicle"], base["cpu_vehicle"]), ".2f"),
            fmt(r["cpu_vehicle_1x"], ".3f"),
            fmt(ratio(r["cpu_vehicle_1x"], base["cpu_vehicle_1x"]), ".2f"),
            f"{r['arrived']}/{r['n']}", str(r["failsafe"]), fmt(r["spread"], ".3f"),
            fmt(r["sep"], ".2f"), fmt(r["err"], ".2f"), fmt(r["lost"], ".3f"),
            fmt(r["wall_s"], ".1f"), fmt(r["load"], ".2f")]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
