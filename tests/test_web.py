"""The web view (`groundstation.web`): its JSON and WebSocket endpoints on a replayed run,
`coopmav view RUN_DIR` as a user runs it, and the page in a real headless browser
(Debian's chromium driven by Selenium) following a mock flight live."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from timing import NO_BOOT, SIMULATOR_NICE, flown_under

from groundstation.fly import FlyConfig, default_agent_config, fly_sim
from groundstation.report import load_vehicle
from groundstation.simulate import SimConfig, simulate_plan, write_run
from groundstation.web import ReplaySource, WebView
from scenarios.generate import abreast, straight_plan

ROOT = Path(__file__).resolve().parents[1]
PLAN = straight_plan(abreast(3, spacing=3.0, length=8.0, duration=5.0, altitude=2.0))
_spec = importlib.util.spec_from_file_location("headless_browser",
                                               ROOT / "bench" / "headless_browser.py")
assert _spec is not None and _spec.loader is not None
browser = importlib.util.module_from_spec(_spec)  # the bench's chromium, shared
_spec.loader.exec_module(browser)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished 3-vehicle run (the in-process closed loop), as `coopmav simulate` writes."""
    out = tmp_path_factory.mktemp("run")
    write_run(simulate_plan(PLAN, SimConfig(hold_s=0.5)), out)
    return out


