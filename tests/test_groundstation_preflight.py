"""The ground station's pre-flight against an in-process mock fleet (loopback, random
ports): nothing arms on a mission that cannot be flown where the vehicles are, a booting
vehicle is waited for (and the user told), a vehicle heard under another system id is
named, and a refused arm shows the autopilot's words next to coopmav's in the CLI output,
the cycle log, the live view and the report."""

from __future__ import annotations

import contextlib
import dataclasses
import json

import numpy as np
import pytest
from rich.console import Console
from timing import NO_BOOT

from groundstation.fly import FlyConfig, GroundStation, default_agent_config, fly_sim
from groundstation.live import LiveView
from groundstation.staging import PreflightError, PreflightLimits
from offboard.agent import BOOTING_STATES
from offboard.clock import ScaledClock
from offboard.cycle_log import read_cycle_log
from offboard.frames import GeodeticPoint, enu_to_geodetic
from planner.mission import DEFAULTS, Origin
from scenarios.generate import abreast, straight_plan
from sitl_mock.endpoint import PortPlan
from sitl_mock.estimate import IDEAL, PX4_LIKE
from sitl_mock.fleet import DEFAULT_ORIGIN, Fleet, FleetConfig
from sitl_mock.geo import GeoOrigin

HOME = GeodeticPoint(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)
SPEED = 2.0


def _plan(n: int = 2, origin: GeodeticPoint | None = HOME):
    """The abreast plan about `origin` (None: left at the mission default)."""
    plan = straight_plan(abreast(n, spacing=3.0, length=6.0, duration=4.0, altitude=2.0))
    o = Origin(**DEFAULTS["origin"]) if origin is None else Origin(
        origin.lat_deg, origin.lon_deg, origin.alt_m)
    return dataclasses.replace(plan, mission=dataclasses.replace(plan.mission, origin=o))


@contextlib.contextmanager
def staged(plan, tmp_path, *, fleet_origin: GeodeticPoint = HOME, spawn_ne=None,
           urls=None, boot_s: float = 1.0, params=(), estimate=PX4_LIKE, **config):
    """A mock fleet spawned on the plan's starts (ground below them, in the frame of
    fleet_origin) and a ground station for it; yields (gs, fleet, said)."""
    n = len(plan.curves)
    spawn = spawn_ne or tuple((float(c.start[1]), float(c.start[0])) for c in plan.curves)
    fleet = Fleet(FleetConfig(n_vehicles=n, spawn_ne=spawn, ports=PortPlan.random_free(n),
                              origin=GeoOrigin(fleet_origin.lat_deg, fleet_origin.lon_deg,
                                               fleet_origin.alt_m),
                              speed_factor=SPEED, boot_s=boot_s, params=tuple(params),
                              estimate=estimate))
    said: list[str] = []
    cfg = FlyConfig(agent=default_agent_config(hold_s=0.5), connect_timeout_s=2.0, **config)
    gs = GroundStation(plan, urls(fleet) if urls else fleet.urls(), tmp_path, config=cfg,
                       clock=ScaledClock(SPEED), say=said.append)
    try:
        gs.open_links()
        fleet.start()
        yield gs, fleet, said
    finally:
        gs.close()
        fleet.stop()
    assert not any(c.armed for c in fleet.commanders), "a vehicle armed"


def test_a_booting_vehicle_is_waited_for_and_the_user_told(tmp_path):
    plan = _plan()
    with staged(plan, tmp_path, boot_s=2.0) as (gs, fleet, said):
        gs.preflight()
        assert "vehicle 1: PX4 still booting (system_status UNINIT), waiting up to 30 s" in said
        assert all(link.state().system_status == 3 for link in gs.links)
        assert fleet.t_s >= 2.0
        # What PX4 will do when the setpoints stop is said, per group of vehicles.
        # PX4's default (0, position hold) is made to land for the flight (--link-loss land).
        assert ("vehicles 1, 2: if coopmav's setpoints stop, PX4 lands where it is after 1 s "
                "(COM_OF_LOSS_T 1, COM_OBL_RC_ACT 4)") in "\n".join(said)
        assert "set from COM_OBL_RC_ACT = 0 (position hold) for the flight" in "\n".join(said)


