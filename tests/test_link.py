"""VehicleLink against a tiny scripted MAVLink 2 peer on loopback (ephemeral ports).

The peer (`FakeVehicle`) speaks raw MAVLink through pymavlink's generated dialect (no
mavutil) and behaves as PX4 does: HEARTBEAT from component 1 with custom_mode = main << 16 |
sub << 24 (``src/modules/commander/px4_custom_mode.h``, ``src/modules/mavlink/streams/
HEARTBEAT.hpp``), COMMAND_ACK to the requester, PARAM_VALUE by name, replies to the last
peer heard from (``src/modules/mavlink/mavlink_receiver.cpp``). Each test scripts the
answers it needs (NACKs, silence, IN_PROGRESS) and checks what the link put on the wire.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import all as mavlink

from offboard import frames
from offboard.clock import ManualClock, MonotonicClock, ScaledClock
from offboard.frames import GeodeticPoint
from offboard.link import (
    DEFAULT_QUIET_STREAMS,
    RATES_THRUST_TYPE_MASK,
    CommandRejected,
    CommandTimeout,
    ConnectTimeout,
    LandedState,
    Px4Mode,
    VehicleLink,
    decode_param_value,
    quiet_streams,
)

MISSION_ORIGIN = GeodeticPoint(47.397742, 8.545594, 488.0)


class _Out:
    """File-like sink for pymavlink: sends each packed frame to the last peer heard."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.addr: tuple[str, int] | None = None

    def write(self, buf: bytes) -> None:
        if self.addr is not None:
            self.sock.sendto(buf, self.addr)


