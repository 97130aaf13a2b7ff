"""Benchmark of the coordination package; prints tables and writes out/bench/coordination.png.

1. GAMMA messages per second one process can encode + send + receive + decode over UDP
   loopback, against raw sendto/recv of equally sized datagrams (the socket floor).
2. Law step time for n = 8 … 256 vehicles: one vectorised step of (6.5) with the Laplacian
   consensus term, against n single-vehicle steps (what n separate agents do).
3. Convergence time of the chapter 6 swap (8 vehicles, all-to-all, 100 Hz, ideal tracking)
   against random packet loss 0–70 %, in the in-process network and over real UDP sockets.

Run: .venv/bin/python bench/bench_coordination.py [--quick]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import time
from pathlib import Path

import matplotlib
import numpy as np

from coordination.coordinator import ConsensusCoordinator
from coordination.gamma_sim import (
    CH6_GAMMA0,
    SimulatedNetwork,
    simulate_fleet,
    square_swap,
)
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState
from coordination.topology import AllToAll, laplacian
from coordination.transport import GammaCodec, GammaMessage, GammaTransport

GAINS = CoordinationGains(a=1.5, b=3.6, delta=3.0)


def _median_time(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def bench_messages(batch: int, repeats: int) -> list[tuple[str, float]]:
    """Messages/s through a transport pair, and raw UDP datagrams/s of the same size."""
    t_now = [1.0]
    a = GammaTransport(1, lambda: t_now[0]).open()
    b = GammaTransport(2, lambda: t_now[0]).open()
    a.set_peers([b.address])
    frame_len = len(GammaCodec(1).encode(GammaMessage(1, 0, 0, 1.0, 1.0, 1.0)))

    def gamma_round() -> None:
        got = 0
        for k in range(batch):
            a.send(1.0 + 1e-3 * k, 1.0)
            if k % 50 == 49:
                got += len(b.receive_all())
        got += len(b.receive_all())
        if got < batch * 0.95:
            raise RuntimeError(f"lost {batch - got} of {batch} loopback datagrams")

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    payload = bytes(frame_len)
    dest = rx.getsockname()

    def raw_round() -> None:
        for k in range(batch):
            tx.sendto(payload, dest)
            if k % 50 == 49:
                while True:
                    try:
                        rx.recv(2048)
                    except BlockingIOError:
                        break
        while True:
            try:
                rx.recv(2048)
            except BlockingIOError:
                break

    try:
        gamma_s = _median_time(gamma_round, repeats)
        raw_s = _median_time(raw_round, repeats)
    finally:
        a.close(), b.close(), tx.close(), rx.close()
    return [
        ("GAMMA encode+send+recv+decode", batch / gamma_s),
        ("raw UDP same size", batch / raw_s),
    ]


def bench_law(sizes: list[int], repeats: int) -> list[tuple[int, float, float]]:
    """Median µs per fleet step: vectorised (n,) step vs n single-vehicle steps."""
    rows = []
    law = CoordinationLaw(GAINS)
    rng = np.random.default_rng(0)
    for n in sizes:
        lap = laplacian(~np.eye(n, dtype=bool))
        state = CoordinationState.initial(rng.uniform(0, 3, n))
        singles = [CoordinationState.initial([g]) for g in state.gamma]
        steps = max(20, 4000 // n)

        def vectorised(state=state, lap=lap, steps=steps) -> None:
            s = state
            for _ in range(steps):
                s = law.step(s, 0.01, lap @ s.gamma)

        def per_agent(singles=singles, lap=lap, steps=steps) -> None:
            s = list(singles)
            for _ in range(max(1, steps // 10)):
                gam = np.array([x.gamma[0] for x in s])
                dis = lap @ gam
                s = [law.step(x, 0.01, [d]) for x, d in zip(s, dis, strict=True)]

        t_vec = _median_time(vectorised, repeats) / steps * 1e6
        t_agents = _median_time(per_agent, repeats) / max(1, steps // 10) * 1e6
        rows.append((n, t_vec, t_agents))
    return rows


def _coordination_time(t: np.ndarray, g: np.ndarray, gd: np.ndarray, tol: float = 0.05) -> float:
    bad = (np.ptp(g, axis=1) >= tol) | (np.abs(gd - 1.0).max(axis=1) >= tol)
    if not bad.any():
        return float(t[0])
    last = int(np.flatnonzero(bad)[-1])
    return float(t[last + 1]) if last + 1 < t.size else float("inf")


def convergence_sim(loss: float, seed: int, send_period_s: float = 0.01) -> float:
    network = SimulatedNetwork(
        8, AllToAll(), loss_probability=loss, send_period_s=send_period_s, seed=seed
    )
    run = simulate_fleet(
        CoordinationLaw(GAINS), square_swap(), network, CoordinationState.initial(CH6_GAMMA0), 10.0
    )
    return run.coordination_time(0.05)


def convergence_udp(loss: float, seed: int, seconds: float = 8.0) -> float:
    clock = [0.0]
    transports = [
        GammaTransport(
            k + 1, lambda: clock[0], rx_drop_probability=loss, seed=seed * 100 + k
        ).open()
        for k in range(8)
    ]
    try:
        for k, tr in enumerate(transports):
            tr.set_peers([o.address for j, o in enumerate(transports) if j != k])
        law = CoordinationLaw(GAINS)
        agents = [ConsensusCoordinator(law, tr) for tr in transports]
        for agent, g in zip(agents, CH6_GAMMA0, strict=True):
            agent.start(0.0, g)
        dt = 0.01
        ts, gs, gds = [], [], []
        for step in range(int(seconds / dt)):
            clock[0] = step * dt
            for agent in agents:
                agent.update(clock[0])
            ts.append(clock[0])
            gs.append([a.state.gamma[0] for a in agents])
            gds.append([a.state.gamma_dot[0] for a in agents])
        return _coordination_time(np.array(ts), np.array(gs), np.array(gds))
    finally:
        for tr in transports:
            tr.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and seeds")
    parser.add_argument("--out", default="out/bench", help="directory for the PNG")
    args = parser.parse_args()
    repeats = 3 if args.quick else 7
    seeds = 2 if args.quick else 5

    print("\n1. GAMMA message throughput (one process, loopback)")
    rows = bench_messages(batch=2000, repeats=repeats)
    base = rows[1][1]
    print(f"{'path':34s} {'msg/s (median)':>15s} {'vs raw UDP':>11s}")
    for name, rate in rows:
        print(f"{name:34s} {rate:15,.0f} {rate / base:11.2f}")

    print("\n2. Law step time, all-to-all consensus term (median µs per fleet step)")
    law_rows = bench_law([8, 16, 32, 64, 128, 256], repeats)
    print(f"{'n':>5s} {'vectorised µs':>14s} {'n agents µs':>12s} {'speed-up':>9s}")
    for n, t_vec, t_agents in law_rows:
        print(f"{n:5d} {t_vec:14.1f} {t_agents:12.1f} {t_agents / t_vec:9.1f}")

    print("\n3. Convergence time vs packet loss (8 vehicles, ch. 6 γ(0), tol 0.05, timeout 0.5 s)")
    losses = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    sim = [[convergence_sim(p, s) for s in range(seeds)] for p in losses]
    sim10 = [[convergence_sim(p, s, 0.1) for s in range(seeds)] for p in losses]
    udp = [[convergence_udp(p, s) for s in range(min(seeds, 2))] for p in losses]
    base_sim = statistics.median(sim[0])
    print(
        f"{'loss':>5s} {'sim 100 Hz s':>13s} {'vs 0 %':>7s} {'sim 10 Hz s':>12s} "
        f"{'UDP 100 Hz s':>13s}"
    )
    for p, ts_sim, ts_10, ts_udp in zip(losses, sim, sim10, udp, strict=True):
        m_sim = statistics.median(ts_sim)
        print(
            f"{p:5.0%} {m_sim:13.2f} {m_sim / base_sim:7.2f} {statistics.median(ts_10):12.2f} "
            f"{statistics.median(ts_udp):13.2f}"
        )

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    pct = 100 * np.array(losses)
    ax.plot(pct, [statistics.median(x) for x in sim], "o-", label="in-process, 100 Hz")
    ax.plot(pct, [statistics.median(x) for x in sim10], "^-", label="in-process, 10 Hz")
    ax.plot(
        pct,
        [statistics.median(x) for x in udp],
        "s--",
        label="UDP loopback 100 Hz, drop at receiver",
    )
    ax.set_xlabel("packet loss (%)")
    ax.set_ylabel("time to coordinate (s)")
    ax.set_title("Chapter 6 swap, 8 vehicles, a = 1.5, b = 3.6")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "coordination.png", dpi=120)
    print(f"\nwrote {out / 'coordination.png'}")


if __name__ == "__main__":
    main()
