"""Benchmark: the control cycle under a junk flood at the link ports (issue 15); one table.

N agents (default 1) in one `run_agents` thread at 50 Hz hover over an N-vehicle `sitl_mock`
fleet running in a child process. In the same run, one phase after the other:

1. no flood (the baseline);
2. a flood from another process: `bench/junk_flood.py` sends 3·10⁴ datagrams/s of junk
   (no valid frame) to every link port — the links are locked onto their vehicles, so the
   kernel turns it away;
3. the same flood carrying each vehicle's own source address (sent through the mock's own
   sockets, inherited by the flood processes): what an attacker who can forge the address
   sends. It reaches the links; each poll's receive work is bounded (`rx_budget_s`).

Per phase: the setpoint period error |Δt − 20 ms| (median, p99) and the largest gap between
setpoints (not counting a hold the agent chose, stale telemetry or a phase change) against the
20 ms deadline and PX4's COM_OF_LOSS_T = 1 s, cycle-start lateness p99,
telemetry (position) age p99, what each flood process achieved (datagrams/s per port, it
may fall short on a loaded machine), the junk that reached the links, the polls that spent
their receive budget, the kernel's overflow drops, and the vehicles still streaming at the
end of the phase; and p99 against the baseline. In phase 3 the kernel drops most of what
arrives, the vehicle's own datagrams among them: a vehicle whose heartbeat does not get
through for 3 s is declared lost and its agent stops (listed below the table) — bounded
receive work keeps the cycle, not the link; only an address the attacker cannot forge
(or signing, which still cannot stop the flood itself) does that.

Each flood is one process per port, each asking 3·10⁴ datagrams/s: N + 2 busy processes.
On a 2-core machine N = 3 starves the mock itself (it falls behind real time, heartbeats
stop: a test of the machine, not of the bridge), hence N = 1 by default.

Run: .venv/bin/python bench/bench_hostile.py [--vehicles 1] [--seconds 8]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from offboard.agent import AgentConfig, VehicleAgent, run_agents
from offboard.clock import MonotonicClock
from offboard.cycle_log import CycleLog, read_cycle_log
from offboard.frames import GeodeticPoint
from offboard.link import VehicleLink
from planner.bernstein import Bernstein

HERE = Path(__file__).resolve().parent
FLOOD = HERE / "junk_flood.py"
RATE_HZ = 50.0
FLOOD_HZ = 30_000.0

# The fleet, in its own process; on "flood SECONDS PORT,PORT,..." it starts one flood per
# vehicle through that vehicle's own API socket and answers with their results.
_FLEET_CHILD = """
import json, subprocess, sys
from sitl_mock.endpoint import PortPlan
from sitl_mock.fleet import Fleet, FleetConfig
cfg = json.loads(sys.argv[1])
fleet = Fleet(FleetConfig(n_vehicles=cfg["n"], layout="grid:3", ports=PortPlan(**cfg["ports"])))
fleet.start()
print("ready", flush=True)
for line in sys.stdin:
    _, seconds, ports = line.split()
    procs = []
    for ep, port in zip(fleet.endpoints, ports.split(",")):
        fd = ep.api.sock.fileno()
        procs.append(subprocess.Popen([sys.executable, cfg["flood"], port, str(cfg["rate"]),
                                       seconds, "--fd", str(fd)], pass_fds=(fd,),
                                      stdout=subprocess.PIPE, text=True))
    results = [p.communicate()[0].split()[1:] for p in procs]
    print(json.dumps(results), flush=True)
