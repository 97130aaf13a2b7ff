"""Faults the ground station must survive, flown over MAVLink/UDP on loopback (mock fleet).

- one vehicle's link dies mid-mission (a relay between it and the ground station is cut):
  its autopilot fails safe, the ground station reports it, the others drop it and finish;
- 30 % of γ packets lost: the mission completes and reports the loss and arrival spread;
- a vehicle pushed back by wind: the others slow down (ᾱ through consensus), separation ≥ E;
- Ctrl-C during the flight: every vehicle is commanded to LAND, nothing is left running.
"""

from __future__ import annotations

import _thread
import dataclasses
import threading

import numpy as np
import pytest
from faultkit import Relay, mock_fleet
from timing import NO_BOOT, at, run_allowances

from groundstation.fly import FlyConfig, GroundStation, default_agent_config, fly_sim
from groundstation.report import load_vehicle
from offboard.agent import Phase
from offboard.frames import enu_to_ned
from scenarios.generate import abreast, straight_plan
from sitl_mock.endpoint import PortPlan

PLAN = straight_plan(abreast(3, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
FAST = FlyConfig(agent=default_agent_config(hold_s=0.5))
SPEED = 2.0


def arrivals(result) -> dict[int, float]:
    return {int(k): v for k, v in result.summary["arrival_times_s"].items()}


@pytest.mark.slow
def test_link_dies_mid_mission_vehicle_fails_safe_others_finish(tmp_path):
    n = len(PLAN.curves)
    ports = PortPlan.random_free(n, gcs_link=False)
    fleet = mock_fleet(PLAN, ports, SPEED)
    relay = Relay(ports.api_send(1))  # vehicle 2 talks to us through the relay
    urls = fleet.urls()
    urls[1] = f"udpin://127.0.0.1:{relay.link_port}"
    clock = fleet.clock()
    gs = GroundStation(PLAN, urls, tmp_path, config=FAST, clock=clock)
    try:
        gs.open_links()
        fleet.start()
        gs.preflight()
        cut_at = gs.start_t + 2.0  # two seconds into tracking
        at(clock, cut_at, relay.cut.set)
        result = gs.run()
        mode_after = fleet.commanders[1].mode_name()
    finally:
        gs.close()
        fleet.stop()
        relay.close()
    phases = [r.phase for r in result.reports]
    assert phases[0] is Phase.DONE and phases[2] is Phase.DONE
    assert phases[1] in (Phase.ABORTED, Phase.FAILSAFE)
    # The vehicle's own autopilot took over (offboard-loss failsafe), not us.
    assert mode_after != "OFFBOARD"
    s = result.summary
    assert s["vehicles_arrived"] == 2
    assert s["outcomes"]["2"]["phase"] in ("aborted", "failsafe")
    assert "vehicle 2" in (tmp_path / "report.md").read_text()
    # The others dropped it from coordination within the neighbour timeout of its last
    # γ report (its last coordination step: the agent stops once its telemetry is stale),
    # up to one period plus the lateness vehicle 1's loop measured of itself.
    v1, v2 = load_vehicle(tmp_path, 1), load_vehicle(tmp_path, 2)
    t_last = float(v2.gamma["t"].max())
    assert t_last >= cut_at - 0.1, (t_last, cut_at)  # it coordinated until the cut
    period = 1.0 / FAST.agent.rate_hz
    after = v1.cycles["t"] > t_last
    late_s = float(np.max(v1.cycles["jitter_s"][after], initial=0.0))
    t_dropped = t_last + FAST.gamma_timeout_s + period + late_s
    late = [nb for t, nb in zip(v1.gamma["t"], v1.gamma["neighbours"], strict=True)
            if t > t_dropped]
    assert late and all(2 not in nb for nb in late), (t_last, t_dropped)


@pytest.mark.slow
def test_thirty_percent_gamma_loss_completes(tmp_path):
    cfg = dataclasses.replace(FAST, gamma_drop=0.3)
    result = fly_sim(PLAN, tmp_path, speed_factor=SPEED, config=cfg, **NO_BOOT)
    s = result.summary
    assert s["vehicles_arrived"] == 3
    assert s["arrival_spread_s"] is not None
    assert s["arrival_spread_s"] < 0.2 + run_allowances(s, PLAN)[1]
    assert 0.25 < s["gamma_packets_lost"] / s["gamma_packets_sent"] < 0.4
    assert "γ packets sent / lost" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_vehicle_pushed_by_wind_makes_the_others_slow_down(tmp_path):
    wind_enu = np.array([-6.0, 0.0, 0.0])  # against the direction of travel

    def gust(gs, fleet):
        def on() -> None:
            p = fleet.sim.params(0)
            fleet.sim.set_params(0, dataclasses.replace(p, wind_ned=tuple(enu_to_ned(wind_enu))))
        at(gs.clock, gs.start_t + 1.0, on)

    result = fly_sim(PLAN, tmp_path, speed_factor=SPEED, config=FAST, on_start=gust,
                     **NO_BOOT)
    s = result.summary
    assert s["vehicles_arrived"] == 3
    assert s["min_separation_m"] >= PLAN.mission.separation.distance
    # They waited for vehicle 1: after the gust their γ̇ drops below 0.99 (measured 0.976
    # with the flight gains; in calm air it stays above 0.998 once tracking has begun) —
    # less than vehicle 1's own, which the tracking error slows first ((6.5)'s ᾱ term).
    t_gust = s["track_start_s"] + 1.0
    def slowest(vid: int) -> float:
        g = load_vehicle(tmp_path, vid).gamma
        return float(g["gamma_dot"][g["t"] > t_gust].min())
    assert max(slowest(2), slowest(3)) < 0.99
    assert slowest(1) < min(slowest(2), slowest(3))
    assert s["arrival_spread_s"] < 0.2 + run_allowances(s, PLAN)[1]


@pytest.mark.slow
def test_ctrl_c_lands_every_vehicle_and_leaves_nothing_running(tmp_path):
    before = set(threading.enumerate())  # what earlier tests left is not this flight's
    seen = {}

    def interrupt_later(gs, fleet):
        seen["fleet"] = fleet
        at(gs.clock, gs.start_t + 1.0, _thread.interrupt_main)

    result = fly_sim(PLAN, tmp_path, speed_factor=SPEED, config=FAST, on_start=interrupt_later,
                     **NO_BOOT)
    assert result.interrupted
    modes = [c.mode_name() for c in seen["fleet"].commanders]
    assert modes == ["AUTO.LAND"] * 3
    assert all(r.phase is Phase.ABORTED for r in result.reports)
    assert "interrupted" in (tmp_path / "report.md").read_text()
    left = {t.name for t in set(threading.enumerate()) - before}
    assert not {n for n in left if n.startswith(("sitl_mock", "link", "tlog", "live"))}
