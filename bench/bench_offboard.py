"""Benchmark of the offboard loop; prints three tables.

1. Per-cycle compute: VT law step (5.11)/(5.12), virtual-target evaluation (2.13)/(2.14),
   the link's state snapshot, and receiving one telemetry datagram (poll, parse, snapshot
   converted NED/FRD → mission ENU/FLU), against packing one SET_ATTITUDE_TARGET with
   pymavlink (the floor of any setpoint sent), median/p99 µs.
2. Telemetry-in → setpoint-out latency over UDP loopback: a peer sends LOCAL_POSITION_NED +
   ATTITUDE_QUATERNION, the link parses them, the law runs, the setpoint goes back and the
   peer timestamps it; against a raw UDP ping-pong of the same datagrams (socket floor).
3. Vehicles one process serves at 100 Hz: N agents in one `run_agents` thread against an
   N-vehicle `sitl_mock` fleet running in a child process (so it does not share our GIL),
   with per-vehicle setpoint period jitter |Δt − 10 ms| (p99 target ≤ 2 ms) and cycle-start
   lateness, beside an empty loop on the same clock (the OS scheduler's jitter right now,
   the floor for any loop on a shared machine), the loop's work per vehicle-cycle (poll +
   parse + law + send + log: wall time outside the clock's waits), which gives the capacity
   of one free core, and the process CPU time per vehicle-cycle (work + the clock's final
   spin before each slot).
   Targets: controller step ≤ 50 µs median; 32 vehicles at 100 Hz.

Run: .venv/bin/python bench/bench_offboard.py [--quick] [--max-vehicles 48]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import all as mavlink

from offboard.agent import AgentConfig, VehicleAgent, run_agents
from offboard.clock import MonotonicClock
from offboard.control import (
    ControllerConfig,
    TargetState,
    VehicleState,
    VirtualTarget,
    VTController,
)
from offboard.cycle_log import CycleLog, read_cycle_log
from offboard.frames import GeodeticPoint
from offboard.link import VehicleLink
from planner.bernstein import Bernstein


def _stats_us(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def _time_calls(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _figure() -> Bernstein:
    rng = np.random.default_rng(1)
    return Bernstein(rng.uniform(-3.0, 3.0, (3, 11)) + [[0.0], [0.0], [5.0]], 0.0, 20.0)


# ---------------------------------------------------------------------------- 1. compute
def bench_compute(n: int) -> list[tuple[str, float, float]]:
    ctrl = VTController(ControllerConfig(mass_kg=1.0, hover_thrust_norm=0.5))
    vt = VirtualTarget([_figure()])
    target = vt.at(7.3, 1.02, 0.01)
    R = np.array([[0.99, -0.1, 0.05], [0.1, 0.99, 0.0], [-0.05, 0.005, 0.9987]])
    R, _ = np.linalg.qr(R)
    state = VehicleState(target.p_enu + [0.2, -0.1, 0.05], target.v_enu + 0.1, R,
                         np.array([0.01, -0.02, 0.1]), 7.3)
    peer = _Peer(mission_origin=GeodeticPoint(47.4, 8.5, 488.0))
    peer.send(peer.vmav.gps_global_origin_encode(474000900, 85000200, 488000).pack(peer.vmav)
              + peer.telemetry)
    while not (peer.link.state().origin_known and peer.link.state().t_position >= 0):
        peer.link.poll(0.01)
    link = peer.link
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)

    def pack():
        mav.set_attitude_target_encode(1234, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.1, -0.2, 0.3,
                                       0.55).pack(mav)

    rows = [("pack SET_ATTITUDE_TARGET (baseline)", pack),
            ("VT law step (5.11)/(5.12)", lambda: ctrl.step(state, target)),
            ("virtual target p_d(γ) (2.13)/(2.14)", lambda: vt.at(7.3, 1.02, 0.01)),
            ("link state snapshot (nothing new)", link.state),
            ("cycle compute: snapshot + target + law",
             lambda: ctrl.step(_vs(link.state()), vt.at(7.3, 1.02, 0.01)))]
    out = []
    for name, fn in rows:
        _time_calls(fn, n // 10)  # warm up
        med, p99 = _stats_us(_time_calls(fn, n))
        out.append((name, med, p99))
    out.append(("poll + parse LPOS + ATT_Q, snapshot → ENU/FLU",
                *_stats_us(_time_received(peer, max(n // 10, 100)))))
    peer.close()
    return out


def _time_received(peer: _Peer, n: int) -> list[float]:
    """Time `poll()` + `state()` for one datagram of LOCAL_POSITION_NED +
    ATTITUDE_QUATERNION already waiting in the socket (decode, frame conversions)."""
    fd = peer.link.fileno()
    out = []
    for _ in range(n + 20):
        peer.send(peer.telemetry)
        select.select([fd], [], [], 1.0)
        t0 = time.perf_counter()
        peer.link.poll()
        peer.link.state()
        out.append(time.perf_counter() - t0)
    return out[20:]


def _vs(s) -> VehicleState:
    return VehicleState(s.p_enu, s.v_enu, s.R_enu_flu, s.omega_flu, 0.0)


# ---------------------------------------------------------------------------- 2. latency
class _Peer:
    """A bare vehicle-side socket that has a `VehicleLink` identify it (no full autopilot)."""

    def __init__(self, mission_origin: GeodeticPoint | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.vmav = vmav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.link = VehicleLink(f"udpout://127.0.0.1:{self.sock.getsockname()[1]}",
                                mission_origin=mission_origin, params=())
        self.link.open()
        self.link.poll()  # our heartbeat: the peer learns our address
        _, self.addr = self.sock.recvfrom(4096)
        self.send(vmav.heartbeat_encode(2, 12, 1, 0, 3).pack(vmav))
        while not self.link.state().sysid:
            self.link.poll(0.01)
        self.telemetry = (
            vmav.local_position_ned_encode(0, 0.1, 0.2, -1.9, 0.0, 0.0, 0.0).pack(vmav)
            + vmav.attitude_quaternion_encode(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(vmav))

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def close(self) -> None:
        self.link.close()
        self.sock.close()


def bench_latency(n: int) -> list[tuple[str, float, float]]:
    p = _Peer()
    link, peer, addr, telemetry = p.link, p.sock, p.addr, p.telemetry
    ctrl = VTController(ControllerConfig(mass_kg=1.0))
    target = TargetState.hover([0.0, 0.0, 2.0])
    conn_fd = link.fileno()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    samples = []
    for k in range(n + 50):
        t0 = time.perf_counter()
        peer.sendto(telemetry, addr)
        select.select([conn_fd], [], [], 1.0)
        link.poll()
        st = link.state()
        cmd = ctrl.step(_vs(st), target)
        link.send_rates_thrust(cmd.omega_flu, cmd.thrust_norm)
        while True:  # skip our own heartbeats; stop at the setpoint
            data, _ = peer.recvfrom(4096)
            msgs = parser.parse_buffer(data) or []
            if any(m.get_type() == "SET_ATTITUDE_TARGET" for m in msgs):
                break
        if k >= 50:
            samples.append(time.perf_counter() - t0)
    link.close()
    # Baseline: the same datagrams bounced by a raw socket with no MAVLink or control.
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    sp = mavlink.MAVLink(None).set_attitude_target_encode(
        0, 1, 1, 128, [1.0, 0, 0, 0], 0, 0, 0, 0.5).pack(mavlink.MAVLink(None))
    raw = []
    for k in range(n + 50):
        t0 = time.perf_counter()
        peer.sendto(telemetry, a.getsockname())
        _, back = a.recvfrom(4096)
        a.sendto(sp, back)
        peer.recvfrom(4096)
        if k >= 50:
            raw.append(time.perf_counter() - t0)
    a.close()
    p.close()
    return [("raw UDP ping-pong (baseline)", *_stats_us(raw)),
            ("telemetry → link → VT law → setpoint", *_stats_us(samples))]


# ---------------------------------------------------------------------------- 3. capacity
_FLEET_CHILD = """
import json, sys, threading
from sitl_mock.endpoint import PortPlan
from sitl_mock.fleet import Fleet, FleetConfig
cfg = json.loads(sys.argv[1])
plan = PortPlan(**cfg["ports"])
fleet = Fleet(FleetConfig(n_vehicles=cfg["n"], layout="grid:3", ports=plan))
fleet.start()
print("ready", flush=True)
sys.stdin.read()  # run until the parent closes our stdin
fleet.stop()
"""


class _MeteredClock(MonotonicClock):
    """MonotonicClock that adds up the real time spent in `sleep_until` (sleep + spin)."""

    def __init__(self) -> None:
        super().__init__()
        self.waited_s = 0.0

    def sleep_until(self, t: float) -> None:
        t0 = time.perf_counter()
        super().sleep_until(t)
        self.waited_s += time.perf_counter() - t0


def bench_capacity(n: int, duration_s: float, rate_hz: float = 100.0) -> dict:
    from sitl_mock.endpoint import PortPlan
    from sitl_mock.fleet import DEFAULT_ORIGIN

    plan = PortPlan.random_free(n)
    ports = {"api_bind_base": plan.api_bind_base, "api_send_base": plan.api_send_base,
             "gcs_bind_base": plan.gcs_bind_base, "gcs_send_port": plan.gcs_send_port,
             "api_send_max_offset": None, "gcs_link": False}
    origin = GeodeticPoint(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)
    clock = _MeteredClock()
    links = [VehicleLink(f"udpin://127.0.0.1:{plan.api_send(i)}", clock=clock,
                         mission_origin=origin) for i in range(n)]
    for link in links:
        link.open()
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    child = subprocess.Popen([sys.executable, "-c", _FLEET_CHILD, json.dumps({"n": n,
                              "ports": ports})], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             env=env, text=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench_offboard_"))
    try:
        assert child.stdout.readline().strip() == "ready"
        with ThreadPoolExecutor(max_workers=min(n, 16)) as pool:
            list(pool.map(lambda lk: lk.connect(10.0, background=False), links))
        cfg = AgentConfig(rate_hz=rate_hz, prestream_s=0.5)
        agents = []
        for i, link in enumerate(links):
            home = link.state().p_enu
            hover = home + [0.0, 0.0, 2.0]
            curve = Bernstein(np.column_stack([hover, hover + [1.0, 0.0, 0.0]]), 0.0, 60.0)
            agents.append(VehicleAgent(link, curve, clock, config=cfg,
                                       log=CycleLog(tmp / f"v{i}.jsonl")))
        cpu0, wall0, waited0 = time.process_time(), time.perf_counter(), clock.waited_s
        reports = run_agents(agents, clock, rate_hz=rate_hz, timeout_s=duration_s)
        cpu_s = time.process_time() - cpu0
        work_s = time.perf_counter() - wall0 - (clock.waited_s - waited0)
    finally:
        for link in links:
            link.close()
        child.stdin.close()
        child.wait(timeout=20)
    period_jitter, lateness, phases, n_cycles = [], [], [], 0
    for i in range(n):
        cycles, _ = read_cycle_log(tmp / f"v{i}.jsonl")
        t = cycles["t"]
        keep = t > t[0] + 1.0  # skip the first second (connect and staging transients)
        period_jitter.extend(np.abs(np.diff(t[keep]) - 1.0 / rate_hz))
        lateness.extend(cycles["jitter_s"][keep])
        n_cycles += len(t)
        phases.append(cycles["phase"][-1])
    return _row(n, period_jitter, lateness, work_s / max(n_cycles, 1), cpu_s / max(n_cycles, 1),
                sum(p in ("transit", "track") for p in phases), [r.phase for r in reports])


def _row(n, period_jitter, lateness, work_per_cycle_s, cpu_per_cycle_s, flying,
         reports) -> dict:
    pj = np.asarray(period_jitter) * 1e3
    late = np.asarray(lateness) * 1e3
    return {"n": n, "period_p50_ms": float(np.median(pj)),
            "period_p99_ms": float(np.percentile(pj, 99)),
            "late_p99_ms": float(np.percentile(late, 99)),
            "work_us": work_per_cycle_s * 1e6, "cpu_us": cpu_per_cycle_s * 1e6,
            "flying": flying,
            "ok": float(np.percentile(pj, 99)) <= 2.0, "reports": reports}


def bench_sleep_floor(duration_s: float, rate_hz: float = 100.0) -> dict:
    """Baseline: an empty loop paced by the same Clock — the scheduler's own jitter now."""
    clock = MonotonicClock()
    t_sched = clock.now()
    starts, late = [], []
    while t_sched < duration_s:
        t_sched += 1.0 / rate_hz
        clock.sleep_until(t_sched)
        now = clock.now()
        starts.append(now)
        late.append(now - t_sched)
    return _row(0, np.abs(np.diff(starts) - 1.0 / rate_hz), late, 0.0, 0.0, 0, [])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="fewer samples, shorter runs, up to 32 vehicles")
    parser.add_argument("--max-vehicles", type=int, default=48)
    args = parser.parse_args()
    n_calls = 2000 if args.quick else 20000
    print("\n1. per-cycle compute (µs)")
    rows = bench_compute(n_calls)
    base = rows[0][1]
    print(f"{'operation':44s} {'median':>9s} {'p99':>9s} {'× baseline':>11s}")
    for name, med, p99 in rows:
        print(f"{name:44s} {med:9.1f} {p99:9.1f} {med / base:11.2f}")
    print(f"target: VT law step ≤ 50 µs median -> {'met' if rows[1][1] <= 50 else 'NOT met'}")

    print("\n2. telemetry-in → setpoint-out over UDP loopback (µs)")
    rows = bench_latency(300 if args.quick else 3000)
    base = rows[0][1]
    print(f"{'path':44s} {'median':>9s} {'p99':>9s} {'× baseline':>11s}")
    for name, med, p99 in rows:
        print(f"{name:44s} {med:9.1f} {p99:9.1f} {med / base:11.2f}")

    print("\n3. vehicles served by one process at 100 Hz (sitl_mock fleet in a child process)")
    print(f"{'vehicles':>8s} {'|Δt−10ms| p50':>14s} {'p99 (ms)':>9s} {'late p99':>9s} "
          f"{'work µs/veh·cyc':>16s} {'CPU µs':>7s} {'flying':>7s} {'p99 ≤ 2 ms':>10s}")
    sizes = [n for n in (1, 8, 16, 32, 48, 64) if n <= (32 if args.quick else args.max_vehicles)]
    duration = 6.0 if args.quick else 10.0
    floor = bench_sleep_floor(duration)
    print(f"{'0 (idle)':>8s} {floor['period_p50_ms']:14.3f} {floor['period_p99_ms']:9.3f} "
          f"{floor['late_p99_ms']:9.3f} {'':>16s} {'':>7s} {'':>7s} "
          f"{'yes' if floor['ok'] else 'no':>10s}   <- baseline: empty loop on the same clock")
    best, costs = 0, []
    for n in sizes:
        r = bench_capacity(n, duration_s=duration)
        print(f"{r['n']:8d} {r['period_p50_ms']:14.3f} {r['period_p99_ms']:9.3f} "
              f"{r['late_p99_ms']:9.3f} {r['work_us']:16.0f} {r['cpu_us']:7.0f} "
              f"{r['flying']:4d}/{n:<2d} {'yes' if r['ok'] else 'no':>10s}")
        costs.append(r["work_us"])
        if r["ok"]:
            best = n
        elif r["period_p50_ms"] > 2.0:  # the loop is out of time: more vehicles cannot fit
            break
    # The busiest run's cost: with few vehicles the core idles between cycles (cold caches,
    # lower clock), so a lone vehicle's cycle costs several times more.
    print(f"target: 32 vehicles at 100 Hz with p99 jitter ≤ 2 ms -> "
          f"{'met' if best >= 32 else 'NOT met'} (largest passing: {best}); at the work "
          f"measured with {sizes[len(costs) - 1]} vehicles, {costs[-1]:.0f} µs per "
          f"vehicle-cycle, one free core fits {int(0.8 * 10_000 / costs[-1])} vehicles at "
          "100 Hz within 80 % load")


if __name__ == "__main__":
    main()
