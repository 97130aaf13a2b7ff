"""What the web view costs the control loops (issue 14): loop jitter with and without it.

Flies the same mock mission (`fly_sim`: n vehicles abreast on the mock fleet, real
MAVLink/UDP on loopback, the agents at `--rate` Hz) with the view off and on, interleaved,
`--repeats` times each, in one of two layouts: ``--layout thread`` (default) — the mock
fleet in the ground station's process, every agent served from its one thread; ``--layout
process`` — the layout of large fleets (`coopmav fly --sim --mock-process
--agent-processes W`): the mock in a process of its own and the agents in W worker
processes (`--agent-processes`, 3), which report their vehicles to the ground station while
the view watches (`groundstation.workers`). With the view on, a `WebView` (aiohttp, its own
thread) follows the ground station from the start of the flight at 10 Hz, as `fly --web`
does (`WebView.attach`), and a WebSocket client in a separate process (as a browser is)
consumes every frame, counting frames and bytes — or, with ``--client browser``, the page
itself in headless chromium (`headless_browser.py`; its rendering shares this machine's
cores). Prints, per setting, the control cycle period (p50 / p99 over every vehicle's
consecutive cycles, ms, on the wall clock: in the thread layout each agent's `step` is timed
with perf_counter, as the mission clock there is the mock's simulated time, moving in 4 ms
physics ticks; in the process layout the mission clock is the wall clock and the cycle logs'
times are used), the agents' own p99 |jitter|
against their schedule as their cycle logs record it (ms, mission clock), the mock's real-
time factor, the frames per second the client received and their size, the server thread's
CPU time per frame (median, ms: the snapshot and its JSON, which the bench makes twice: the
figure is an upper bound), in the process layout each worker's CPU time per report of its
vehicles (the CPU time its agent loop spent on them, mean over every report) and its
reports per second of flight (the view's rate when the loop's idle time holds them), the
CPU of the whole run in cores (CPU seconds of the ground station and every child it waited
for — mock, workers, the WebSocket client — per wall second), the 1-minute load average
before the
run, and the ratios on / off of the cycle-period p50 and p99 and of
the jitter p99 (same process, interleaved runs). Target: frames ≥ 10 Hz for 32 vehicles with
the p99 cycle period within 10 % of the run without the view; a row also says whether the
machine holds n vehicles at all (without the view: median period within 5 % of 1/rate, every
vehicle arrived). Prints the load average with the table.

    .venv/bin/python bench/bench_web.py [--vehicles 8 16 32] [--repeats 2] [--rate 50]
                                           [--client ws|browser]
                                           [--layout thread|process] [--agent-processes 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from pathlib import Path

import numpy as np

from groundstation.fly import FlyConfig, default_agent_config, fly_sim
from groundstation.report import load_vehicle
from groundstation.snapshot import fleet_snapshot
from groundstation.web import WEB_RATE_HZ, WebView, snapshot_dict
from offboard.agent import VehicleAgent
from scenarios.generate import abreast, straight_plan

sys.path.insert(0, str(Path(__file__).resolve().parent))
from headless_browser import chromium  # noqa: E402  (bench/, beside this script)

#: Wall-clock start of every agent cycle: agent → perf_counter() stamps.
STEPS: dict[int, list[float]] = {}


def _timed_step(step):
    def run(self, t_sched=None):
        if not self.done:
            STEPS.setdefault(id(self), []).append(time.perf_counter())
        return step(self, t_sched)
    return run


VehicleAgent.step = _timed_step(VehicleAgent.step)  # type: ignore[method-assign]

#: The WebSocket client (a separate process): prints "frames bytes seconds" once the server
#: closes the stream, counting state frames from the first one.
CLIENT = textwrap.dedent("""
    import asyncio, json, sys, time
    import aiohttp

    async def main(url):
        frames = size = 0
        t0 = t1 = None
        async with aiohttp.ClientSession() as s, s.ws_connect(url + "ws") as ws:
            async for msg in ws:
                if json.loads(msg.data)["type"] != "state":
                    continue
                t1 = time.monotonic()
                t0 = t0 or t1
                frames += 1
                size += len(msg.data)
        print(frames, size, (t1 or 0.0) - (t0 or 0.0), flush=True)

    asyncio.run(main(sys.argv[1]))
