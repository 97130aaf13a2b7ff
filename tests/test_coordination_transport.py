"""The GAMMA transport: wire format, resolution, counters, signing, multicast, real sockets;
the γ hub (agents of one process in memory, remote hubs over UDP, each frame decoded once)."""

import os
import socket

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from coordination.coordinator import ConsensusCoordinator, OffsetSchedule
from coordination.gamma_sim import CH6_GAMMA0
from coordination.law import CoordinationGains, CoordinationLaw, GammaLimits
from coordination.transport import (
    SEQ_MODULO,
    GammaCodec,
    GammaEnvelope,
    GammaHub,
    GammaMessage,
    GammaTransport,
    PacketError,
    TransportStats,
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


def _pair(clock, **kwargs):
    """Two open transports (ids 1 and 2) on ephemeral loopback ports, peered."""
    a = GammaTransport(1, clock.now, wall_time=lambda: WALL_S, **kwargs).open()
    b = GammaTransport(2, clock.now, wall_time=lambda: WALL_S, **kwargs).open()
    a.set_peers([b.address])
    b.set_peers([a.address])
    return a, b


def _raw_sender():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


# --- wire format ----------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    vehicle=st.integers(1, 255),
    mission=st.integers(0, 255),
    seq=st.integers(0, SEQ_MODULO - 1),
    t=st.floats(0.0, 1e6),
    lead=st.floats(-10.0, 10.0),
    gamma_dot=st.floats(-5.0, 5.0),
)
def test_roundtrip_keeps_every_field(vehicle, mission, seq, t, lead, gamma_dot):
    msg = GammaMessage(vehicle, mission, seq, t, t + lead, gamma_dot)
    out = GammaCodec(vehicle, mission).decode(GammaCodec(vehicle, mission).encode(msg))
    assert (out.vehicle_id, out.mission_id, out.seq) == (vehicle, mission, seq)
    assert out.t == pytest.approx(t, abs=0.5e-6)  # µs timestamp
    # γ rides as float32 lead over the exact µs clock: error ≤ half an ulp of the lead
    assert abs(out.gamma - msg.gamma) <= np.spacing(np.float32(abs(lead) + 1e-6)) + 1e-9
    assert out.gamma_dot == pytest.approx(float(np.float32(gamma_dot)), rel=0, abs=0)


@pytest.mark.parametrize("gamma", [10.0, 100.0, 1000.0, 10000.0])
def test_gamma_resolution_does_not_degrade_with_mission_length(gamma):
    """float32(γ) alone resolves 2⁻²⁴γ (61 µs at 1000 s); our encoding stays sub-µs."""
    rng = np.random.default_rng(7)
    codec = GammaCodec(3)
    errors, naive = [], []
    for g in gamma + rng.uniform(-1.0, 1.0, 200):
        t = g - rng.uniform(-2.0, 2.0)  # coordinated: γ within a couple of s of the clock
        out = codec.decode(codec.encode(GammaMessage(3, 0, 0, t, g, 1.0)))
        errors.append(abs(out.gamma - g))
        naive.append(abs(float(np.float32(g)) - g))
    assert max(errors) <= 2.0 * 2.0**-24 + 1e-9  # |lead| ≤ 2 s → ≤ 1.2e-7 s
    if gamma >= 1000.0:
        assert max(naive) > 100 * max(errors)


def test_frame_is_a_standard_debug_vect_any_mavlink_parser_reads():
    frame = GammaCodec(7, mission_id=9).encode(GammaMessage(7, 9, 42, 12.5, 13.0, 0.98))
    parser = mavlink2.MAVLink(None)
    (m,) = parser.parse_buffer(frame)
    assert m.get_type() == "DEBUG_VECT" and m.name == "GAMMA"
    assert m.get_srcSystem() == 7 and m.time_usec == 12_500_000
    assert m.x == pytest.approx(0.5) and m.y == pytest.approx(0.98)
    assert m.z == 9 * SEQ_MODULO + 42
    assert frame[0] == mavlink2.PROTOCOL_MARKER_V2


@settings(max_examples=200, deadline=None)
@given(vehicle=st.integers(1, 255), seq=st.integers(0, SEQ_MODULO - 1),
       t=st.floats(0.0, 1e5), lead=st.floats(-50.0, 50.0), gamma_dot=st.floats(-3.0, 3.0),
       flip=st.integers(0, 60))
