"""`coopmav agent` × 2 processes fly the same mission as `coopmav fly`: each process has
its own MAVLink link and γ transport, a shared mission clock (common Unix epoch) and a
common tracking start; they coordinate only through their γ transport: UDP, or Zenoh as
clients of a Zenoh router (`--gamma-transport zenoh --zenoh-mode client`)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faultkit import GcsWatch, mock_fleet_config, run_all
from timing import SIMULATOR_NICE, flown_under, run_allowances

from groundstation.report import RunInfo, build_report, load_vehicle, write_run_info
from scenarios.generate import abreast, straight_plan
from sitl_mock.endpoint import PortPlan, free_udp_ports
from sitl_mock.process import FleetProcess

ROOT = Path(__file__).resolve().parents[1]
# The agents are processes on the wall clock and the mock paces itself to it: at 1× the mock
# needs half the CPU it would at 2×. The mock runs in a process of its own at the
# simulator's priority (`timing.SIMULATOR_NICE`), as PX4 would beside the agents: in
# pytest's process, a loaded machine held it behind the agents' real-time clock (its 1 Hz
# HEARTBEAT must arrive within the agents' 3 s heartbeat timeout, its vehicles keep pace).
SPEED = 1.0
# Mission time at which the agents start tracking together: each must be up (imports, plan,
# link) and staged (pre-stream, arming, the shortest transit) by then, or it starts late
# (then the two-agent flight is flown again, on what the machine measured).
START_AT = 14.0


def _gamma_options(gamma: str, gamma_ports: list[int], k: int, router) -> list[str]:
    if gamma == "udp":
        return ["--bind", f"127.0.0.1:{gamma_ports[k]}",
                "--peers", f"127.0.0.1:{gamma_ports[1 - k]}"]
    from coordination.zenoh_transport import session_locators

    (endpoint,) = session_locators(router, "router")
    return ["--gamma-transport", "zenoh", "--zenoh-mode", "client", "--zenoh-connect",
            endpoint]


def _fly_agents(out: Path, plan, gamma: str, router, start_at: float):
    """Both agents as processes against a mock process at the simulator's priority,
    tracking from `start_at` on a common epoch; their (exit code, stdout, stderr) and the
    stopped `FleetProcess` (its pace)."""
    out.mkdir()
    fleet = FleetProcess(mock_fleet_config(plan, PortPlan.random_free(2), SPEED),
                         nice=SIMULATOR_NICE)
    fleet.start()  # before the epoch: the mock's start-up is not the agents' to make up
    gamma_ports = free_udp_ports(2)
    epoch = time.time()
    cmds = [[sys.executable, "-m", "groundstation", "agent", "--plan", str(out.parent /
             "plan.json"), "--vehicle", str(vid), "--connect", fleet.urls()[k],
             *_gamma_options(gamma, gamma_ports, k, router), "--epoch", repr(epoch),
             "--start-at", repr(start_at), "--speed-factor", str(SPEED), "--hold", "0.5",
             "--out", str(out)] for k, vid in enumerate(plan.ids)]
    try:
        return run_all(cmds, timeout=start_at + 106), fleet
    finally:
        fleet.stop()


@pytest.mark.slow
@pytest.mark.parametrize("gamma", ["udp", "zenoh"])
def test_two_agent_processes_fly_the_mission_coordinated(tmp_path, gamma):
    router = None
    if gamma == "zenoh":
        zenoh = pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed "
                                    "(pip install 'coopmav[zenoh]')")
        from coordination.zenoh_transport import zenoh_config

        router = zenoh.open(zenoh_config("router", ["tcp/127.0.0.1:0"], []))
    plan = straight_plan(abreast(2, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
    plan.save(tmp_path / "plan.json")
    try:
        start_at, out = START_AT, tmp_path / "first"
        runs, fleet = _fly_agents(out, plan, gamma, router, start_at)
        tracked = {vid: load_vehicle(out, vid).phase_time("track") for vid in plan.ids}
        if max(tracked.values()) > start_at + 0.1:
            # An agent was not up and staged by the common start: the machine's start-up
            # (imports, plan, link: 17-21 s at load ~10 on 2 cores), not the coordination
            # under test. Fly again, starting at twice what the slower agent took.
            start_at, out = 2.0 * max(tracked.values()), tmp_path / "again"
            runs, fleet = _fly_agents(out, plan, gamma, router, start_at)
            tracked = {vid: load_vehicle(out, vid).phase_time("track") for vid in plan.ids}
    finally:
        if router is not None:
            router.close()
    pace = fleet.pace
    mock = f"mock {pace.summary()} (niceness {fleet.niceness})"
    for code, stdout, err in runs:
        assert code == 0, (stdout + err, mock)
        assert "done" in stdout, mock
    write_run_info(out, RunInfo(
        "agents", plan.mission.name, plan.ids, plan.mission.separation.distance, 50.0, 0, 0,
        mock_min_speed_fraction=pace.min_factor if pace.windows else None))
    s = build_report(out)
    flown = (f"{flown_under(s)}; tracking began at "
             f"{ {vid: round(t, 2) for vid, t in tracked.items()} } (start-at {start_at:g})")
    assert s["vehicles_arrived"] == 2, (s, flown)
    spread_s = 0.1 + run_allowances(s, plan)[1]
    assert s["arrival_spread_s"] < spread_s, (s["arrival_spread_s"], spread_s, flown)
    assert s["min_separation_m"] >= plan.mission.separation.distance, flown
    assert s["min_mu_hat"] > 0.5, flown  # they heard each other while coordinating


@pytest.mark.slow
def test_ctrl_c_in_an_agent_process_lands_its_vehicle(tmp_path):
    """SIGINT to `coopmav agent` mid-flight: the agent stops streaming and lands the vehicle
    where it is (NAV_LAND superseding its own HOLD), and the process exits with 130. The
    mock (its own process, at the simulator's priority) is watched on its GCS stream."""
    plan = straight_plan(abreast(1, length=8.0, duration=5.0, altitude=2.0))
    plan.save(tmp_path / "plan.json")
    ports = PortPlan.random_free(1, gcs_link=True)
    fleet = FleetProcess(mock_fleet_config(plan, ports, SPEED), nice=SIMULATOR_NICE)
    fleet.start()  # before the epoch: the mock's start-up is not the agent's to make up
    (gamma_port,) = free_udp_ports(1)
    cmd = [sys.executable, "-m", "groundstation", "agent", "--plan", str(tmp_path / "plan.json"),
           "--vehicle", str(plan.ids[0]), "--connect", fleet.urls()[0],
           "--bind", f"127.0.0.1:{gamma_port}", "--epoch", repr(time.time()),
           "--start-at", "14", "--speed-factor", str(SPEED), "--out", str(tmp_path)]
    watch = GcsWatch(ports.gcs_send_port)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        def flying(v) -> bool:
            assert proc.poll() is None, proc.communicate()
            return watch.all_flying(1, height_m=0.5)

        watch.wait(flying, 60.0, "flying in OFFBOARD")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, out + err
        (vid,) = watch.vehicles
        watch.wait(lambda v: v[vid].mode == "LAND"
                   and "Landing at current position" in v[vid].texts, 30.0, "landing")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        fleet.stop()
        watch.close()
