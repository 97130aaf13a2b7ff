"""γ over Zenoh (`coordination.zenoh_transport`) on loopback: 8 agents under 30 % loss
reach consensus as over UDP, the signing and admitted-id checks hold for publications,
clients of a router hear each other, and a mock flight of 3 vehicles arrives coordinated.

Zenoh delivers on its own threads, so the runs here advance the mission clock by one step
per cycle and never faster than real time: a frame's delay in mission time is at most its
real delay, whatever the machine's load does to the loop."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

zenoh = pytest.importorskip(
    "zenoh", reason="eclipse-zenoh is not installed (pip install 'coopmav[zenoh]')")

from coordination.coordinator import ConsensusCoordinator  # noqa: E402
from coordination.gamma_sim import CH6_GAMMA0  # noqa: E402
from coordination.law import CoordinationGains, CoordinationLaw  # noqa: E402
from coordination.transport import (  # noqa: E402
    GammaCodec,
    GammaMessage,
    GammaTransport,
    signing_timestamp_from_unix,
)
from coordination.zenoh_transport import (  # noqa: E402
    ZenohGammaTransport,
    gamma_key,
    open_zenoh_mesh,
)

KEY = bytes(range(32))
WALL_S = 1.8e9
SIGN_TS = signing_timestamp_from_unix(WALL_S)
CONVERGED_S = 0.05  # coordination error (s) and |γ̇ − 1| below which the fleet agrees


class _Clock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def _mesh(ids, clock, **kwargs) -> list[ZenohGammaTransport]:
    """Zenoh peers on loopback, one per id, each admitting the others' ids."""
    return open_zenoh_mesh(ids, lambda vid, connect: ZenohGammaTransport(
        vid, clock.now, connect=connect, peer_ids=[j for j in ids if j != vid],
        wall_time=lambda: WALL_S, **kwargs))


def _udp(ids, clock, **kwargs) -> list[GammaTransport]:
    trs = [GammaTransport(vid, clock.now, wall_time=lambda: WALL_S, **kwargs).open()
           for vid in ids]
    for tr in trs:
        tr.set_peers({o.vehicle_id: o.address for o in trs if o is not tr})
    return trs


def _paced(steps: int, dt: float):
    """Step indices, each yielded no earlier than k·dt real seconds after the first."""
    t0 = time.perf_counter()
    for k in range(steps):
        wait = t0 + k * dt - time.perf_counter()
        if wait > 0.0:
            time.sleep(wait)
        yield k


def _drain(transports, timeout_s: float = 2.0) -> None:
    """Receive until nothing more arrives for 50 ms (what is in flight lands)."""
    deadline = time.monotonic() + timeout_s
    quiet_since = time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - quiet_since < 0.05:
        before = sum(tr.stats.received for tr in transports)
        for tr in transports:
            tr.receive_all()
        if sum(tr.stats.received for tr in transports) != before:
            quiet_since = time.monotonic()
        time.sleep(0.005)


def _eight_agents(kind: str) -> dict:
    """Chapter 6 initial γ, all-to-all, 30 % of frames dropped at each receiver, 100 Hz;
    vehicle 8 goes silent at 5 s. Returns what the test asserts on."""
    clock = _Clock(0.0)
    ids = list(range(1, 9))
    law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
    make = _mesh if kind == "zenoh" else _udp
    transports = make(ids, clock, mission_id=6, rx_drop_probability=0.3, seed=11,
                      rx_budget_s=0.01)
    try:
        agents = [ConsensusCoordinator(law, tr) for tr in transports]
        for agent, g in zip(agents, CH6_GAMMA0, strict=True):
            agent.start(0.0, g)
        dt, history = 0.01, []
        for step in _paced(750, dt):
            clock.t = step * dt
            for agent in agents if clock.t < 5.0 else agents[:7]:
                agent.update(clock.t)
            history.append((clock.t, [a.state.gamma[0] for a in agents],
                            [a.state.gamma_dot[0] for a in agents]))
        _drain(transports[:7])
        fanout = 7 if kind == "udp" else 1  # datagrams per report / publications per report
        published = {tr.vehicle_id: tr.stats.sent // fanout for tr in transports}
        return {
            "t": np.array([h[0] for h in history]),
            "gamma": np.array([h[1] for h in history]),
            "gamma_dot": np.array([h[2] for h in history]),
            "neighbours": [a.neighbour_ids for a in agents[:7]],
            "stats": [tr.stats for tr in transports],
            "published": published,
        }
    finally:
        for tr in transports:
            tr.close()


@pytest.mark.slow
def test_eight_agents_over_zenoh_with_30_percent_loss_coordinate_as_over_udp():
    runs = {kind: _eight_agents(kind) for kind in ("udp", "zenoh")}
    t_c = {}
    for kind, r in runs.items():
        t, g, gd = r["t"], r["gamma"], r["gamma_dot"]
        agree = (np.ptp(g, axis=1) < CONVERGED_S) & (np.abs(gd - 1).max(axis=1) < CONVERGED_S)
        t_c[kind] = t[np.flatnonzero(~agree[t < 5.0])[-1] + 1]
        assert t_c[kind] < 4.0, (kind, t_c)  # all-to-all without loss: < 3 s
        # vehicle 8 fell silent: the other seven dropped it and still agree
        assert r["neighbours"] == [tuple(j for j in range(1, 8) if j != i)
                                   for i in range(1, 8)], kind
        late = t >= 5.5
        assert np.ptp(g[late][:, :7], axis=1).max() < CONVERGED_S, kind
        for rx, s in enumerate(r["stats"][:7], start=1):
            # every report a peer published reached the receiver (UDP: or the kernel
            # counted it dropped at the full socket); 30 % of them were then dropped
            expected = sum(n for vid, n in r["published"].items() if vid != rx)
            assert s.received + s.overflow == expected, (kind, s)
            assert s.dropped_injected / s.received == pytest.approx(0.3, abs=0.03), kind
            assert s.accepted == s.received - s.dropped_injected, (kind, s)
            assert s.impostor == s.rejected == 0, (kind, s)
    # the same law under the same loss: Zenoh's extra hop costs at most a few cycles
    assert abs(t_c["zenoh"] - t_c["udp"]) < 0.5, t_c