def test_unsigned_gamma_decodes_as_pymavlink_decodes_it(vehicle, seq, t, lead, gamma_dot,
                                                       flip):
    """The unsigned fast path (one struct unpack, `_unpack_gamma`) gives what pymavlink's
    decode gives (MAVLink 2 trims trailing zero bytes: short payloads too), and a frame with
    any byte changed is refused, never decoded to other values."""
    tx, rx = GammaCodec(vehicle), GammaCodec(256 - vehicle)
    frame = tx.encode(GammaMessage(vehicle, 0, seq, t, t + lead, gamma_dot))
    m = mavlink2.MAVLink(None).parse_buffer(frame)[0]
    got = rx.decode(frame)
    assert got.vehicle_id == m.get_srcSystem() and got.seq == int(m.z) % SEQ_MODULO
    assert got.t == m.time_usec * 1e-6 and got.gamma == m.time_usec * 1e-6 + m.x
    assert got.gamma_dot == m.y
    k = flip % len(frame)
    bad = bytearray(frame)
    bad[k] ^= 0x5A
    with pytest.raises(PacketError) as refused:  # the CRC covers every byte after the magic
        rx.decode(bytes(bad))
    assert refused.value.kind in ("malformed", "other")


def test_bad_messages_name_the_field():
    with pytest.raises(ValueError, match="gamma"):
        GammaMessage(1, 0, 0, 1.0, float("nan"), 1.0)
    with pytest.raises(ValueError, match="vehicle_id"):
        GammaMessage(0, 0, 0, 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="key"):
        GammaCodec(1, key=b"short")
    with pytest.raises(ValueError, match="t must"):
        GammaMessage(1, 0, 0, -1.0, 1.0, 1.0)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=80), signed=st.booleans())
def test_arbitrary_bytes_are_classified_never_raised(data, signed):
    clock = _Clock(1.0)
    tr = GammaTransport(5, clock.now, key=KEY if signed else None).open()
    try:
        for datagram in (data, b"\xfd" + data, b"\xfe" + data):
            assert tr.ingest(datagram) is None
        st_ = tr.stats
        ignored = sum(
            getattr(st_, k)
            for k in ("malformed", "unsigned", "forged", "other", "duplicate", "stale")
        )
        assert st_.received == 3 and st_.accepted == 0 and ignored + st_.wrong_mission == 3
    finally:
        tr.close()


# --- counters over real sockets -------------------------------------------------------


def test_each_kind_of_bad_packet_is_counted_and_ignored():
    clock = _Clock(10.0)
    a, b = _pair(clock, mission_id=4, timeout_s=0.5, rx_budget_s=5.0)  # all in one call
    raw = _raw_sender()
    b.set_peers([raw.getsockname()])  # the test speaks as b's peer
    try:
        codec = GammaCodec(1, mission_id=4)
        good = codec.encode(GammaMessage(1, 4, 100, 10.0, 10.2, 1.0))
        older = codec.encode(GammaMessage(1, 4, 99, 10.0, 10.1, 1.0))
        stale = codec.encode(GammaMessage(1, 4, 101, 8.0, 8.0, 1.0))
        other_mission = GammaCodec(1, mission_id=5).encode(GammaMessage(1, 5, 102, 10.0, 9, 1))
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        heartbeat = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav)
        corrupt = bytearray(good)
        corrupt[14] ^= 0xFF  # payload byte: CRC no longer matches
        own = GammaCodec(2, mission_id=4).encode(GammaMessage(2, 4, 0, 10.0, 10.0, 1.0))
        for datagram in (
            good,
            good,
            older,
            stale,
            other_mission,
            heartbeat,
            bytes(corrupt),
            good[:-3],
            os.urandom(30),
            own,
        ):
            raw.sendto(datagram, b.address)
        accepted = b.receive_all()
        assert [m.seq for m in accepted] == [100]
        s = b.stats
        assert (s.duplicate, s.out_of_order, s.stale, s.wrong_mission) == (1, 1, 1, 1)
        assert s.lost == 0  # the stale report (seq 101) did arrive: rejected, not lost
        assert (s.other, s.own) == (1, 1)
        assert s.malformed == 3
        assert s.received == 10
        nb = b.neighbours()[1]
        assert nb.message.gamma == pytest.approx(10.2, abs=1e-6)
        assert nb.message.predicted_gamma(10.5) == pytest.approx(10.7, abs=1e-6)
    finally:
        a.close(), b.close(), raw.close()


