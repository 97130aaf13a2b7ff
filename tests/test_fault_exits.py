"""Faults end with every vehicle disarmed on the ground: `coopmav fly --connect` (and
`agent`, `fly --sim`) as real processes against a mock fleet that is a process of its own
(`coopmav sim`), so it can be paused and its links cut. The vehicles are watched on their
GCS stream, before and after the ground station exits.

- SIGTERM (twice) mid-flight: every vehicle is landed, run.json/summary.json/report.md are
  written, exit status 143;
- SIGHUP to `fly --sim`, SIGTERM to `agent`: the same;
- a 2 s SIGSTOP of the mock: the agents hold, wait, resume and finish the mission;
- the offboard links cut mid-flight: PX4's offboard-loss failsafe (made to land by the
  ground station) brings the vehicles down, and the ground station reports it from the
  GCS stream.
"""

from __future__ import annotations

import json
import signal
import time

import pytest
from faultkit import MOCK_ALTITUDE_M, GcsWatch, Relay, coopmav, lanes, stop, wait_for_line

from groundstation.report import read_run_info
from offboard.cycle_log import read_cycle_log
from sitl_mock.endpoint import PortPlan, free_udp_ports, ports_free

N = 3


def _sim(ports: PortPlan, *extra: str):
    proc = coopmav("sim", "--vehicles", str(N), "--layout", "line:4",
                   "--api-bind-base", str(ports.api_bind_base),
                   "--api-send-base", str(ports.api_send_base),
                   "--gcs-bind-base", str(ports.gcs_bind_base),
                   "--gcs-port", str(ports.gcs_send_port), "--boot", "0", *extra)
    wait_for_line(proc, "serving")
    return proc


def _fly(mission, plan, urls, out, *extra: str):
    args = ["fly", str(mission), "--plan", str(plan), "--out", str(out), "--no-live",
            "--hold", "0.5", "--land-wait", "40"]
    for url in urls:
        args += ["--connect", url]
    return coopmav(*args, *extra)


def _run_json(out) -> dict:
    return json.loads((out / "run.json").read_text())


@pytest.mark.slow
def test_sigterm_to_fly_lands_every_vehicle_and_writes_the_run(tmp_path):
    mission, plan = lanes(tmp_path, N, altitude=MOCK_ALTITUDE_M)
    ports = PortPlan.random_free(N, gcs_link=True)
    sim = _sim(ports)
    watch = GcsWatch(ports.gcs_send_port)
    out = tmp_path / "run"
    fly = _fly(mission, plan, [ports.client_url(i) for i in range(N)], out, "--tlog-port", "0")
    try:
        watch.wait(lambda v: watch.all_flying(N), 60.0, "all flying")
        fly.send_signal(signal.SIGTERM)
        time.sleep(0.3)
        fly.send_signal(signal.SIGTERM)  # a second one must not cut the landing short
        out_text, err = fly.communicate(timeout=90)
        assert fly.returncode == 143, out_text + err
        assert "interrupted (SIGTERM)" in err and "SIGTERM again" in err
        watch.wait(lambda v: watch.all_down(N), 30.0, "all disarmed on the ground")
    finally:
        stop(fly)
        stop(sim)
        watch.close()
    info = read_run_info(out)
    assert all(o["exit_safe"] for o in info.outcomes.values()), (info.outcomes, info.notes)
    assert any("interrupted (SIGTERM)" in n for n in info.notes)
    assert (out / "summary.json").exists() and "SIGTERM" in (out / "report.md").read_text()
    # Every vehicle was commanded to land where it was: none flew on.
    assert all("Landing at current position" in watch.vehicles[v].texts for v in range(1, N + 1))


def _tracking(out, vid: int) -> bool:
    """The vehicle's cycle log (flushed as it flies) shows it tracking its plan."""
    try:
        text = (out / f"vehicle_{vid}.jsonl").read_text()
    except OSError:
        return False
    return '"detail": "track"' in text


@pytest.mark.slow
def test_sighup_to_fly_sim_lands_the_in_process_fleet_before_it_stops(tmp_path):
    mission, plan = lanes(tmp_path, 2, altitude=MOCK_ALTITUDE_M)
    default = PortPlan()  # `fly --sim` serves its mock on PX4's own ports
    ports = [p for i in range(2) for p in (default.api_bind(i), default.api_send(i),
                                            default.gcs_bind(i))]
    deadline = time.monotonic() + 300.0  # another suite's flight on them ends in < 1 min
    while not ports_free(ports):
        if time.monotonic() > deadline:
            pytest.skip("PX4's SITL ports stayed in use on this machine for 5 min")
        time.sleep(1.0)
    out = tmp_path / "run"
    (gcs,) = free_udp_ports(1)
    fly = coopmav("fly", str(mission), "--plan", str(plan), "--sim", "--out", str(out),
                  "--no-live", "--gcs-forward", f"127.0.0.1:{gcs}")
    try:
        deadline = time.monotonic() + 60.0
        while not (_tracking(out, 1) and _tracking(out, 2)):
            assert fly.poll() is None and time.monotonic() < deadline, stop(fly)
            time.sleep(0.1)
        fly.send_signal(signal.SIGHUP)
        out_text, err = fly.communicate(timeout=90)
        assert fly.returncode == 129, out_text + err
    finally:
        stop(fly)
    info = read_run_info(out)
    # The mock fleet lives in the process: it stopped only once both were down.
    assert [o["exit"] for o in info.outcomes.values()] == ["on the ground, disarmed"] * 2
    assert any("interrupted (SIGHUP)" in n for n in info.notes)
    assert (out / "report.md").exists()


