"""PX4 commander rules of sitl_mock, stepped in-process (no sockets): PX4's own
(``src/modules/commander/Commander.cpp``, ``src/modules/mavlink/mavlink_receiver.cpp``) and
what PX4 SITL (SIH) was observed to do."""

import math
import socket
import threading

import numpy as np
import pytest

from sitl_mock.autopilot import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_INJECT_FAILURE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_PARAM_TYPE_INT32,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    ParamStore,
    param_from_wire,
    param_to_wire,
)
from sitl_mock.dynamics import G_MPS2
from sitl_mock.endpoint import (
    SPARE_PORTS_LO,
    PortPlan,
    free_udp_ports,
    ports_free,
    spare_ports_hi,
)
from sitl_mock.estimate import IDEAL
from sitl_mock.fleet import (
    BEHIND_REPEAT_S,
    BEHIND_WINDOW_S,
    Fleet,
    FleetConfig,
    layout_offsets,
)

ARM = (1.0, 0, 0, 0, 0, 0, 0)
DISARM = (0.0, 0, 0, 0, 0, 0, 0)
OFFBOARD = (1.0, 6.0, 0.0)
POSCTL = (1.0, 3.0, 0.0)
LAND = (1.0, 4.0, 6.0)
HOLD = (1.0, 4.0, 3.0)
RATES_ONLY = 128   # SET_ATTITUDE_TARGET: attitude ignored, body rates + thrust used


def make_fleet(n=1, **kw):
    """A fleet whose vehicles have booted (the boot rule has a test of its own) and report
    their true state (estimate IDEAL): these tests hold the commander and the mock's
    controllers to exact positions and states, which EKF2-like estimate error would blur."""
    return Fleet(FleetConfig(n_vehicles=n, **{"boot_s": 0.0, "estimate": IDEAL, **kw}))


def run(fleet, seconds, each_tick=None):
    for _ in range(round(seconds / fleet.dt_s)):
        if each_tick is not None:
            each_tick(fleet.t_s)
        fleet.tick()


def stream_rates(cmd, thrust=0.5, period=0.02, type_mask=RATES_ONLY):
    """A 50 Hz SET_ATTITUDE_TARGET stream (rates zero) for ``run(..., each_tick=...)``."""
    state = {"next": -1.0}

    def send(t):
        if t >= state["next"]:
            assert cmd.attitude_target(type_mask, (0, 0, 0, 0), (0.0, 0.0, 0.0), thrust, t)
            state["next"] = t + period
    return send


def set_mode(cmd, words, t):
    return cmd.command(MAV_CMD_DO_SET_MODE, words, t)


def texts(cmd):
    """STATUSTEXTs said so far, then forgotten (the fleet drains the send queue itself)."""
    out = [t.text for t in cmd.status_history]
    cmd.status_history.clear()
    return out


def test_heartbeat_words_match_px4():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    assert (cmd.base_mode, cmd.custom_mode, cmd.system_status) == (0x1D, 0x03040000, 3)
    assert set_mode(cmd, POSCTL, 0.0) == MAV_RESULT_ACCEPTED
    assert (cmd.base_mode, cmd.custom_mode) == (0x51, 0x00030000)
    assert set_mode(cmd, LAND, 0.0) == MAV_RESULT_ACCEPTED
    assert cmd.custom_mode == 0x06040000
    assert set_mode(cmd, OFFBOARD, 0.0) == MAV_RESULT_ACCEPTED   # any mode while disarmed
    assert (cmd.base_mode, cmd.custom_mode) == (0x01, 0x00060000)
    run(fleet, 0.1, stream_rates(cmd, thrust=0.0))
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == MAV_RESULT_ACCEPTED
    assert (cmd.base_mode, cmd.system_status) == (0x81, 4)


def test_set_mode_needs_custom_bit_and_known_mode():
    cmd = make_fleet().commanders[0]
    assert set_mode(cmd, (0.0, 6.0, 0.0), 0.0) == MAV_RESULT_DENIED
    assert set_mode(cmd, (1.0, 42.0, 0.0), 0.0) == MAV_RESULT_DENIED
    assert set_mode(cmd, (29.0, 6.0, 0.0), 0.0) == MAV_RESULT_ACCEPTED   # pymavlink's word
    assert set_mode(cmd, (129.0, 6.0, math.nan), 0.0) == MAV_RESULT_ACCEPTED   # MAVSDK's


