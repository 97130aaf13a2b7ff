"""Ground station end to end over real MAVLink/UDP on loopback (in-process mock fleet).

A short 3-vehicle abreast mission flown at 2× real time: staging (pre-stream, OFFBOARD,
arm, transit), coordinated tracking with γ over UDP, hold, landing; then the run directory
(report, PNGs, summary.json, cycle logs, a .tlog pymavlink can read) and a clean shutdown.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import threading
import time

import numpy as np
import pytest
from rich.console import Console
from timing import NO_BOOT, flown_under, run_allowances

from coordination.coordinator import OffsetSchedule
from groundstation.fly import (
    START_MARGIN_MIN_S,
    FlyConfig,
    StagingBudget,
    controller_for,
    default_agent_config,
    fly_sim,
)
from groundstation.live import LiveView
from groundstation.staging import PreflightError, agent_segments, check_transits, staging_transits
from offboard.agent import AgentConfig, Phase
from offboard.clock import EpochClock
from offboard.control import VirtualTarget
from offboard.yaw import HoldHeading
from planner.bernstein import Bernstein
from scenarios.generate import abreast, straight_plan
from sitl_mock.endpoint import free_udp_ports, ports_free

PLAN = straight_plan(abreast(3, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
FAST = FlyConfig(agent=default_agent_config(hold_s=0.5))


class MavsdkWatcher(threading.Thread):
    """MAVSDK as a GCS in its own thread/event loop: records the flight modes and armed
    state it sees of the first autopilot on `url` until `stop` is set; `listening` is set
    once MAVSDK is up and listening."""

    def __init__(self, url: str) -> None:
        super().__init__(name="mavsdk-watch", daemon=True)
        self.url = url
        self.stop = threading.Event()
        self.listening = threading.Event()
        self.modes: set[str] = set()
        self.seen: list[tuple[float, str]] = []  # (monotonic s, what) for failure messages
        self.armed_seen = False
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._watch())
        except BaseException as exc:  # reported to the test
            self.error = exc

    async def _watch(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as mavsdk:
            await mavsdk.add_any_connection(self.url)
            self.listening.set()
            system = await mavsdk.first_autopilot(timeout_s=20.0)
            self.seen.append((time.monotonic(), "autopilot found"))
            if system is None:
                raise AssertionError("MAVSDK saw no autopilot on the relayed GCS stream")
            tel = TelemetryAsync(system)

            async def modes() -> None:
                async for mode in tel.subscribe_flight_mode():
                    self.modes.add(mode.name)
                    self.seen.append((time.monotonic(), mode.name))

            async def armed() -> None:
                async for a in tel.subscribe_armed():
                    self.armed_seen |= bool(a)

            tasks = [asyncio.create_task(modes()), asyncio.create_task(armed())]
            await asyncio.to_thread(self.stop.wait)
            for task in tasks:
                task.cancel()




@pytest.mark.slow
def test_flies_a_coordinated_mission_and_writes_the_run(tmp_path):
    before = set(threading.enumerate())  # what earlier tests left is not this flight's
    seen = {}

    def on_start(gs, fleet):
        seen["gs"], seen["fleet"] = gs, fleet
        seen["threads"] = {t.name for t in threading.enumerate()}
        stop_mock = gs.after_flight

        def after_flight():  # the mock stops once the flight is over, before the report
            seen["after_flight"] = (fleet.running, (tmp_path / "summary.json").exists())
            stop_mock()
        gs.after_flight = after_flight

    (watch_port,) = free_udp_ports(1)
    watcher = MavsdkWatcher(f"udpin://127.0.0.1:{watch_port}")
    watcher.start()
    # The flight starts once MAVSDK listens (its start-up time must not decide what it sees).
    assert watcher.listening.wait(30.0), watcher.error
    t_fly = time.monotonic()
    try:
        result = fly_sim(PLAN, tmp_path, speed_factor=2.0, config=FAST, on_start=on_start,
                         gcs_forward=("127.0.0.1", watch_port), **NO_BOOT)
    finally:
        watcher.stop.set()
        watcher.join(timeout=10.0)
    # MAVSDK, listening where a GCS would, watched a vehicle through the ground station's
    # relay: it saw the vehicle armed in OFFBOARD, then landing.
    assert watcher.error is None, watcher.error
    assert {"OFFBOARD", "LAND"} <= watcher.modes, (
        [(round(t - t_fly, 2), what) for t, what in watcher.seen], time.monotonic() - t_fly)
    assert watcher.armed_seen
    assert [r.phase for r in result.reports] == [Phase.DONE] * 3, result.reports
    assert seen["after_flight"] == (True, False) and not seen["fleet"].running
    budget = seen["gs"].staging  # the pre-flight checks timed every vehicle's answers
    assert 0.0 < budget.round_trip_s < FAST.agent.command_timeout_s, budget
    s = result.summary
    track_m, late_s = run_allowances(s, PLAN)  # what this run's own loop lateness adds
    assert s["vehicles_arrived"] == 3
    assert s["arrival_spread_s"] < 0.1 + late_s
    assert s["min_separation_m"] >= PLAN.mission.separation.distance
    assert s["max_tracking_error_m"] < 1.0 + track_m
    assert 0.0 < s["mock_realtime_factor"] <= 1.05   # measured, whatever the machine did
    assert s["gamma_packets_sent"] > 0 and s["gamma_packets_lost"] >= 0
    for name in ("report.md", "summary.json", "run.json", "plan.json", "paths_3d.png",
                 "paths_2d.png", "gamma.png", "coordination_error.png", "tracking_error.png",
                 "separation.png", "mu_hat.png", "vehicle_1.jsonl", "gamma_3.jsonl"):
        assert (tmp_path / name).stat().st_size > 0, name
    # The telemetry log is a real MAVLink tlog: pymavlink reads every vehicle's heartbeats.
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    autopilots, others = set(), set()
    try:
        while (msg := mlog.recv_match(type="HEARTBEAT")) is not None:
            is_px4 = msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
            (autopilots if is_px4 else others).add(msg.get_srcSystem())
    finally:
        mlog.close()
    assert autopilots == {1, 2, 3}
    assert others  # the GCS's own heartbeats, relayed back to the vehicles, are logged too
    # The live table renders every vehicle from the ground station's state.
    console = Console(record=True, width=120)
    console.print(LiveView(seen["gs"]).table())
    text = console.export_text()
    assert all(f" {vid} " in text for vid in (1, 2, 3)) and "done" in text
    # Nothing is left behind: the flight's threads end (each waited for, up to a hang
    # guard: a loaded machine may hold one over its last step), every port can be bound
    # again.
    ours = [t for t in set(threading.enumerate()) - before
            if t.name.startswith(("sitl_mock", "link", "tlog", "live"))]
    for t in ours:
        t.join(timeout=30.0)
    assert not [t.name for t in ours if t.is_alive()]
    ports = seen["fleet"].config.ports
    assert ports_free([ports.api_send(i) for i in range(3)] + [ports.api_bind(i) for i in range(3)]
                      + [ports.gcs_send_port])


def test_staging_budget_grows_with_the_round_trips_the_checks_measured():
    """The staging budget is the pre-stream plus a round trip (and a control period) per
    vehicle secured before the agents start and per staging command; the margin ten round
    trips, never below its floor; a vehicle that did not answer falls back to the fixed
    budget (two thirds of the command timeout, 2 s); a configured margin is kept."""
    cfg = default_agent_config()
    period = 1.0 / cfg.rate_hz
    quiet = StagingBudget.derive(0.01, 3, cfg, None)
    assert quiet.staging_s == pytest.approx(cfg.prestream_s + 5 * (0.01 + period))
    assert quiet.margin_s == START_MARGIN_MIN_S
    loaded = StagingBudget.derive(0.3, 3, cfg, None)
    assert loaded.staging_s == pytest.approx(cfg.prestream_s + 5 * (0.3 + period))
    assert loaded.margin_s == pytest.approx(10 * 0.3) and loaded.margin_s > quiet.margin_s
    assert StagingBudget.derive(0.01, 0, cfg, None).staging_s < quiet.staging_s
    silent = StagingBudget.derive(float("nan"), 3, cfg, None)
    assert silent.staging_s == pytest.approx(cfg.prestream_s + 2 * cfg.command_timeout_s / 3)
    assert silent.margin_s == 2.0
    assert "no command round trip measured" in silent.line()
    assert StagingBudget.derive(0.3, 3, cfg, 1.5).margin_s == 1.5
    assert "slowest command round trip 300 ms" in loaded.line()


def test_staging_refuses_transits_that_cross():
    starts = np.array([c.start for c in PLAN.curves])
    swapped = starts[[1, 0, 2]] - [0.0, 0.0, 3.0]  # on the ground under each other's start
    transits = staging_transits(PLAN, swapped, 0.0, 30.0, AgentConfig())
    with pytest.raises(PreflightError, match="transits of vehicles 1 and 2"):
        check_transits(PLAN, transits)
    ok = staging_transits(PLAN, starts - [0.0, 0.0, 3.0], 0.0, 30.0, AgentConfig())
    check_transits(PLAN, ok)
    assert all(abs(s.tf - 30.0) < 1e-9 for s in ok)  # all end at the common start time


def test_transit_to_a_plan_leaving_rest_with_acceleration_ends_on_a_hover():
    """Vehicle 1's curve leaves rest with p̈ = 20 (b − a)/T² ≠ 0 (control points a, a, b, …),
    vehicle 2's at hover. Both transits from the ground below must stay on the straight line
    to the start (no excursion a T²/20 past it) and end at rest with p̈ = 0, and the fleet
    must begin tracking with virtual times at most one setpoint period apart."""
    straight = straight_plan(abreast(2, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
    a, b = straight.curves[0].start, straight.curves[0].end
    plan = dataclasses.replace(straight, curves=(
        Bernstein(np.column_stack([a, a, b, b, b, b]), 0.0, 5.0), straight.curves[1]))
    cfg = default_agent_config()
    assert np.linalg.norm(VirtualTarget(plan.curves[:1]).at(0.0).a_enu) > 1.0
    starts = np.array([c.start for c in plan.curves])
    p0 = starts - [0.0, 0.0, 2.0]
    for seg, lo, hi in zip(staging_transits(plan, p0, 0.0, 10.0, cfg), p0, starts,
                           strict=True):
        u = (hi - lo) / np.linalg.norm(hi - lo)
        rel = seg.cpts - lo[:, None]
        along = u @ rel  # the hull of the control points is the curve's bound (P2)
        np.testing.assert_allclose(rel - np.outer(u, along), 0.0, atol=1e-6)  # µm
        assert along.min() >= -1e-6 and along.max() <= np.linalg.norm(hi - lo) + 1e-6
        np.testing.assert_allclose(seg.diff(1)(seg.tf), 0.0, atol=1e-6)
        np.testing.assert_allclose(seg.diff(2)(seg.tf), 0.0, atol=1e-6)
    targets = [VirtualTarget(agent_segments(c, cfg.rate_hz)) for c in plan.curves]
    t_starts = [vt.t_start for vt in targets]
    assert t_starts[0] < 0.0 == t_starts[1]  # only vehicle 1 needs the hover
    assert max(t_starts) - min(t_starts) <= 1.0 / cfg.rate_hz + 1e-12
    hover = targets[0].at(t_starts[0])
    np.testing.assert_allclose(hover.p_enu, a)
    assert not hover.v_enu.any() and not hover.a_enu.any()
    with pytest.raises(ValueError, match="rate_hz"):
        agent_segments(plan.curves[0], 0.0)


def test_epoch_clock_is_shared_by_construction():
    epoch = time.time() - 5.0
    a, b = EpochClock(epoch), EpochClock(epoch, 2.0)
    assert a.now() == pytest.approx(5.0, abs=0.05)
    assert b.now() == pytest.approx(10.0, abs=0.1)
    with pytest.raises(ValueError, match="epoch_unix"):
        EpochClock(float("nan"))


def test_offset_schedule_is_piecewise_constant_and_validated():
    s = OffsetSchedule((0.0, 2.0, 5.0), (0.0, -1.5, 1.0))
    assert [s.at(t) for t in (-1.0, 0.0, 1.9, 2.0, 4.0, 9.0)] == [0.0, 0.0, 0.0, -1.5, -1.5, 1.0]
    with pytest.raises(ValueError, match="increase"):
        OffsetSchedule((0.0, 0.0), (0.0, 1.0))


def test_flight_controller_follows_px4s_yaw_gain_and_holds_the_heading():
    """`controller_for`: PX4's yaw attitude gain MC_YAW_P is k_R,yaw (roll and pitch fly
    k_R = 10, the B.3.4 reading), the heading is held, and the flight law leaves Lemma 1
    room for the 4 m/s² the bundled missions plan (‖p̈_d‖ < accel_margin_mps2)."""
    ctl = controller_for({"MC_YAW_P": 2.8, "SIH_MASS": 1.2, "SIH_KDV": 1.0})
    c = ctl.config
    assert (c.kR, c.kR_yaw) == (10.0, 2.8)
    assert isinstance(ctl.yaw, HoldHeading)
    assert (c.mass_kg, c.drag_n_s_per_m) == (1.2, 1.0)
    assert c.accel_margin_mps2 > 4.0
    assert controller_for({}).config.kR_yaw == 2.8  # no MC_YAW_P: PX4's default


@pytest.mark.slow
def test_a_mock_fleet_in_its_own_process_flies_the_mission(tmp_path):
    """`fly_sim(mock_process=True)` (`fly --sim --mock-process`): the mock runs in a child
    process at real time, by default `MOCK_PRIORITY` less nice than the ground station if
    it may (said to the user, in the summary), the mission on a real-time clock; the fleet
    arrives together and the child's pace is reported."""
    import subprocess
    import sys

    from groundstation.fly import MOCK_PRIORITY, FlyConfig, default_agent_config, fly_sim
    from scenarios.generate import abreast, straight_plan

    plan = straight_plan(abreast(2, spacing=3.0, length=6.0, duration=4.0, altitude=2.0))
    fleets, said = [], []
    result = fly_sim(plan, tmp_path, config=FlyConfig(agent=default_agent_config(hold_s=0.5)),
                     mock_process=True, say=said.append, **NO_BOOT,
                     on_start=lambda gs, fleet: fleets.append(fleet))
    own = os.getpriority(os.PRIO_PROCESS, 0)  # what a process may not lower without root
    may = subprocess.run([sys.executable, "-c", "import os; os.nice(-1)"]).returncode == 0
    want = max(own - MOCK_PRIORITY, -20) if may else own
    assert fleets[0].niceness == want, (fleets[0].niceness, want)
    assert result.summary["mock_niceness"] == want
    line = (f"mock process at niceness {want} " if may else
            f"mock process at the ground station's niceness ({own})")
    assert any(x.startswith(line) for x in said), said
    s = result.summary
    assert s["vehicles_arrived"] == 2, (s, flown_under(s))
    assert s["min_separation_m"] >= plan.mission.separation.distance
    assert s["mock_realtime_factor"] is not None and s["mock_realtime_factor"] > 0.5, \
        flown_under(s)
    assert s["mock_min_speed_fraction"] is not None
