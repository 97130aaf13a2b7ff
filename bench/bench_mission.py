"""Mission benchmark: n = 8, 16, 32 mock vehicles served by one ground-station process.

Each row flies a real-time mission over MAVLink/UDP on loopback (in-process mock fleet, or
with --mock-process also a mock fleet in a process of its own,
one thread stepping all agents at 50 Hz, γ over UDP): n vehicles abreast, 3 m apart,
fly a 10 m rest-to-rest line in 6 s at 3 m altitude (`planner.scenarios.abreast` with its
defaults), then hold 1 s and land. Printed per
n: achieved loop rate (median over vehicles of 1/median cycle period), p99 loop jitter,
CPU use of the process (CPU seconds per wall second: 1.0 = one core), mission success
(arrived, arrival spread, min separation, max tracking error), and the ratio of rate and
CPU to the n = 8 baseline run in the same process.

    .venv/bin/python bench/bench_mission.py [--sizes 8 16 32] [--out out/bench_mission]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from groundstation.fly import FlyConfig, default_agent_config, fly_sim
from scenarios.generate import abreast, straight_plan


def run(n: int, out: Path, mock_process: bool = False) -> dict:
    cfg = FlyConfig(agent=default_agent_config(hold_s=1.0))
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = fly_sim(straight_plan(abreast(n)), out / f"n{n}{'p' if mock_process else ''}",
                     speed_factor=1.0, config=cfg, mock_process=mock_process)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    s = result.summary
    return {"n": n, "mock": "process" if mock_process else "thread",
            "rtf": s.get("mock_realtime_factor"), "wall_s": wall, "cpu": cpu / wall,
            "rate": s["loop_rate_hz"],
            "jitter": s["loop_jitter_p99_s"], "arrived": s["vehicles_arrived"],
            "spread": s["arrival_spread_s"], "sep": s["min_separation_m"],
            "err": s["max_tracking_error_m"],
            "lost": s["gamma_packets_lost"] / max(s["gamma_packets_sent"], 1)}


def fmt(x, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--mock-process", action="store_true",
                    help="also fly each size with the mock in a process of its own")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_mission_"))
    rows = [run(n, out) for n in args.sizes]
    if args.mock_process:
        rows += [run(n, out, mock_process=True) for n in args.sizes]
    base = rows[0]
    print(f"mission benchmark (runs in {out}); ratios vs n = {base['n']}")
    head = ("n", "mock", "mock RTF", "rate Hz", "rate ratio", "jitter p99 ms", "CPU cores",
            "CPU ratio", "arrived", "spread s", "min sep m", "max e_p m", "γ lost", "wall s")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        print(" | ".join([
            str(r["n"]), r["mock"], fmt(r["rtf"], ".2f"), fmt(r["rate"], ".1f"),
            fmt(r["rate"] / base["rate"] if r["rate"] and base["rate"] else None, ".2f"),
            fmt(None if r["jitter"] is None else 1e3 * r["jitter"], ".1f"),
            fmt(r["cpu"], ".2f"), fmt(r["cpu"] / base["cpu"], ".2f"),
            f"{r['arrived']}/{r['n']}", fmt(r["spread"], ".3f"), fmt(r["sep"], ".2f"),
            fmt(r["err"], ".2f"), fmt(r["lost"], ".3f"), fmt(r["wall_s"], ".1f")]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
