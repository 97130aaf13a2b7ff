"""The link's receive path per vehicle-cycle, against pymavlink's own decode of the same frames.

What an agent's link does each cycle for the telemetry PX4 streams at the loop rate: one
datagram of LOCAL_POSITION_NED + ATTITUDE_QUATERNION (sample values change every cycle)
waiting in the socket, read and decoded by `VehicleLink.poll()`, then the snapshot converted
to the mission frame (`VehicleLink.state()`: ENU position and velocity, R_enu_flu, ω_FLU);
and the state streams heard between (EXTENDED_SYS_STATE + CURRENT_MODE at 10 Hz, SYS_STATUS
at 5 Hz, `offboard.link.STATE_STREAM_HZ`), one datagram of the three, through `poll()`;
and the cycle's setpoint out (`VehicleLink.send_rates_thrust`: checks, FLU → FRD, pack,
send). Baseline: pymavlink parsing the same datagram (`MAVLink.parse_buffer`: CRC, fields,
message objects) with nothing of the link's handling or frame conversions; for the
setpoint, pymavlink packing the same SET_ATTITUDE_TARGET (no checks, conversion or send).
Printed: median µs per call over `--repeats` batches (each batch's median), its ratio to
the baseline of the same datagram, and the machine's load (`uptime`) before the run, as
the machine is shared.

    .venv/bin/python bench/bench_link_receive.py [--calls 2000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import select
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import all as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_offboard import _Peer  # noqa: E402 - the bare vehicle socket of that benchmark

from offboard.frames import GeodeticPoint  # noqa: E402


def _median_us(fn: Callable[[int], float], calls: int, repeats: int) -> float:
    """Median over `repeats` batches of each batch's median of `fn(k)` (seconds), µs."""
    batches = []
    for _ in range(repeats):
        batches.append(statistics.median(fn(k) for k in range(calls)))
    return 1e6 * statistics.median(batches)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    load = os.getloadavg()
    peer = _Peer(mission_origin=GeodeticPoint(47.4, 8.5, 488.0))
    vm, link = peer.vmav, peer.link
    peer.send(vm.gps_global_origin_encode(474000900, 85000200, 488000).pack(vm))
    while not link.state().origin_known:
        link.poll(0.01)
    fd = link.fileno()

    def telemetry(k: int) -> bytes:
        s = 1e-3 * (k % 1000)
        return (vm.local_position_ned_encode(20 * k, 0.1 + s, 0.2 - s, -1.9, 0.5 + s, -0.1, 0.02)
                .pack(vm)
                + vm.attitude_quaternion_encode(20 * k, 0.999, 0.01 + 0.01 * s, 0.02, 0.03,
                                                0.05, -0.02 + s, 0.1).pack(vm))

    def state_streams(k: int) -> bytes:
        return (vm.extended_sys_state_encode(0, 2).pack(vm)
                + vm.current_mode_encode(0, 6 << 16 | k % 2, 6 << 16).pack(vm)
                + vm.sys_status_encode(0, 0, 0, 500, 12000 + k % 7, -1, 100, 0, 0, 0, 0, 0, 0)
                .pack(vm))

    def through_link(make: Callable[[int], bytes], snapshot: bool) -> Callable[[int], float]:
        def one(k: int) -> float:
            peer.send(make(k))
            select.select([fd], [], [], 1.0)
            t0 = time.perf_counter()
            link.poll()
            if snapshot:
                link.state()
            return time.perf_counter() - t0
        return one

    parser = mavlink.MAVLink(None)

    def by_pymavlink(make: Callable[[int], bytes]) -> Callable[[int], float]:
        frames = [make(k) for k in range(64)]

        def one(k: int) -> float:
            data = frames[k % 64]
            t0 = time.perf_counter()
            parser.parse_buffer(data)
            return time.perf_counter() - t0
        return one

    rows = []
    for name, make, snapshot in (
            ("LOCAL_POSITION_NED + ATTITUDE_QUATERNION: poll() + state()", telemetry, True),
            ("EXTENDED_SYS_STATE + CURRENT_MODE + SYS_STATUS: poll()", state_streams, False)):
        base = _median_us(by_pymavlink(make), args.calls, args.repeats)
        ours = _median_us(through_link(make, snapshot), args.calls, args.repeats)
        rows.append((name, ours, base))
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)

    def pack(k: int) -> float:
        t0 = time.perf_counter()
        mav.set_attitude_target_encode(k, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.2,
                                       0.3 + 1e-4 * k, 0.55).pack(mav)
        return time.perf_counter() - t0

    def send(k: int) -> float:
        omega = np.array([0.1, 0.2, 0.3 + 1e-4 * k])
        t0 = time.perf_counter()
        link.send_rates_thrust(omega, 0.55)
        return time.perf_counter() - t0

    rows.append(("SET_ATTITUDE_TARGET out: send_rates_thrust()",
                 _median_us(send, args.calls, args.repeats),
                 _median_us(pack, args.calls, args.repeats)))
    peer.close()
    print(f"link receive path (median µs per call, {args.repeats} × {args.calls} calls; "
          f"load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cores)")
    print("datagram: what the link does | link µs | pymavlink parse_buffer (pack) µs "
          "(baseline) | ratio")
    print("--- | --- | --- | ---")
    for name, ours, base in rows:
        print(f"{name} | {ours:.1f} | {base:.1f} | {ours / base:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
