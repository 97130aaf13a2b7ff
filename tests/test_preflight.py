"""Pre-flight checks of `groundstation.staging` (pure functions over the plan and what the
links report) and the STATUSTEXT reassembly of `offboard.link`, on hand-made inputs with
known answers: PX4 SITL's own SYS_STATUS / ESTIMATOR_STATUS words, a mission origin left at
its default, origins thousands of km apart, curves that bulge out of a box by a known
amount, transits that are too long or too fast, PX4's failsafe settings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from groundstation.staging import (
    Geofence,
    PreflightError,
    check_ekf_origins,
    check_geofence,
    check_origin,
    check_transit_bounds,
    health_problems,
    mission_geofence,
    offboard_loss_failsafe,
    px4_words,
)
from offboard import frames
from offboard.frames import GeodeticPoint
from offboard.link import StatusText, StatustextAssembler, VehicleHealth
from planner.bernstein import Bernstein
from planner.mission import DEFAULTS, Origin, mission_from_dict
from scenarios.generate import abreast

HOME = GeodeticPoint(47.397742, 8.545594, 488.0)  # PX4 SITL's default home
# PX4 SITL (SIH) after boot and while booting (observed): present, enabled, health.
PX4_READY = (0x0300402F, 0x0301402F, 0x1320C83F)
PX4_BOOTING = (0x0300400F, 0x0301400F, 0x0320883F)


def _health(sensors=PX4_READY, **kw) -> VehicleHealth:
    base = dict(system_status=3, sensors_present=sensors[0], sensors_enabled=sensors[1],
                sensors_health=sensors[2], battery_remaining_pct=100, battery_voltage_v=16.2,
                gps_fix_type=3, gps_satellites=10, estimator_flags=0x3FF, home_known=True,
                t_sys_status=0.0, t_gps=0.0, t_estimator=0.0)
    return VehicleHealth(**{**base, **kw})


# ----------------------------------------------------------------------------- origin
def test_a_mission_left_at_the_default_origin_is_refused_saying_so():
    placed = abreast(2)
    check_origin(placed)
    mission = dataclasses.replace(placed, origin=Origin(**DEFAULTS["origin"]))
    assert mission.origin_is_default
    with pytest.raises(PreflightError, match=r"origin is left at its default \(0, 0, 0\)"):
        check_origin(mission)


def test_ekf_origins_far_from_the_mission_origin_are_refused_naming_the_distance():
    # The issue's case: the default origin (0°, 0°) against PX4's Zürich home is 5,335 km.
    nowhere = GeodeticPoint(0.0, 0.0, 0.0)
    with pytest.raises(PreflightError, match=r"vehicle 2: its EKF origin .* is 5,3\d\d\.\d km"):
        check_ekf_origins(nowhere, {1: nowhere, 2: HOME}, 100.0)
    east_150 = frames.enu_to_geodetic([150.0, 0.0, 0.0], HOME)
    with pytest.raises(PreflightError, match=r"vehicle 1: .* is 150\.0 m .*east 150 m"):
        check_ekf_origins(HOME, {1: east_150}, 100.0)
    check_ekf_origins(HOME, {1: frames.enu_to_geodetic([4.0, 0.0, 0.8], HOME),
                             2: frames.enu_to_geodetic([90.0, 30.0, 0.0], HOME)}, 100.0)


# ----------------------------------------------------------------------------- geofence
def _mission(**extra):
    return mission_from_dict({
        "name": "fence", "dynamics": {"model": "multirotor"}, "timing": {"kind": "fixed",
                                                                         "t_final": 4.0},
        "obstacles": [{"center": [5.0, 20.0, 2.0], "radius": 1.0}],
        "vehicles": [{"id": 1, "start": [0.0, 0.0, 2.0], "goal": [10.0, 0.0, 3.0]}], **extra})


def test_derived_geofence_is_the_mission_box_grown_by_the_margin():
    fence = mission_geofence(_mission())
    m = DEFAULTS["geofence"]["margin"]
    # z: obstacle bottom 2 − 1 − margin, but no lower than altitude_floor (0, the ground).
    np.testing.assert_allclose(fence.lo, [0.0 - m, 0.0 - m, max(1.0 - m, 0.0)])
    np.testing.assert_allclose(fence.hi, [10.0 + m, 21.0 + m, 3.0 + m])  # obstacle y 20 + 1
    fence = mission_geofence(_mission(geofence={"floor": 0.5, "ceiling": 12.0, "margin": 1.0}))
    np.testing.assert_allclose(fence.lo, [-1.0, -1.0, 0.5])
    np.testing.assert_allclose(fence.hi, [11.0, 22.0, 12.0])
    fence = mission_geofence(_mission(geofence={"min": [-2, -2, 0], "max": [12, 3, 9]}))
    np.testing.assert_allclose([fence.lo, fence.hi], [[-2, -2, 0], [12, 3, 9]])
    assert "given" in fence.source


@pytest.mark.parametrize("fence, message", [
    ({"min": [0, 0, 0]}, "geofence.max: give both"),
    ({"min": [0, 0, 0], "max": [1, 0, 1]}, "geofence.max: must exceed min"),
    ({"floor": 3.0, "ceiling": 2.0}, "geofence.ceiling: must exceed the floor"),
    ({"margin": -1.0}, "geofence.margin: must be >= 0"),
    ({"roof": 3.0}, "geofence.roof: unknown key"),
])
def test_geofence_errors_name_the_field(fence, message):
    with pytest.raises(ValueError, match=message):
        _mission(geofence=fence)


def test_geofence_is_part_of_the_mission_round_trip():
    m = _mission(geofence={"floor": 0.5, "min": [-1, -1, 0], "max": [11, 2, 6]})
    assert mission_from_dict(m.to_dict()).geofence == m.geofence


def test_a_plan_bulging_out_of_the_fence_is_refused_where_it_leaves():
    """A quadratic in y from 0 through 0 with control point 2: its peak is 1 m (at the
    midpoint), the fence's y limit 0.5 m: it leaves by 0.5 m at t = 2 s. Its control
    points poke out to 2 m in the other case too, while the curve peaks at 0.4 m: the
    convex hull alone would refuse it, the certified maximum does not."""
    fence = Geofence(np.array([-1.0, -1.0, 0.0]), np.array([11.0, 0.5, 5.0]), "test")
    out = Bernstein(np.array([[0.0, 5.0, 10.0], [0.0, 2.0, 0.0], [2.0, 2.0, 2.0]]), 0.0, 4.0)
    with pytest.raises(PreflightError, match=r"vehicle 3: the plan leaves the geofence .*"
                                             r"y = 1\.00 m at t = 2\.00 s, 0\.50 m beyond"):
        check_geofence(fence, {1: [fence_inside()], 3: [out]})
    bulge = Bernstein(np.array([[0.0, 2.5, 5.0, 7.5, 10.0], [0.0, -0.8, 2.0, -0.8, 0.0],
                                [2.0, 2.0, 2.0, 2.0, 2.0]]), 0.0, 4.0)
    assert bulge.cpts[1].max() > fence.hi[1] and max(bulge(np.linspace(0, 4, 401))[1]) < 0.5
    check_geofence(fence, {1: [bulge]})


def fence_inside() -> Bernstein:
    return Bernstein(np.array([[0.0, 10.0], [0.0, 0.0], [2.0, 2.0]]), 0.0, 4.0)


# ----------------------------------------------------------------------------- transits
def test_a_vehicle_far_from_its_start_or_a_fast_transit_is_refused():
    start = np.array([0.0, 0.0, 2.0])
    near = Bernstein(np.column_stack([[3.0, 4.0, 0.0]] * 3 + [start] * 3), 0.0, 5.0)
    check_transit_bounds([1], np.array([[3.0, 4.0, 0.0]]), [near], 30.0, 5.0)
    far_p0 = np.array([[0.0, 40.0, 0.0]])
    far = Bernstein(np.column_stack([far_p0[0]] * 3 + [start] * 3), 0.0, 20.0)
    with pytest.raises(PreflightError, match=r"vehicle 7 is 40\.0 m from its plan start .* "
                                             r"farther than --max-transit-m 30 m"):
        check_transit_bounds([7], far_p0, [far], 30.0, 5.0)
    # 5 m in 1 s, rest to rest: a quintic peaking at 15/8 · 5 = 9.375 m/s.
    fast = Bernstein(np.column_stack([[5.0, 0.0, 2.0]] * 3 + [start] * 3), 0.0, 1.0)
    with pytest.raises(PreflightError, match=r"vehicle 2: its transit .* needs 9\.38 m/s"):
        check_transit_bounds([2], np.array([[5.0, 0.0, 2.0]]), [fast], 30.0, 5.0)


# ----------------------------------------------------------------------------- health
def test_px4_sitl_ready_is_healthy_and_booting_is_not():
    assert health_problems(_health(), 30.0) == []
    booting = health_problems(_health(PX4_BOOTING), 30.0)
    assert booting == ["unhealthy: position control",
                       "PX4's arming checks do not pass (SYS_STATUS pre-arm bit clear)"]


@pytest.mark.parametrize("change, problem", [
    ({"sensors_health": PX4_READY[2] & ~0x20}, "unhealthy: GPS"),
    ({"sensors_health": PX4_READY[2] & ~0x06}, "unhealthy: accelerometer, magnetometer"),
    ({"sensors_health": None}, "no SYS_STATUS"),
    ({"gps_fix_type": 2, "gps_satellites": 4}, "GPS fix 2-D (4 satellites), a 3-D fix"),
    ({"gps_fix_type": None}, "no GPS_RAW_INT"),
    ({"estimator_flags": 0x3FF & ~0x0A}, "estimator has no valid horizontal velocity, "
                                         "horizontal position"),
    ({"estimator_flags": 0x3FF | 0x400}, "estimator reports GPS glitch"),
    ({"home_known": False}, "no home position"),
    ({"battery_remaining_pct": 21}, "battery at 21 % (< 30 %)"),
])
def test_each_health_problem_is_named(change, problem):
    problems = health_problems(_health(**change), 30.0)
    assert len(problems) == 1 and problems[0].startswith(problem), problems


def test_unknown_estimator_and_battery_are_not_held_against_the_vehicle():
    assert health_problems(_health(estimator_flags=None, battery_remaining_pct=-1), 30.0) == []


# ----------------------------------------------------------------------------- failsafe
@pytest.mark.parametrize("action, says, refused", [
    (0, "switches to Position mode and hovers where it is after 1 s", False),
    (4, "lands where it is after 1 s", False),
    (5, "holds where it is", False),
    (3, "returns to launch", False),
    (1, "Altitude mode, which holds no position", True),
    (2, "Stabilized mode", True),
    (6, "terminates the flight", True),
    (7, "disarms (motors off: it falls)", True),
    (9, "action 9 (unknown)", True),
])
def test_what_px4_does_when_setpoints_stop_is_said_and_useless_actions_refused(
        action, says, refused):
    text, why = offboard_loss_failsafe({"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": action,
                                        "NAV_DLL_ACT": 0, "COM_DL_LOSS_T": 10.0}, 2.0)
    assert says in text and f"COM_OBL_RC_ACT {action}" in text
    assert "without coopmav's heartbeat for 10 s it does nothing more (NAV_DLL_ACT 0)" in text
    assert bool(why) == refused, why


def test_a_long_or_unknown_offboard_loss_timeout_is_refused():
    _, why = offboard_loss_failsafe({"COM_OF_LOSS_T": 5.0, "COM_OBL_RC_ACT": 4}, 2.0)
    assert "COM_OF_LOSS_T 5 s" in why and "at most 2 s" in why
    _, why = offboard_loss_failsafe({"COM_OBL_RC_ACT": 4}, 2.0)
    assert "COM_OF_LOSS_T not read" in why


# ----------------------------------------------------------------------------- PX4's words
def test_statustext_chunks_are_reassembled_as_px4_sends_them():
    """PX4 `streams/STATUSTEXT.hpp`: one id per text, 50-character chunks, the last one
    shorter (seen on PX4 SITL: "Arming denied: Resolve system health failures firs" + "t")."""
    asm = StatustextAssembler(timeout_s=0.5)
    assert asm.feed(0.0, 2, b"Arming denied: Resolve system health failures firs", 7, 0) == []
    (done,) = asm.feed(0.01, 2, b"t\t\x00\x00", 7, 1)
    assert (done.t, done.severity, done.text) == (0.0, 2, "Arming denied: Resolve system "
                                                           "health failures first")
    assert str(done) == "CRITICAL: Arming denied: Resolve system health failures first"
    (short,) = asm.feed(1.0, 6, "Armed by external command", 8, 0)
    assert short.text == "Armed by external command"
    # Exactly 50 characters and nothing after it: given up on after the timeout.
    fifty = "x" * 50
    assert asm.feed(2.0, 4, fifty, 9, 0) == [] and asm.flush(2.4) == []
    assert [st.text for st in asm.flush(2.6)] == [fifty]
    # A lost chunk (seq 0 then 2) ends the first text with what arrived.
    asm.feed(3.0, 4, "a" * 50, 10, 0)
    done = asm.feed(3.1, 4, "b", 10, 2)
    assert [st.text for st in done] == ["a" * 50, "b"]


def test_px4_words_keep_refusals_and_warnings_once_latest_last():
    texts = [StatusText(1.0, 6, "Armed by external command"),
             StatusText(2.0, 2, "Arm auth: No response"),
             StatusText(2.1, 2, "Arming denied: Resolve system health failures first"),
             StatusText(2.2, 2, "Arm auth: No response")]
    assert px4_words(texts) == ("; PX4 says: Arming denied: Resolve system health failures "
                                "first | Arm auth: No response")
    assert px4_words(texts, since=3.0) == ""