def test_sequence_wraps_without_false_out_of_order():
    clock = _Clock(1.0)
    tr = GammaTransport(2, clock.now).open()
    try:
        codec = GammaCodec(1)
        for k, seq in enumerate((SEQ_MODULO - 2, SEQ_MODULO - 1, 0, 1)):
            t = 1.0 + 0.02 * k
            assert tr.ingest(codec.encode(GammaMessage(1, 0, seq, t, t, 1.0))) is not None
        assert tr.stats.out_of_order == 0 and tr.stats.gaps == 0
        tr.ingest(codec.encode(GammaMessage(1, 0, 5, 1.1, 1.1, 1.0)))
        assert tr.stats.gaps == 3 and tr.stats.lost == 3
        tr.ingest(codec.encode(GammaMessage(1, 0, 3, 1.06, 1.06, 1.0)))  # one turns up late
        assert (tr.stats.out_of_order, tr.stats.late, tr.stats.lost) == (1, 1, 2)
    finally:
        tr.close()


def test_silent_neighbour_expires_after_the_timeout():
    clock = _Clock(0.0)
    a, b = _pair(clock, timeout_s=0.3)
    try:
        a.send(0.0, 1.0)
        assert set(b.poll()) == {1}
        clock.t = 0.29
        assert set(b.poll()) == {1}
        clock.t = 0.31
        assert b.poll() == {}
        assert b.stats.expired == 1
    finally:
        a.close(), b.close()


def test_stats_partition_received_datagrams():
    names = set(TransportStats.__dataclass_fields__)
    assert {"stale", "duplicate", "out_of_order", "wrong_mission", "malformed"} <= names
    assert {"unsigned", "forged"} <= names


# --- signing --------------------------------------------------------------------------


def test_signed_link_rejects_unsigned_and_forged_frames():
    clock = _Clock(1.0)
    a, b = _pair(clock, key=KEY)
    raw = _raw_sender()
    b.set_peers([a.address, raw.getsockname()])  # raw: a listed peer with the wrong key
    try:
        a.send(1.0, 1.0)
        assert [m.vehicle_id for m in b.receive_all()] == [1]
        unsigned = GammaCodec(1).encode(GammaMessage(1, 0, 50, 1.0, 1.0, 1.0))
        future = SIGN_TS + 10**9  # forged frame claims a timestamp hours ahead
        wrong_key = GammaCodec(1, key=bytes(32), signing_timestamp=future, link_id=1).encode(
            GammaMessage(1, 0, 51, 1.0, 1.0, 1.0)
        )
        raw.sendto(unsigned, b.address)
        raw.sendto(wrong_key, b.address)
        assert b.receive_all() == []
        assert (b.stats.unsigned, b.stats.forged) == (1, 1)
        # the forged frame's far-future timestamp did not lock the real sender out
        a.send(1.01, 1.0)
        assert len(b.receive_all()) == 1
    finally:
        a.close(), b.close(), raw.close()


def test_replayed_signed_frame_is_rejected():
    clock = _Clock(1.0)
    tr = GammaTransport(2, clock.now, key=KEY, wall_time=lambda: WALL_S).open()
    try:
        codec = GammaCodec(1, key=KEY, signing_timestamp=SIGN_TS)
        frame = codec.encode(GammaMessage(1, 0, 0, 1.0, 1.0, 1.0))
        assert tr.ingest(frame) is not None
        assert tr.ingest(frame) is None  # same signing timestamp: a replay
        assert tr.stats.forged == 1
        stale_stream = GammaCodec(3, key=KEY, signing_timestamp=SIGN_TS - 10**8)  # 1000 s old
        assert tr.ingest(stale_stream.encode(GammaMessage(3, 0, 0, 1.0, 1.0, 1.0))) is None
        assert tr.stats.forged == 2
    finally:
        tr.close()


def test_codec_without_key_accepts_signed_frames_from_the_fleet():
    frame = GammaCodec(1, key=KEY).encode(GammaMessage(1, 0, 0, 1.0, 1.0, 1.0))
    assert GammaCodec(2).decode(frame).vehicle_id == 1
    with pytest.raises(PacketError) as info:
        GammaCodec(2, key=KEY).decode(GammaCodec(1).encode(GammaMessage(1, 0, 0, 1, 1, 1)))
    assert info.value.kind == "unsigned"


