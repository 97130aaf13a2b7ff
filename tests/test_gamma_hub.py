"""The γ hub: agents of one process in memory, remote hubs over UDP, each frame decoded once."""

import socket

import numpy as np
import pytest

from coordination.coordinator import ConsensusCoordinator
from coordination.gamma_sim import CH6_GAMMA0
from coordination.law import CoordinationGains, CoordinationLaw
from coordination.transport import (
    GammaCodec,
    GammaHub,
    GammaMessage,
    signing_timestamp_from_unix,
)

KEY = bytes(range(32))
WALL_S = 1.8e9  # injected Unix time: seeds the signing timestamps deterministically
SIGN_TS = signing_timestamp_from_unix(WALL_S)


class _Clock:
    """Mission time that moves only when the test says so."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def _raw_sender():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _fleet(clock, groups, key=None, **kwargs):
    """One open hub per group of vehicle ids, an open endpoint per id, peers set."""
    hubs = [GammaHub(key=key, wall_time=lambda: WALL_S).open() for _ in groups]
    eps = {vid: hub.endpoint(vid, clock.now, **kwargs).open()
           for hub, ids in zip(hubs, groups, strict=True) for vid in ids}
    addresses = {vid: hub.address for hub, ids in zip(hubs, groups, strict=True)
                 for vid in ids}
    for hub in hubs:
        hub.set_peers(addresses)
    return hubs, eps


def _close(hubs, eps):
    for ep in eps.values():
        ep.close()
    for hub in hubs:
        hub.close()


def _counting_decodes(hub):
    """Wrap the hub's decoder: returns the list every decoded frame is appended to."""
    decoded = []
    decode = hub._codec.decode

    def counted(datagram):
        decoded.append(datagram)
        return decode(datagram)

    hub._codec.decode = counted
    return decoded


def test_local_agents_in_memory_and_a_remote_hub_each_frame_decoded_once():
    clock = _Clock(1.0)
    hubs, eps = _fleet(clock, [(1, 2, 3), (4,)])
    decoded = _counting_decodes(hubs[0])
    try:
        for vid, ep in eps.items():
            ep.send(1.0 + 0.01 * vid, 1.0)
        seen = {vid: ep.poll() for vid, ep in eps.items()}
        for vid, nbs in seen.items():
            assert set(nbs) == {1, 2, 3, 4} - {vid}
            assert nbs[(vid % 4) + 1].message.gamma == pytest.approx(1.0 + 0.01 * ((vid % 4) + 1),
                                                                     abs=1e-6)
        # hub 1 decoded vehicle 4's one frame once for its three agents; its own agents'
        # reports never became frames to decode
        assert len(decoded) == 1
        assert hubs[0].stats.accepted == 1 and hubs[0].stats.received == 1
        assert hubs[1].stats.received == 3  # one datagram per report of hub 1's agents
        # each endpoint counts a report per peer reached, and its own arrivals
        assert [eps[v].stats.sent for v in (1, 2, 3, 4)] == [3, 3, 3, 3]
        assert [eps[v].stats.accepted for v in (1, 2, 3, 4)] == [3, 3, 3, 3]
        assert all(ep.stats.spoofed == ep.stats.lost == 0 for ep in eps.values())
    finally:
        _close(hubs, eps)


def test_each_local_agent_keeps_its_own_sequence_and_drop_accounting():
    """A remote frame delivered twice is one duplicate at every local endpoint; a drop
    injected at one endpoint is that endpoint's alone."""
    clock = _Clock(1.0)
    hub = GammaHub().open()
    remote = _raw_sender()  # plays the remote hub serving vehicle 9
    eps = [hub.endpoint(1, clock.now).open(),
           hub.endpoint(2, clock.now, rx_drop_probability=1.0, seed=0).open()]
    hub.set_peers({1: hub.address, 2: hub.address, 9: remote.getsockname()})
    try:
        frame = GammaCodec(9).encode(GammaMessage(9, 0, 7, 1.0, 1.0, 1.0))
        remote.sendto(frame, hub.address)
        remote.sendto(frame, hub.address)
        skip = GammaCodec(9).encode(GammaMessage(9, 0, 10, 1.01, 1.01, 1.0))
        remote.sendto(skip, hub.address)
        a, b = (ep.receive_all() for ep in eps)
        assert [m.seq for m in a] == [7, 10] and b == []
        assert (eps[0].stats.duplicate, eps[0].stats.gaps, eps[0].stats.peers[9].lost) == (
            1, 2, 2)
        assert (eps[1].stats.received, eps[1].stats.dropped_injected) == (3, 3)
        assert hub.stats.accepted == 3  # the hub hands on; the endpoints judge
    finally:
        for ep in eps:
            ep.close()
        hub.close(), remote.close()