def test_a_vehicle_that_stays_uninit_is_refused_after_the_boot_timeout(tmp_path):
    with staged(_plan(1), tmp_path, boot_s=60.0,
                preflight=PreflightLimits(boot_timeout_s=1.0)) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1 .* not ready after 1 s "
                                                 r"\(system_status UNINIT"):
            gs.preflight()


def test_a_vehicle_heard_under_another_system_id_is_named(tmp_path):
    with staged(_plan(2), tmp_path, urls=lambda f: f.urls()[::-1]) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1 .* not answering: .*heartbeats "
                           r"arrive from sysid 2, compid 1 on this link, not the mission's "
                           r"vehicle 1"):
            gs.preflight()


def test_a_mission_left_at_the_default_origin_is_refused_before_connecting(tmp_path):
    with staged(_plan(1, origin=None), tmp_path) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match="origin is left at its default"):
            gs.preflight()
        assert gs.links[0].state().sysid == 0  # never connected


def test_the_origin_can_be_taken_from_a_vehicle_and_is_said(tmp_path):
    plan = _plan(2, origin=None)
    # IDEAL: the positions are compared with the plan starts to 5 cm (frames, not EKF2).
    with staged(plan, tmp_path, origin_from_vehicle=1, estimate=IDEAL) as (gs, fleet, said):
        gs.preflight()
        o = gs.links[0].vehicle_origin
        assert (f"mission origin: vehicle 1's EKF origin, lat {o.lat_deg:.7f}, lon "
                f"{o.lon_deg:.7f}, alt {o.alt_m:.2f} m (--origin-from-vehicle 1)") in said
        assert gs.plan.mission.origin == Origin(o.lat_deg, o.lon_deg, o.alt_m)
        assert fleet.spawn_ned[0].tolist() == [0.0, 0.0, 0.0]  # vehicle 1's home is HOME
        # In the frame of vehicle 1's origin each vehicle stands below its plan start.
        for link, curve in zip(gs.links, gs.plan.curves, strict=True):
            np.testing.assert_allclose(link.state().p_enu[:2], curve.start[:2], atol=0.05)


def test_ekf_origins_far_from_the_mission_origin_are_refused(tmp_path):
    east_1km = enu_to_geodetic([1000.0, 0.0, 0.0], HOME)
    with staged(_plan(1, origin=east_1km), tmp_path) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1: its EKF origin .* is 1000\.0 m "
                                                 r"from the mission origin"):
            gs.preflight()


def test_a_vehicle_far_from_its_start_is_refused(tmp_path):
    plan = _plan(1)
    spawn = ((float(plan.curves[0].start[1]) + 40.0, float(plan.curves[0].start[0])),)
    with staged(plan, tmp_path, spawn_ne=spawn) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1 is 40\.\d m from its plan start"):
            gs.preflight()


def test_a_plan_leaving_the_mission_geofence_is_refused_before_connecting(tmp_path):
    plan = _plan(2)
    fenced = dataclasses.replace(plan, mission=dataclasses.replace(
        plan.mission, geofence=dataclasses.replace(plan.mission.geofence, ceiling=1.5)))
    with staged(fenced, tmp_path) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1: the plan leaves the geofence "
                                                 r".* z = 2\.00 m .* beyond 1\.50 m"):
            gs.preflight()
        assert gs.links[0].state().sysid == 0


def test_a_failsafe_that_would_drop_the_vehicle_is_refused(tmp_path):
    with staged(_plan(1), tmp_path, params=(("COM_OBL_RC_ACT", 7),)) as (gs, _fleet, _said):
        with pytest.raises(PreflightError, match=r"vehicle 1 .* COM_OBL_RC_ACT 7: PX4 disarms "
                                                 r"\(motors off: it falls\)"):
            gs.preflight()


