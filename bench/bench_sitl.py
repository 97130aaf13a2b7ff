"""Real-time factor and CPU per vehicle of the mock PX4 fleet (sitl_mock).

Runs 1, 8, 32 and 100 vehicles at 250 Hz physics with full PX4 telemetry on both links
(offboard/API + GCS, default rates) and ``speed_factor`` unbounded, all vehicles armed and
holding a hover after an AUTO.TAKEOFF, and prints a table: median over repeats of the
real-time factor (sim seconds per wall second), CPU milliseconds per vehicle per sim second
and the real-time factor that CPU time allows on one free core (``RTF/CPU``: sim seconds per
CPU second; on a shared machine the wall figure is lower),
the same with the API link only (no GCS link), the same with one message per datagram as
PX4 sends them (``datagram_bytes=0``; the default packs a tick's messages up to 1400 bytes),
and the ratio against a physics-only baseline (``QuadrotorSim.step`` alone, same process).
Targets (issue 4): 8 vehicles ≥ 20× real time, 32 vehicles ≥ 1× on one core.

    .venv/bin/python bench/bench_sitl.py [--sim-seconds 4] [--repeats 3] [--vehicles 1 8 32 100]
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import time

import numpy as np

from sitl_mock.dynamics import QuadrotorSim
from sitl_mock.endpoint import PACKED_DATAGRAM_BYTES, PortPlan
from sitl_mock.fleet import Fleet, FleetConfig

TARGETS = {8: 20.0, 32: 1.0}


def _airborne_fleet(n: int, rng: random.Random, gcs_link: bool = True,
                    datagram_bytes: int = PACKED_DATAGRAM_BYTES) -> Fleet:
    send = rng.randrange(20000, 60000 - n)
    plan = PortPlan(api_bind_base=0, gcs_bind_base=0, api_send_base=send,
                    gcs_send_port=rng.randrange(20000, 60000), api_send_max_offset=None,
                    gcs_link=gcs_link)
    fleet = Fleet(FleetConfig(n_vehicles=n, layout="grid:5", ports=plan,
                              speed_factor=math.inf, datagram_bytes=datagram_bytes))
    fleet.open()
    for c in fleet.commanders:
        c.command(400, (1.0,), 0.0)        # arm
        c.command(22, (0.0,) * 7, 0.0)     # takeoff, then AUTO.LOITER
    for _ in range(round(3.0 / fleet.dt_s)):
        fleet.tick()
    return fleet


def measure_fleet(n: int, sim_seconds: float, rng: random.Random, gcs_link: bool = True,
                  datagram_bytes: int = PACKED_DATAGRAM_BYTES) -> tuple[float, float]:
    """(real-time factor, CPU ms per vehicle per sim second) of one run."""
    fleet = _airborne_fleet(n, rng, gcs_link, datagram_bytes)
    try:
        ticks = round(sim_seconds / fleet.dt_s)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(ticks):
            fleet.tick()
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        fleet.close()
    sim = ticks * fleet.dt_s
    return sim / wall, 1e3 * cpu / (n * sim)


def measure_physics(n: int, sim_seconds: float) -> float:
    """Real-time factor of the bare vectorised dynamics (no commander, control or I/O)."""
    sim = QuadrotorSim(n)
    for i in range(n):
        sim.reset(i, (0.0, 0.0, -10.0))
    omega, thrust = np.zeros((n, 3)), np.full(n, 0.5)
    ticks = round(sim_seconds * 250)
    wall0 = time.perf_counter()
    for _ in range(ticks):
        sim.step(1.0 / 250.0, omega, thrust)
    return (ticks / 250.0) / (time.perf_counter() - wall0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-seconds", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--vehicles", type=int, nargs="+", default=[1, 8, 32, 100])
    args = ap.parse_args(argv)
    rng = random.Random(0)
    header = (f"{'vehicles':>8} | {'RTF full':>9} | {'target':>6} | {'CPU ms/veh/s':>12} | "
              f"{'RTF/CPU':>8} | {'RTF API-only':>12} | {'RTF 1 msg/dgram':>15} | "
              f"{'RTF physics':>11} | {'full/physics':>12}")
    print(header)
    print("-" * len(header))
    for n in args.vehicles:
        seconds = args.sim_seconds if n <= 32 else args.sim_seconds / 2
        runs = [measure_fleet(n, seconds, rng) for _ in range(args.repeats)]
        rtf = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        api = statistics.median(measure_fleet(n, seconds, rng, gcs_link=False)[0]
                                for _ in range(args.repeats))
        single = statistics.median(measure_fleet(n, seconds, rng, datagram_bytes=0)[0]
                                   for _ in range(args.repeats))
        phys = statistics.median(measure_physics(n, seconds) for _ in range(args.repeats))
        target = f"{TARGETS[n]:.0f}x" if n in TARGETS else "-"
        print(f"{n:>8} | {rtf:>8.1f}x | {target:>6} | {cpu:>12.1f} | "
              f"{1e3 / (cpu * n):>7.1f}x | {api:>11.1f}x | {single:>14.1f}x | {phys:>10.1f}x | "
              f"{rtf / phys:>12.3f}", flush=True)


if __name__ == "__main__":
    main()
