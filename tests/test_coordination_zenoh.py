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
from timing import NO_BOOT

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
    session_locators,
    zenoh_config,
)
from groundstation.fly import FlyConfig, default_agent_config, fly_sim  # noqa: E402
from offboard.agent import Phase  # noqa: E402
from scenarios.generate import abreast, straight_plan  # noqa: E402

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


def _drain(transports, expected, quiet_steps: int = 100, period_s: float = 0.005) -> None:
    """Receive until each transport has received the `expected(tr)` frames its peers
    published — then nothing is in flight — or, where some never come (Zenoh drops at a
    sender whose queue is full, or from a full ring), until `quiet_steps` passes of this
    loop (one `period_s` apart on an idle machine) in a row brought nothing. Quiet is
    counted in the loop's own passes, not in wall time: a machine that holds the loop off
    holds off Zenoh's delivery threads in this process too."""
    quiet = 0
    while quiet < quiet_steps:
        before = sum(tr.stats.received for tr in transports)
        for tr in transports:
            tr.receive_all()
        if all(tr.stats.received + tr.stats.overflow >= expected(tr) for tr in transports):
            return
        quiet = 0 if sum(tr.stats.received for tr in transports) != before else quiet + 1
        time.sleep(period_s)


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
        fanout = 7 if kind == "udp" else 1  # datagrams per report / publications per report
        published = {tr.vehicle_id: tr.stats.sent // fanout for tr in transports}
        _drain(transports[:7], lambda tr: sum(
            n for vid, n in published.items() if vid != tr.vehicle_id))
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
            # counted it dropped at the full socket; Zenoh's congestion control drops at
            # the sender of a loaded machine instead — a few, seen only as sequence gaps);
            # 30 % of them were then dropped
            expected = sum(n for vid, n in r["published"].items() if vid != rx)
            if kind == "udp":
                assert s.received + s.overflow == expected, (kind, s)
            else:
                assert expected * 0.99 <= s.received <= expected, (kind, s)
            assert s.dropped_injected / s.received == pytest.approx(0.3, abs=0.03), kind
            assert s.accepted == s.received - s.dropped_injected, (kind, s)
            assert s.impostor == s.rejected == 0, (kind, s)
    # the same law under the same loss: Zenoh's extra hop costs at most a few cycles
    assert abs(t_c["zenoh"] - t_c["udp"]) < 0.5, t_c


def _until(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _intruder(target: ZenohGammaTransport):
    """A foreign Zenoh session linked with ``target`` (once it is, its publishers' matching
    status tells whether ``target``'s subscriber is known)."""
    session = zenoh.open(zenoh_config("peer", [], target.locators))
    assert _until(lambda: len(session.info.peers_zid()) >= 1)
    return session


def _receive(tr: ZenohGammaTransport, received: int, timeout_s: float = 5.0) -> list:
    """What ``tr`` accepts until it has received ``received`` frames in all (or timeout)."""
    got: list[GammaMessage] = []
    _until(lambda: got.extend(tr.receive_all()) or tr.stats.received >= received, timeout_s)
    return got


def test_forged_unsigned_and_misplaced_publications_are_counted_and_ignored():
    """A session on the Zenoh network may publish on any key: only the signature tells the
    fleet's frames apart; a frame on a key that is no admitted peer's, or whose sysid is not
    its key's vehicle, is spoofed."""
    clock = _Clock(1.0)
    a, b = open_zenoh_mesh([1, 2], lambda vid, connect: ZenohGammaTransport(
        vid, clock.now, connect=connect, peer_ids=[1, 3] if vid == 2 else [2], key=KEY,
        wall_time=lambda: WALL_S))
    intruder = _intruder(b)
    try:
        a.send(1.0, 1.0)
        assert [m.vehicle_id for m in _receive(b, 1)] == [1]

        def frame(vid, seq, **codec):
            return GammaCodec(vid, **codec).encode(GammaMessage(vid, 0, seq, 1.0, 1.0, 1.0))

        future = SIGN_TS + 10**9  # the forged frame claims a timestamp hours ahead
        sent = [
            (1, frame(1, 50)),  # unsigned
            (1, frame(1, 51, key=bytes(32), signing_timestamp=future, link_id=1)),  # forged
            (1, b"not a MAVLink frame"),  # malformed
            # vehicle 1's first frame, replayed on vehicle 3's key
            (3, frame(1, 0, key=KEY, signing_timestamp=SIGN_TS, link_id=1)),
            (9, frame(9, 0)),  # not an admitted vehicle's key: not even decoded
            (2, frame(2, 0)),  # b's own key, from elsewhere
        ]
        publishers = {vid: intruder.declare_publisher(gamma_key(0, vid)) for vid, _ in sent}
        assert _until(lambda: all(p.matching_status for p in publishers.values()))
        for vid, payload in sent:
            publishers[vid].put(payload)
        assert _receive(b, 1 + len(sent)) == []
        s = b.stats
        assert (s.unsigned, s.forged, s.malformed, s.spoofed) == (1, 2, 1, 2), s
        assert s.accepted == 1 and s.impostor == 5
        # the forged far-future timestamp did not lock the real vehicle 1 out
        a.send(1.01, 1.0)
        assert [m.seq for m in _receive(b, 2 + len(sent))] == [1]
    finally:
        intruder.close()
        a.close(), b.close()


def test_a_frame_on_another_vehicles_key_is_spoofed():
    """Without signing, the key expression is all that says who published: a frame whose
    sysid is not its key's vehicle is spoofed, as a UDP datagram from another's address."""
    clock = _Clock(1.0)
    a, b = open_zenoh_mesh([1, 2], lambda vid, connect: ZenohGammaTransport(
        vid, clock.now, connect=connect, peer_ids=[1, 3] if vid == 2 else [2]))
    intruder = _intruder(b)
    try:
        three = intruder.declare_publisher(gamma_key(0, 3))
        assert _until(lambda: three.matching_status)
        for vid in (1, 3):  # vehicle 1's id on vehicle 3's key, then vehicle 3 itself
            three.put(GammaCodec(vid).encode(GammaMessage(vid, 0, 0, 1.0, 1.0, 1.0)))
        assert [m.vehicle_id for m in _receive(b, 2)] == [3]
        assert (b.stats.spoofed, b.stats.peers[1].spoofed, b.stats.peers[3].accepted) == (
            1, 1, 1)
    finally:
        intruder.close()
        a.close(), b.close()


def test_clients_of_a_router_hear_each_other_through_it():
    """Router mode: three agents are clients of one Zenoh router (here in the test) and
    talk only through it; each hears the other two, and agrees with them."""
    clock = _Clock(0.0)
    router = zenoh.open(zenoh_config("router", ["tcp/127.0.0.1:0"], []))
    ids = [1, 2, 3]
    clients: list[ZenohGammaTransport] = []
    try:
        endpoint = session_locators(router, "router")
        assert endpoint and all(e.startswith("tcp/127.0.0.1:") for e in endpoint)
        clients = [ZenohGammaTransport(vid, clock.now, mode="client", connect=endpoint,
                                       peer_ids=[j for j in ids if j != vid]).open()
                   for vid in ids]
        assert all(tr.connected() == 1 for tr in clients)  # the router, not each other
        law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
        agents = [ConsensusCoordinator(law, tr) for tr in clients]
        for agent, g0 in zip(agents, (0.0, 1.0, 2.0), strict=True):
            agent.start(0.0, g0)
        dt = 0.01
        for step in _paced(300, dt):
            clock.t = step * dt
            for agent in agents:
                agent.update(clock.t)
        assert [a.neighbour_ids for a in agents] == [(2, 3), (1, 3), (1, 2)]
        spread = np.ptp([a.state.gamma[0] for a in agents])
        assert spread < CONVERGED_S, spread  # from 2 s apart
        _drain(clients, lambda tr: sum(  # the router's backlog on a loaded machine lands
            o.stats.sent for o in clients if o is not tr))
        accepted = [tr.stats.accepted for tr in clients]
        assert all(a > 0.9 * 2 * 300 for a in accepted), accepted
    finally:
        for tr in clients:
            tr.close()
        router.close()


PLAN = straight_plan(abreast(3, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))


@pytest.mark.slow
def test_mock_flight_of_three_vehicles_over_zenoh_arrives_coordinated(tmp_path):
    """`coopmav fly --sim --gamma-transport zenoh`: the ground station's agents exchange γ
    as Zenoh peers only, and the fleet flies the mission coordinated."""
    seen = {}
    config = FlyConfig(agent=default_agent_config(hold_s=0.5), gamma_transport="zenoh")
    result = fly_sim(PLAN, tmp_path, speed_factor=2.0, config=config,
                     on_start=lambda gs, fleet: seen.setdefault("gs", gs),
                     **NO_BOOT)
    assert all(isinstance(tr, ZenohGammaTransport) for tr in seen["gs"].transports)
    assert [r.phase for r in result.reports] == [Phase.DONE] * 3, result.reports
    s = result.summary
    assert s["vehicles_arrived"] == 3
    assert s["max_coordination_error"] < 0.1, s
    assert s["min_separation_m"] >= PLAN.mission.separation.distance
    links = json.loads((tmp_path / "run.json").read_text())["gamma_links"]
    for rx in ("1", "2", "3"):
        assert set(links[rx]) == {"1", "2", "3"} - {rx}
        assert all(p["accepted"] > 0 and p["spoofed"] == 0 for p in links[rx].values())
    assert s["gamma_packets_lost"] == 0  # TCP on loopback: nothing lost