class FakeVehicle:
    """Scripted PX4-like MAVLink peer bound to 127.0.0.1 on an ephemeral port.

    `results[cmd]` is a list of MAV_RESULTs (None = stay silent) consumed per received
    COMMAND_LONG, last entry repeated; unscripted commands are ACCEPTED. An accepted
    DO_SET_MODE / ARM changes the heartbeat like PX4.
    """

    def __init__(self, sysid: int = 1, *, origin: GeodeticPoint = MISSION_ORIGIN,
                 p_ned=(0.0, 0.0, 0.0), key: bytes | None = None,
                 hb_period: float = 0.05, send_to: tuple[str, int] | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.out = _Out(self.sock)
        self.out.addr = send_to
        self.mav = mavlink.MAVLink(self.out, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self.sysid = sysid
        self.origin = origin
        self.p_ned = np.asarray(p_ned, dtype=float)
        self.q_wxyz = (1.0, 0.0, 0.0, 0.0)  # the attitude it reports (FRD to NED)
        self.hb_period = hb_period
        self.heartbeats = True
        self.telemetry = True
        self.custom_mode = Px4Mode.HOLD.value[1] << 24 | Px4Mode.HOLD.value[0] << 16
        self.armed = False
        # Set: a SYS_STATUS with each heartbeat, these MAV_SYS_STATUS_SENSOR bits unhealthy.
        self.unhealthy: int | None = None
        self.params = {"MPC_THR_HOVER": (0.42, mavlink.MAV_PARAM_TYPE_REAL32),
                       "THR_MDL_FAC": (0.0, mavlink.MAV_PARAM_TYPE_REAL32),
                       "COM_OF_LOSS_T": (1.0, mavlink.MAV_PARAM_TYPE_REAL32),
                       "COM_OBL_RC_ACT": (_int_as_float(4), mavlink.MAV_PARAM_TYPE_INT32)}
        self.results: dict[int, list[int | None]] = {}
        self.received: list = []
        self.bad = 0
        self.mode_refused_after_ack = False
        self.foreign_ack_first = False  # first an ACK (DENIED) meant for another client
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeVehicle:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def of_type(self, mtype: str) -> list:
        return [m for m in list(self.received) if m.get_type() == mtype]

    def _run(self) -> None:
        next_hb = 0.0
        next_pos = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.heartbeats and now >= next_hb:
                base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                        base, self.custom_mode, mavlink.MAV_STATE_STANDBY)
                present = 0x0300402F  # PX4 SITL's (SIH): gyro, accel, mag, baro, GPS, ...
                if self.unhealthy is not None:
                    self.mav.sys_status_send(present, present, (present & ~self.unhealthy)
                                             | mavlink.MAV_SYS_STATUS_PREARM_CHECK, 250,
                                             16200, -1, 100, 0, 0, 0, 0, 0, 0)
                next_hb = now + self.hb_period
            if self.telemetry and now >= next_pos:
                n, e, d = self.p_ned
                self.mav.local_position_ned_send(int(now * 1000) & 0xFFFFFFFF, n, e, d,
                                                 0.5, 0.0, -0.25)
                self.mav.attitude_quaternion_send(0, *self.q_wxyz, 0.1, 0.2, 0.3)
                self.mav.extended_sys_state_send(0, mavlink.MAV_LANDED_STATE_ON_GROUND)
                next_pos = now + 0.02
            try:
                data, addr = self.sock.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            self.out.addr = addr
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                msg.t_rx = time.monotonic()
                self.received.append(msg)
                self._answer(msg)

    def _answer(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG":
            script = self.results.get(msg.command, [mavlink.MAV_RESULT_ACCEPTED])
            result = script.pop(0) if len(script) > 1 else script[0]
            if result is None:
                return
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self._apply(msg)
            if self.foreign_ack_first:
                self.mav.command_ack_send(msg.command, mavlink.MAV_RESULT_DENIED, 0, 0, 99, 1)
            self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                      msg.get_srcComponent())
        elif mtype == "PARAM_REQUEST_READ":
            name = msg.param_id
            if name in self.params:
                value, ptype = self.params[name]
                self.mav.param_value_send(name.encode(), value, ptype, len(self.params), 0)

    def _apply(self, msg) -> None:
        if msg.command == mavlink.MAV_CMD_DO_SET_MODE and int(msg.param1) & 1:
            if not self.mode_refused_after_ack:
                self.custom_mode = int(msg.param2) << 16 | int(msg.param3) << 24
        elif msg.command == mavlink.MAV_CMD_NAV_LAND:
            self.custom_mode = Px4Mode.LAND.value[0] << 16 | Px4Mode.LAND.value[1] << 24
        elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = msg.param1 == 1.0
        elif msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            o = self.origin
            if int(msg.param1) == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                self.mav.gps_global_origin_send(round(o.lat_deg * 1e7), round(o.lon_deg * 1e7),
                                                round(o.alt_m * 1e3))


def _int_as_float(i: int) -> float:
    return struct.unpack("<f", struct.pack("<i", i))[0]


def _link(peer: FakeVehicle, **kw) -> VehicleLink:
    kw.setdefault("ack_timeout_s", 0.1)
    kw.setdefault("mission_origin", MISSION_ORIGIN)
    return VehicleLink(f"udpout://127.0.0.1:{peer.port}", **kw)


class _TickingClock(ManualClock):
    """Mission time that moves `step` s at every read: time passes as the code under test
    looks at it, whatever the machine's load does to its wall-clock pace."""

    def __init__(self, step: float) -> None:
        super().__init__()
        self.step = step

    def now(self) -> float:
        self.advance(self.step)
        return super().now()


def _until(predicate, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def _record_polls(link: VehicleLink) -> list[tuple[float, float, bool]]:
    """From now on, every `link.poll()` (its own thread's too) is recorded as (clock at
    its start, clock at its end, whether it emptied the socket: spent no receive budget)."""
    polls: list[tuple[float, float, bool]] = []
    poll = link.poll

    def recorded(timeout: float = 0.0) -> int:
        t_start, spent = link.clock.now(), link.stats().rx_budget_spent
        n = poll(timeout)
        polls.append((t_start, link.clock.now(), link.stats().rx_budget_spent == spent))
        return n

    link.poll = recorded  # type: ignore[method-assign]
    return polls


# ---------------------------------------------------------------------------- pure parts
@pytest.mark.parametrize("word, mode", [
    (0x00060000, Px4Mode.OFFBOARD), (0x00030000, Px4Mode.POSCTL),
    (0x03040000, Px4Mode.HOLD), (0x06040000, Px4Mode.LAND), (0x02040000, Px4Mode.TAKEOFF),
    (0x00070000, Px4Mode.STABILIZED), (0x0F040000, Px4Mode.UNKNOWN)])
def test_px4_custom_mode_words(word, mode):
    assert Px4Mode.from_custom_mode(word) is mode


def test_int_params_are_bit_cast():
    assert decode_param_value(_int_as_float(4), mavlink.MAV_PARAM_TYPE_INT32) == 4.0
    assert decode_param_value(_int_as_float(-7), mavlink.MAV_PARAM_TYPE_INT32) == -7.0
    assert decode_param_value(0.42, mavlink.MAV_PARAM_TYPE_REAL32) == pytest.approx(0.42)


def test_constructor_does_no_io_and_validates():
    link = VehicleLink("udpin://127.0.0.1:0")
    assert link.local_address is None  # nothing opened
    with pytest.raises(ValueError, match="telemetry_hz"):
        VehicleLink("udpin://127.0.0.1:0", telemetry_hz=10)
    with pytest.raises(ValueError, match="signing_key"):
        VehicleLink("udpin://127.0.0.1:0", signing_key=b"short")


# ---------------------------------------------------------------------------- connect
def test_no_heartbeat_times_out_naming_the_url():
    # On a clock that moves only as the link reads it, connect gives up once its clock
    # passed the timeout: not before, and a few reads later at most (opening, the deadline,
    # the last pass of its loop, ours: 4 today), however long a loaded machine takes over
    # each read.
    clock = _TickingClock(0.01)
    link = VehicleLink("udpin://127.0.0.1:0", clock=clock)
    t0 = clock.now()
    with pytest.raises(ConnectTimeout, match=r"udpin://127\.0\.0\.1:0.*heartbeat"):
        link.connect(timeout=0.3)
    waited = clock.now() - t0
    assert 0.3 <= waited <= 0.3 + 10 * clock.step, waited
    link.close()


def test_connect_identifies_autopilot_reads_params_origin_and_requests_streams():
    origin = frames.enu_to_geodetic([10.0, -4.0, 2.0], MISSION_ORIGIN)
    with FakeVehicle(sysid=3, origin=origin, p_ned=(1.0, 2.0, -3.0)) as peer:
        # A GCS on another component of the same system must not be taken for the autopilot.
        gcs = mavlink.MAVLink(peer.out, srcSystem=3, srcComponent=190)
        link = _link(peer)
        link.open()
        link.poll()  # our first heartbeat tells the peer where we are
        assert _until(lambda: peer.out.addr is not None)
        gcs.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        with link.connect(timeout=3.0):
            st = link.state()
            assert (st.sysid, st.compid, st.autopilot) == (3, 1, mavlink.MAV_AUTOPILOT_PX4)
            assert link.params["MPC_THR_HOVER"] == pytest.approx(0.42)
            assert link.params["COM_OBL_RC_ACT"] == 4.0
            intervals = {int(m.param1): m.param2 for m in peer.of_type("COMMAND_LONG")
                         if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
            for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                           mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
                assert 0 < intervals[msg_id] <= 1e6 / 50  # at least 50 Hz
            assert _until(lambda: link.state().landed_state is LandedState.ON_GROUND)
            st = link.state()
            assert st.mode is Px4Mode.HOLD and not st.armed and not st.lost
            assert st.origin_known
            # local NED (1, 2, -3) about an origin at ENU (10, -4, 2) → (12, -3, 5).
            np.testing.assert_allclose(st.p_enu, [12.0, -3.0, 5.0], atol=0.01)
            np.testing.assert_allclose(st.v_enu, [0.0, 0.5, 0.25])
            np.testing.assert_allclose(st.omega_flu, [0.1, -0.2, -0.3])  # FRD → FLU
            # identity q (FRD aligned with NED): FLU x = ENU y (north), FLU z = ENU −z... no:
            # FLU up is NED up, so R_enu_flu maps body-forward (north) to ENU y.
            np.testing.assert_allclose(st.R_enu_flu @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                                       atol=1e-12)
            np.testing.assert_allclose(st.R_enu_flu @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0],
                                       atol=1e-12)
            assert st.position_age(link.clock.now()) < 0.5


def test_two_vehicles_started_10_m_apart_come_out_10_m_apart():
    east = frames.enu_to_geodetic([10.0, 0.0, 0.0], MISSION_ORIGIN)
    with FakeVehicle(1) as a, FakeVehicle(2, origin=east) as b:
        with _link(a).connect(3.0) as la, _link(b).connect(3.0) as lb:
            # connect waits for heartbeat, parameters and origin; the first position may
            # come a stream period later (on a loaded machine, after connect returned).
            assert _until(lambda: np.isfinite(la.state().p_enu).all()
                          and np.isfinite(lb.state().p_enu).all(), 5.0)
            pa, pb = la.state().p_enu, lb.state().p_enu
            # GPS_GLOBAL_ORIGIN carries degE7: 1e-7° ≈ 1.1 cm of latitude.
            np.testing.assert_allclose(pb - pa, [10.0, 0.0, 0.0], atol=0.011)


def test_udpin_link_hears_a_vehicle_that_sends_first():
    link = VehicleLink("udpin://127.0.0.1:0", mission_origin=None, params=())
    link.open()
    with FakeVehicle(5, send_to=link.local_address, p_ned=(1.0, 0.0, -2.0)):
        with link.connect(3.0):
            assert link.state().sysid == 5
            np.testing.assert_allclose(link.state().p_enu, [0.0, 1.0, 2.0])


def test_udpin_link_locks_onto_the_first_autopilot_and_talks_to_it_only():
    """Two senders claim to be system 1: the first valid autopilot HEARTBEAT locks the link
    onto its address; the other is then refused by the kernel and never hears from us."""
    link = VehicleLink("udpin://127.0.0.1:0", mission_origin=None, params=(), retries=1,
                       ack_timeout_s=0.05)
    link.open()
    link.poll()  # nobody heard yet: our heartbeat goes nowhere
    assert link.stats().tx_unsent >= 1 and link.peer_address is None
    with FakeVehicle(1, send_to=link.local_address) as real:
        assert _until(lambda: link.poll() is not None and link.peer_address is not None)
        with FakeVehicle(1, send_to=link.local_address, p_ned=(9.0, 9.0, -9.0)) as twin:
            with link.connect(3.0):
                assert link.peer_address == ("127.0.0.1", real.port)
                time.sleep(0.3)
                np.testing.assert_allclose(link.state().p_ned, [0.0, 0.0, 0.0])
                link.send_rates_thrust(np.zeros(3), 0.5)
                assert _until(lambda: real.of_type("SET_ATTITUDE_TARGET"))
                assert twin.received == []
    link.close()


def test_tcp_link_reads_frames_split_anywhere_in_the_stream():
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    vmav = mavlink.MAVLink(None, srcSystem=4, srcComponent=1)
    hb = vmav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0x03040000,
                               mavlink.MAV_STATE_STANDBY).pack(vmav)
    pos = vmav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(vmav)
    stop = threading.Event()

    def vehicle() -> None:
        conn, _ = server.accept()
        with conn:
            stream = (b"\x00junk" + hb + pos) * 3
            while not stop.is_set():
                for cut in (5, 17, len(stream)):  # frames split across segments
                    try:
                        conn.sendall(stream[:cut])
                    except OSError:  # the link closed: done
                        return
                    stream = stream[cut:] + stream[:cut]
                    time.sleep(0.01)

    thread = threading.Thread(target=vehicle, daemon=True)
    thread.start()
    link = VehicleLink(f"tcp://127.0.0.1:{server.getsockname()[1]}", mission_origin=None,
                       params=(), retries=1, ack_timeout_s=0.05)
    try:
        with link.connect(3.0):
            assert link.state().sysid == 4 and link.state().mode is Px4Mode.HOLD
            assert _until(lambda: link.state().p_ned[2] == -3.0)
            assert link.stats().rx_bad > 0  # the junk between frames, counted
    finally:
        stop.set()
        thread.join(2.0)
        server.close()


# ---------------------------------------------------------------------------- setpoints
def test_setpoint_wire_format_and_our_heartbeat():
    clock = ScaledClock(10.0)  # 1 Hz heartbeats in clock time, 10 per real second
    with FakeVehicle(7) as peer, _link(peer, clock=clock).connect(3.0) as link:
        for k in range(3):
            link.send_rates_thrust(np.array([0.1, 0.2, 0.3]), 0.6 + 0.1 * k)
            time.sleep(0.01)
        assert _until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) == 3)
        sps = peer.of_type("SET_ATTITUDE_TARGET")
        for sp in sps:
            assert sp.type_mask == RATES_THRUST_TYPE_MASK == 128
            assert not sp.type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
            assert (sp.target_system, sp.target_component) == (7, 1)
            # FLU (0.1, 0.2, 0.3) is FRD (0.1, −0.2, −0.3): a left yaw is negative in FRD.
            np.testing.assert_allclose([sp.body_roll_rate, sp.body_pitch_rate,
                                        sp.body_yaw_rate], [0.1, -0.2, -0.3], rtol=1e-6)
        np.testing.assert_allclose([s.thrust for s in sps], [0.6, 0.7, 0.8], rtol=1e-6)
        boots = [s.time_boot_ms for s in sps]
        assert boots == sorted(boots) and boots[-1] > boots[0]
        assert _until(lambda: len(peer.of_type("HEARTBEAT")) >= 4, 1.5)
        hb = peer.of_type("HEARTBEAT")[0]
        assert hb.type == mavlink.MAV_TYPE_GCS  # PX4 sends STATUSTEXT only to a GCS
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_INVALID
        assert link.stats().tx_setpoints == 3