@pytest.mark.slow
def test_a_refused_arm_shows_the_autopilots_words_next_to_coopmavs(tmp_path):
    """MAV_FWDEXTSP = 0: the vehicle ignores the setpoints, so OFFBOARD (asked while
    disarmed) is taken but arming is refused ("no offboard signal"). The agent stops with
    coopmav's reason; the autopilot's words are next to it everywhere the user looks."""
    seen = {}
    said: list[str] = []
    result = fly_sim(_plan(1), tmp_path, speed_factor=SPEED, say=said.append,
                     config=FlyConfig(agent=default_agent_config(hold_s=0.5)),
                     fleet_params=(("MAV_FWDEXTSP", 0),), **NO_BOOT,
                     on_start=lambda gs, fleet: seen.update(gs=gs))
    (report,) = result.reports
    assert report.phase.value == "aborted" and report.reason.startswith("arm refused")
    assert "TEMPORARILY_REJECTED" in report.reason
    px4 = "Arming denied: no offboard signal"
    outcome = result.summary["outcomes"]["1"]
    assert outcome["reason"] == report.reason and px4 in outcome["px4"]
    assert result.summary["vehicles_arrived"] == 0
    md = (tmp_path / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| 1 |"))
    assert "arm refused" in row and px4 in row
    assert "vehicle 1, t = " in md and f"CRITICAL: {px4}" in md
    _cycles, events = read_cycle_log(tmp_path / "vehicle_1.jsonl")
    assert {"event": "statustext", "detail": f"CRITICAL: {px4}"} in [
        {k: e[k] for k in ("event", "detail")} for e in events]
    run = json.loads((tmp_path / "run.json").read_text())
    assert any(text == px4 for _t, _sev, text in run["statustexts"]["1"])
    console = Console(record=True, width=400)
    live = LiveView(seen["gs"])
    console.print(live.table())
    text = console.export_text()
    assert "coopmav: arm refused" in text and f"PX4: {px4}" in text
    assert any("vehicle 1 coopmav aborted: arm refused" in m for m in live.messages())
    assert any(f"vehicle 1 PX4 CRITICAL: {px4}" in m for m in live.messages())


@pytest.mark.slow
def test_one_vehicle_flies_and_gets_a_full_report(tmp_path):
    # At the file's SPEED: the mission clock is the in-process mock's simulated time, so a
    # loaded machine slows both, and nothing here is a tracking bound.
    result = fly_sim(_plan(1), tmp_path, speed_factor=SPEED, **NO_BOOT,
                     config=FlyConfig(agent=default_agent_config(hold_s=0.5)))
    s = result.summary
    assert "error" not in s, s
    assert s["vehicles"] == s["vehicles_arrived"] == 1 and s["min_separation_m"] is None
    assert s["max_tracking_error_m"] is not None and s["arrival_spread_s"] == 0.0
    for name in ("report.md", "summary.json", "paths_3d.png", "separation.png"):
        assert (tmp_path / name).stat().st_size > 0, name


def test_a_vehicle_left_disarmed_in_offboard_is_switched_to_hold(tmp_path):
    """After an offboard flight PX4 SITL can be left disarmed in OFFBOARD, where with no
    setpoints its arming checks fail (UNINIT): the ground station switches it to HOLD, says
    so, and goes on."""
    with staged(_plan(1), tmp_path, boot_s=0.0) as (gs, fleet, said):
        assert fleet.commanders[0].command(176, (1.0, 6.0, 0.0), fleet.t_s) == 0
        # The vehicle has been left so: the link has heard it (on a busy machine the next
        # heartbeat can come after preflight has begun, which then finds nothing to do).
        link, deadline = gs.links[0], gs.clock.now() + 10.0
        while not (link.state().mode.name == "OFFBOARD"
                   and link.state().system_status in BOOTING_STATES):
            assert gs.clock.now() < deadline, link.state()
            link.poll(0.01)
        gs.preflight()
        assert ("vehicle 1: disarmed in OFFBOARD with no setpoints, so PX4 reports UNINIT: "
                "switching it to HOLD") in said
        assert gs.links[0].state().mode.name == "HOLD"