def test_strangers_and_impostors_are_counted_at_the_hub_and_reach_no_agent():
    clock = _Clock(1.0)
    hubs, eps = _fleet(clock, [(1, 2), (3,)])
    stranger = _raw_sender()
    try:
        target = hubs[0].address
        stranger.sendto(GammaCodec(3).encode(GammaMessage(3, 0, 0, 1.0, 1.0, 1.0)), target)
        stranger.sendto(b"\x00" * 40, target)
        assert eps[1].receive_all() == [] and eps[2].receive_all() == []
        assert hubs[0].stats.spoofed == 2  # not from a remote hub's address: not decoded
        # from the remote hub's own address, ids it does not carry: a local agent's, a
        # stranger's, and another mission's report
        raw_b = hubs[1]._sock
        for msg in (GammaMessage(2, 0, 0, 1.0, 1.0, 1.0), GammaMessage(77, 0, 0, 1.0, 1.0, 1.0)):
            raw_b.sendto(GammaCodec(msg.vehicle_id).encode(msg), target)
        raw_b.sendto(GammaCodec(3, 5).encode(GammaMessage(3, 5, 0, 1.0, 1.0, 1.0)), target)
        raw_b.sendto(b"\xfd" + b"\x00" * 30, target)
        assert eps[1].receive_all() == [] and eps[2].receive_all() == []
        s = hubs[0].stats
        assert (s.spoofed, s.wrong_mission, s.malformed, s.accepted) == (4, 1, 1, 0)
        assert s.impostor == 4 and s.rejected == 2
        assert all(ep.stats.received == 0 for ep in eps.values())
        with pytest.raises(ValueError, match="served here"):
            hubs[0].set_peers({1: hubs[1].address})
    finally:
        _close(hubs, eps)
        stranger.close()


def test_signed_frames_through_the_hub_forged_unsigned_and_replayed_rejected_once():
    clock = _Clock(1.0)
    hubs, eps = _fleet(clock, [(1, 2), (3,)], key=KEY)
    try:
        eps[3].send(1.0, 1.0)
        eps[1].send(1.0, 1.0)
        assert set(eps[1].poll()) == {3} and set(eps[2].poll()) == {1, 3}
        assert set(eps[3].poll()) == {1}
        target, raw_b = hubs[0].address, hubs[1]._sock  # frames from hub 2's address
        unsigned = GammaCodec(3).encode(GammaMessage(3, 0, 50, 1.0, 1.0, 1.0))
        wrong_key = GammaCodec(3, key=bytes(32), signing_timestamp=SIGN_TS + 10**9,
                               link_id=3).encode(GammaMessage(3, 0, 51, 1.0, 1.0, 1.0))
        good = GammaCodec(3, key=KEY, signing_timestamp=SIGN_TS + 10**6, link_id=3).encode(
            GammaMessage(3, 0, 2, 1.02, 1.02, 1.0))
        for frame in (unsigned, wrong_key, good, good):  # the second `good` is a replay
            raw_b.sendto(frame, target)
        got = {vid: eps[vid].receive_all() for vid in (1, 2)}
        assert [m.seq for m in got[1]] == [2] and [m.seq for m in got[2]] == [2]
        s = hubs[0].stats
        assert (s.unsigned, s.forged, s.accepted) == (1, 2, 2)
        assert all(eps[v].stats.forged == eps[v].stats.unsigned == 0 for v in (1, 2))
    finally:
        _close(hubs, eps)


def test_full_inbox_drops_and_counts_overflow_closed_endpoint_hears_nothing():
    clock = _Clock(1.0)
    hub = GammaHub(inbox_frames=4).open()
    eps = {v: hub.endpoint(v, clock.now, max_rate_hz=1e3).open() for v in (1, 2, 3)}
    hub.set_peers(dict.fromkeys(eps, hub.address))
    try:
        for k in range(6):
            clock.t = 1.0 + 0.01 * k
            eps[1].send(clock.t, 1.0)
        assert len(eps[2].receive_all()) == 4
        assert (eps[2].stats.overflow, eps[3].stats.overflow) == (2, 2)
        eps[3].close()
        eps[1].send(1.1, 1.0)
        assert eps[1].stats.sent == 6 * 2 + 1  # to 2 and 3, then to 2 alone
        with pytest.raises(ValueError, match="already has an endpoint"):
            hub.endpoint(2, clock.now).open()
    finally:
        for ep in eps.values():
            ep.close()
        hub.close()


def test_eight_agents_on_three_hubs_with_30_percent_drop_coordinate():
    """Chapter 6 initial γ over hubs of 3, 3 and 2 agents, 30 % of reports dropped at
    each receiver: coordinated as all-to-all unicast is (the same bound)."""
    clock = _Clock(0.0)
    law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
    hubs, eps = _fleet(clock, [(1, 2, 3), (4, 5, 6), (7, 8)], rx_drop_probability=0.3)
    try:
        agents = [ConsensusCoordinator(law, eps[v]) for v in range(1, 9)]
        for agent, g in zip(agents, CH6_GAMMA0, strict=True):
            agent.start(0.0, g)
        g_hist, gd_hist = [], []
        for step in range(600):
            clock.t = step * 0.01
            for agent in agents:
                agent.update(clock.t)
            g_hist.append([a.state.gamma[0] for a in agents])
            gd_hist.append([a.state.gamma_dot[0] for a in agents])
        g, gd = np.array(g_hist), np.array(gd_hist)
        coordinated = (np.ptp(g, axis=1) < 0.05) & (np.abs(gd - 1).max(axis=1) < 0.05)
        assert 0.01 * (np.flatnonzero(~coordinated)[-1] + 1) < 4.0
        s = eps[1].stats
        assert s.dropped_injected / s.received == pytest.approx(0.3, abs=0.03)
        for hub in hubs:  # the last reports sent after the hubs' last pump
            hub.pump()
        assert sum(h.stats.accepted for h in hubs) == 600 * 8 * 2  # each frame to 2 hubs
    finally:
        _close(hubs, eps)