def test_non_finite_or_out_of_range_setpoints_never_reach_the_wire():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        with pytest.raises(ValueError, match="omega_flu"):
            link.send_rates_thrust(np.array([0.0, math.nan, 0.0]), 0.5)
        with pytest.raises(ValueError, match="thrust_norm"):
            link.send_rates_thrust(np.zeros(3), math.inf)
        with pytest.raises(ValueError, match="thrust_norm"):
            link.send_rates_thrust(np.zeros(3), 1.2)
        link.send_rates_thrust(np.zeros(3), 0.25)  # then a valid one: once it is there,
        assert _until(lambda: peer.of_type("SET_ATTITUDE_TARGET"))  # so would they be
        assert [m.thrust for m in peer.of_type("SET_ATTITUDE_TARGET")] == [0.25]


# ---------------------------------------------------------------------------- commands
def test_nack_raises_naming_command_and_result():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        peer.results[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [
            mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
        with pytest.raises(CommandRejected) as err:
            link.arm()
        assert err.value.command == "MAV_CMD_COMPONENT_ARM_DISARM"
        assert err.value.result == "MAV_RESULT_TEMPORARILY_REJECTED"
        assert "udpout://" in str(err.value)
        assert not link.state().armed


def test_acks_for_another_client_are_ignored():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        peer.foreign_ack_first = True
        link.arm()  # the DENIED addressed to system 99 must not fail our command
        assert _until(lambda: link.state().armed)


def test_lost_commands_are_resent_with_confirmation_and_mode_is_confirmed():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        peer.results[mavlink.MAV_CMD_DO_SET_MODE] = [None, None, mavlink.MAV_RESULT_ACCEPTED]
        link.set_mode(Px4Mode.OFFBOARD)
        sent = [m for m in peer.of_type("COMMAND_LONG")
                if m.command == mavlink.MAV_CMD_DO_SET_MODE]
        assert [m.confirmation for m in sent] == [0, 1, 2]
        assert all((m.param1, m.param2, m.param3) == (1.0, 6.0, 0.0) for m in sent)
        assert link.state().mode is Px4Mode.OFFBOARD
        link.hold()
        link.land()
        modes = [(m.param2, m.param3) for m in peer.of_type("COMMAND_LONG")
                 if m.command == mavlink.MAV_CMD_DO_SET_MODE][-2:]
        assert modes == [(4.0, 3.0), (4.0, 6.0)]
        assert link.state().mode is Px4Mode.LAND
        link.disarm(force=True)
        arm = [m for m in peer.of_type("COMMAND_LONG")
               if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM][-1]
        assert (arm.param1, arm.param2) == (0.0, 21196.0)


def test_takeoff_asks_for_an_amsl_altitude_above_the_vehicle_origin():
    origin = GeodeticPoint(47.0, 8.0, 500.0)
    with FakeVehicle(origin=origin) as peer, _link(peer, mission_origin=None).connect(3.0) as link:
        assert _until(lambda: link.vehicle_origin is not None)
        link.takeoff(2.5)
        (cmd,) = [m for m in peer.of_type("COMMAND_LONG")
                  if m.command == mavlink.MAV_CMD_NAV_TAKEOFF]
        assert cmd.param7 == pytest.approx(502.5, abs=1e-3)  # param7 is AMSL in PX4
        assert math.isnan(cmd.param4)  # yaw: keep current
        with pytest.raises(ValueError, match="height_m"):
            link.takeoff(-1.0)


def test_silent_vehicle_gives_command_timeout_after_retries():
    with FakeVehicle() as peer, _link(peer, retries=3, ack_timeout_s=0.05).connect(3.0) as link:
        peer.results[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [None]
        with pytest.raises(CommandTimeout, match="MAV_CMD_COMPONENT_ARM_DISARM after 3 tries"):
            link.arm()


def test_in_progress_ack_waits_without_resending():
    with FakeVehicle() as peer, _link(peer, ack_timeout_s=0.15).connect(3.0) as link:
        peer.results[mavlink.MAV_CMD_NAV_TAKEOFF] = [mavlink.MAV_RESULT_IN_PROGRESS,
                                                     mavlink.MAV_RESULT_ACCEPTED]
        pending = link.send_command(mavlink.MAV_CMD_NAV_TAKEOFF)
        assert _until(lambda: peer.results[mavlink.MAV_CMD_NAV_TAKEOFF] == [
            mavlink.MAV_RESULT_ACCEPTED])
        time.sleep(0.05)
        assert not pending.done  # IN_PROGRESS keeps it open
        assert _until(lambda: pending.done, 2.0) and pending.check()


def test_emergency_landing_supersedes_an_unanswered_hold():
    # The Ctrl-C race: an agent's HOLD is still awaiting its ACK when the ground station
    # lands the vehicle. Resent after the landing, HOLD would switch it back to loiter.
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        polls = _record_polls(link)
        peer.results[mavlink.MAV_CMD_DO_SET_MODE] = [None]   # HOLD is never answered
        hold = link.set_mode_command(Px4Mode.HOLD)
        t_budget = link.clock.now() + link.retries * link.ack_timeout_s  # its last resend
        assert _until(lambda: peer.of_type("COMMAND_LONG"))
        land = link.land_now()
        assert _until(lambda: land.done) and land.check()
        with pytest.raises(CommandTimeout, match="cancelled: superseded"):
            hold.check()
        # Past the HOLD's whole retry budget on the link's clock, a poll (which would have
        # resent it) ran; a setpoint sent after that reached the peer, and so had any resend.
        assert _until(lambda: any(p[0] > t_budget for p in list(polls)), 30.0)
        link.send_rates_thrust(np.zeros(3), 0.5)
        assert _until(lambda: peer.of_type("SET_ATTITUDE_TARGET"), 30.0)
        cmds = peer.of_type("COMMAND_LONG")
        i_land = [m.command for m in cmds].index(mavlink.MAV_CMD_NAV_LAND)
        assert [m.command for m in cmds[i_land:]] == [mavlink.MAV_CMD_NAV_LAND]
        assert math.isnan(cmds[i_land].param5) and math.isnan(cmds[i_land].param6)
        assert _until(lambda: link.state().mode is Px4Mode.LAND)
        assert link.cancel_commands(mavlink.MAV_CMD_DO_SET_MODE, "nothing queued") == 0


def test_accepted_mode_that_never_shows_raises():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        peer.mode_refused_after_ack = True
        with pytest.raises(ConnectTimeout, match="OFFBOARD accepted but not shown"):
            link.set_mode(Px4Mode.OFFBOARD, confirm_timeout=0.3)


# ---------------------------------------------------------------------------- liveness
def test_reopened_udpin_link_talks_to_its_vehicle_and_counts_silence_from_reopening():
    """Closed while another process flew the vehicle on its port (agent workers), then
    opened again: the link stays locked onto the vehicle it identified (commands reach it
    before anything new was heard), and the silence while it was closed is not a loss."""
    clock = ManualClock()
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = VehicleLink(f"udpin://127.0.0.1:{port}", clock=clock, mission_origin=None,
                       params=())
    link.open()
    with FakeVehicle(4, send_to=link.local_address) as peer:
        link.connect(3.0, background=False)
        vehicle = link.peer_address
        link.close()
        peer.heartbeats = False
        clock.advance(10.0)  # far beyond the heartbeat timeout
        link.open()
        assert link.local_address[1] == port and link.peer_address == vehicle
        link.poll()
        assert not link.state().lost
        link.set_mode_command(Px4Mode.HOLD)
        assert _until(lambda: any(m.command == mavlink.MAV_CMD_DO_SET_MODE
                                  for m in peer.of_type("COMMAND_LONG")))
        clock.advance(link.heartbeat_timeout_s + 0.1)
        link.poll()
        assert link.state().lost  # silence since the reopening does count
    link.close()


def test_heartbeat_loss_is_reported_at_once_and_recovery_too():
    """At once: by the first of the link's polls that ran after the loss was due (its clock
    past the last heartbeat's receipt + the timeout), unless that poll left datagrams queued
    (one of them may be a heartbeat). Judged on the polls the link made, not on a wall-clock
    bound: a loaded machine delays the polls, not the rule."""
    seen = []
    with FakeVehicle() as peer:
        link = _link(peer, heartbeat_timeout_s=0.3, on_event=seen.append)
        polls = _record_polls(link)
        with link.connect(3.0):
            peer.heartbeats = False
            assert _until(lambda: link.state().lost, 30.0)
            t_heartbeat, timeout = link.state().t_heartbeat, link.heartbeat_timeout_s
            due = t_heartbeat + timeout
            (lost,) = [e for e in seen if e.kind == "lost"]
            assert lost.t - t_heartbeat > timeout, (lost, t_heartbeat)
            missed = [p for p in list(polls) if due < p[0] and p[1] < lost.t and p[2]]
            assert missed == [], (missed, lost, due)
            peer.heartbeats = True
            assert _until(lambda: not link.state().lost, 30.0)
            kinds = [e.kind for e in link.events()]
            assert kinds.index("lost") < kinds.index("regained")


def test_manual_clock_drives_loss_detection_without_a_thread():
    clock = ManualClock()
    with FakeVehicle() as peer:
        link = _link(peer, clock=clock, mission_origin=None, params=())
        link.open()
        while not link.state().sysid:  # connect needs time to pass only on timeouts
            link.poll(0.01)
        link.connect(5.0, background=False)
        peer.heartbeats = False
        link.poll(0.05)
        assert not link.state().lost
        clock.advance(3.5)
        link.poll()
        assert link.state().lost
        link.close()


def test_garbage_and_malformed_messages_are_counted_not_fatal():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        bad0 = link.stats().rx_bad
        for junk in (b"\xfd\x09garbage", bytes(range(256)), b"\xfe" * 40):
            peer.sock.sendto(junk, peer.out.addr)
        # A zero quaternion is not an attitude: dropped, the last good one is kept.
        peer.mav.attitude_quaternion_send(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert _until(lambda: link.stats().rx_bad > bad0)
        time.sleep(0.1)
        assert link.state().t_position > 0 and not link.state().lost
        np.testing.assert_allclose(np.linalg.det(link.state().R_enu_flu), 1.0)
        link.send_rates_thrust(np.zeros(3), 0.5)  # still serving



def test_highres_imu_gives_the_specific_force_in_flu_and_needs_its_accel_fields():
    """HIGHRES_IMU's accelerometers (FRD) come out as `f_flu` with PX4's sample time; a
    message whose accelerometer fields are not marked updated changes nothing."""
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        assert link.state().imu_time_usec == 0 and np.all(np.isnan(link.state().f_flu))
        peer.mav.highres_imu_send(123_000, 0.5, -0.25, -9.5, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                  0x1FFF)
        assert _until(lambda: link.state().imu_time_usec == 123_000)
        np.testing.assert_allclose(link.state().f_flu, frames.frd_to_flu([0.5, -0.25, -9.5]))
        np.testing.assert_allclose(link.state().f_flu, [0.5, 0.25, 9.5])
        peer.mav.highres_imu_send(124_000, 1.0, 1.0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                  0x1FF8)  # gyro, mag, pressure only
        peer.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"after it", 0, 0)
        assert _until(lambda: link.statustexts())  # so the link has handled the one before
        assert link.state().imu_time_usec == 123_000


def test_quiet_streams_keep_the_imu_only_when_asked():
    assert "HIGHRES_IMU" in quiet_streams(imu=False) == DEFAULT_QUIET_STREAMS
    assert "HIGHRES_IMU" not in quiet_streams(imu=True)
    assert set(quiet_streams(imu=True)) == set(DEFAULT_QUIET_STREAMS) - {"HIGHRES_IMU"}


def test_one_datagram_unused_frames_skipped_bad_counted_v1_parsed():
    """Frames of one datagram: unused kinds dropped undecoded, a bad CRC counted, the used
    ones handled in order, and a MAVLink 1 tail left to pymavlink's parser."""
    with FakeVehicle() as peer, _link(peer).connect(3.0, background=False) as link:
        peer.telemetry = False
        link.poll(0.05)
        s0 = link.stats()
        vmav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hud = vmav.vfr_hud_encode(1.0, 2.0, 90, 50, 10.0, 0.5).pack(vmav)
        bad = bytearray(vmav.local_position_ned_encode(0, 9.0, 9.0, -9.0, 0, 0, 0).pack(vmav))
        bad[-1] ^= 0xFF
        pos = vmav.local_position_ned_encode(0, 3.0, 4.0, -5.0, 0, 0, 0).pack(vmav)
        pos_v1 = vmav.local_position_ned_encode(0, 6.0, 7.0, -8.0, 0, 0, 0).pack(
            vmav, force_mavlink1=True)

        def north_is(x: float) -> bool:
            link.poll()
            return link.state().p_ned[0] == x

        peer.sock.sendto(hud + bytes(bad) + hud + pos, peer.out.addr)
        assert _until(lambda: north_is(3.0))
        s1 = link.stats()
        assert (s1.rx_skipped - s0.rx_skipped, s1.rx_bad - s0.rx_bad) == (2, 1)
        peer.sock.sendto(pos + pos_v1, peer.out.addr)
        assert _until(lambda: north_is(6.0))
        np.testing.assert_array_equal(link.state().p_ned, [6.0, 7.0, -8.0])
        assert link.stats().rx_bad == s1.rx_bad

# ---------------------------------------------------------------------------- signing
def test_signed_link_signs_setpoints_and_rejects_unsigned_acks():
    key = bytes(range(32))
    with FakeVehicle(key=key) as peer, _link(peer, signing_key=key).connect(3.0) as link:
        link.send_rates_thrust(np.zeros(3), 0.5)
        assert _until(lambda: peer.of_type("SET_ATTITUDE_TARGET"))
        assert peer.of_type("SET_ATTITUDE_TARGET")[0].get_signed()
        assert peer.bad == 0
    with FakeVehicle() as unsigned_peer:  # no exemption: not even its HEARTBEAT is heard
        link = _link(unsigned_peer, signing_key=key, params=(), mission_origin=None)
        with pytest.raises(ConnectTimeout, match="heartbeat"):
            link.connect(0.5)
        assert link.stats().rx_unsigned > 0 and link.stats().rx_messages == 0
        link.close()


def test_clocks(monkeypatch):
    c = ManualClock(1.0)
    c.sleep_until(3.0)
    c.sleep_until(2.0)
    assert c.now() == 3.0
    c.advance(0.5)
    assert c.now() == 3.5
    with pytest.raises(ValueError, match="dt"):
        c.advance(-1.0)
    # ScaledClock(50): 50 clock seconds a real second, read between two readings of the
    # monotonic clock on either side; its sleep returns once the clock reached the time,
    # never asking the OS for more than the real time left (what the OS then adds is the
    # machine's load, not the clock's).
    fast = ScaledClock(50.0)
    m0 = time.monotonic()
    f0 = fast.now()
    m1 = time.monotonic()
    deadline = fast.monotonic_at_zero + (f0 + 1.0) / 50.0  # in monotonic seconds
    asked: list[tuple[float, float]] = []  # (sleep asked for, real time left at most)
    real_sleep, known = time.sleep, [m1]  # a monotonic reading before each sleep

    def sleep(s: float) -> None:
        asked.append((s, deadline - known[-1]))
        real_sleep(s)
        known.append(time.monotonic())

    monkeypatch.setattr("offboard.clock.time.sleep", sleep)
    fast.sleep_until(f0 + 1.0)  # one clock second = 20 ms
    m2 = time.monotonic()
    f1 = fast.now()
    m3 = time.monotonic()
    monkeypatch.undo()
    assert f1 >= f0 + 1.0 and m3 - m0 >= 1.0 / 50.0
    assert 50.0 * (m2 - m1) <= f1 - f0 <= 50.0 * (m3 - m0)
    assert asked and all(0.0 < s <= left for s, left in asked), asked
    real = MonotonicClock()
    a = real.now()
    real.sleep_until(a + 0.01)
    assert real.now() - a >= 0.01
    with pytest.raises(ValueError, match="speed_factor"):
        ScaledClock(0.0)


# ---------------------------------------------------------------------------- PX4's words
def test_heartbeats_from_another_system_are_named_in_the_connect_error():
    """A mission vehicle id that is not the autopilot's MAV_SYS_ID: heartbeats do arrive, and
    the error says from whom (not just "no heartbeat")."""
    with FakeVehicle(sysid=1) as peer:
        link = _link(peer, target_system=2)
        with pytest.raises(ConnectTimeout, match=r"no autopilot heartbeat within 0\.5 s: "
                           r"heartbeats arrive from sysid 1, compid 1 on this link, not the "
                           r"mission's vehicle 2"):
            link.connect(timeout=0.5)
        assert link.heard_heartbeats() == {(1, 1): (mavlink.MAV_TYPE_QUADROTOR,
                                                    mavlink.MAV_AUTOPILOT_PX4)}
        link.close()


def test_chunked_statustexts_reach_the_events_whole():
    seen = []
    with FakeVehicle() as peer, _link(peer, on_event=seen.append).connect(3.0) as link:
        text = b"Arming denied: Resolve system health failures first"
        peer.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, text[:50], 3, 0)
        peer.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, text[50:] + b"\t", 3, 1)
        peer.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"Armed by external command", 4, 0)
        assert _until(lambda: len(link.statustexts()) == 2)
        first, second = link.statustexts()
        assert (first.severity, first.text) == (2, text.decode())
        assert second.text == "Armed by external command"
        details = [e.detail for e in seen if e.kind == "statustext"]
        assert details == [f"CRITICAL: {text.decode()}", "INFO: Armed by external command"]