""")


class WsClient:
    """The WebSocket client process (`CLIENT`); `result()` once the server has stopped:
    (frames per second, KB per frame)."""

    def __init__(self, url: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", CLIENT, url],
                                     stdout=subprocess.PIPE, text=True)

    def result(self) -> tuple[float, float]:
        text, _ = self.proc.communicate(timeout=60)
        frames, size, span = text.split()
        fps = (int(frames) - 1) / float(span) if float(span) > 0 else float("nan")
        return fps, int(size) / max(int(frames), 1) / 1e3


class BrowserClient:
    """Headless chromium showing the page (`headless_browser.chromium`), its received
    frames and bytes (``window.coopmav``) sampled every 0.5 s until `result()`."""

    def __init__(self, url: str) -> None:
        self.driver = chromium()
        self.driver.get(url)
        self.samples: list[tuple[float, int, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.5):
            f, b = self.driver.execute_script(
                "return [window.coopmav.frames, window.coopmav.bytes]")
            self.samples.append((time.monotonic(), int(f), int(b)))

    def result(self) -> tuple[float, float]:
        self._stop.set()
        self._thread.join()
        self.driver.quit()
        live = [s for s in self.samples if s[1] > 0]
        moving = [s for a, s in zip(live, live[1:], strict=False) if s[1] > a[1]]
        if not live or not moving:
            return float("nan"), float("nan")
        (t0, f0, b0), (t1, f1, b1) = live[0], moving[-1]
        return (f1 - f0) / (t1 - t0), (b1 - b0) / max(f1 - f0, 1) / 1e3


def logged_jitter(run_dir: Path, ids) -> np.ndarray:
    """Every vehicle's cycle-log |jitter| records (s, mission clock)."""
    return np.concatenate([np.abs(load_vehicle(run_dir, vid).cycles["jitter_s"])
                           for vid in ids])


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def logged_periods(run_dir: Path, ids) -> np.ndarray:
    """Every vehicle's consecutive cycle periods from its cycle log (s, mission clock)."""
    return np.concatenate([np.diff(load_vehicle(run_dir, vid).cycles["t"]) for vid in ids])


