"""γ over Zenoh against γ over UDP, 8 agents on loopback (issue 14 item 5); prints a table.

1. Throughput: GAMMA frames per second one agent receives and classifies (`receive_all`,
   signed frames), 7 agents sending to it as fast as one process can; end to end (send +
   carry + receive, wall time until the last frame is in) and the receiver's own cost (time
   inside ``receive_all`` only), counting the frames accepted; what a sender's queue or the
   receiver's socket dropped under the burst is printed as lost. Zenoh's network threads
   work beside the sender and receiver, so its end-to-end figure counts their time only
   where it delays the last frame.
2. Latency: the fleet at its flight rate, 8 agents at 100 Hz all-to-all (agents 2–8 send
   and poll once per cycle in one thread, as `groundstation.fly.run_agents` serves them;
   agent 1 sends at 100 Hz too, from its own process, polling without pause so that it
   times each arrival): send → accepted, median and p99, from the frames' own µs stamps
   (time.perf_counter: CLOCK_MONOTONIC, one clock for both processes).

UDP and Zenoh runs alternate (``--repeats`` each) so that both see the same machine load;
every figure is the median over the runs, with the ratio Zenoh / UDP.

Run: .venv/bin/python bench/bench_gamma_transport.py [--repeats N] [--seconds S]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import time
from multiprocessing.connection import Connection

import numpy as np

from coordination.transport import GammaEndpoint, GammaTransport
from coordination.zenoh_transport import ZenohGammaTransport, open_zenoh_mesh

KEY = bytes(range(32))
IDS = list(range(1, 9))
RATE_HZ = 100.0


def _now() -> float:
    return time.perf_counter()


def _common() -> dict:
    """Signed; no rate/stale limits (the bursts are the point)."""
    return dict(now=_now, key=KEY, timeout_s=1e6, max_rate_hz=1e7, rx_max_datagrams=4096,
                rx_budget_s=1.0)


def _make(kind: str, vid: int, connect: list[str]) -> GammaEndpoint:
    """Vehicle vid's transport, not open yet."""
    if kind == "zenoh":
        return ZenohGammaTransport(vid, connect=connect, peer_ids=[j for j in IDS if j != vid],
                                   queue_capacity=1 << 16, **_common())
    return GammaTransport(vid, **_common())


def fleet(kind: str, ids: list[int]) -> list[GammaEndpoint]:
    """Open transports for ``ids``, meshed (Zenoh) or peered all-to-all (UDP)."""
    if kind == "zenoh":
        return list(open_zenoh_mesh(ids, lambda vid, connect: _make(kind, vid, connect)))
    udp = [_make(kind, vid, []).open() for vid in ids]
    _peer_udp(udp, {})
    return udp


def _peer_udp(trs: list, extra: dict[int, tuple[str, int]]) -> None:
    addresses = {tr.vehicle_id: tr.address for tr in trs} | extra
    for tr in trs:
        tr.set_peers({vid: a for vid, a in addresses.items() if vid != tr.vehicle_id})


def throughput(kind: str, rounds: int) -> tuple[float, float, int]:
    """(end-to-end msg/s, receive_all msg/s, frames lost) of agent 1 receiving 7 agents'
    bursts; the rates count the frames accepted."""
    trs = fleet(kind, IDS)
    rx, senders = trs[0], trs[1:]
    try:
        expected = rounds * len(senders)
        got, t_rx = 0, 0.0
        t0 = time.perf_counter()
        for k in range(rounds):
            for tr in senders:
                tr.send(1.0, 1.0, t=1e-4 * k)
            if k % 10 == 9:
                t1 = time.perf_counter()
                got += len(rx.receive_all())
                t_rx += time.perf_counter() - t1
        t_last = time.perf_counter()  # drain until 0.2 s pass without a frame
        while got < expected and time.perf_counter() - t_last < 0.2:
            t1 = time.perf_counter()
            if (n := len(rx.receive_all())):
                got += n
                t_last = time.perf_counter()
            t_rx += time.perf_counter() - t1
        elapsed = t_last - t0
        return got / elapsed, got / t_rx, expected - got
    finally:
        for tr in trs:
            tr.close()


