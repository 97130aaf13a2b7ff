"""Hostile input to the mock's MAVLink endpoint: garbage is counted and dropped, never fatal."""

import math
import random
import socket
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.dynamics import QuadrotorParams
from sitl_mock.endpoint import API_RATES_HZ, HOST, VECTOR_STREAMS, PortPlan
from sitl_mock.estimate import IDEAL
from sitl_mock.fleet import Fleet, FleetConfig

N_DATAGRAMS = 10_000


def _valid_frames(sysid=1):
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    msgs = [
        mav.command_long_encode(sysid, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0),
        mav.set_attitude_target_encode(0, sysid, 1, 128, [1, 0, 0, 0], 0.1, 0.0, 0.0, 0.5),
        mav.param_set_encode(sysid, 1, b"MPC_THR_HOVER", 0.5, 9),
        mav.ping_encode(1, 2, 0, 0),
        mav.heartbeat_encode(6, 8, 0, 0, 0),
    ]
    return [m.pack(mav) for m in msgs]


def _hostile_datagrams(rng: random.Random, n: int):
    """Random bytes, truncated / bit-flipped / glued valid frames, and a few intact ones.

    Returns the datagrams, how many are intact frames, and how many are a truncated frame
    glued to an intact one (the decoder may or may not resynchronise on those)."""
    frames = _valid_frames()
    out, n_valid, n_glued = [], 0, 0
    for k in range(n):
        kind = k % 5
        frame = rng.choice(frames)
        if kind == 0:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300)))
        elif kind == 1:
            data = frame[: rng.randrange(0, len(frame))]
        elif kind == 2:
            b = bytearray(frame)
            b[rng.randrange(1, len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif kind == 3:
            data = bytes([0xFD]) + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 40)))
        elif k % 50 == 4:
            data = frame
            n_valid += 1
        else:
            data = frame[: len(frame) // 2] + frame
            n_glued += 1
        out.append(data)
    return out, n_valid, n_glued


def test_decoder_counts_every_bad_datagram_and_recovers():
    fleet = Fleet(FleetConfig())
    link = fleet.endpoints[0].api
    datagrams, n_valid, n_glued = _hostile_datagrams(random.Random(1), N_DATAGRAMS)
    good = 0
    for data in datagrams:
        good += len(link.decode_datagram(data))
        assert len(link.decode_datagram(_valid_frames()[3])) == 1   # parser state never leaks
    c = link.counters
    assert c.datagrams == 2 * N_DATAGRAMS
    assert good == c.messages - N_DATAGRAMS
    assert n_valid <= good <= n_valid + n_glued
    assert c.dropped >= N_DATAGRAMS - n_valid   # every other datagram left a count


def test_valid_but_absurd_messages_never_reach_the_physics():
    fleet = Fleet(FleetConfig())
    ep, link = fleet.endpoints[0], fleet.endpoints[0].api
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    nan, inf = math.nan, math.inf
    msgs = [
        mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], nan, 0, 0, 0.5),
        mav.set_attitude_target_encode(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, nan),
        mav.set_attitude_target_encode(0, 1, 1, 0, [nan, 0, 0, 0], 0, 0, 0, 0.5),
        mav.set_position_target_local_ned_encode(0, 1, 1, 1, 0, inf, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                 0),
        mav.command_long_encode(1, 1, 511, 0, nan, nan, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 512, 0, 1e30, 0, 0, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 176, 0, nan, inf, -inf, 0, 0, 0, 0),
        mav.command_long_encode(1, 1, 400, 0, nan, nan, nan, nan, nan, nan, nan),
        mav.param_set_encode(1, 1, b"MPC_THR_HOVER", nan, 9),
        mav.param_set_encode(1, 1, b"SIH_MASS", -5.0, 9),
        mav.param_set_encode(1, 1, b"NOT_A_PARAM", 1.0, 9),
        mav.param_request_read_encode(1, 1, b"", 10_000),
        mav.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),   # another vehicle
    ]
    for m in msgs:
        for decoded in link.decode_datagram(m.pack(mav)):
            ep.handle(link, decoded, fleet.frame())
    for _ in range(250):
        fleet.tick()
    assert np.isfinite(fleet.sim.p_ned).all() and np.isfinite(fleet.sim.R_ned_frd).all()
    assert not fleet.commanders[0].armed
    assert fleet.commanders[0].params["MPC_THR_HOVER"] == 0.5
    assert link.counters.rejected_setpoints == 4 and link.counters.wrong_target == 1