def test_armed_and_mode_come_from_the_ack_and_current_mode_not_the_1_hz_heartbeat():
    """PX4's heartbeat is 1 Hz (it refuses a faster one): the link takes armed from the
    accepted arm ACK (a heartbeat PX4 sent before the change is not believed) and the mode
    from CURRENT_MODE, and asks for CURRENT_MODE and EXTENDED_SYS_STATE at 10 Hz."""
    with FakeVehicle(hb_period=0.5) as peer, _link(peer).connect(3.0) as link:
        intervals = {int(m.param1): m.param2 for m in peer.of_type("COMMAND_LONG")
                     if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
        assert intervals[mavlink.MAVLINK_MSG_ID_CURRENT_MODE] == 1e5
        assert intervals[mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE] == 1e5
        peer.heartbeats = False  # from here on, only stale heartbeats
        pending = link.arm_command(True)
        assert _until(lambda: pending.done) and pending.check()
        assert link.state().armed  # at the ACK, no heartbeat since
        peer.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, peer.custom_mode,
                                mavlink.MAV_STATE_STANDBY)  # sent before the arm took effect
        # Then a STATUSTEXT: once the link has it, it has handled the heartbeat sent before.
        peer.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"after the stale heartbeat", 0, 0)
        assert _until(lambda: link.statustexts())
        assert link.state().armed
        offboard = Px4Mode.OFFBOARD.value[0] << 16
        peer.mav.current_mode_send(0, offboard, offboard)  # no heartbeat says OFFBOARD
        assert _until(lambda: link.state().mode is Px4Mode.OFFBOARD)
        kinds = [(e.kind, e.detail) for e in link.events()]
        assert ("armed", "COMMAND_ACK") in kinds and ("mode", "OFFBOARD (CURRENT_MODE)") in kinds


