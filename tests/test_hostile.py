"""A hostile neighbour on the same machine, and the probes of issue 15 it ran (loopback only).

Against a mock PX4 (`sitl_mock`) and the bridge's own sockets, each probe bounded in count
and time:

- forged LOCAL_POSITION_NED stream and forged HEARTBEAT from another local process:
  the link hears only its vehicle's address, nothing moves;
- 1-byte datagrams to the link's port: nothing is ever sent back to their sender;
- a second bind of the link's port fails while the link holds it;
- a junk flood (3·10⁴ datagrams/s per port) from another process, and one that appears to
  come from the vehicle's own address: the control cycle keeps its deadline, the flood is
  counted;
- with signing on both ends an unsigned HEARTBEAT (or a 200 Hz flood of them) changes
  nothing; `sim --signing-key` and `fly --signing-key` fly together from the CLI;
- γ from a fake vehicle id with lead ±1e9, and an impostor of vehicle 2 with a high
  sequence number: rejected and counted as spoofed, the law unaffected, vehicle 2 still
  heard; lost counts only what never arrived;
- the real PX4 SITL (one `px4_sitl.Px4Fleet` vehicle): the link hears only PX4 (a forged
  position stream, a second bind), and whether PX4 honours SETUP_SIGNING.

The flood senders run in child processes (a neighbour does not share our interpreter).
"""

from __future__ import annotations

import errno
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_link import MISSION_ORIGIN, FakeVehicle

from coordination.coordinator import FLIGHT_GAINS, ConsensusCoordinator
from coordination.law import CoordinationLaw, GammaLimits
from coordination.transport import GammaCodec, GammaMessage, GammaTransport
from offboard.clock import MonotonicClock
from offboard.frames import GeodeticPoint
from offboard.link import Px4Mode, VehicleLink
from sitl_mock.endpoint import PortPlan
from sitl_mock.estimate import IDEAL
from sitl_mock.fleet import DEFAULT_ORIGIN, Fleet, FleetConfig

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = GeodeticPoint(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)
FLOOD_HZ = 30_000.0  # junk datagrams per second per port (issue 15)
COM_OF_LOSS_T = 1.0  # PX4's offboard-loss timeout (s): a longer setpoint gap is a failsafe
FLOODER = ROOT / "bench" / "junk_flood.py"  # one bounded junk sender, for bench and tests


class Flood:
    """A child process sending `bench/junk_flood.py`'s junk (no valid frame, 255 bytes) to
    `ports` at `rate_hz` each for `seconds`, from its own socket or from socket `fd`."""

    def __init__(self, ports, seconds: float, rate_hz: float = FLOOD_HZ,
                 fd: int | None = None) -> None:
        args = [sys.executable, str(FLOODER), ",".join(map(str, ports)), str(rate_hz),
                str(seconds)]
        if fd is not None:
            args += ["--fd", str(fd)]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True,
                                     pass_fds=() if fd is None else (fd,))
        assert self.proc.stdout.readline().strip() == "go"

    def result(self) -> tuple[int, float]:
        """(datagrams sent, seconds) once it is done."""
        out, _ = self.proc.communicate(timeout=60)
        sent, seconds = out.split()
        return int(sent), float(seconds)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()


@pytest.fixture
def mock_vehicle():
    """A one-vehicle mock PX4 and a connected udpin link (PX4 SITL's way round). The
    vehicle reports its true state (estimate IDEAL): the probes judge what a forged or
    hostile frame moved to centimetres, which EKF2-like estimate error would blur."""
    made = []

    def make():
        ports = PortPlan.random_free(1)
        fleet = Fleet(FleetConfig(n_vehicles=1, ports=ports, estimate=IDEAL))
        link = VehicleLink(fleet.urls()[0], mission_origin=ORIGIN, target_system=1)
        link.open()
        fleet.start()
        made.append((fleet, link))
        link.connect(10.0, background=False)
        return fleet, link

    yield make
    for fleet, link in made:
        link.close()
        fleet.stop()