# --- multicast ------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["multicast", "broadcast"])
def test_group_on_loopback_reaches_every_member(kind):
    clock = _Clock(2.0)
    rng = np.random.default_rng()
    if kind == "multicast":
        group = f"239.255.{rng.integers(0, 255)}.{os.getpid() % 250 + 1}"
    else:
        group = "127.255.255.255"
    first = GammaTransport(1, clock.now, group=(group, 0)).open()
    port = first.address[1]
    members = [first] + [GammaTransport(k, clock.now, group=(group, port)).open() for k in (2, 3)]
    try:
        for k, m in enumerate(members):
            m.send(2.0 + 0.1 * k, 1.0)
        for k, m in enumerate(members, start=1):
            assert set(m.poll()) == {1, 2, 3} - {k}
            assert m.stats.own == 1
    finally:
        for m in members:
            m.close()


def test_group_must_be_multicast_or_loopback_broadcast():
    with pytest.raises(ValueError, match="group"):
        GammaTransport(1, lambda: 0.0, group=("127.0.0.1", 0))
    with pytest.raises(ValueError, match="group"):
        GammaTransport(1, lambda: 0.0, group=("239.1.1.1", 0), peers=[("127.0.0.1", 9)])


# --- the law through real sockets -----------------------------------------------------


def test_eight_agents_over_udp_with_30_percent_drop_coordinate_and_survive_a_silent_peer():
    """Chapter 6 initial γ, all-to-all unicast on loopback, 30 % of datagrams dropped at
    each receiver; then vehicle 8 goes silent: the others drop it and stay coordinated."""
    clock = _Clock(0.0)
    law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
    transports = [
        GammaTransport(k + 1, clock.now, mission_id=6, rx_drop_probability=0.3, seed=k).open()
        for k in range(8)
    ]
    try:
        for k, tr in enumerate(transports):
            tr.set_peers([o.address for j, o in enumerate(transports) if j != k])
        agents = [ConsensusCoordinator(law, tr) for tr in transports]
        for agent, g in zip(agents, CH6_GAMMA0, strict=True):
            agent.start(0.0, g)
        dt = 0.01
        history = []
        for step in range(900):
            clock.t = step * dt
            active = agents if clock.t < 6.0 else agents[:7]
            for agent in active:
                agent.update(clock.t)
            history.append(
                (
                    clock.t,
                    [a.state.gamma[0] for a in agents],
                    [a.state.gamma_dot[0] for a in agents],
                )
            )
        t = np.array([h[0] for h in history])
        g = np.array([h[1] for h in history])
        gd = np.array([h[2] for h in history])
        coordinated = (np.ptp(g, axis=1) < 0.05) & (np.abs(gd - 1).max(axis=1) < 0.05)
        t_c = t[np.flatnonzero(~coordinated[t < 6.0])[-1] + 1]
        assert t_c < 4.0  # all-to-all without loss: < 3 s
        # after vehicle 8 stops, the other seven drop it and keep agreeing
        assert all(8 not in a.neighbour_ids for a in agents[:7])
        assert all(
            a.neighbour_ids == tuple(k for k in range(1, 8) if k != i + 1)
            for i, a in enumerate(agents[:7])
        )
        late = t >= 6.0
        assert np.ptp(g[late][:, :7], axis=1).max() < 0.05
        assert np.abs(gd[late][:, :7] - 1.0).max() < 0.05
        s = transports[0].stats
        assert s.dropped_injected / s.received == pytest.approx(0.3, abs=0.03)
        assert s.malformed == s.forged == s.unsigned == 0
    finally:
        for tr in transports:
            tr.close()