def test_health_is_what_sys_status_gps_and_estimator_status_say():
    with FakeVehicle() as peer, _link(peer).connect(3.0) as link:
        h = link.health()
        assert h.sensors_health is None and h.gps_fix_type is None and not h.home_known
        peer.mav.sys_status_send(0x0300402F, 0x0301402F, 0x0320883F, 250, 15800, 120, 64,
                                 0, 0, 0, 0, 0, 0)
        peer.mav.gps_raw_int_send(0, 2, 473977420, 85455940, 488000, 120, 150, 0, 0, 5)
        peer.mav.estimator_status_send(0, 0x3FF, 0, 0, 0, 0, 0, 0, 0, 0)
        peer.mav.home_position_send(473977420, 85455940, 488000, 0, 0, 0, [1, 0, 0, 0], 0, 0,
                                    0)
        assert _until(lambda: link.health().estimator_flags is not None
                      and link.health().home_known and link.health().gps_fix_type is not None)
        h = link.health()
        assert (h.sensors_present, h.sensors_enabled, h.sensors_health) == (
            0x0300402F, 0x0301402F, 0x0320883F)
        assert h.unhealthy_sensors == 0x4000  # position control (PX4 while booting)
        assert (h.battery_remaining_pct, h.battery_voltage_v) == (64, 15.8)
        assert (h.gps_fix_type, h.gps_satellites, h.estimator_flags) == (2, 5, 0x3FF)