def _attacker() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def _serve(link: VehicleLink, seconds: float, each=None) -> list[tuple[float, object]]:
    """Poll `link` at 50 Hz for `seconds`: [(cycle start, state)]; `each(k)` runs first."""
    clock = MonotonicClock()
    out, t_next, k = [], clock.now(), 0
    t_end = t_next + seconds
    while clock.now() < t_end:
        if each is not None:
            each(k)
        link.poll()
        out.append((clock.now(), link.state()))
        t_next += 0.02
        clock.sleep_until(t_next)
        k += 1
    return out


# ---------------------------------------------------------------------------- the link
def test_forged_position_stream_from_another_process_moves_nothing(mock_vehicle):
    fleet, link = mock_vehicle()
    true_ned = link.state().p_ned.copy()
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the vehicle's ids
    attacker = _attacker()
    port = link.local_address[1]

    def forge(k: int) -> None:  # 200 Hz: four frames a cycle, 10 m north of the truth
        for _ in range(4):
            frame = forger.local_position_ned_encode(k, true_ned[0] + 10.0, true_ned[1],
                                                     true_ned[2], 0.0, 0.0, 0.0).pack(forger)
            forger.seq = (forger.seq + 1) & 0xFF
            attacker.sendto(frame, ("127.0.0.1", port))

    try:
        seen = _serve(link, 1.5, forge)
    finally:
        attacker.close()
    north = np.array([st.p_ned[0] for _, st in seen])
    assert np.abs(north - true_ned[0]).max() < 0.05, north.max()  # on the ground, unmoved
    assert link.stats().rx_messages > 0 and not seen[-1][1].lost


def test_forged_heartbeat_cannot_change_the_vehicle_s_mode_or_arm_it(mock_vehicle):
    fleet, link = mock_vehicle()
    before = link.state()
    link.events()  # those of the connect
    forger = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    attacker = _attacker()
    loiter = Px4Mode.HOLD.value[0] << 16 | Px4Mode.HOLD.value[1] << 24
    land = Px4Mode.LAND.value[0] << 16 | Px4Mode.LAND.value[1] << 24

    def forge(k: int) -> None:  # armed, alternating LOITER / LAND, 200 Hz
        for j in range(4):
            frame = forger.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                loiter if (k + j) % 2 else land, mavlink.MAV_STATE_ACTIVE).pack(forger)
            forger.seq = (forger.seq + 1) & 0xFF
            attacker.sendto(frame, ("127.0.0.1", link.local_address[1]))

    try:
        seen = _serve(link, 1.5, forge)
    finally:
        attacker.close()
    assert not any(st.armed for _, st in seen)
    assert {st.mode for _, st in seen} == {before.mode}
    assert [e.kind for e in link.events() if e.kind in ("armed", "mode")] == []


def test_junk_datagrams_get_nothing_back(mock_vehicle):
    """pymavlink's udpin adds every sender to its clients and copies all output to them: a
    1-byte datagram was enough to receive the bridge's setpoints."""
    fleet, link = mock_vehicle()
    attacker = _attacker()
    received = []

    def probe(k: int) -> None:
        attacker.sendto(b"\x00", ("127.0.0.1", link.local_address[1]))
        link.send_rates_thrust(np.zeros(3), 0.0)  # disarmed: the mock ignores it
        try:
            while True:
                received.append(attacker.recv(4096))
        except (BlockingIOError, ConnectionRefusedError):
            pass

    try:
        _serve(link, 1.0, probe)
    finally:
        attacker.close()
    assert received == []
    assert link.stats().tx_setpoints >= 40  # the vehicle got them all along


def test_second_bind_of_the_link_port_fails_while_the_link_holds_it(mock_vehicle):
    fleet, link = mock_vehicle()
    for option in (socket.SO_REUSEADDR, socket.SO_REUSEPORT):
        thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        thief.setsockopt(socket.SOL_SOCKET, option, 1)  # what pymavlink's udpin sets
        try:
            with pytest.raises(OSError) as err:
                thief.bind(link.local_address)
            assert err.value.errno == errno.EADDRINUSE
        finally:
            thief.close()
    seen = _serve(link, 0.5)
    assert seen[-1][1].position_age(seen[-1][0]) < 0.2  # the link still hears its vehicle


