"""Per-call cost of what an agent runs every cycle, fast path against its reference in the
same process (median µs per call; the machine's load is printed beside the figures).

1. The coordination step (6.5) for one vehicle: `CoordinationLaw.step` on (1,) arrays with
   its validation against `CoordinationLaw.step_one` on floats; ᾱ (6.5) `alpha_bar` against
   `alpha_bar_one`; and a whole `ConsensusCoordinator.update` with 31 neighbours from an
   in-memory endpoint (no sockets: the law's share of the cycle, not the transport's).
2. The mock's decode of one setpoint datagram (SET_ATTITUDE_TARGET, unsigned):
   `MavLink.decode_datagram` through pymavlink's parse against the `sitl_mock.wire` path.

Run: .venv/bin/python bench/bench_cycle_paths.py [--repeats N]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import all as mavlink

from coordination.coordinator import FLIGHT_GAINS, ConsensusCoordinator
from coordination.law import (
    CoordinationLaw,
    CoordinationState,
    GammaLimits,
    alpha_bar,
    alpha_bar_one,
)
from coordination.transport import GammaMessage, Neighbour
from sitl_mock.fleet import Fleet, FleetConfig


def per_call_us(fn: Callable[[], object], calls: int, repeats: int) -> float:
    """Median over `repeats` batches of `calls` calls, µs per call."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(samples)


class _StillNeighbours:
    """An endpoint with a fixed neighbour table and a send that keeps nothing."""

    def __init__(self, n: int) -> None:
        self.table = {k: Neighbour(GammaMessage(k, 0, 1, 1.0, 1.0 + 0.01 * k, 1.0), 1.0)
                      for k in range(2, n + 2)}

    def poll(self) -> dict[int, Neighbour]:
        return self.table

    def send(self, xi: float, gamma_dot: float, t: float | None = None) -> None:
        pass


def _load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    calls, repeats = 2000, args.repeats
    law = CoordinationLaw(FLIGHT_GAINS, GammaLimits(0.0, 1.25, 0.6))
    state = CoordinationState.initial([3.0], 1.0)
    v, e = np.array([2.0, -1.0, 0.5]), np.array([0.1, 0.2, -0.05])
    vt, et = tuple(v.tolist()), tuple(e.tolist())
    rows = [
        ("law step (6.5), n = 1", lambda: law.step(state, 0.02, 0.3, 0.05, 0.0),
         lambda: law.step_one(3.0, 1.0, 0.02, 0.3, 0.05, 0.0)),
        ("ᾱ (6.5), one vehicle", lambda: alpha_bar(v, e, 5.0),
         lambda: alpha_bar_one(vt, et, 5.0)),
    ]
    print(f"{_load()}")
    print(f"{'per call (median µs)':<34}{'reference':>10}{'fast':>10}{'ratio':>8}")
    for name, ref, fast in rows:
        t_ref, t_fast = per_call_us(ref, calls, repeats), per_call_us(fast, calls, repeats)
        print(f"{name:<34}{t_ref:>10.2f}{t_fast:>10.2f}{t_ref / t_fast:>8.1f}")
    coord = ConsensusCoordinator(law, _StillNeighbours(31))
    coord.start(0.0, 0.0)
    clock = [0.0]

    def update() -> None:
        clock[0] += 0.02
        coord.update(clock[0], e, v)

    t_up = per_call_us(update, calls, repeats)
    print(f"{'ConsensusCoordinator.update, 31 nb':<34}{'':>10}{t_up:>10.2f}")
    fleet = Fleet(FleetConfig(n_vehicles=2))
    fast_link, ref_link = fleet.endpoints[0].api, fleet.endpoints[1].api
    ref_link.fast_in = False  # pymavlink's parse, as before sitl_mock.wire
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = bytes(mav.set_attitude_target_encode(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, 0.0,
                                                 0.0, 0.5).pack(mav))
    t_ref = per_call_us(lambda: ref_link.decode_datagram(frame), calls, repeats)
    t_fast = per_call_us(lambda: fast_link.decode_datagram(frame), calls, repeats)
    print(f"{'mock decode SET_ATTITUDE_TARGET':<34}{t_ref:>10.2f}{t_fast:>10.2f}"
          f"{t_ref / t_fast:>8.1f}")
    print(f"{_load()}")


if __name__ == "__main__":
    main()