def test_coordinator_follows_the_agent_protocol_and_the_alpha_sign():
    """``update(t, e_p_enu = p_d − p, pd_prime_enu)`` as offboard.agent calls it: a vehicle
    behind its target (p_d − p along p_d') slows γ; one ahead speeds it up."""
    clock = _Clock(0.0)
    law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
    with GammaTransport(1, clock.now) as tr_a, GammaTransport(2, clock.now) as tr_b:
        behind, ahead = ConsensusCoordinator(law, tr_a), ConsensusCoordinator(law, tr_b)
        with pytest.raises(RuntimeError, match="before start"):
            behind.update(0.0)
        pd_prime = np.array([4.0, 0.0, 0.0])
        for c in (behind, ahead):
            c.start(0.0, 5.0)
        g_behind = behind.update(0.02, 0.5 * pd_prime, pd_prime)
        g_ahead = ahead.update(0.02, -0.5 * pd_prime, pd_prime)
        assert g_behind.gamma_dot < 1.0 < g_ahead.gamma_dot
        assert g_behind.gamma_ddot < 0.0 < g_ahead.gamma_ddot
        assert g_behind.gamma == pytest.approx(5.0 + 0.02 * g_behind.gamma_dot)
        with pytest.raises(ValueError, match="both"):
            behind.update(0.04, e_p_enu=np.zeros(3))


def test_coordinators_keep_an_offset_schedule_changed_on_line():
    """Two vehicles over UDP hold γ_2 − γ_1 = offset_2 − offset_1; a new offset is taken up."""
    clock = _Clock(0.0)
    law = CoordinationLaw(CoordinationGains(1.5, 3.6, 3.0))
    a, b = _pair(clock)
    try:
        first, second = ConsensusCoordinator(law, a), ConsensusCoordinator(law, b, offset=2.0)
        first.start(0.0, 0.0)
        second.start(0.0, 0.0)
        dt = 0.02
        for k in range(1, 751):
            clock.t = k * dt
            if k == 400:
                second.set_offset(-1.0)  # e.g. a phase change commanded in flight
            for c in (first, second):
                c.update(clock.t)
            if k == 399:
                lead = second.state.gamma[0] - first.state.gamma[0]
                assert lead == pytest.approx(2.0, abs=0.01)
        lead = second.state.gamma[0] - first.state.gamma[0]
        assert lead == pytest.approx(-1.0, abs=0.01)
    finally:
        a.close(), b.close()


def test_constructor_opens_nothing_and_closed_transport_refuses_traffic():
    tr = GammaTransport(1, lambda: 0.0, bind=("127.0.0.1", 0))
    with pytest.raises(RuntimeError, match="not open"):
        tr.address  # noqa: B018
    with pytest.raises(RuntimeError, match="not open"):
        tr.send(0.0, 1.0)
    with tr:
        assert tr.address[0] == "127.0.0.1"
    with pytest.raises(RuntimeError, match="not open"):
        tr.receive_all()


# --- who may speak, and what the law can say -------------------------------------------


def test_peers_by_id_admit_each_id_from_its_own_address_only():
    clock = _Clock(1.0)
    a, b = _pair(clock)
    three = _raw_sender()  # vehicle 3's socket
    stranger = _raw_sender()
    b.set_peers({1: a.address, 3: three.getsockname()})
    try:
        def frame(vid, seq):
            return GammaCodec(vid).encode(GammaMessage(vid, 0, seq, 1.0, 1.0, 1.0))

        three.sendto(frame(3, 0), b.address)  # itself: accepted
        three.sendto(frame(1, 0), b.address)  # claims to be vehicle 1
        three.sendto(frame(7, 0), b.address)  # not a mission peer
        stranger.sendto(frame(3, 1), b.address)  # no peer's address at all
        a.send(1.0, 1.0)
        assert sorted(m.vehicle_id for m in b.receive_all()) == [1, 3]
        s = b.stats
        assert (s.accepted, s.spoofed, s.impostor) == (2, 3, 3)
        assert (s.peers[1].spoofed, s.peers[1].accepted, s.peers[3].accepted) == (1, 1, 1)
    finally:
        a.close(), b.close(), three.close(), stranger.close()


def test_a_listed_address_is_bound_to_the_first_id_heard_from_it():
    clock = _Clock(1.0)
    tr = GammaTransport(2, clock.now, peer_ids=[1, 3]).open()
    one, three = _raw_sender(), _raw_sender()
    tr.set_peers([one.getsockname(), three.getsockname()])
    try:
        def send(sock, vid, seq):
            sock.sendto(GammaCodec(vid).encode(GammaMessage(vid, 0, seq, 1.0, 1.0, 1.0)),
                        tr.address)

        send(one, 1, 0)
        send(three, 1, 1)  # vehicle 1's id from vehicle 3's address
        send(three, 3, 0)
        send(one, 3, 1)  # vehicle 3's id from vehicle 1's address
        assert [m.vehicle_id for m in tr.receive_all()] == [1, 3]
        assert tr.stats.spoofed == 2
    finally:
        tr.close(), one.close(), three.close()