def _flood_and_serve(link: VehicleLink, flood_kw: dict, seconds: float = 2.0):
    flood = Flood([link.local_address[1]], seconds, **flood_kw)
    try:
        seen = _serve(link, seconds)
        sent, took = flood.result()
    finally:
        flood.kill()
    # The deadline: a cycle every 20 ms (half of them would do on a loaded machine).
    assert len(seen) >= 0.5 * seconds * 50, (len(seen), sent / took)
    gaps = np.diff([t for t, _ in seen])
    ages = np.array([st.position_age(t) for t, st in seen])
    return sent / took, gaps, ages


def test_junk_flood_from_another_process_does_not_reach_the_loop(mock_vehicle):
    fleet, link = mock_vehicle()
    s0 = link.stats()
    rate, gaps, ages = _flood_and_serve(link, {})
    assert gaps.max() < COM_OF_LOSS_T / 2, (gaps.max(), rate)
    assert ages.max() < 0.5, (ages.max(), rate)  # the agent's telemetry timeout
    # The link is locked onto its vehicle: the kernel turned the flood away.
    s1 = link.stats()
    reached = (s1.rx_bad - s0.rx_bad) + (s1.rx_foreign_source - s0.rx_foreign_source)
    assert reached <= 10, (reached, rate)


def test_junk_flood_from_the_vehicle_s_own_address_is_bounded_per_poll(mock_vehicle):
    """The worst case: junk that carries the vehicle's source address (an attacker who can
    forge it; here a child process sending through the mock's own socket). Every poll's
    receive work is bounded, so the cycle keeps its deadline; the excess waits or is
    dropped by the kernel, and both are counted."""
    fleet, link = mock_vehicle()
    s0 = link.stats()
    fd = fleet.endpoints[0].api.sock.fileno()
    rate, gaps, ages = _flood_and_serve(link, {"fd": fd})
    assert gaps.max() < COM_OF_LOSS_T / 2, (gaps.max(), rate)
    s1 = link.stats()
    assert s1.rx_bad - s0.rx_bad > 1000, rate  # it did reach the loop, and was counted
    # What one poll did not read waited for the next (budget spent) or overflowed the socket's
    # buffer between polls (the kernel dropped it): which of the two depends on how fast this
    # machine parses junk against how fast the flood fills the buffer; both are counted.
    waited = s1.rx_budget_spent - s0.rx_budget_spent
    dropped = s1.rx_overflow - s0.rx_overflow
    assert waited + dropped > 0, (waited, dropped, rate)


# ---------------------------------------------------------------------------- signing
def test_signed_link_ignores_unsigned_heartbeats_even_from_the_vehicle_s_address():
    """PX4 used to exempt HEARTBEAT from signing; a 200 Hz flood of unsigned heartbeats
    saying LOITER aborted every agent although both ends signed. Here they come from the
    vehicle's own socket: counted, and nothing changes."""
    key = bytes(range(32))
    with FakeVehicle(key=key) as peer:
        link = VehicleLink(f"udpout://127.0.0.1:{peer.port}", mission_origin=MISSION_ORIGIN,
                           signing_key=key, ack_timeout_s=0.1)
        with link.connect(3.0, background=False):
            plain = mavlink.MAVLink(None, srcSystem=peer.sysid, srcComponent=1)
            loiter = Px4Mode.HOLD.value[0] << 16 | Px4Mode.HOLD.value[1] << 24
            link.poll()
            before = link.state()
            assert before.mode is Px4Mode.HOLD and not before.armed
            peer.custom_mode = Px4Mode.OFFBOARD.value[0] << 16  # the real vehicle: OFFBOARD
            time.sleep(0.2)
            link.poll()
            assert link.state().mode is Px4Mode.OFFBOARD

            def forge(k: int) -> None:
                for _ in range(4):
                    frame = plain.heartbeat_encode(
                        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, loiter,
                        mavlink.MAV_STATE_ACTIVE).pack(plain)
                    plain.seq = (plain.seq + 1) & 0xFF
                    peer.sock.sendto(frame, peer.out.addr)

            s0 = link.stats()
            seen = _serve(link, 1.0, forge)
            assert {st.mode for _, st in seen} == {Px4Mode.OFFBOARD}
            assert link.stats().rx_unsigned - s0.rx_unsigned >= 150


