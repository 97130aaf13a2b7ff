"""The agents flown from worker processes (`FlyConfig.agent_processes`, `groundstation.workers`),
end to end over MAVLink/UDP on loopback against a mock fleet in its own process:

- 4 vehicles over 2 workers arrive together, separated, with γ crossing between the
  workers (every agent heard every other), and the run directory is complete;
- a worker killed mid-flight: the ground station commands its vehicles down at once and
  every vehicle is down or coming down at exit; the other worker's vehicles finish;
- Ctrl-C: forwarded to the workers, every vehicle lands, no worker is left.
"""

from __future__ import annotations

import _thread
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading

import pytest
from timing import NO_BOOT, SIMULATOR_NICE, flown_under, run_allowances

from groundstation.fly import FlyConfig, default_agent_config, fly_sim
from groundstation.workers import WORKER_PRIORITY, split_fleet
from offboard.agent import Phase
from scenarios.generate import abreast, straight_plan

PLAN = straight_plan(abreast(4, spacing=3.0, length=6.0, duration=4.0, altitude=2.0))
SPLIT = FlyConfig(agent=default_agent_config(hold_s=0.5), agent_processes=2)


def test_the_fleet_splits_into_contiguous_near_equal_groups():
    assert split_fleet([1, 2, 3, 4, 5], 2) == [(1, 2), (3, 4, 5)]
    assert split_fleet([1, 2], 4) == [(1,), (2,)]
    assert split_fleet(list(range(1, 33)), 2) == [tuple(range(1, 17)), tuple(range(17, 33))]
    with pytest.raises(ValueError, match="agent_processes"):
        FlyConfig(agent_processes=0)
    with pytest.raises(ValueError, match="udp"):
        FlyConfig(agent_processes=2, gamma_transport="zenoh")


@pytest.mark.slow
def test_four_vehicles_over_two_worker_processes_fly_coordinated(tmp_path):
    seen = {}
    result = fly_sim(PLAN, tmp_path, config=SPLIT, mock_nice=SIMULATOR_NICE,
                     on_start=lambda gs, fleet: seen.update(gs=gs), **NO_BOOT)
    s = result.summary
    flown = flown_under(s)
    assert not result.interrupted
    assert [r.phase for r in result.reports] == [Phase.DONE] * 4, (result.reports, flown)
    assert s["vehicles_arrived"] == 4, (s, flown)
    assert s["min_separation_m"] >= PLAN.mission.separation.distance, flown
    # Coordinated: the abreast line arrives together (the thesis's γ law over UDP between
    # the two processes), within what the loop measured of its own lateness.
    spread_s = 0.2 + run_allowances(s, PLAN)[1]
    assert s["arrival_spread_s"] < spread_s, (s["arrival_spread_s"], spread_s, flown)
    run = json.loads((tmp_path / "run.json").read_text())
    links = run["gamma_links"]
    ids = [str(v) for v in PLAN.ids]
    for rx in ids:  # every agent heard every other, across the workers too
        assert sorted(links[rx]) == sorted(set(ids) - {rx})
        assert all(links[rx][tx]["accepted"] > 0 for tx in links[rx])
    for vid in PLAN.ids:  # logs the workers wrote
        assert (tmp_path / f"vehicle_{vid}.jsonl").stat().st_size > 0
        assert (tmp_path / f"gamma_{vid}.jsonl").stat().st_size > 0
    assert all(e.safe for e in result.exits)
    assert not any(n.startswith("agent worker") for n in run["notes"]), run["notes"]
    # The workers' control loops ran before the ground station's work (if they could).
    ours = os.getpriority(os.PRIO_PROCESS, 0)
    may = subprocess.run([sys.executable, "-c", "import os; os.nice(-1)"]).returncode == 0
    want = max(ours - WORKER_PRIORITY, -20) if may else ours
    assert [r.niceness for r in seen["gs"].workers.results.values()] == [want, want]


@pytest.mark.slow
def test_a_worker_killed_mid_flight_has_its_vehicles_landed_by_the_ground_station(tmp_path):
    killed: dict[str, object] = {}

    def kill_later(gs, fleet):
        def kill():
            while gs.workers is None or not gs.workers.flying:  # start_t is final then
                threading.Event().wait(0.02)
            gs.clock.sleep_until(gs.start_t + 1.0)  # tracking, in the air
            pid = gs.workers.pids[0]
            killed["pid"] = pid
            os.kill(pid, signal.SIGKILL)

        threading.Thread(target=kill, name="test-kill", daemon=True).start()

    result = fly_sim(PLAN, tmp_path, config=SPLIT, on_start=kill_later,
                     mock_nice=SIMULATOR_NICE, **NO_BOOT)
    assert "pid" in killed
    first, second = split_fleet(PLAN.ids, 2)
    by_id = dict(zip(PLAN.ids, result.reports, strict=True))
    for vid in first:
        assert by_id[vid].phase is Phase.ABORTED
        assert "exited with code" in by_id[vid].reason
    assert [by_id[vid].phase for vid in second] == [Phase.DONE] * len(second)
    exits = {e.vehicle_id: e for e in result.exits}
    assert all(e.safe for e in exits.values()), result.exits
    run = json.loads((tmp_path / "run.json").read_text())
    assert any("exited with code" in n and "commanded to LAND" in n
               for n in run["notes"]), run["notes"]


@pytest.mark.slow
def test_ctrl_c_reaches_the_workers_and_lands_every_vehicle(tmp_path):
    """Ctrl-C in the ground station (the workers ignore SIGINT): forwarded as SIGTERM, each
    worker aborts its agents (NAV_LAND in the air) and reports; all are down or landing at
    exit and no worker process is left."""

    def interrupt_later(gs, fleet):
        def interrupt():
            while gs.workers is None or not gs.workers.flying:
                threading.Event().wait(0.02)
            gs.clock.sleep_until(gs.start_t + 1.0)
            _thread.interrupt_main()

        threading.Thread(target=interrupt, name="test-interrupt", daemon=True).start()

    result = fly_sim(PLAN, tmp_path, config=SPLIT, on_start=interrupt_later,
                     mock_nice=SIMULATOR_NICE, **NO_BOOT)
    assert result.interrupted
    assert all(r.phase is Phase.ABORTED for r in result.reports), result.reports
    assert all("interrupted" in r.reason for r in result.reports), result.reports
    assert all(e.safe for e in result.exits), result.exits
    assert not [p for p in multiprocessing.active_children() if p.name.startswith("agents")]