@pytest.mark.slow
def test_sigterm_to_an_agent_lands_its_vehicle_and_writes_its_run(tmp_path):
    mission, plan = lanes(tmp_path, 1, altitude=MOCK_ALTITUDE_M)
    ports = PortPlan.random_free(1, gcs_link=True)
    sim = _sim(ports, "--vehicles", "1")
    watch = GcsWatch(ports.gcs_send_port)
    (gamma_port,) = free_udp_ports(1)
    agent = coopmav("agent", "--plan", str(plan), "--vehicle", "1", "--connect",
                    ports.client_url(0), "--bind", f"127.0.0.1:{gamma_port}",
                    "--epoch", repr(time.time()), "--start-at", "12", "--out", str(tmp_path))
    try:
        watch.wait(lambda v: watch.all_flying(1), 60.0, "flying")
        agent.send_signal(signal.SIGTERM)
        out_text, err = agent.communicate(timeout=90)
        assert agent.returncode == 143, out_text + err
        watch.wait(lambda v: watch.all_down(1), 30.0, "disarmed on the ground")
    finally:
        stop(agent)
        stop(sim)
        watch.close()
    outcome = read_run_info(tmp_path).outcomes[1]
    assert outcome["phase"] == "aborted" and "SIGTERM" in outcome["reason"]
    assert outcome["exit_safe"]


@pytest.mark.slow
def test_a_paused_mock_is_waited_for_and_the_mission_resumes(tmp_path):
    """SIGSTOP of the autopilot process for 2 s mid-track (4 × the telemetry timeout):
    every agent stops its setpoints and holds, then resumes when telemetry returns, and
    the mission ends with all vehicles arrived and landed."""
    mission, plan = lanes(tmp_path, N, altitude=MOCK_ALTITUDE_M)
    ports = PortPlan.random_free(N, gcs_link=True)
    sim = _sim(ports)
    watch = GcsWatch(ports.gcs_send_port)
    out = tmp_path / "run"
    fly = _fly(mission, plan, [ports.client_url(i) for i in range(N)], out, "--tlog-port", "0")
    try:
        deadline = time.monotonic() + 60.0
        while not all(_tracking(out, vid) for vid in range(1, N + 1)):
            assert fly.poll() is None and time.monotonic() < deadline, stop(fly)
            time.sleep(0.1)
        sim.send_signal(signal.SIGSTOP)
        time.sleep(2.0)
        sim.send_signal(signal.SIGCONT)
        out_text, err = fly.communicate(timeout=120)
        assert fly.returncode == 0, out_text + err
        watch.wait(lambda v: watch.all_down(N), 30.0, "all disarmed on the ground")
    finally:
        sim.send_signal(signal.SIGCONT)
        stop(fly)
        stop(sim)
        watch.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vehicles_arrived"] == N
    for vid in range(1, N + 1):
        _, events = read_cycle_log(out / f"vehicle_{vid}.jsonl")
        kinds = [e["event"] for e in events]
        assert "stale" in kinds and "resume" in kinds, kinds
        phases = [e["detail"] for e in events if e["event"] == "phase"]
        assert phases[phases.index("stale") - 1] == "track", phases  # paused mid-track
        assert phases[-1] == "done"


@pytest.mark.slow
def test_cut_offboard_links_are_landed_by_px4s_failsafe_and_reported(tmp_path):
    """Every offboard link cut mid-flight (both directions): no command of ours can reach
    the vehicles; the ground station made PX4's offboard-loss action land before arming
    (COM_OBL_RC_ACT 0 → 4), so they come down by themselves; the ground station sees that
    on the GCS stream (a second path) and reports it per vehicle."""
    mission, plan = lanes(tmp_path, N, altitude=MOCK_ALTITUDE_M)
    ports = PortPlan.random_free(N, gcs_link=True)
    link_ports = free_udp_ports(N + 1)
    forward = link_ports.pop()
    relays = [Relay(ports.api_send(i), link_ports[i]) for i in range(N)]
    sim = _sim(ports)
    watch = GcsWatch(forward)
    out = tmp_path / "run"
    fly = _fly(mission, plan, [f"udpin://127.0.0.1:{p}" for p in link_ports], out,
               "--tlog-port", str(ports.gcs_send_port), "--gcs-forward", f"127.0.0.1:{forward}")
    try:
        watch.wait(lambda v: watch.all_flying(N), 60.0, "all flying")
        for r in relays:
            r.cut.set()
        out_text, err = fly.communicate(timeout=120)
        assert fly.returncode == 1, out_text + err  # nobody arrived
        watch.close()
        watch = GcsWatch(ports.gcs_send_port)  # the ground station has gone: listen there
        watch.wait(lambda v: watch.all_down(N), 40.0, "all disarmed on the ground")
    finally:
        stop(fly)
        stop(sim)
        watch.close()
        for r in relays:
            r.close()
    info = read_run_info(out)
    for o in info.outcomes.values():
        assert o["phase"] == "failsafe" and "PX4's offboard-loss failsafe" in o["reason"], o
        # Seen on the GCS stream: down in AUTO.LAND, PX4's failsafe (our LAND never arrived).
        assert o["exit_safe"] and "GCS stream" in o["exit"] and "LAND" in o["exit"], o
    assert sum("set to 4 (land)" in n for n in info.notes) == N