def test_keys_come_from_private_files_only(tmp_path):
    from sitl_mock.keyfile import KeyFileError, SigningKeys, key_option, read_key_file

    key = os.urandom(32)
    path = tmp_path / "mission.key"
    path.write_text(key.hex() + "\n")
    path.chmod(0o600)
    assert read_key_file(path) == key
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    raw.chmod(0o400)
    assert read_key_file(raw) == key
    path.chmod(0o644)
    with pytest.raises(KeyFileError, match=r"mission\.key.*0644.*chmod 600"):
        read_key_file(path)
    path.chmod(0o600)
    short = tmp_path / "short.key"
    short.write_text("abcd")
    short.chmod(0o600)
    with pytest.raises(KeyFileError, match="64 hex digits"):
        read_key_file(short)
    keys = SigningKeys.from_options([key_option(str(path)), key_option(f"2:{raw}")])
    assert keys.for_vehicle(1) == key and keys.for_vehicle(2) == key
    with pytest.raises(ValueError, match="vehicle 2"):
        SigningKeys.from_options([(2, key), (2, os.urandom(32))])


def _lines_mission(n: int) -> str:
    """n vehicles abreast, 3 m apart east (where `coopmav sim --layout line:3` spawns them),
    each flying 5 m north in 5 s at 2 m."""
    lines = "\n".join(
        f"  - {{id: {k + 1}, path: {{kind: line, start: [{3.0 * k}, 0.0, 2.0], "
        f"goal: [{3.0 * k}, 5.0, 2.0], duration: 5.0}}}}" for k in range(n))
    return ("format: coopmav-paths\nname: lines\n"
            "origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}\n"
            f"separation: 1.0\norder: 5\nvehicles:\n{lines}\n")


class SimProcess:
    """`coopmav sim` (python -m sitl_mock) with n vehicles on free ports, in real time in a
    process of its own — as PX4 runs, on its own clock; `fly_args` connect to it. Its
    vehicles need no boot (`coopmav sim --boot 0`)."""

    def __init__(self, tmp_path: Path, n: int, *extra: str) -> None:
        self.plan = PortPlan.random_free(n)
        self.mission = tmp_path / "lines.yaml"
        self.mission.write_text(_lines_mission(n))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_mock", "--vehicles", str(n), "--no-gcs", "--layout",
             "line:3", "--api-bind-base", str(self.plan.api_bind_base), "--api-send-base",
             str(self.plan.api_send_base), "--boot", "0", *extra],
            cwd=ROOT, stdout=subprocess.PIPE,
            text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert "vehicle 0" in self.proc.stdout.readline()
        self.ports = [self.plan.api_send(i) for i in range(n)]

    def fly_args(self, out: Path, *extra: str) -> list[str]:
        args = ["fly", str(self.mission), "--tlog-port", "0", "--no-live", "--hold", "0.5",
                "--connect-timeout", "10", "--out", str(out), *extra]
        for port in self.ports:
            args += ["--connect", f"udpin://127.0.0.1:{port}"]
        return args

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)
        self.proc.stdout.close()


@pytest.mark.slow
def test_three_vehicle_flight_under_a_junk_flood_at_every_link_port(tmp_path):
    """The issue's probe: `coopmav fly --connect` ×3 against `coopmav sim`, junk at every
    link port from before the connect to the landing → all three vehicles in FAILSAFE, a
    3.5 s gap in the cycle log against COM_OF_LOSS_T = 1 s. Now they all arrive and no
    setpoint gap comes near PX4's offboard-loss timeout."""
    from groundstation.cli import main
    from groundstation.report import load_vehicle

    sim = SimProcess(tmp_path, 3)
    flood = Flood(sim.ports, seconds=40.0)  # the ports are PX4's: known before we bind
    try:
        code = main(sim.fly_args(tmp_path / "run"))
    finally:
        flood.kill()
        sim.close()
    assert code == 0
    for vid in (1, 2, 3):
        t = load_vehicle(tmp_path / "run", vid).cycles["t"]  # mission clock: real time
        assert np.diff(t).max() < COM_OF_LOSS_T / 2, (vid, np.diff(t).max())
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["vehicles_arrived"] == 3
    assert s["gamma_packets_spoofed"] == 0 and s["gamma_packets_rejected"] == 0
    assert set(s["gamma_links"]) == {"1", "2", "3"}


