"""Agents agree on time without trusting wall clocks (`coordination.timesync`): the offset
estimate and its bound, the clock server on loopback with skewed client clocks, signing, and
two `coopmav agent` processes whose clocks are set seconds apart (libfaketime) starting
together on a `coopmav clock-server`'s time."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faultkit import mock_fleet_config, run_all
from timing import SIMULATOR_NICE, flown_under, run_allowances

from coordination.timesync import (
    ClockServer,
    ClockSyncError,
    estimate_offset,
    measure_offset,
)
from groundstation.report import RunInfo, build_report, read_run_info, write_run_info
from offboard.clock import EpochClock
from scenarios.generate import abreast, straight_plan
from sitl_mock.endpoint import PortPlan, free_udp_ports
from sitl_mock.process import FleetProcess

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))


def _skewed(skew_s: float):
    return lambda: time.time_ns() + round(skew_s * 1e9)


def test_offset_is_that_of_the_fastest_exchange_and_its_bound_holds():
    """θ = t_s − (t1 + t4)/2 of the smallest round trip; the true offset (here 2.5 s) lies
    within δ/2 of it however the delays split between the two directions."""
    theta = 2_500_000_000
    exchanges = []
    for t1, up, down in [(0, 9_000_000, 1_000_000), (50_000_000, 300_000, 100_000),
                         (90_000_000, 2_000_000, 7_000_000)]:
        ts = t1 + up + theta
        exchanges.append((t1, ts, t1 + up + down))
    offset, bound = estimate_offset(exchanges)
    assert bound == pytest.approx(200e-6)  # (300 + 100) µs / 2: the second exchange
    assert abs(offset - 2.5) <= bound
    assert offset == pytest.approx(2.5 + 100e-6)
    with pytest.raises(ValueError, match="no exchanges"):
        estimate_offset([])
    with pytest.raises(ValueError, match="before request"):
        estimate_offset([(10, 5, 3)])


@pytest.mark.parametrize("skew_s", [3.0, -2.0, 0.0])
def test_clients_with_skewed_clocks_measure_the_servers_time(skew_s):
    """A client whose clock is `skew_s` off the server's measures −skew_s within the bound,
    and an `EpochClock` on its corrected time has its mission zero at the same monotonic
    instant as the server's (within 10 ms: what makes agents start together)."""
    with ClockServer() as server:
        off = measure_offset(server.address, unix_time_ns=_skewed(skew_s))
        epoch = time.time() + 1.0
        server_clock = EpochClock(epoch)
        client_clock = EpochClock(epoch, unix_time=lambda: _skewed(skew_s)() * 1e-9
                                  + off.offset_s)
    assert off.samples == 16 and server.answered >= 16
    assert abs(off.offset_s + skew_s) <= off.error_bound_s + 1e-6
    assert off.error_bound_s < 0.005
    assert abs(client_clock.monotonic_at_zero - server_clock.monotonic_at_zero) < 0.010
    naive = EpochClock(epoch, unix_time=lambda: _skewed(skew_s)() * 1e-9)
    assert abs(naive.monotonic_at_zero - server_clock.monotonic_at_zero) == pytest.approx(
        abs(skew_s), abs=0.010)  # uncorrected, the skew would be the start difference


def test_signed_server_answers_only_signed_requests_of_the_mission_key():
    with ClockServer(key=KEY) as server:
        with pytest.raises(ClockSyncError, match="no TIMESYNC reply"):
            measure_offset(server.address, timeout_s=0.5)  # unsigned: ignored
        with pytest.raises(ClockSyncError, match="no TIMESYNC reply"):
            measure_offset(server.address, key=bytes(32), timeout_s=0.5)  # wrong key
        assert server.answered == 0 and server.rejected > 0
        off = measure_offset(server.address, key=KEY)
    assert off.samples == 16 and abs(off.offset_s) < off.error_bound_s + 1e-6


def test_no_server_is_a_clear_error():
    (port,) = free_udp_ports(1)
    with pytest.raises(ClockSyncError, match=rf"127.0.0.1:{port}: no TIMESYNC reply"):
        measure_offset(("127.0.0.1", port), timeout_s=0.3)


def _faketime_works() -> bool:
    exe = shutil.which("faketime")
    if exe is None:
        return False
    out = subprocess.run([exe, "-f", "+100s", sys.executable, "-c",
                          "import time; time.sleep(0.01); print(time.time())"],
                         capture_output=True, text=True)
    return out.returncode == 0 and float(out.stdout) - time.time() > 90.0