def test_arming_in_offboard_needs_a_setpoint_stream():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    set_mode(cmd, OFFBOARD, 0.0)
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_TEMPORARILY_REJECTED
    assert not cmd.armed
    assert any("offboard" in t.lower() for t in texts(cmd))
    run(fleet, 0.3, stream_rates(cmd, thrust=0.0))
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == MAV_RESULT_ACCEPTED
    assert "Armed by external command" in texts(cmd)


def test_switch_to_offboard_while_armed_needs_fresh_stream():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_ACCEPTED
    assert set_mode(cmd, OFFBOARD, 0.0) == MAV_RESULT_TEMPORARILY_REJECTED
    run(fleet, 0.2, stream_rates(cmd, thrust=0.0))
    run(fleet, cmd.params["COM_OF_LOSS_T"] + 0.1)   # the stream went stale
    assert set_mode(cmd, OFFBOARD, fleet.t_s) == MAV_RESULT_TEMPORARILY_REJECTED
    run(fleet, 0.1, stream_rates(cmd, thrust=0.0))
    assert set_mode(cmd, OFFBOARD, fleet.t_s) == MAV_RESULT_ACCEPTED


def _offboard_hover(fleet, cmd, seconds=2.0):
    """Arm in OFFBOARD on a hover-ish stream and climb a little; returns the stream."""
    send = stream_rates(cmd, thrust=0.6)
    run(fleet, 0.2, send)
    set_mode(cmd, OFFBOARD, fleet.t_s)
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == MAV_RESULT_ACCEPTED
    run(fleet, seconds, send)
    assert not cmd.landed
    return send


@pytest.mark.parametrize(("action", "mode"), [(0, "POSCTL"), (4, "AUTO.LAND"),
                                               (5, "AUTO.LOITER")])
def test_offboard_loss_failsafe_after_com_of_loss_t(action, mode):
    fleet = make_fleet(params=(("COM_OBL_RC_ACT", action), ("COM_OF_LOSS_T", 0.5)))
    cmd = fleet.commanders[0]
    _offboard_hover(fleet, cmd)
    texts(cmd)
    t_stop = cmd._last_offboard_t
    while cmd.main_mode.name == "OFFBOARD":
        fleet.tick()
        assert fleet.t_s < t_stop + 2.0
    assert t_stop + 0.5 <= fleet.t_s <= t_stop + 0.5 + 2 * fleet.dt_s
    assert cmd.mode_name() == mode and cmd.failsafe and cmd.system_status == 5
    assert any("Failsafe activated" in t for t in texts(cmd))
    run(fleet, 3.0)
    if action == 4:
        run(fleet, 10.0)
        assert cmd.landed and not cmd.armed
    else:   # holds where it lost the signal
        assert cmd.armed and not cmd.landed
        assert abs(fleet.sim.v_ned[0, 2]) < 0.1


def test_throttle_ignore_gives_zero_thrust_and_falls():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    _offboard_hover(fleet, cmd, seconds=3.0)
    ignore = stream_rates(cmd, thrust=0.9, type_mask=RATES_ONLY | 0x40)
    v0 = fleet.sim.v_ned[0, 2]
    run(fleet, 0.5, ignore)
    assert fleet.sim.thrust_n[0] < 0.01 * fleet.sim.params(0).max_thrust_n
    assert fleet.sim.v_ned[0, 2] - v0 > 0.8 * 0.5 * G_MPS2 * 0.8   # free fall minus drag/lag


def test_rates_thrust_075_climbs_like_px4():
    """As PX4 SITL (SIH) was observed: type_mask 128, zero rates, thrust 0.75 from the ground
    climbs at ≈ 5 m/s after ≈ 3 s."""
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    send = stream_rates(cmd, thrust=0.75)
    run(fleet, 0.2, send)
    set_mode(cmd, OFFBOARD, fleet.t_s)
    cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s)
    run(fleet, 3.0, send)
    assert 4.5 < -fleet.sim.v_ned[0, 2] < 5.5


