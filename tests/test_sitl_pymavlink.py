"""A raw pymavlink client against a running mock fleet on loopback (random free ports)."""

import collections
import math
import os
import struct
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl_mock.endpoint import PortPlan  # noqa: E402
from sitl_mock.estimate import IDEAL  # noqa: E402
from sitl_mock.fleet import Fleet, FleetConfig  # noqa: E402

G = 9.80665
ACCEPTED, TEMP_REJECTED, UNSUPPORTED, FAILED = 0, 1, 3, 4
MODE_OFFBOARD = 0x00060000
CMD_ARM, CMD_SET_MODE, CMD_TAKEOFF, CMD_LAND = 400, 176, 22, 21
CMD_SET_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512


class Client:
    """A ground station on ``udpin://127.0.0.1:port`` talking to system ``sysid``; it
    heartbeats as a GCS (1 Hz of the vehicle's clock, once it heard the vehicle), as PX4
    needs before it sends STATUSTEXT; `speed` is the mock's speed factor (its sim time runs
    that much faster than ours, and PX4's GCS timeout is on the sim clock)."""

    def __init__(self, port: int, sysid: int, speed: float = 1.0, **kw):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190, **kw)
        self.sysid = sysid
        self.last_ms = 0
        self.seen = collections.deque(maxlen=2000)   # non-telemetry messages, in order
        self._next_heartbeat = 0.0
        self._heartbeat_period_s = 1.0 / speed
        self.heartbeat_type = mavutil.mavlink.MAV_TYPE_GCS

    def close(self):
        self.conn.close()

    def wait_ready(self, timeout=30.0):
        """Wait for the end of the vehicle's boot (system_status UNINIT → STANDBY)."""
        return self.recv("HEARTBEAT", timeout, lambda m: m.system_status == 3)

    def recv(self, types, timeout=10.0, cond=None):
        deadline = time.monotonic() + timeout
        types = [types] if isinstance(types, str) else list(types)
        while time.monotonic() < deadline:
            if time.monotonic() >= self._next_heartbeat and self.conn.clients:
                self.conn.mav.heartbeat_send(self.heartbeat_type,
                                             mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
                self._next_heartbeat = time.monotonic() + self._heartbeat_period_s
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None:
                continue
            if hasattr(msg, "time_boot_ms"):
                self.last_ms = msg.time_boot_ms
            else:
                self.seen.append(msg)
            if msg.get_type() in types and (cond is None or cond(msg)):
                return msg
        raise AssertionError(f"no {types} within {timeout} s")

    def command(self, command, *params, timeout=10.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, lambda m: m.command == command).result

    def attitude_rates(self, rates=(0.0, 0.0, 0.0), thrust=0.5, type_mask=128):
        self.conn.mav.set_attitude_target_send(self.last_ms, self.sysid, 1, type_mask,
                                               [1, 0, 0, 0], *rates, thrust)

    def sim_time(self):
        """Latest sim time seen in telemetry, s."""
        return self.recv("ATTITUDE").time_boot_ms / 1000.0


@pytest.fixture
def fleet_factory():
    fleets, clients = [], []

    def make(n=1, instance=0, speed=4.0, ready=True, **kw):
        plan = PortPlan.random_free(n)
        fleet = Fleet(FleetConfig(n_vehicles=n, ports=plan, speed_factor=speed, **kw))
        client = Client(plan.api_send(instance), instance + 1, speed)
        clients.append(client)
        fleets.append(fleet.start())
        if ready:
            client.wait_ready()
        return fleet, client

    yield make
    for c in clients:
        c.close()
    for f in fleets:
        f.stop()
        assert f.error is None


def test_heartbeat_identity_and_default_mode(fleet_factory):
    _fleet, client = fleet_factory(n=3, instance=2, ready=False, estimate=IDEAL)  # home exact
    hb = client.recv("HEARTBEAT")
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
    # Booting, as PX4: UNINIT, pre-arm health bit clear, arming refused with PX4's words.
    assert (hb.base_mode, hb.custom_mode, hb.system_status) == (0x1D, 0x03040000, 0)
    status = client.recv("SYS_STATUS")
    assert not status.onboard_control_sensors_health & 0x10000000
    assert client.command(CMD_ARM, 1) == TEMP_REJECTED
    # 51 characters: two chunks of one id, as PX4 sends it (the first one 50 long).
    first, second = client.recv("STATUSTEXT"), client.recv("STATUSTEXT")
    assert (first.id, first.chunk_seq, second.id, second.chunk_seq) == (
        first.id, 0, first.id, 1)
    assert first.text + second.text == "Arming denied: Resolve system health failures first"
    hb = client.wait_ready()
    assert (hb.base_mode, hb.custom_mode, hb.system_status) == (0x1D, 0x03040000, 3)
    status = client.recv("SYS_STATUS")
    assert status.onboard_control_sensors_health & 0x10000000
    assert client.command(CMD_ARM, 1) == ACCEPTED
    home = client.recv("HOME_POSITION")
    origin = client.recv("GPS_GLOBAL_ORIGIN")
    assert (home.latitude, home.longitude) == (origin.latitude, origin.longitude)
    gpi = client.recv("GLOBAL_POSITION_INT")
    assert abs(gpi.lat - home.latitude) <= 1 and abs(gpi.lon - home.longitude) <= 1
    lpn = client.recv("LOCAL_POSITION_NED")
    assert max(abs(lpn.x), abs(lpn.y), abs(lpn.z)) < 1e-3   # local frame = own home
    ess = client.recv("EXTENDED_SYS_STATE")
    assert ess.landed_state == 1


def _rates(client, window_s=2.0):
    """Messages per second of sim time over ``window_s`` s of sim time."""
    counts, t0 = {}, None
    deadline = time.monotonic() + 30.0
    while True:
        msg = client.conn.recv_match(blocking=True, timeout=2.0)
        assert msg is not None and time.monotonic() < deadline
        if msg.get_type() == "ATTITUDE":
            t = msg.time_boot_ms / 1000.0
            t0 = t if t0 is None else t0
            if t - t0 >= window_s:
                return {k: v / window_s for k, v in counts.items()}
        if t0 is not None:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1


def test_default_rates_and_set_message_interval(fleet_factory):
    _fleet, client = fleet_factory(speed=2.0)
    client.recv("HEARTBEAT")
    rates = _rates(client)
    expected = {"ATTITUDE": 100, "ATTITUDE_QUATERNION": 50, "GLOBAL_POSITION_INT": 50,
                "LOCAL_POSITION_NED": 30, "ALTITUDE": 10, "SYS_STATUS": 5,
                "EXTENDED_SYS_STATE": 5, "HIGHRES_IMU": 50, "TIMESYNC": 10}
    for name, hz in expected.items():
        assert rates.get(name, 0) == pytest.approx(hz, rel=0.15, abs=1.0), name
    assert client.command(CMD_SET_INTERVAL, 32, 100_000) == ACCEPTED   # LOCAL_POSITION_NED
    assert client.command(CMD_SET_INTERVAL, 30, -1) == ACCEPTED         # ATTITUDE off
    client.recv("HEARTBEAT")
    counts, t0 = {}, None
    deadline = time.monotonic() + 30.0
    while True:   # window on ATTITUDE_QUATERNION now that ATTITUDE is off
        msg = client.conn.recv_match(blocking=True, timeout=2.0)
        assert msg is not None and msg.get_type() != "ATTITUDE" and time.monotonic() < deadline
        if msg.get_type() == "ATTITUDE_QUATERNION":
            t0 = msg.time_boot_ms if t0 is None else t0
            if msg.time_boot_ms - t0 >= 2000:
                break
        if t0 is not None:
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
    assert counts["LOCAL_POSITION_NED"] / 2.0 == pytest.approx(10, abs=1.0)
    assert client.command(CMD_SET_INTERVAL, 99999, 1000) != ACCEPTED
    # Turning off a stream the mock never sends (ODOMETRY, 331) is accepted, as on PX4:
    # the client's quiet-streams request must not look like a refusal.
    assert client.command(CMD_SET_INTERVAL, 331, -1) == ACCEPTED
    assert client.command(CMD_SET_INTERVAL, 331, 20_000) != ACCEPTED


def test_commands_answered_like_px4(fleet_factory):
    _fleet, client = fleet_factory()
    client.recv("HEARTBEAT")
    assert client.command(CMD_REQUEST_MESSAGE, 148) == ACCEPTED
    order = [m.get_type() for m in client.seen if m.get_type() != "HEARTBEAT"]
    assert order[-2:] == ["AUTOPILOT_VERSION", "COMMAND_ACK"]   # message first, then ACK
    av = next(m for m in client.seen if m.get_type() == "AUTOPILOT_VERSION")
    assert av.capabilities == 59647 and av.flight_sw_version >> 24 == 1
    assert client.command(31000) == UNSUPPORTED                    # MAV_CMD_USER_1
    assert client.command(CMD_REQUEST_MESSAGE, 397) == UNSUPPORTED  # COMPONENT_METADATA
    client.conn.mav.command_int_send(1, 1, 0, CMD_SET_MODE, 0, 0, 1, 3, 0, 0, 0, 0, 0.0)
    assert client.recv("COMMAND_ACK", cond=lambda m: m.command == CMD_SET_MODE).result == 0
    client.recv("HEARTBEAT", cond=lambda m: m.custom_mode == 0x00030000)
    client.conn.mav.ping_send(123456, 7, 0, 0)
    ping = client.recv("PING", cond=lambda m: m.seq == 7)
    assert (ping.time_usec, ping.target_system, ping.target_component) == (123456, 255, 190)
    client.conn.mav.timesync_send(0, 987654321)
    ts = client.recv("TIMESYNC", cond=lambda m: m.ts1 == 987654321)
    assert ts.tc1 > 0
    client.conn.mav.mission_request_list_send(1, 1, 0)
    assert client.recv("MISSION_COUNT").count == 0


def test_parameter_protocol(fleet_factory):
    _fleet, client = fleet_factory()
    client.recv("HEARTBEAT")
    client.conn.mav.param_request_list_send(1, 1)
    first = client.recv("PARAM_VALUE")
    seen = {first.param_index: first}
    while len(seen) < first.param_count:
        msg = client.recv("PARAM_VALUE")
        assert msg.param_count == first.param_count
        seen[msg.param_index] = msg
    names = {m.param_id: m for m in seen.values()}
    assert names["MPC_THR_HOVER"].param_value == pytest.approx(0.5)
    assert names["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
    assert names["THR_MDL_FAC"].param_value == pytest.approx(0.0)   # linear thrust curve
    client.conn.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.45, 9)
    assert client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MPC_THR_HOVER") \
        .param_value == pytest.approx(0.45)
    raw = struct.unpack("<f", struct.pack("<i", 4))[0]
    client.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", raw, 6)
    msg = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", msg.param_value))[0] == 4   # INT32 bit-cast
    client.conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    msg = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert msg.param_index == names["COM_OF_LOSS_T"].param_index


def _stream_for(client, seconds_wall, thrust=0.5, type_mask=128, law=None):
    end = time.monotonic() + seconds_wall
    while time.monotonic() < end:
        rates, u = law() if law is not None else ((0.0, 0.0, 0.0), thrust)
        client.attitude_rates(rates, u, type_mask)
        client.recv(["ATTITUDE", "LOCAL_POSITION_NED"], timeout=2.0)


class HoverLaw:
    """A small rate + thrust law holding ``p0_ned`` (PD on position, P on tilt)."""

    def __init__(self, client, p0_ned, hover=0.5):
        self.client, self.p0, self.hover = client, p0_ned, hover
        self.p = list(p0_ned)
        self.v = [0.0, 0.0, 0.0]
        self.att = (0.0, 0.0, 0.0)
        self.worst = 0.0
        self.drained = []

    def observe(self):
        c = self.client
        self.drained = []
        while True:
            msg = c.conn.recv_match(blocking=False)
            if msg is None:
                return
            self.drained.append(msg)
            if msg.get_type() == "LOCAL_POSITION_NED":
                self.p, self.v = [msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz]
            elif msg.get_type() == "ATTITUDE":
                c.last_ms = msg.time_boot_ms
                self.att = (msg.roll, msg.pitch, msg.yaw)

    def __call__(self):
        self.observe()
        err = [p - q for p, q in zip(self.p, self.p0, strict=True)]
        self.worst = max(self.worst, math.sqrt(sum(e * e for e in err)))
        a = [-1.5 * e - 2.0 * v for e, v in zip(err, self.v, strict=True)]
        roll, pitch, yaw = self.att
        roll_d, pitch_d = a[1] / G, -a[0] / G
        thrust = self.hover * (1.0 - a[2] / G) / max(0.5, math.cos(roll) * math.cos(pitch))
        return (4.0 * (roll_d - roll), 4.0 * (pitch_d - pitch), -1.0 * yaw), thrust


def test_raw_flow_takeoff_offboard_hover_land(fleet_factory):
    _fleet, client = fleet_factory(speed=2.0)
    client.recv("HEARTBEAT")
    assert client.command(CMD_ARM, 1) == ACCEPTED
    assert client.command(CMD_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    lpn = client.recv("LOCAL_POSITION_NED", timeout=20, cond=lambda m: m.z < -2.3)
    client.recv("HEARTBEAT", timeout=10, cond=lambda m: m.custom_mode == 0x03040000)
    lpn = client.recv("LOCAL_POSITION_NED")
    law = HoverLaw(client, [lpn.x, lpn.y, lpn.z])
    _stream_for(client, 0.5, law=law)                          # pre-stream ≈ 1 s of sim time
    assert client.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
    deadline = time.monotonic() + 10.0
    while True:   # keep streaming while waiting for the heartbeat that shows OFFBOARD
        rates, u = law()
        client.attitude_rates(rates, u)
        if any(m.get_type() == "HEARTBEAT" and m.custom_mode == MODE_OFFBOARD
               and m.base_mode & 0x80 for m in law.drained):
            break
        assert time.monotonic() < deadline
        time.sleep(0.01)
    law.worst = 0.0
    t0 = client.sim_time()
    while client.sim_time() - t0 < 5.0:
        rates, u = law()
        client.attitude_rates(rates, u)
        time.sleep(0.01)
    assert law.worst < 0.5
    assert client.command(CMD_LAND) == ACCEPTED
    client.recv("EXTENDED_SYS_STATE", timeout=30, cond=lambda m: m.landed_state == 1)
    client.recv("HEARTBEAT", timeout=15, cond=lambda m: not m.base_mode & 0x80)


def test_arming_in_offboard_refused_without_stream(fleet_factory):
    _fleet, client = fleet_factory()
    client.recv("HEARTBEAT")
    assert client.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED     # disarmed: any mode is fine
    assert client.command(CMD_ARM, 1) == TEMP_REJECTED
    text = client.recv("STATUSTEXT")
    assert "offboard" in text.text.lower()
    hb = client.recv("HEARTBEAT")
    assert not hb.base_mode & 0x80
    _stream_for(client, 0.3, thrust=0.0)
    assert client.command(CMD_ARM, 1) == ACCEPTED


def test_statustext_goes_only_to_a_link_that_heard_a_gcs_heartbeat(fleet_factory):
    """As PX4 (`streams/STATUSTEXT.hpp`): a client heartbeating as an onboard controller
    hears none of the vehicle's reasons; once it heartbeats as a GCS, it does."""
    _fleet, client = fleet_factory(ready=False)
    client.heartbeat_type = mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    client.wait_ready()
    assert client.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
    assert client.command(CMD_ARM, 1) == TEMP_REJECTED
    with pytest.raises(AssertionError, match="no"):
        client.recv("STATUSTEXT", timeout=1.5)
    client.heartbeat_type = mavutil.mavlink.MAV_TYPE_GCS
    client.recv("HEARTBEAT")
    client.recv("HEARTBEAT", timeout=3.0)  # our GCS heartbeat went out meanwhile
    assert client.command(CMD_ARM, 1) == TEMP_REJECTED
    assert "offboard" in client.recv("STATUSTEXT").text.lower()


def _fly_offboard(client, seconds_wall=1.0):
    _stream_for(client, 0.3, thrust=0.6)
    assert client.command(CMD_SET_MODE, 1, 6, 0) == ACCEPTED
    assert client.command(CMD_ARM, 1) == ACCEPTED
    _stream_for(client, seconds_wall, thrust=0.6)


def test_offboard_loss_failsafe_timing(fleet_factory):
    _fleet, client = fleet_factory(speed=2.0)
    client.recv("HEARTBEAT")
    # PX4 keeps HEARTBEAT at 1 Hz (a faster one is refused); CURRENT_MODE carries the mode.
    assert client.command(CMD_SET_INTERVAL, 0, 20_000) == FAILED
    assert client.command(CMD_SET_INTERVAL, 436, 20_000) == ACCEPTED  # 50 Hz CURRENT_MODE
    _fly_offboard(client)
    client.attitude_rates((0.0, 0.0, 0.0), 0.5)
    t_last = client.sim_time()            # the vehicle got the setpoint at or before this
    text = client.recv("STATUSTEXT", cond=lambda m: "Failsafe" in m.text)
    assert text.severity == 2
    mode = client.recv("CURRENT_MODE")
    t_fs = client.sim_time()
    assert mode.custom_mode == 0x00030000   # COM_OBL_RC_ACT 0: POSCTL
    assert 1.0 - 0.05 <= t_fs - t_last <= 1.0 + 0.5
    assert client.recv("HEARTBEAT").system_status == 5   # armed in failsafe


def test_throttle_ignore_gives_zero_thrust(fleet_factory):
    _fleet, client = fleet_factory(speed=2.0)
    client.recv("HEARTBEAT")
    _fly_offboard(client, seconds_wall=1.5)
    lpn = client.recv("LOCAL_POSITION_NED")
    t0, vz0 = lpn.time_boot_ms, lpn.vz
    while client.last_ms - t0 < 500:            # 0.5 s of sim time with THROTTLE_IGNORE
        client.attitude_rates((0.0, 0.0, 0.0), 0.9, type_mask=128 | 64)
        client.recv("ATTITUDE")
    lpn = client.recv("LOCAL_POSITION_NED")
    dt = (lpn.time_boot_ms - t0) / 1000.0
    accel = (lpn.vz - vz0) / dt          # NED: positive = accelerating downwards
    assert accel > 0.6 * G               # falling (drag 0.9/s slows it a little)


def test_replies_go_to_the_first_partner_only(fleet_factory):
    """As PX4 (`set_client_source_initialized`): the address of the first frame is the
    link's partner for good; a second client is obeyed but answered to the partner."""
    fleet, client = fleet_factory()
    client.recv("HEARTBEAT")
    client.conn.mav.ping_send(1, 1, 0, 0)   # the client speaks first: it is the partner
    client.recv("PING", cond=lambda m: m.seq == 1)
    other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{fleet.endpoints[0].api.bind_port}",
                                       source_system=254)
    try:
        other.mav.ping_send(42, 9, 0, 0)
        reply = client.recv("PING", cond=lambda m: m.seq == 9)
        assert (reply.target_system, reply.time_usec) == (254, 42)
        assert other.recv_match(blocking=True, timeout=1.0) is None   # nothing to it
    finally:
        other.close()


def test_signing_rejects_unsigned_and_wrong_key(fleet_factory):
    key = bytes(range(32))
    fleet, client = fleet_factory(signing_key=key)
    client.recv("HEARTBEAT")
    assert client.conn.mav.signing.sig_count > 0           # the vehicle signs what it sends
    counters = fleet.endpoints[0].api.counters
    client.conn.mav.command_long_send(1, 1, CMD_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
    client.conn.mav.heartbeat_send(6, 8, 0, 0, 0)          # HEARTBEAT is accepted unsigned
    with pytest.raises(AssertionError):
        client.recv("COMMAND_ACK", timeout=1.0)
    client.conn.setup_signing(bytes(32), sign_outgoing=True)
    client.conn.mav.command_long_send(1, 1, CMD_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
    with pytest.raises(AssertionError):
        client.recv("COMMAND_ACK", timeout=1.0)
    client.conn.setup_signing(key, sign_outgoing=True)
    assert client.command(CMD_SET_MODE, 1, 3, 0) == ACCEPTED
    assert counters.bad_signature >= 2


def test_fleet_each_vehicle_on_its_port_with_own_home(fleet_factory):
    """Three vehicles on a 40 m square: own sysid and port, LOCAL_POSITION_NED relative to the
    own home, GLOBAL_POSITION_INT absolute (maps back to the spawn point via PX4's projection)."""
    fleet, first = fleet_factory(n=3, layout="square:40", estimate=IDEAL)  # exact positions
    clients = [first] + [Client(fleet.config.ports.api_send(i), i + 1, fleet.config.speed_factor)
                       for i in (1, 2)]
    try:
        for i, client in enumerate(clients):
            hb = client.recv("HEARTBEAT")
            assert hb.get_srcSystem() == i + 1
            lpn = client.recv("LOCAL_POSITION_NED")
            assert max(abs(lpn.x), abs(lpn.y)) < 1e-3
            gpi = client.recv("GLOBAL_POSITION_INT")
            p = fleet.config.origin.to_ned(gpi.lat * 1e-7, gpi.lon * 1e-7, gpi.alt * 1e-3)
            np.testing.assert_allclose(p[:2], fleet.spawn_ned[i, :2], atol=0.02)
        assert len({tuple(s) for s in fleet.spawn_ned}) == 3
    finally:
        for client in clients[1:]:
            client.close()