@pytest.mark.slow
@pytest.mark.skipif(not _faketime_works(), reason="libfaketime (Debian faketime) not installed")
def test_agents_with_clocks_seconds_apart_start_together_on_the_clock_servers_time(tmp_path):
    """Two `coopmav agent` processes, one host clock +3 s and one −2 s off (libfaketime),
    both on a `coopmav clock-server`: each measures its own skew (to its error bound + 2 ms)
    and they fly the mission coordinated, arriving together; on their own clocks they would
    start 5 s apart (`test_clients_with_skewed_clocks_measure_the_servers_time` shows the
    corrected start instants agree within 10 ms)."""
    plan = straight_plan(abreast(2, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
    plan.save(tmp_path / "plan.json")
    # The mock in a process of its own at the simulator's priority: the agents are
    # processes on the real-time clock, and in pytest's process a loaded machine held
    # the mock behind them (tests/test_groundstation_agents.py).
    fleet = FleetProcess(mock_fleet_config(plan, PortPlan.random_free(2)),
                         nice=SIMULATOR_NICE)
    clock_port, *gamma_ports = free_udp_ports(3)
    server = subprocess.Popen([sys.executable, "-m", "groundstation", "clock-server",
                               "--bind", f"127.0.0.1:{clock_port}"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "answering TIMESYNC" in server.stdout.readline()
    fleet.start()  # before the epoch: the mock's start-up is not the agents' to make up
    epoch = time.time()
    skews = {1: 3.0, 2: -2.0}
    cmds = [["faketime", "-f", f"{skews[vid]:+g}s", sys.executable, "-m", "groundstation",
             "agent", "--plan", str(tmp_path / "plan.json"), "--vehicle", str(vid),
             "--connect", fleet.urls()[k], "--bind", f"127.0.0.1:{gamma_ports[k]}",
             "--peers", f"127.0.0.1:{gamma_ports[1 - k]}", "--epoch", repr(epoch),
             "--start-at", "14", "--hold", "0.5", "--clock-server",
             f"127.0.0.1:{clock_port}", "--out", str(tmp_path / f"a{vid}")]
            for k, vid in enumerate(plan.ids)]
    try:
        runs = run_all(cmds, timeout=150)
    finally:
        server.terminate()
        served = server.communicate(timeout=10)[0]
        fleet.stop()
    pace = fleet.pace
    mock = f"mock {pace.summary()} (niceness {fleet.niceness})"
    for code, out, err in runs:
        assert code == 0, (out + err, mock)
    assert "answered, 0 rejected" in served, served
    clocks = {vid: read_run_info(tmp_path / f"a{vid}").clock for vid in plan.ids}
    for vid, c in clocks.items():
        assert c["source"] == f"127.0.0.1:{clock_port}"
        assert abs(c["offset_s"] + skews[vid]) <= c["error_bound_s"] + 0.002, c
    run = tmp_path / "run"
    run.mkdir()
    for vid in plan.ids:  # one run directory of both agents' logs, as for `fly`
        for f in (tmp_path / f"a{vid}").glob(f"*_{vid}.jsonl"):
            shutil.copy(f, run / f.name)
    write_run_info(run, RunInfo(
        "agents", plan.mission.name, plan.ids, plan.mission.separation.distance, 50.0, 0, 0,
        mock_min_speed_fraction=pace.min_factor if pace.windows else None))
    s = build_report(run)
    flown = flown_under(s)
    assert s["vehicles_arrived"] == 2, (s, flown)
    spread_s = 0.1 + run_allowances(s, plan)[1]  # what the agents' loops measured
    assert s["arrival_spread_s"] < spread_s, (s["arrival_spread_s"], spread_s, flown)


def _agent_refusal(tmp_path, capsys, server: tuple[str, int], *extra: str) -> str:
    from groundstation.cli import main

    plan = straight_plan(abreast(2, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
    plan.save(tmp_path / "plan.json")
    (vehicle_port,) = free_udp_ports(1)  # nothing there: the clock is checked first
    code = main(["agent", "--plan", str(tmp_path / "plan.json"), "--vehicle", "1",
                 "--connect", f"udpin://127.0.0.1:{vehicle_port}", "--epoch", "0",
                 "--start-at", "10", "--clock-server", f"{server[0]}:{server[1]}",
                 "--out", str(tmp_path / "run"), *extra])
    assert code == 2
    return capsys.readouterr().err


def test_agent_refuses_a_clock_it_cannot_trust(tmp_path, capsys):
    """No reply from the clock server, a host clock 5 s off with --max-clock-offset 1, or an
    error bound over --max-clock-error: one line each, before the vehicle is contacted."""
    (dead,) = free_udp_ports(1)
    err = _agent_refusal(tmp_path, capsys, ("127.0.0.1", dead))
    assert f"--clock-server: clock server 127.0.0.1:{dead}: no TIMESYNC reply" in err
    with ClockServer(unix_time_ns=_skewed(5.0)) as server:
        err = _agent_refusal(tmp_path, capsys, server.address, "--max-clock-offset", "1")
        assert "over --max-clock-offset 1 s off" in err and "+5.0" in err
        err = _agent_refusal(tmp_path, capsys, server.address, "--max-clock-error", "1e-9")
        assert "over --max-clock-error" in err