def fly_once(n: int, rate_hz: float, view: bool, client_kind: str = "ws",
             agent_processes: int = 1) -> dict:
    """One flight; agent_processes > 1: the process layout (mock and agents in processes
    of their own), else the thread layout."""
    plan = straight_plan(abreast(n, spacing=3.0, length=8.0, duration=6.0, altitude=2.0))
    cfg = FlyConfig(agent=default_agent_config(rate_hz=rate_hz, hold_s=0.5),
                    agent_processes=agent_processes)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        web: WebView | None = None
        client: WsClient | BrowserClient | None = None
        snap_s: list[float] = []
        on_start = None
        if view:
            web = WebView().start()
            client = (BrowserClient if client_kind == "browser" else WsClient)(web.url)

            def on_start(gs, fleet, web=web):
                stations.append(gs)
                web.attach(gs)  # as `fly --web` does; then the same source, timed

                def timed():  # the snapshot and its JSON: the server thread's CPU time
                    t0 = time.thread_time()
                    snap = fleet_snapshot(gs)
                    json.dumps(snapshot_dict(snap, "live"))
                    snap_s.append(time.thread_time() - t0)
                    return snap

                web.follow(timed, "live")
        STEPS.clear()
        stations: list = []
        wall0, cpu0, kids0 = time.perf_counter(), time.process_time(), _children_cpu_s()
        try:
            result = fly_sim(plan, tmp, config=cfg, on_start=on_start,
                             mock_process=agent_processes > 1)
        finally:
            if web is not None:
                web.stop()  # ends the stream: the WebSocket client reports
            if client is not None:
                out["fps"], out["kb"] = client.result()
        wall = time.perf_counter() - wall0
        out["cpu"] = (time.process_time() - cpu0 + _children_cpu_s() - kids0) / wall
        workers = stations[0].workers if stations else None
        if view and workers is not None:
            made = [r for r in workers.results.values() if r.live_reports]
            out["report_ms"] = (1e3 * sum(r.live_cpu_s for r in made)
                                / max(sum(r.live_reports for r in made), 1))
            t = np.concatenate([load_vehicle(Path(tmp), vid).cycles["t"] for vid in plan.ids])
            out["report_hz"] = (sum(r.live_reports for r in made) / len(workers.jobs)
                                / max(float(t.max() - t.min()), 1e-9))
        periods = (logged_periods(Path(tmp), plan.ids) if agent_processes > 1 else
                   np.concatenate([np.diff(stamps) for stamps in STEPS.values()]))
        jitter = logged_jitter(Path(tmp), plan.ids)
        out |= {"p50": float(np.percentile(periods, 50)), "p99": float(np.percentile(periods, 99)),
               "jitter99": float(np.percentile(jitter, 99)),
               "rtf": result.summary.get("mock_realtime_factor") or float("nan"),
               "arrived": result.summary.get("vehicles_arrived")}
        if view:
            out["snap_ms"] = 1e3 * statistics.median(snap_s) if snap_s else float("nan")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (50)")
    ap.add_argument("--client", choices=("ws", "browser"), default="ws",
                    help="what consumes the view: a WebSocket client process (ws) or the "
                         "page in headless chromium (browser, on this machine's cores too)")
    ap.add_argument("--layout", choices=("thread", "process"), default="thread",
                    help="thread: mock and agents in the ground station's process (fly_sim's "
                         "default); process: the mock in its own process and the agents in "
                         "--agent-processes workers (fly --mock-process --agent-processes W)")
    ap.add_argument("--agent-processes", type=int, default=3, metavar="W",
                    help="with --layout process: agent worker processes (3)")
    args = ap.parse_args(argv)
    if args.layout == "process" and args.agent_processes < 2:
        ap.error("--layout process needs --agent-processes >= 2")
    workers = args.agent_processes if args.layout == "process" else 1
    load0 = os.getloadavg()[0]
    consumer = ("the page in headless chromium" if args.client == "browser" else
                "a WebSocket client process")
    layout = (f"mock and agents in {workers} worker processes" if workers > 1 else
              "mock and agents in the ground station's process")
    print(f"web view cost on the control loops: {layout}, {args.rate:g} Hz control, view "
          f"at {WEB_RATE_HZ:g} Hz consumed by {consumer}; {args.repeats} "
          f"runs each, interleaved, medians over runs; {os.cpu_count()} cores, load average "
          f"{load0:.2f} at the start")
    print(f"{'n':>3} {'view':<5} {'period p50 ms':>13} {'p99 ms':>8} {'|jitter| p99 ms':>16} "
          f"{'mock RTF':>9} {'arrived':>8} {'CPU cores':>9} {'client fps':>11} "
          f"{'KB/frame':>9} {'frame CPU ms':>12} {'report CPU ms':>13} {'reports/s':>9} "
          f"{'load':>5}")
    verdicts = []
    for n in args.vehicles:
        runs: dict[bool, list[dict]] = {False: [], True: []}
        for _ in range(args.repeats):
            for view in (False, True):
                load = os.getloadavg()[0]
                runs[view].append(fly_once(n, args.rate, view, args.client, workers)
                                  | {"load": load})

        def med(view: bool, key: str, runs=runs) -> float:
            return statistics.median(r[key] for r in runs[view])

        for view in (False, True):
            report = (f"{med(view, 'report_ms'):>13.2f} {med(view, 'report_hz'):>9.1f}"
                      if view and workers > 1 else f"{'—':>13} {'—':>9}")
            extra = (f"{med(view, 'fps'):>11.1f} {med(view, 'kb'):>9.1f} "
                     f"{med(view, 'snap_ms'):>12.2f} {report}" if view else
                     f"{'—':>11} {'—':>9} {'—':>12} {report}")
            print(f"{n:>3} {'on' if view else 'off':<5} {1e3 * med(view, 'p50'):>13.2f} "
                  f"{1e3 * med(view, 'p99'):>8.2f} {1e3 * med(view, 'jitter99'):>16.2f} "
                  f"{med(view, 'rtf'):>9.2f} {min(r['arrived'] for r in runs[view]):>8} "
                  f"{med(view, 'cpu'):>9.2f} {extra} {med(view, 'load'):>5.2f}", flush=True)
        r50, r99 = med(True, "p50") / med(False, "p50"), med(True, "p99") / med(False, "p99")
        rj = med(True, "jitter99") / med(False, "jitter99")
        # The machine holds n when, without the view, the loop keeps its rate (median
        # period within 5 %) and every vehicle arrives.
        holds = (med(False, "p50") <= 1.05 / args.rate
                 and min(r["arrived"] for r in runs[False]) == n)
        ok = med(True, "fps") >= 0.95 * WEB_RATE_HZ and r99 <= 1.10
        verdicts.append(f"{n:>3}: ratio on/off period p50 {r50:.3f}, p99 {r99:.3f}, "
                        f"|jitter| p99 {rj:.3f}; machine holds {n} at {args.rate:g} Hz: "
                        f"{'yes' if holds else 'NO'}; target (client >= {WEB_RATE_HZ:g} fps, "
                        f"p99 period within 10 %): {'met' if ok else 'NOT met'}")
    print("\n".join(verdicts))
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