@pytest.mark.slow
def test_sim_and_fly_fly_signed_from_the_command_line(tmp_path):
    """`coopmav sim --signing-key` + `coopmav fly --signing-key`: both links signed (the
    mock refuses anything else), γ signed with the mission key."""
    from groundstation.cli import main

    key_file = tmp_path / "fleet.key"
    key_file.write_text(os.urandom(32).hex())
    key_file.chmod(0o600)
    sim = SimProcess(tmp_path, 2, "--signing-key", str(key_file))
    try:
        # Without the key the signed vehicles are never heard (the issue: no option): not in
        # 3 s, three periods of their 1 Hz heartbeat (signed, they connect at the first).
        assert main(sim.fly_args(tmp_path / "unsigned", "--connect-timeout", "3")) == 2
        assert main(sim.fly_args(tmp_path / "signed", "--signing-key", str(key_file))) == 0
    finally:
        sim.close()
    s = json.loads((tmp_path / "signed" / "summary.json").read_text())
    assert s["vehicles_arrived"] == 2
    assert s["gamma_packets_sent"] > 0 and s["gamma_packets_spoofed"] == 0
    assert s["gamma_packets_lost"] <= 0.01 * s["gamma_packets_sent"]


# ---------------------------------------------------------------------------- γ
class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


def _two_coordinated(clock: _Clock):
    """Vehicles 1 and 2, each other's only peer, with the flight gains and bounds (2.16)."""
    limits = GammaLimits(0.0, 1.25, 2.0)
    law = CoordinationLaw(FLIGHT_GAINS, limits)
    trs = [GammaTransport(k, clock.now).open() for k in (1, 2)]
    trs[0].set_peers([trs[1].address])
    trs[1].set_peers([trs[0].address])
    coords = [ConsensusCoordinator(law, tr) for tr in trs]
    for c in coords:
        c.start(0.0, 0.0)
    return trs, coords


@pytest.mark.parametrize("lead", [-1e9, 1e9])
def test_gamma_from_a_fake_vehicle_with_a_huge_lead_changes_nothing(lead):
    """A fake sysid with γ lead −1e9 delayed the mission 12.6 s; +1e9 drove γ̇ to 1.25."""
    clock = _Clock()
    trs, coords = _two_coordinated(clock)
    fake = GammaCodec(9)
    attacker = _attacker()
    try:
        seq = 0
        for step in range(1, 151):  # 3 s at 50 Hz
            clock.t = step * 0.02
            for tr in trs:
                attacker.sendto(fake.encode(GammaMessage(9, 0, seq, clock.t, clock.t + lead,
                                                         1.0)), tr.address)
            seq += 1
            for c in coords:
                c.update(clock.t)
        for c in coords:
            assert abs(c.state.gamma_dot[0] - 1.0) < 1e-6
            assert c.state.gamma[0] == pytest.approx(clock.t, abs=1e-6)
            assert 9 not in c.neighbour_ids
        assert all(tr.stats.spoofed >= 140 for tr in trs)
    finally:
        attacker.close()
        for tr in trs:
            tr.close()


def test_impostor_of_vehicle_2_with_a_high_sequence_does_not_lock_it_out():
    """Claiming sysid 2 with a sequence number 30000 ahead made every real report of
    vehicle 2 look out of order (625 of them): vehicle 1 lost its neighbour."""
    clock = _Clock()
    trs, coords = _two_coordinated(clock)
    attacker = _attacker()
    impostor = GammaCodec(2)
    try:
        for step in range(1, 101):
            clock.t = step * 0.02
            if step == 20:  # vehicle 2 has sent 19 reports (seq 0..18)
                seq = 19 + 30000
                attacker.sendto(impostor.encode(GammaMessage(2, 0, seq, clock.t, clock.t,
                                                             1.0)), trs[0].address)
            for c in coords:
                c.update(clock.t)
        assert 2 in coords[0].neighbour_ids
        s = trs[0].stats
        assert s.out_of_order == 0 and s.spoofed == 1
        assert s.peers[2].accepted >= 95
    finally:
        attacker.close()
        for tr in trs:
            tr.close()