def test_ten_thousand_hostile_datagrams_over_udp():
    plan = PortPlan.random_free(1)
    fleet = Fleet(FleetConfig(ports=plan, speed_factor=4.0))
    datagrams, n_valid, _ = _hostile_datagrams(random.Random(2), N_DATAGRAMS)
    with fleet, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.bind((HOST, 0))
        link = fleet.endpoints[0].api
        target = (HOST, link.bind_port)
        for start in range(0, N_DATAGRAMS, 100):
            for data in datagrams[start:start + 100]:
                sender.sendto(data, target)
            deadline = time.monotonic() + 10.0
            while link.counters.datagrams < start + 100:   # keep within the socket buffer
                assert time.monotonic() < deadline and fleet.error is None
                time.sleep(0.001)
        # It still answers. Telemetry follows us too and has filled our receive buffer
        # meanwhile (the kernel drops what does not fit, maybe the answer): drain, then
        # ask every 0.5 s until a PING answer is among what arrives.
        sender.setblocking(False)
        while True:
            try:
                sender.recvfrom(65535)
            except BlockingIOError:
                break
        sender.settimeout(0.05)
        mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        ping = mav.ping_encode(5, 99, 0, 0).pack(mav)
        deadline, next_ping, answered = time.monotonic() + 20.0, 0.0, False
        while not answered:
            assert time.monotonic() < deadline, "no PING answer"
            if time.monotonic() >= next_ping:
                sender.sendto(ping, target)
                next_ping = time.monotonic() + 0.5
            try:
                data, _ = sender.recvfrom(65535)
            except TimeoutError:
                continue
            answered = any(m.get_type() == "PING" and m.seq == 99
                           for m in mavlink.MAVLink(None).parse_buffer(data) or [])
    assert fleet.error is None
    c = link.counters
    assert c.handler_errors == 0, c.last_error
    assert c.datagrams >= N_DATAGRAMS + 1
    assert c.dropped >= N_DATAGRAMS - n_valid


def test_fast_framing_is_byte_identical_to_pymavlink():
    """Every telemetry message, framed by the endpoint's fast paths (scalar and fleet-wide
    vectorised), equals pymavlink's own pack of the same values."""
    fleet = Fleet(FleetConfig(n_vehicles=3, physics=QuadrotorParams(noise_p_m=0.3,
                                                                    noise_att_rad=0.1)))
    fleet.commanders[1].command(400, (1.0,), 0.0)
    fleet.commanders[1].command(22, (0.0,) * 7, 0.0)
    for _ in range(300):
        fleet.tick()
    frame = fleet.frame()
    names = set(API_RATES_HZ) | {"AUTOPILOT_VERSION"}
    assert names == set(VECTOR_STREAMS) | set(fleet.endpoints[0]._builders)
    for ep in fleet.endpoints:
        ep._use_frame(frame)
        ours, theirs = ep.api, mavlink.MAVLink(None, srcSystem=ep.sysid, srcComponent=1)
        for name in sorted(names):
            if name in VECTOR_STREAMS:
                msg = VECTOR_STREAMS[name][0](*frame.message_args(name, ep.commander.instance))
            else:
                cls, args = ep._builders[name]()
                msg = cls(*args)
            theirs.seq = ours.mav.seq
            expected = msg.pack(theirs)
            ours._out.clear()
            ep._queue_stream(ours, name)
            assert bytes(ours._out) == expected, name
            assert ours.decode_datagram(expected)[0].get_type() == name


def test_vectorised_fields_match_the_states():
    fleet = Fleet(FleetConfig(n_vehicles=2, layout="line:10", estimate=IDEAL))  # exact fields
    fleet.commanders[1].command(400, (1.0,), 0.0)
    fleet.commanders[1].command(22, (0.0,) * 7, 0.0)
    for _ in range(500):
        fleet.tick()
    frame = fleet.frame()
    lpn = mavlink.MAVLink_local_position_ned_message(*frame.message_args("LOCAL_POSITION_NED", 1))
    np.testing.assert_allclose([lpn.x, lpn.y, lpn.z], fleet.sim.p_ned[1] - fleet.spawn_ned[1],
                               atol=1e-5)
    gpi = mavlink.MAVLink_global_position_int_message(
        *frame.message_args("GLOBAL_POSITION_INT", 1))
    assert gpi.relative_alt == round(-fleet.sim.p_ned[1, 2] * 1000)
    assert gpi.time_boot_ms == int(fleet.t_s * 1000)