def get_json(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


async def ws_messages(url: str, n_states: int) -> list[dict]:
    """The first messages of /ws up to `n_states` state frames."""
    import aiohttp

    out: list[dict] = []
    async with aiohttp.ClientSession() as session, session.ws_connect(url + "ws") as ws:
        async for msg in ws:
            out.append(json.loads(msg.data))
            if sum(m["type"] == "state" for m in out) >= n_states:
                break
    return out


def test_replay_is_the_logged_flight_and_its_targets_are_the_plan(run_dir):
    src = ReplaySource(run_dir)
    assert (src.t_start, src.info.vehicle_ids) == (0.0, PLAN.ids)
    for t in (1.0, 2.5, 4.0):
        snap = src.at(t)
        assert [v.vehicle_id for v in snap.vehicles] == list(PLAN.ids)
        for v in snap.vehicles:
            s = load_vehicle(run_dir, v.vehicle_id)
            k = int(np.searchsorted(s.cycles["t"], t, side="right")) - 1
            np.testing.assert_array_equal(v.p_enu, s.cycles["p_enu"][k])  # the logged cycle
            assert v.phase == "track" and v.mode == "OFFBOARD" and v.armed
            # The virtual target is p_d(γ) of the plan (2.13), γ the coordinator's.
            c = PLAN.curve(v.vehicle_id)
            np.testing.assert_allclose(v.p_d_enu, c(v.gamma), atol=1e-9)
            assert v.progress == pytest.approx((v.gamma - c.t0) / (c.tf - c.t0))
            # No loss, all-to-all, starting together: γ runs at the nominal rate (6.5).
            assert v.gamma_dot == pytest.approx(1.0, abs=0.02)
            assert v.neighbours == 2
        assert snap.progress == min(v.progress for v in snap.vehicles)
    end = src.at(src.t_end + 1.0)
    assert all(v.phase == "hold" and v.progress == 1.0 for v in end.vehicles)
    before = src.at(-1.0)
    assert all(v.phase == "waiting" and np.isnan(v.gamma) for v in before.vehicles)


def test_replay_says_what_the_autopilot_said_when_it_said_it(run_dir, tmp_path):
    import dataclasses

    from groundstation.report import read_run_info, write_run_info

    for f in run_dir.iterdir():
        shutil.copy(f, tmp_path / f.name)
    said = {1: ((1.0, 6, "Armed by external command"),),
            2: ((2.0, 2, "Failsafe activated: offboard signal lost"),)}  # INFO, CRITICAL
    write_run_info(tmp_path, dataclasses.replace(read_run_info(tmp_path), statustexts=said))
    src = ReplaySource(tmp_path)
    early, late = src.at(1.5), src.at(3.0)
    assert [m.line() for m in early.messages] == [
        "vehicle 1 PX4 INFO: Armed by external command"]
    assert [(m.vehicle_id, m.warning) for m in late.messages] == [(1, False), (2, True)]
    assert [v.px4_warning for v in late.vehicles] == [
        "", "Failsafe activated: offboard signal lost", ""]
    assert all(v.px4_warning == "" for v in early.vehicles)


def test_server_serves_page_plan_state_and_a_stream(run_dir):
    with WebView(rate_hz=20.0) as web:
        # Nothing to show yet: the API says so instead of inventing a state.
        assert get_json(web.url + "api/state")[0] == 503
        assert get_json(web.url + "api/plan")[0] == 503
        src = ReplaySource(run_dir, speed=2.0)
        web.show(src.plan)
        web.follow(src, "replay")
        status, plan = get_json(web.url + "api/plan")
        assert status == 200 and plan["ids"] == list(PLAN.ids)
        for v in plan["vehicles"]:  # the Bernstein curve sampled from its start to its goal
            c = PLAN.curve(v["id"])
            np.testing.assert_allclose(v["path_enu"][0], c(c.t0), atol=1e-3)
            np.testing.assert_allclose(v["path_enu"][-1], c(c.tf), atol=1e-3)
        msgs = asyncio.run(ws_messages(web.url, 6))
        assert msgs[0]["type"] == "plan" and msgs[0]["plan"] == plan
        states = [m["state"] for m in msgs if m["type"] == "state"]
        assert all(s["source"] == "replay" and len(s["vehicles"]) == 3 for s in states)
        t = [s["t"] for s in states]
        assert all(b > a for a, b in zip(t, t[1:], strict=False)), t  # the replay moves
        status, state = get_json(web.url + "api/state")
        assert status == 200 and state["t"] >= t[-1] and state["mission"] == "abreast_3"
        with urllib.request.urlopen(web.url, timeout=10) as r:
            page = r.read().decode()
        assert "/static/app.js" in page and "://" not in page.replace("http://www.w3.org", "")
        with urllib.request.urlopen(web.url + "static/app.js", timeout=10) as r:
            assert b"WebSocket" in r.read()
        # A second server on the same port is refused with a clear error.
        with pytest.raises(OSError):
            WebView(web.port).start()
    with pytest.raises(ValueError, match="rate_hz"):
        WebView(rate_hz=0.0)


def serve_until_interrupted(args: list[str]) -> tuple[dict, str]:
    """Run `coopmav ARGS` (a command that serves the web view until Ctrl-C): read the URL it
    prints first, wait for its replay line, fetch /api/state, then SIGINT it; returns the
    state and what it printed, after asserting it exited 0."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "groundstation", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        while not lines or "replaying" not in lines[-1]:
            lines.append(proc.stdout.readline())
            assert lines[-1], (lines, proc.stderr.read() if proc.stderr else "")
        url = lines[0].split("web view: ")[-1].strip()
        assert url.startswith("http://127.0.0.1:"), lines  # printed at the start
        status, state = get_json(url + "api/state")
        deadline = time.monotonic() + 30.0
        while status == 503 and time.monotonic() < deadline:  # before the first tick
            time.sleep(0.1)
            status, state = get_json(url + "api/state")
        assert status == 200, state
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "web view: stopped" in out
    return state, "".join(lines) + out


def test_coopmav_view_replays_a_run_until_interrupted(run_dir, tmp_path):
    state, out = serve_until_interrupted(["view", str(run_dir)])
    assert "replaying abreast_3" in out
    assert state["source"] == "replay" and [v["id"] for v in state["vehicles"]] == list(PLAN.ids)
    bad = subprocess.run([sys.executable, "-m", "groundstation", "view", str(tmp_path)],
                         capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert bad.returncode == 2 and "run.json" in bad.stderr and "web view" not in bad.stdout


@pytest.mark.slow
def test_simulate_with_web_replays_its_run_once_written(tmp_path):
    mission = ROOT / "scenarios" / "ch7_line_semicircle.yaml"
    state, out = serve_until_interrupted(["simulate", str(mission), "--out", str(tmp_path),
                                          "--web"])
    assert out.index("report:") < out.index("replaying")  # the run was written first
    assert [v["id"] for v in state["vehicles"]] == [1, 2]
    assert (tmp_path / "summary.json").exists()


def test_web_option_parses_an_optional_port():
    from groundstation.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["demo", "--web"]).web == 0
    assert parser.parse_args(["demo"]).web is None
    assert parser.parse_args(["fly", "m.yaml", "--sim", "--web", "8080"]).web == 8080
    assert parser.parse_args(["simulate", "m.yaml", "--web", "0"]).web == 0
    with pytest.raises(SystemExit):
        parser.parse_args(["demo", "--web", "70000"])


def _free_tcp_port_taken() -> socket.socket:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


def test_web_option_on_a_busy_port_is_a_one_line_error(tmp_path):
    from groundstation.cli import main

    with _free_tcp_port_taken() as s:
        port = s.getsockname()[1]
        code = main(["view", str(tmp_path), "--port", str(port)])
    assert code == 2  # not a run directory: refused before listening
    write_run(simulate_plan(PLAN, SimConfig(hold_s=0.2, t_max_s=1.0)), tmp_path)
    with _free_tcp_port_taken() as s:
        port = s.getsockname()[1]
        assert main(["view", str(tmp_path), "--port", str(port)]) == 2


# --------------------------------------------------------------------------- browser
@pytest.mark.slow
@pytest.mark.skipif(browser.CHROMIUM is None or browser.CHROMEDRIVER is None,
                    reason="Debian's chromium and chromium-driver are not installed "
                           "(apt-get install chromium chromium-driver; .ci/run does)")
def test_browser_follows_a_mock_flight_live(tmp_path):
    seen: dict = {}
    web = WebView().start()
    attached = threading.Event()

    def on_start(gs, fleet):
        web.attach(gs)
        seen["gs"] = gs
        attached.set()

    def watch() -> None:  # the browser, while the flight runs in the test's thread
        try:
            attached.wait(120.0)
            driver = browser.chromium()
            try:
                driver.get(web.url)
                state = "return window.coopmav.state"
                deadline = time.monotonic() + 120.0
                while time.monotonic() < deadline:  # until every vehicle tracks its target
                    s = driver.execute_script(state)
                    if s and all(v["phase"] == "track" for v in s["vehicles"]):
                        break
                    time.sleep(0.1)
                seen["rows"] = len(driver.find_elements("css selector", "#fleet tbody tr"))
                seen["paths"] = len(driver.find_elements("css selector", "#paths polyline"))
                samples = []
                for _ in range(2):
                    s = driver.execute_script(state)
                    cells = [[td.text for td in tr.find_elements("css selector", "td")]
                             for tr in driver.find_elements("css selector", "#fleet tbody tr")]
                    shown = driver.find_elements(
                        "css selector", "#vehicles circle[visibility=visible]")
                    samples.append((s, cells, len(shown),
                                    driver.execute_script("return window.coopmav.frames")))
                    time.sleep(1.0)
                seen["samples"] = samples
                seen["console"] = [e for e in driver.get_log("browser")
                                   if e["level"] in ("SEVERE", "WARNING")]
                driver.save_screenshot(str(tmp_path / "web_view.png"))
            finally:
                driver.quit()
        except Exception as exc:  # reported by the test's thread
            seen["error"] = exc

    watcher = threading.Thread(target=watch, name="test-browser", daemon=True)
    watcher.start()
    cfg = FlyConfig(agent=default_agent_config(hold_s=1.0))
    try:
        result = fly_sim(straight_plan(abreast(3, spacing=3.0, length=12.0, duration=8.0,
                                               altitude=2.0)),
                         tmp_path, config=cfg, on_start=on_start, **NO_BOOT)
    finally:
        watcher.join(timeout=180.0)
        web.stop()
    assert "error" not in seen, seen.get("error")
    assert result.summary["vehicles_arrived"] == 3
    assert seen["rows"] == 3 and seen["paths"] == 3
    assert seen["console"] == []  # the page ran without a script error
    (s1, cells1, shown1, frames1), (s2, cells2, shown2, frames2) = seen["samples"]
    assert shown1 == shown2 == 3  # every vehicle drawn where it is
    assert s1["source"] == "live" and len(s1["vehicles"]) == 3
    assert s2["t"] > s1["t"] and frames2 > frames1  # the page follows the flight
    gamma_col = 5  # id, phase, mode, armed, failsafe, γ ...
    assert all(a[gamma_col] != b[gamma_col] for a, b in zip(cells1, cells2, strict=True))
    assert [row[2] for row in cells1] == ["OFFBOARD"] * 3 and [row[3] for row in cells1] == [
        "yes"] * 3
    # What the page showed is the flight's own γ at that instant (its γ history), within
    # the snapshot's sampling: one control period plus the loop's measured lateness.
    tau = 1.0 / cfg.agent.rate_hz + (result.summary["loop_jitter_p99_s"] or 0.0)
    for s in (s1, s2):
        for v in s["vehicles"]:
            g = load_vehicle(tmp_path, v["id"]).gamma
            assert abs(v["gamma"] - np.interp(s["t"], g["t"], g["gamma"])) < 2.0 * tau + 0.01
    png = (tmp_path / "web_view.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


@pytest.mark.slow
def test_view_follows_a_flight_whose_agents_fly_in_worker_processes(tmp_path):
    """`fly --web` with the agents in worker processes: the ground station holds no agent,
    the workers report their vehicles (`groundstation.workers`), and the view shows the
    same live fleet as in the one-process layout — every vehicle tracking in OFFBOARD,
    armed, where it is and its virtual target, γ moving and the flight's own."""
    from groundstation.live import fleet_snapshot

    plan = straight_plan(abreast(4, spacing=3.0, length=12.0, duration=8.0, altitude=2.0))
    cfg = FlyConfig(agent=default_agent_config(hold_s=1.0), agent_processes=2)
    web = WebView().start()
    seen: dict = {"snaps": [], "states": [], "reports": []}
    attached, flown = threading.Event(), threading.Event()

    def on_start(gs, fleet):
        web.attach(gs)
        seen["gs"] = gs
        attached.set()

    def watch() -> None:
        # Snapshots at least spacing_s apart on the mission clock, each once the workers
        # reported since the last (a condition, not a wall-clock sleep: a loaded machine
        # slows the reports, not what the view must show), from a neighbour expiry window
        # into the tracking until 4 or the flight ends;
        # with each, the page's state once the view's ticker has read the fleet since the
        # first tracking snapshot (a loaded machine delays the ticker too).
        spacing_s = 0.5
        try:
            while not attached.wait(0.05):
                if flown.is_set():
                    return
            gs = seen["gs"]
            t_next, last = -math.inf, None
            while not flown.is_set() and len(seen["snaps"]) < 4:
                before = dict(gs.remote)  # the reports as they were before the snapshot
                stamp = tuple(r.t for r in before.values())
                if stamp != last:
                    seen["reports"].append(min(stamp, default=math.nan))
                if stamp == last or gs.clock.now() < t_next:
                    time.sleep(0.02)
                    continue
                last = stamp
                snap = fleet_snapshot(gs)
                # Reported once every vehicle had a neighbour expiry window of γ exchange
                # since tracking began (start_t is final once the agents track): before,
                # a neighbour not heard yet is the start, not a lost link.
                heard = min(stamp) >= gs.start_t + cfg.gamma_timeout_s if stamp else False
                if heard and all(v.phase == "track" for v in snap.vehicles):
                    seen["snaps"].append((before, snap))
                    t_first = seen["snaps"][0][1].t
                    state = get_json(web.url + "api/state")
                    while (state[0] == 200 and state[1]["t"] < t_first
                           and not flown.is_set()):
                        time.sleep(1.0 / web.rate_hz)
                        state = get_json(web.url + "api/state")
                    seen["states"].append(state)
                    t_next = snap.t + spacing_s
        except Exception as exc:  # reported by the test's thread
            seen["error"] = exc

    watcher = threading.Thread(target=watch, name="test-view", daemon=True)
    watcher.start()
    try:
        result = fly_sim(plan, tmp_path, config=cfg, on_start=on_start,
                         mock_nice=SIMULATOR_NICE, **NO_BOOT)
    finally:
        flown.set()
        watcher.join(timeout=60.0)
        web.stop()
    assert "error" not in seen, seen.get("error")
    gs = seen["gs"]
    reports = np.unique(np.asarray(seen["reports"]))
    gap_s = float(np.max(np.diff(reports))) if reports.size > 1 else math.nan
    measured = (f"{len(seen['snaps'])} tracking snapshots; reports seen {reports.size}, "
                f"largest gap {gap_s:.2f} s; workers' "
                f"reports {[r.live_reports for r in gs.workers.results.values()]}; "
                f"{flown_under(result.summary)}")
    assert result.summary["vehicles_arrived"] == 4, measured
    assert gs.agents == []  # nothing flew in the ground station's process
    assert len(seen["snaps"]) >= 2, f"the view never showed the fleet tracking: {measured}"
    tau = 1.0 / cfg.agent.rate_hz + (result.summary["loop_jitter_p99_s"] or 0.0)
    for before, snap in seen["snaps"]:
        for v in snap.vehicles:
            assert (v.mode, v.armed, v.lost) == ("OFFBOARD", True, False), (v, measured)
            assert np.all(np.isfinite(v.p_enu)) and np.all(np.isfinite(v.p_d_enu))
            assert math.isfinite(v.e_p_m), (v, measured)
            # γ and the neighbours heard are the flight's own: what its coordinator
            # recorded between the report seen before the snapshot (at its time, within a
            # cycle) and the snapshot (a loaded machine may hold a worker's γ past the
            # neighbour expiry: the view then shows fewer, as the coordinator had them).
            g = load_vehicle(tmp_path, v.vehicle_id).gamma
            t_lo = before[v.vehicle_id].t - 2.0 * tau
            lo = np.interp(t_lo, g["t"], g["gamma"])
            hi = np.interp(snap.t, g["t"], g["gamma"])
            assert lo - 1e-9 <= v.gamma <= hi + 1e-9, (v.vehicle_id, lo, v.gamma, hi,
                                                        measured)
            k0 = max(int(np.searchsorted(g["t"], t_lo, side="right")) - 1, 0)
            k1 = int(np.searchsorted(g["t"], snap.t, side="right"))
            heard = {len(n) for n in g["neighbours"][k0:k1]}
            assert v.neighbours in heard, (v.vehicle_id, v.neighbours, heard, measured)
    for vid in plan.ids:  # γ crossed between the workers: every agent heard every other
        heard_ids = set().union(*load_vehicle(tmp_path, vid).gamma["neighbours"])
        assert heard_ids == set(plan.ids) - {vid}, (vid, heard_ids)
    gammas = [[v.gamma for v in snap.vehicles] for _, snap in seen["snaps"]]
    assert all(b > a for a, b in zip(gammas[0], gammas[-1], strict=True)), (gammas,
                                                                            measured)  # moves
    for status, state in seen["states"]:  # what the page receives (the ticker's
        # snapshot, read since the first tracking one)
        assert status == 200 and state["source"] == "live"
        assert [v["id"] for v in state["vehicles"]] == list(plan.ids)
        assert all(v["phase"] == "track" and v["gamma"] is not None and v["p_enu"]
                   for v in state["vehicles"])