def test_sequence_jump_beyond_the_senders_rate_is_implausible():
    clock = _Clock(1.0)
    tr = GammaTransport(2, clock.now, max_rate_hz=100.0).open()
    codec = GammaCodec(1)
    try:
        def ingest(seq, t):
            return tr.ingest(codec.encode(GammaMessage(1, 0, seq, t, t, 1.0)))

        assert ingest(0, 1.0) is not None
        assert ingest(30000, 1.01) is None  # 30000 reports in 10 ms
        assert ingest(1, 1.01) is not None  # the real sender goes on
        assert ingest(5, 1.05) is not None  # 4 reports in 40 ms at ≤ 100 Hz: fine
        s = tr.stats
        assert (s.implausible, s.accepted, s.gaps, s.out_of_order) == (1, 3, 3, 0)
    finally:
        tr.close()


def test_envelope_rejects_what_the_law_cannot_produce():
    env = GammaEnvelope(gamma_dot_min=0.0, gamma_dot_max=1.25, t_start=10.0, gamma0_min=0.0,
                        gamma0_max=0.0, offset_min=0.0, offset_max=2.0, slack_s=0.5)

    def msg(t, xi, rate=1.0):
        return GammaMessage(1, 0, 0, t, xi, rate)

    # τ = 2 s: ξ ∈ [0 − 2 + 0·2 − 0.5, 0 − 0 + 1.25·2 + 0.5] = [−2.5, 3.0]
    assert env.check(msg(12.0, 2.9), None) == ""
    assert "outside" in env.check(msg(12.0, 3.1), None)
    assert "outside" in env.check(msg(12.0, -2.6), None)
    assert "γ̇" in env.check(msg(12.0, 2.0, 1.3), None)
    assert env.check(msg(12.0, 2.0, 1.25), None) == ""
    assert "before" in env.check(msg(9.0, 0.0), None)
    assert "outside" in env.check(msg(12.0, 12.0 + 1e9), None)
    # Against our own ξ: at most 2 (offsets) + 1.25·2 + 0.5 = 5 s apart.
    own = GammaMessage(2, 0, 0, 12.0, 3.0, 1.0)
    assert env.check(msg(12.0, -1.9), own) == ""
    assert "from ours" in env.check(msg(12.0, -2.4), own)
    with pytest.raises(ValueError, match="gamma_dot_min"):
        GammaEnvelope(1.5, 2.0, 0.0, 0.0, 0.0)


def test_envelope_never_rejects_the_law_itself():
    """Three agents with different γ(0), an offset schedule changed on line, γ̇ saturating
    at its bounds (2.16): every report stays inside the envelope."""
    clock = _Clock(0.0)
    limits = GammaLimits(0.2, 1.25, 0.5)
    law = CoordinationLaw(CoordinationGains(3.0, 5.0, 5.0), limits)
    gamma0 = [0.0, -1.5, 2.0]
    schedule = OffsetSchedule((0.0, 4.0), (0.0, 3.0))
    env = GammaEnvelope.for_fleet(limits, 0.0, gamma0, [0.0, 3.0], slack_s=0.1)
    trs = [GammaTransport(k + 1, clock.now, envelope=env, max_rate_hz=100.0).open()
           for k in range(3)]
    try:
        for k, tr in enumerate(trs):
            tr.set_peers({j + 1: o.address for j, o in enumerate(trs) if j != k})
        coords = [ConsensusCoordinator(law, trs[0]), ConsensusCoordinator(law, trs[1]),
                  ConsensusCoordinator(law, trs[2], schedule=schedule)]
        for c, g0 in zip(coords, gamma0, strict=True):
            c.start(0.0, g0)
        for step in range(1, 501):
            clock.t = step * 0.02
            for c in coords:
                c.update(clock.t)
        for tr in trs:
            s = tr.stats
            assert s.implausible == 0 and s.accepted >= 2 * 490, s
        gd = [rec.gamma_dot for c in coords for rec in c.history]
        assert max(gd) == pytest.approx(1.25) and min(gd) < 0.9  # the bounds were used
    finally:
        for tr in trs:
            tr.close()


# --- hub -----------------------------------------------------------------------------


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