def _listener(kind: str, conn: Connection, connect: list[str]) -> None:
    """Agent 1 in its own process (no GIL shared with the fleet): from "go" to "stop" sends
    at 100 Hz, polls without pause, times each frame accepted; sends back (delays, lost)."""
    tr = _make(kind, 1, connect).open()
    try:
        conn.send(tr.address if isinstance(tr, GammaTransport) else "open")
        if isinstance(tr, GammaTransport):
            tr.set_peers(conn.recv())
        conn.recv()  # go
        delays: list[float] = []
        next_send = time.perf_counter()
        while not conn.poll():
            if time.perf_counter() >= next_send:
                tr.send(1.0, 1.0)
                next_send += 1.0 / RATE_HZ
            for msg in tr.receive_all():
                delays.append(_now() - msg.t)
            time.sleep(50e-6)
        conn.send((delays, tr.stats.lost))
    finally:
        tr.close()


def latency(kind: str, seconds: float) -> tuple[float, float, int, int, float]:
    """(median s, p99 s, frames timed, frames lost, the fleet's rate achieved Hz) at agent
    1, 8 agents at 100 Hz."""
    others = fleet(kind, IDS[1:])
    ctx = multiprocessing.get_context("spawn")
    conn, child_conn = ctx.Pipe()
    connect = [e for tr in others if isinstance(tr, ZenohGammaTransport) for e in tr.locators]
    child = ctx.Process(target=_listener, args=(kind, child_conn, connect))
    try:
        child.start()
        address = conn.recv()
        if kind == "udp":
            _peer_udp(others, {1: address})
            conn.send({tr.vehicle_id: tr.address for tr in others})
        else:
            deadline = time.monotonic() + 10.0
            while any(tr.connected() < len(IDS) - 1 for tr in others):  # type: ignore[attr-defined]
                if time.monotonic() > deadline:
                    raise RuntimeError("zenoh: agent 1 did not join the mesh in 10 s")
                time.sleep(0.005)
        conn.send("go")
        period = 1.0 / RATE_HZ
        t0 = time.perf_counter()
        for k in range(int(seconds * RATE_HZ)):
            wait = t0 + k * period - time.perf_counter()
            if wait > 0.0:
                time.sleep(wait)
            for tr in others:
                tr.send(1.0, 1.0)
                tr.receive_all()
        rate_hz = int(seconds * RATE_HZ) / (time.perf_counter() - t0)
        time.sleep(0.1)  # the last frames land
        conn.send("stop")
        delays, lost = conn.recv()
    finally:
        child.join(timeout=10.0)
        for tr in others:
            tr.close()
    d = np.array(delays)
    return float(np.median(d)), float(np.percentile(d, 99)), len(d), int(lost), rate_hz


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="runs per transport (5)")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="length of one latency run (5 s)")
    parser.add_argument("--rounds", type=int, default=2000,
                        help="bursts of 7 frames per throughput run (2000)")
    args = parser.parse_args()

    tput: dict[str, list[tuple[float, float, int]]] = {"udp": [], "zenoh": []}
    lat: dict[str, list[tuple[float, float, int, int, float]]] = {"udp": [], "zenoh": []}
    for _ in range(args.repeats):
        for kind in ("udp", "zenoh"):
            tput[kind].append(throughput(kind, args.rounds))
            lat[kind].append(latency(kind, args.seconds))

    def med(rows, i: int) -> float:
        return statistics.median(r[i] for r in rows)

    load = os.getloadavg()
    print(f"\nγ transport, 8 agents on loopback, signed frames; {args.repeats} runs each "
          f"(median); load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} cores")
    print(f"{'figure':44s} {'UDP':>12s} {'Zenoh':>12s} {'Zenoh/UDP':>10s}")
    rows = [
        ("throughput end to end, msg/s", med(tput["udp"], 0), med(tput["zenoh"], 0), 1.0),
        ("throughput receive_all only, msg/s", med(tput["udp"], 1), med(tput["zenoh"], 1),
         1.0),
        ("latency median at 100 Hz, ms", med(lat["udp"], 0), med(lat["zenoh"], 0), 1e3),
        ("latency p99 at 100 Hz, ms", med(lat["udp"], 1), med(lat["zenoh"], 1), 1e3),
    ]
    for name, u, z, scale in rows:
        print(f"{name:44s} {u * scale:12,.3f} {z * scale:12,.3f} {z / u:10.2f}")
    for kind in ("udp", "zenoh"):
        sent = args.repeats * args.rounds * (len(IDS) - 1)
        print(f"{kind}: throughput runs lost {sum(r[2] for r in tput[kind])} of {sent} "
              f"frames; latency runs timed {sum(r[2] for r in lat[kind])} frames at agent 1, "
              f"{sum(r[3] for r in lat[kind])} lost, agents 2–8 kept "
              f"{med(lat[kind], 4):.1f} Hz (median)")


if __name__ == "__main__":
    main()