def test_lost_counts_what_never_arrived_not_sent_minus_accepted():
    """With spoofs accepted, lost = sent − accepted stayed 0 while real reports were lost:
    30 % of vehicle 1's reports are dropped at vehicle 2 while an impostor fills in."""
    clock = _Clock()
    a = GammaTransport(1, clock.now).open()
    b = GammaTransport(2, clock.now, rx_drop_probability=0.3, seed=4).open()
    a.set_peers([b.address])
    b.set_peers([a.address])
    attacker = _attacker()
    impostor = GammaCodec(1)
    try:
        for step in range(1, 501):
            clock.t = step * 0.02
            a.send(clock.t, 1.0)
            attacker.sendto(impostor.encode(GammaMessage(1, 0, 0, clock.t, clock.t, 1.0)),
                            b.address)
            b.poll()
        s = b.stats
        assert s.spoofed + s.dropped_injected > 0
        # Lost is what b never got from a: its injected drops, give or take the last one.
        assert abs(s.lost - round(0.3 * a.stats.sent)) <= 3 * math.sqrt(0.21 * 500)
        assert s.peers[1].lost == s.lost and s.peers[1].accepted == s.accepted
    finally:
        attacker.close()
        a.close()
        b.close()


# ---------------------------------------------------------------------------- real PX4
# One vehicle of a `px4_sitl.Px4Fleet`: sysid 1, its offboard link on udpin 14540.
PX4_SYSID = 1
PX4_PORT = 14540

# Run inside the network namespace: listen where the vehicle sends (PX4_PORT), note whether
# its frames are signed, provision a key with SETUP_SIGNING (src/modules/mavlink/
# mavlink_sign_control.cpp handles it where PX4 has signing), then look again and ask for a
# message unsigned. Prints JSON.
SETUP_SIGNING_PROBE = r"""
import json, socket, sys, time
from pymavlink.dialects.v20 import common as mavlink
port, sysid, key = int(sys.argv[1]), int(sys.argv[2]), bytes.fromhex(sys.argv[3])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", port))
s.settimeout(0.2)
mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)

def listen(seconds):
    out, src, end = [], None, time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, src = s.recvfrom(65535)
        except TimeoutError:
            continue
        out.append(data)
    return out, src

def signed(datagrams):
    v2 = [d for d in datagrams if d and d[0] == 0xFD]
    return [sum(bool(d[2] & 1) for d in v2), len(v2)]

before, src = listen(3.0)
result = {"before": signed(before)}
if src is not None:
    stamp = int((time.time() - 1420070400) * 1e5)
    for _ in range(3):
        s.sendto(mavlink.MAVLink_setup_signing_message(sysid, 1, list(key), stamp).pack(mav),
                 src)
        mav.seq = (mav.seq + 1) & 0xFF
        time.sleep(0.1)
    after, _ = listen(3.0)
    result["after"] = signed(after)
    s.sendto(mavlink.MAVLink_command_long_message(sysid, 1, 512, 0, 148, 0, 0, 0, 0, 0,
                                                  0).pack(mav), src)
    answers, _ = listen(1.5)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    types = {m.get_type() for d in answers for m in parser.parse_buffer(d) or ()}
    result["unsigned_request_answered"] = bool({"COMMAND_ACK", "AUTOPILOT_VERSION"} & types)
print(json.dumps(result))
"""