def test_takeoff_hold_land_and_auto_disarm():
    fleet = make_fleet(2, layout="square:40")
    cmd = fleet.commanders[1]
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_ACCEPTED
    assert cmd.command(MAV_CMD_NAV_TAKEOFF, (0,) * 6 + (math.nan,), 0.0) == MAV_RESULT_ACCEPTED
    run(fleet, 4.0)
    assert cmd.mode_name() == "AUTO.LOITER"
    assert "Takeoff complete" in texts(cmd)
    p_local = fleet.sim.p_ned[1] - fleet.spawn_ned[1]
    np.testing.assert_allclose(p_local, [0, 0, -cmd.params["MIS_TAKEOFF_ALT"]], atol=0.25)
    assert cmd.landed_state == MAV_LANDED_STATE_IN_AIR
    worst = []
    run(fleet, 5.0, lambda t: worst.append(np.abs(fleet.sim.p_ned[1] - fleet.spawn_ned[1]
                                                  - [0, 0, -2.5]).max()))
    assert max(worst) < 0.1
    assert fleet.commanders[0].landed and not fleet.commanders[0].armed   # the other one idles
    assert cmd.command(MAV_CMD_NAV_LAND, (0,) * 7, fleet.t_s) == MAV_RESULT_ACCEPTED
    assert "Landing at current position" in texts(cmd)   # PX4's words
    run(fleet, 6.0)
    assert cmd.landed and cmd.landed_state == MAV_LANDED_STATE_ON_GROUND
    np.testing.assert_allclose(fleet.sim.p_ned[1], fleet.spawn_ned[1], atol=0.05)
    run(fleet, cmd.params["COM_DISARM_LAND"] + 0.1)
    assert not cmd.armed
    assert any("auto disarm" in t for t in texts(cmd))


def test_preflight_auto_disarm():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0)
    run(fleet, cmd.params["COM_DISARM_PRFLT"] - 0.1)
    assert cmd.armed
    run(fleet, 0.2)
    assert not cmd.armed


def test_disarm_in_air_denied_unless_forced():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    _offboard_hover(fleet, cmd)
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, DISARM, fleet.t_s) == MAV_RESULT_DENIED
    assert cmd.armed
    forced = (0.0, 21196.0, 0, 0, 0, 0, 0)
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, forced, fleet.t_s) == MAV_RESULT_ACCEPTED
    assert not cmd.armed


def test_duplicate_commands_are_idempotent():
    cmd = make_fleet().commanders[0]
    for _ in range(3):
        assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_ACCEPTED
        assert set_mode(cmd, HOLD, 0.0) == MAV_RESULT_ACCEPTED
    assert texts(cmd).count("Armed by external command") == 1


def test_offboard_position_setpoint_reaches_target():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    target = (3.0, -2.0, -4.0)

    def send(t):
        assert cmd.position_target(0b100111111000, target, (0, 0, 0), 0.5, t)
    run(fleet, 0.1, send)
    set_mode(cmd, OFFBOARD, fleet.t_s)
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == MAV_RESULT_ACCEPTED
    run(fleet, 15.0, send)
    np.testing.assert_allclose(fleet.sim.p_ned[0] - fleet.spawn_ned[0], target, atol=0.05)
    yaw = math.atan2(fleet.sim.R_ned_frd[0, 1, 0], fleet.sim.R_ned_frd[0, 0, 0])
    assert yaw == pytest.approx(0.5, abs=0.02)