fleet.stop()
"""


def _flood_result(out: str) -> tuple[int, float]:
    lines = out.split()
    return int(lines[1]), float(lines[2])  # after "go"


def bench(n: int, seconds: float) -> list[dict]:
    from sitl_mock.endpoint import PortPlan
    from sitl_mock.fleet import DEFAULT_ORIGIN

    plan = PortPlan.random_free(n)
    ports = {"api_bind_base": plan.api_bind_base, "api_send_base": plan.api_send_base,
             "gcs_bind_base": plan.gcs_bind_base, "gcs_send_port": plan.gcs_send_port,
             "api_send_max_offset": None, "gcs_link": False}
    origin = GeodeticPoint(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)
    clock = MonotonicClock()
    budget_s = min(0.002, 0.25 / (RATE_HZ * n))  # as the ground station sets it
    links = [VehicleLink(f"udpin://127.0.0.1:{plan.api_send(i)}", clock=clock,
                         mission_origin=origin, target_system=i + 1, rx_budget_s=budget_s)
             for i in range(n)]
    for link in links:
        link.open()
    link_ports = ",".join(str(link.local_address[1]) for link in links)
    env = dict(os.environ, PYTHONPATH=str(HERE.parent))
    child = subprocess.Popen(
        [sys.executable, "-c", _FLEET_CHILD,
         json.dumps({"n": n, "ports": ports, "flood": str(FLOOD), "rate": FLOOD_HZ})],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_hostile_"))
    phases = [("no flood", None), ("flood from another process", "foreign"),
              ("flood with the vehicles' addresses", "same")]
    marks: list[tuple[float, dict]] = []  # (clock time, per-link stats) at phase starts
    floods: list[tuple[int, float]] = []
    try:
        assert child.stdout.readline().strip() == "ready"
        for link in links:
            link.connect(10.0, background=False)
        cfg = AgentConfig(rate_hz=RATE_HZ, prestream_s=0.5)
        agents = []
        for i, link in enumerate(links):
            hover = link.state().p_enu + [0.0, 0.0, 2.0]
            curve = Bernstein(np.column_stack([hover, hover + [0.5, 0.0, 0.0]]), 0.0, 600.0)
            agents.append(VehicleAgent(link, curve, clock, config=cfg,
                                       log=CycleLog(tmp / f"v{i}.jsonl")))
        warmup = 6.0  # offboard, arm, climb: then the phases, all while tracking

        def script() -> None:
            clock.sleep_until(clock.now() + warmup)
            for _, kind in phases:
                marks.append((clock.now(), [link.stats() for link in links]))
                if kind == "foreign":  # one flood process per port, as in phase 3
                    procs = [subprocess.Popen([sys.executable, str(FLOOD), port,
                                               str(FLOOD_HZ), str(seconds)],
                                              stdout=subprocess.PIPE, text=True)
                             for port in link_ports.split(",")]
                    results = [_flood_result(p.communicate()[0]) for p in procs]
                    floods.append((sum(r[0] for r in results), max(r[1] for r in results)))
                elif kind == "same":
                    child.stdin.write(f"flood {seconds} {link_ports}\n")
                    child.stdin.flush()
                    results = json.loads(child.stdout.readline())
                    floods.append((sum(int(r[0]) for r in results),
                                   max(float(r[1]) for r in results)))
                else:
                    clock.sleep_until(clock.now() + seconds)
                    floods.append((0, seconds))
            marks.append((clock.now(), [link.stats() for link in links]))
            for a in agents:
                a.abort("bench over")

        thread = threading.Thread(target=script, daemon=True)
        thread.start()
        reports = run_agents(agents, clock, rate_hz=RATE_HZ,
                             timeout_s=warmup + 3 * seconds + 60.0)
        thread.join(timeout=3 * seconds + 30.0)
        if len(marks) < len(phases) + 1:
            raise SystemExit("bench_hostile: the phases did not run to the end")
    finally:
        for link in links:
            link.close()
        child.stdin.close()
        child.wait(timeout=30)
    logs = [read_cycle_log(tmp / f"v{i}.jsonl") for i in range(n)]
    rows = []
    for k, (name, _) in enumerate(phases):
        (t0, s0), (t1, s1) = marks[k], marks[k + 1]
        period, late, age, gap = [], [], [], 0.0
        for c, events in logs:
            sel = (c["t"] >= t0 + 0.2) & (c["t"] < t1)
            t = c["t"][sel]
            if t.size > 2:
                dt = np.diff(t)
                # A gap the agent chose (it held for telemetry, changed phase) is no miss.
                chosen = np.array([e["t"] for e in events if e["event"] in ("stale", "phase")])
                kept = ~np.any((chosen[None, :] > t[:-1, None]) & (chosen[None, :] <= t[1:, None]),
                               axis=1) if chosen.size else np.ones(dt.size, bool)
                period.extend(np.abs(dt[kept] - 1.0 / RATE_HZ))
                gap = max(gap, float(dt[kept].max(initial=0.0)))
            late.extend(c["jitter_s"][sel])
            age.extend(c["pos_age_s"][sel])
        sent, took = floods[k]

        def pct(x, q):
            return float(np.percentile(x, q)) * 1e3 if len(x) else math.nan

        rows.append({
            "phase": name, "offered_hz": sent / took / n if sent else 0.0,
            "period_p50_ms": pct(period, 50), "period_p99_ms": pct(period, 99),
            "max_gap_ms": gap * 1e3, "late_p99_ms": pct(late, 99), "age_p99_ms": pct(age, 99),
            "reached": sum(b.rx_bad - a.rx_bad + b.rx_foreign_source - a.rx_foreign_source
                           for a, b in zip(s0, s1, strict=True)),
            "budget": sum(b.rx_budget_spent - a.rx_budget_spent for a, b in zip(s0, s1,
                                                                             strict=True)),
            "overflow": sum(b.rx_overflow - a.rx_overflow for a, b in zip(s0, s1, strict=True)),
            "streaming": sum(bool(c["t"].size) and c["t"][-1] >= t1 - 0.1 for c, _ in logs),
        })
    stopped = [f"vehicle {i + 1}: {r.phase.value} ({r.reason})" for i, r in enumerate(reports)
               if r.reason != "bench over"]
    return rows, stopped


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each phase")
    args = parser.parse_args()
    load = os.getloadavg()
    print(f"\ncontrol cycle under a junk flood: {args.vehicles} vehicles at {RATE_HZ:g} Hz, "
          f"flood {FLOOD_HZ:g} datagrams/s per port asked, {args.seconds:g} s per phase "
          f"(load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} on {os.cpu_count()} cores)")
    rows, stopped = bench(args.vehicles, args.seconds)
    base = rows[0]
    print(f"{'phase':36s} {'offered/port':>12s} {'|Δt−20ms| p50':>14s} {'p99 ms':>7s} "
          f"{'× base':>7s} {'max gap ms':>10s} {'late p99':>9s} {'pos age p99':>11s} "
          f"{'junk in':>8s} {'budget polls':>12s} {'overflow':>8s} {'streaming':>9s}")
    for r in rows:
        print(f"{r['phase']:36s} {r['offered_hz']:10.0f}/s {r['period_p50_ms']:14.3f} "
              f"{r['period_p99_ms']:7.2f} {r['period_p99_ms'] / base['period_p99_ms']:7.2f} "
              f"{r['max_gap_ms']:10.1f} {r['late_p99_ms']:9.2f} {r['age_p99_ms']:11.1f} "
              f"{r['reached']:8d} {r['budget']:12d} {r['overflow']:8d} "
              f"{r['streaming']:5d}/{args.vehicles}")
    worst = max(r["max_gap_ms"] for r in rows)
    print(f"deadline: largest setpoint gap {worst:.1f} ms in any phase (period 20 ms, PX4 "
          f"COM_OF_LOSS_T 1000 ms) -> {'kept' if worst < 500 else 'NOT kept'}")
    if stopped:  # e.g. junk carrying a vehicle's own address starves its heartbeat
        print("stopped before the end: " + "; ".join(stopped))


if __name__ == "__main__":
    main()