@settings(max_examples=100, deadline=None)
@given(values=st.lists(st.floats(-1e3, 1e3, width=32) | st.just(0.0), min_size=11,
                       max_size=11), boot_ms=st.integers(0, 2**32 - 1))
def test_unsigned_hot_streams_decode_as_pymavlink_decodes_them(values, boot_ms):
    """Attitude and position frames (trailing zeros truncated by MAVLink 2, so short
    payloads too) decoded without pymavlink give pymavlink's fields, type and source."""
    from offboard.link import _FAST_STREAMS

    vmav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    frames_ = [vmav.attitude_quaternion_encode(boot_ms, *values[:7], values[7:11]).pack(vmav),
               vmav.local_position_ned_encode(boot_ms, *values[:6]).pack(vmav)]
    for frame in frames_:
        unpacker, fields_type = _FAST_STREAMS[frame[7]]
        fast = fields_type(*unpacker.unpack(bytes(frame)), frame[5], frame[6])
        slow = mavlink.MAVLink(None).decode(bytearray(frame))
        assert (fast.get_type(), fast.get_srcSystem(), fast.get_srcComponent()) == (
            slow.get_type(), 7, 1)
        for name in slow.get_fieldnames():
            want = getattr(slow, name)
            got = ([getattr(fast, f"{name}_{k}") for k in range(len(want))]
                   if isinstance(want, list) else getattr(fast, name))
            assert got == want