def test_invalid_setpoints_are_refused():
    cmd = make_fleet().commanders[0]
    assert not cmd.attitude_target(RATES_ONLY, (0, 0, 0, 0), (math.nan, 0, 0), 0.5, 0.0)
    assert not cmd.attitude_target(RATES_ONLY, (0, 0, 0, 0), (0, 0, 0), math.inf, 0.0)
    assert not cmd.attitude_target(0b11 | 0x80, (1, 0, 0, 0), (0, 0, 0), 0.5, 0.0)
    assert not cmd.position_target(0b111111111111, (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert not cmd.offboard_signal(0.0)
    cmd.set_param("MAV_FWDEXTSP", 0)
    assert not cmd.attitude_target(RATES_ONLY, (0, 0, 0, 0), (0, 0, 0), 0.5, 0.0)


def test_param_store_semantics():
    store = ParamStore()
    assert store["MPC_THR_HOVER"] == 0.5 and store["COM_OF_LOSS_T"] == 1.0
    assert store.type_of("COM_OBL_RC_ACT") == MAV_PARAM_TYPE_INT32
    assert [store.name_at(store.index(n)) for n in store] == list(store)
    with pytest.raises(ValueError, match="NOPE"):
        store.set("NOPE", 1.0)
    with pytest.raises(ValueError, match="COM_OBL_RC_ACT"):
        store.set("COM_OBL_RC_ACT", 9)
    for value in (0, 7, 123456):
        wire = param_to_wire(value, MAV_PARAM_TYPE_INT32)
        assert param_from_wire(wire, MAV_PARAM_TYPE_INT32) == value


def test_hover_parameter_feeds_the_position_controller():
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    cmd.set_param("MPC_THR_HOVER", 0.3)
    assert fleet.table.hover_thrust_norm[0] == 0.3


def test_layouts():
    sq = np.array(layout_offsets("square:40", 8))
    assert np.abs(sq).max() == pytest.approx(20.0)
    assert len({tuple(p) for p in sq.round(6)}) == 8
    assert np.all(np.isclose(np.abs(sq), 20.0).any(axis=1))   # all on the perimeter
    line = layout_offsets("line:3", 3)
    assert line == [(0.0, 0.0), (0.0, 3.0), (0.0, 6.0)]
    with pytest.raises(ValueError, match="layout"):
        layout_offsets("hexagon:3", 2)
    with pytest.raises(ValueError, match="layout"):
        layout_offsets("line:-1", 2)


def test_homes_given_as_lat_lon_alt():
    homes = ((47.3980, 8.5460, 500.0), (47.3975, 8.5450, 480.0))
    fleet = make_fleet(2, homes_lla=homes)
    frame = fleet.frame()
    for i, (lat, lon, alt) in enumerate(homes):
        assert frame.home_lat_deg[i] == pytest.approx(lat, abs=1e-9)
        assert frame.home_lon_deg[i] == pytest.approx(lon, abs=1e-9)
        assert frame.alt_m[i] == pytest.approx(alt)
        np.testing.assert_array_equal(frame.p_ned[i], 0.0)
    with pytest.raises(ValueError, match="homes_lla"):
        make_fleet(2, homes_lla=homes[:1])


def test_a_booting_vehicle_says_uninit_and_refuses_to_arm_as_px4():
    """PX4 SITL reports system_status UNINIT (0) for its first seconds, until its pre-flight
    checks pass, and refuses to arm with "Arming denied: Resolve system health failures
    first" (PX4 Commander::arm)."""
    fleet = Fleet(FleetConfig(n_vehicles=1, boot_s=1.0))
    cmd = fleet.commanders[0]
    run(fleet, 0.5)
    assert cmd.booting and cmd.system_status == 0
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == \
        MAV_RESULT_TEMPORARILY_REJECTED
    assert texts(cmd) == ["Arming denied: Resolve system health failures first"]
    run(fleet, 0.6)
    assert not cmd.booting and cmd.system_status == 3
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, fleet.t_s) == MAV_RESULT_ACCEPTED


def test_a_sensor_is_switched_off_only_where_failure_injection_is_enabled_as_px4():
    """MAV_CMD_INJECT_FAILURE (unit, type): denied unless SYS_FAILURE_EN; a barometer
    switched off is unhealthy in SYS_STATUS, fails the pre-flight checks (no arming) until
    it is switched back on; units and types the mock does not model are unsupported."""
    fleet = make_fleet()
    cmd = fleet.commanders[0]
    baro_off, baro_ok = (3.0, 1.0, 0, 0, 0, 0, 0), (3.0, 0.0, 0, 0, 0, 0, 0)
    assert cmd.command(MAV_CMD_INJECT_FAILURE, baro_off, 0.0) == MAV_RESULT_DENIED
    assert cmd.failed_sensors == 0
    cmd.set_param("SYS_FAILURE_EN", 1)
    assert cmd.command(MAV_CMD_INJECT_FAILURE, baro_off, 0.0) == MAV_RESULT_ACCEPTED
    assert cmd.failed_sensors == 0x08 and not cmd.prearm_ok and cmd.system_status == 0
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == \
        MAV_RESULT_TEMPORARILY_REJECTED
    assert cmd.command(MAV_CMD_INJECT_FAILURE, (101.0, 1.0, 0, 0, 0, 0, 0), 0.0) == \
        MAV_RESULT_UNSUPPORTED  # FAILURE_UNIT_SYSTEM_MOTOR
    assert cmd.command(MAV_CMD_INJECT_FAILURE, (3.0, 2.0, 0, 0, 0, 0, 0), 0.0) == \
        MAV_RESULT_UNSUPPORTED  # FAILURE_TYPE_STUCK
    assert cmd.command(MAV_CMD_INJECT_FAILURE, baro_ok, 0.0) == MAV_RESULT_ACCEPTED
    assert cmd.failed_sensors == 0 and cmd.prearm_ok
    assert cmd.command(MAV_CMD_COMPONENT_ARM_DISARM, ARM, 0.0) == MAV_RESULT_ACCEPTED


def _paced_fleet(wall: dict, wall_per_tick: float, **kw):
    """A fleet whose every tick costs `wall_per_tick` physics steps of (fake) wall time."""
    fleet = Fleet(FleetConfig(n_vehicles=1), wall_clock=lambda: wall["t"], **kw)
    real_tick = fleet.tick

    def tick():
        real_tick()
        wall["t"] += wall_per_tick * fleet.dt_s

    fleet.tick = tick
    return fleet


def test_the_fleet_says_when_it_falls_behind_real_time():
    """Every tick costs two physics steps of wall time at speed 1: the fleet keeps half the
    requested speed, records it, warns once per BEHIND_REPEAT_S and tells its GCSs."""
    wall = {"t": 0.0}
    said, queued = [], []
    fleet = _paced_fleet(wall, 2.0, on_behind=said.append)
    fleet.endpoints[0].status_text = lambda sev, text: queued.append((sev, text))
    fleet.run(threading.Event(), duration_s=6.0)
    pace = fleet.pace
    assert pace.min_factor == pytest.approx(0.5, abs=0.01)
    assert pace.behind_windows == pace.windows >= 12 / BEHIND_WINDOW_S - 1
    assert pace.behind_s == pytest.approx(12.0, abs=BEHIND_WINDOW_S)
    assert len(said) == pace.warnings == math.ceil(12.0 / BEHIND_REPEAT_S)
    assert said[0] == "sitl_mock: behind real time: 0.50x instead of 1x (1 vehicles)"
    assert queued[0] == (4, said[0])   # a STATUSTEXT, MAV_SEVERITY_WARNING
    assert pace.summary() == (f"behind real time for {pace.behind_s:.1f} s, at worst 0.50x "
                              "the requested speed")
    on_time = _paced_fleet(wall, 1.0)
    on_time.run(threading.Event(), duration_s=3.0)
    assert not on_time.pace.fell_behind and on_time.pace.summary() == "kept real time"


def test_test_ports_are_free_and_below_the_kernel_s_own_choices():
    """`free_udp_ports` and `PortPlan.random_free` pick from [SPARE_PORTS_LO, the first
    ephemeral port): a port the kernel hands out by itself (bind(0)) never lands there, so
    another process cannot take it between the choice and the bind."""
    hi = spare_ports_hi()
    with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
        assert hi == int(f.read().split()[0])
    ports = free_udp_ports(8)
    assert len(set(ports)) == 8 and all(SPARE_PORTS_LO <= p < hi for p in ports)
    assert ports_free(ports)
    plan = PortPlan.random_free(4, gcs_link=True)
    chosen = [p for i in range(4) for p in (plan.api_bind(i), plan.api_send(i), plan.gcs_bind(i))]
    assert all(SPARE_PORTS_LO <= p < hi for p in [*chosen, plan.gcs_send_port])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    assert s.getsockname()[1] >= hi  # where the kernel's own choices go
    s.close()