# Run inside the namespace: a coopmav link to the vehicle, a forged LOCAL_POSITION_NED stream
# 10 m north from another socket, and a second bind of the link's port. Prints JSON.
LINK_PROBE = r"""
import errno, json, socket, sys, time
from pymavlink.dialects.v20 import common as mavlink
from offboard.link import VehicleLink
port, sysid = int(sys.argv[1]), int(sys.argv[2])
link = VehicleLink(f"udpin://127.0.0.1:{port}", target_system=sysid, mission_origin=None)
link.connect(30.0, background=False)
north0 = float(link.state().p_ned[0])
thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
thief.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
try:
    thief.bind(("127.0.0.1", port))
    second_bind = "bound"
except OSError as exc:
    second_bind = errno.errorcode.get(exc.errno, str(exc.errno))
forger = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
attacker.bind(("127.0.0.1", 0))
worst, t_end = 0.0, time.monotonic() + 2.0
while time.monotonic() < t_end:
    for _ in range(4):
        attacker.sendto(forger.local_position_ned_encode(0, north0 + 10.0, 0.0, 0.0, 0.0, 0.0,
                                                         0.0).pack(forger), ("127.0.0.1", port))
    link.poll()
    worst = max(worst, abs(float(link.state().p_ned[0]) - north0))
    time.sleep(0.02)
st = link.state()
print(json.dumps({"sysid": st.sysid, "params": dict(link.params), "second_bind": second_bind,
                  "north_moved_m": worst, "position_age_s": st.position_age(link.clock.now()),
                  "lost": st.lost}))
link.close()
"""


@pytest.fixture(scope="module")
def px4_instance(tmp_path_factory):
    """One PX4 SITL vehicle (`px4_sitl.Px4Fleet`: its own network namespace and /tmp, the
    machine's one fleet); yields run(code, *args) → stdout of `python -c code args` run
    inside its namespace (the repository on PYTHONPATH)."""
    from px4_sitl import Px4Fleet, locate_launcher, unavailable_reason

    why = unavailable_reason()
    if why is not None:
        pytest.skip(why)

    with Px4Fleet(locate_launcher(), [(0.0, 0.0)], tmp_path_factory.mktemp("px4-logs")) as fleet:
        def run(code: str, *args: str) -> str:
            proc = subprocess.run(fleet.exec([sys.executable, "-c", code, *args]),
                                  capture_output=True, text=True, timeout=120,
                                  env=fleet.client_env())
            assert proc.returncode == 0, proc.stderr
            return proc.stdout

        yield run


@pytest.mark.slow
@pytest.mark.px4
def test_px4_sitl_link_hears_only_px4(px4_instance):
    """Against the real PX4: the link locks onto PX4's address, a forged position stream
    from another local socket moves nothing, and its port cannot be bound a second time."""
    r = json.loads(px4_instance(LINK_PROBE, str(PX4_PORT), str(PX4_SYSID)))
    assert r["sysid"] == PX4_SYSID and r["params"]["COM_OF_LOSS_T"] > 0, r
    assert r["second_bind"] == "EADDRINUSE", r
    assert r["north_moved_m"] < 1.0, r  # EKF2 noise on the ground, not the forged 10 m
    assert r["position_age_s"] < 0.5 and not r["lost"], r


@pytest.mark.slow
@pytest.mark.px4
def test_px4_sitl_setup_signing(px4_instance):
    """Whether the real PX4 SITL honours SETUP_SIGNING, the message coopmav's key files pair
    with (README, Signing). The bundled build (PX4 main of July 2025) predates PX4's
    signing support (src/modules/mavlink/mavlink_sign_control.cpp, PX4 pull request
    #25284): then it keeps sending unsigned and obeys unsigned requests, and this test says
    so and skips; a build with signing must start signing and refuse unsigned requests."""
    result = json.loads(px4_instance(SETUP_SIGNING_PROBE, str(PX4_PORT),
                                     str(PX4_SYSID), os.urandom(32).hex()))
    signed_before, total_before = result["before"]
    assert total_before > 50 and signed_before == 0, result  # PX4 unsigned before any key
    signed_after, total_after = result["after"]
    if signed_after == 0:
        assert result["unsigned_request_answered"], result
        pytest.skip(f"this PX4 SITL build ignores SETUP_SIGNING: 0 of {total_after} frames "
                    "signed after it, unsigned requests still answered (it predates "
                    "src/modules/mavlink/mavlink_sign_control.cpp); coopmav's signing is "
                    "tested against sitl_mock")
    assert signed_after == total_after, result
    assert not result["unsigned_request_answered"], result
