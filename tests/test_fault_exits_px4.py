"""The fault exits against the real PX4 SITL (SIH): SIGTERM to `coopmav fly` lands both
vehicles; with the offboard links cut, PX4's own offboard-loss failsafe (made to land by
the ground station before arming) brings them down and the ground station reports it from
the GCS stream. One `px4_sitl.Px4Fleet` of two vehicles serves the module (rebooted at the
homes when a test left the vehicles elsewhere); the relays and GCS watchers run as
processes inside the fleet's network namespace (`faultkit.RelayProcess`, `WatchProcess`).
"""

from __future__ import annotations

import json
import signal

import pytest
from faultkit import LANE_M, RelayProcess, WatchProcess, lanes, stop
from px4_sitl import GCS_PORT, OFFBOARD_PORT

from groundstation.report import read_run_info
from sitl_mock.endpoint import free_udp_ports

pytestmark = [pytest.mark.px4, pytest.mark.slow]

N = 2
#: Where `faultkit.lanes` starts its lanes: (east, north) m from PX4's default home.
PX4_HOMES_ENU = tuple((LANE_M * k, 0.0) for k in range(N))
@pytest.fixture
def px4(px4_fleet):
    """The module's fleet, every vehicle disarmed on the ground at its home."""
    px4_fleet.idle(at_homes=True)
    return px4_fleet


def _fly(fleet, mission, plan, urls, out, *extra):
    args = ["fly", str(mission), "--plan", str(plan), "--out", str(out), "--no-live",
            "--hold", "0.5", "--land-wait", "60"]
    for url in urls:
        args += ["--connect", url]
    return fleet.popen_coopmav([*args, *fleet.speed_args, *extra])


def test_sigterm_to_fly_lands_both_px4_vehicles(tmp_path, px4):
    mission, plan = lanes(tmp_path, N)
    slow = 1.0 / px4.speed_factor  # waits below are PX4 seconds
    watch = WatchProcess(GCS_PORT, px4.exec([]))
    out = tmp_path / "run"
    fly = _fly(px4, mission, plan, px4.urls, out, "--tlog-port", "0")
    try:
        watch.wait(lambda v: watch.all_flying(N), 120.0 * slow, "both flying")
        fly.send_signal(signal.SIGTERM)
        out_text, err = fly.communicate(timeout=120 * slow)
        assert fly.returncode == 143, out_text + err
        watch.wait(lambda v: watch.all_down(N), 60.0 * slow, "both disarmed on the ground")
    finally:
        stop(fly)
        watch.close()
    info = read_run_info(out)
    assert all(o["exit_safe"] for o in info.outcomes.values()), info.outcomes
    assert any("interrupted (SIGTERM)" in n for n in info.notes)
    assert json.loads((out / "summary.json").read_text())["vehicles"] == N


def test_cut_links_land_px4_by_its_own_failsafe_and_it_is_reported(tmp_path, px4):
    mission, plan = lanes(tmp_path, N)
    slow = 1.0 / px4.speed_factor  # waits below are PX4 seconds
    link_ports = free_udp_ports(N + 1)
    forward = link_ports.pop()
    relays = RelayProcess([(OFFBOARD_PORT + k, link_ports[k]) for k in range(N)], px4.exec([]))
    watch = WatchProcess(forward, px4.exec([]))
    out = tmp_path / "run"
    fly = _fly(px4, mission, plan, [f"udpin://127.0.0.1:{p}" for p in link_ports], out,
               "--tlog-port", str(GCS_PORT), "--gcs-forward", f"127.0.0.1:{forward}")
    try:
        watch.wait(lambda v: watch.all_flying(N), 120.0 * slow, "both flying")
        relays.cut()
        out_text, err = fly.communicate(timeout=180 * slow)
        assert fly.returncode == 1, out_text + err
        watch.close()
        watch = WatchProcess(GCS_PORT, px4.exec([]))
        watch.wait(lambda v: watch.all_down(N), 60.0 * slow, "both disarmed on the ground")
    finally:
        stop(fly)
        watch.close()
        relays.close()
    info = read_run_info(out)
    for o in info.outcomes.values():
        assert o["phase"] == "failsafe", o
        # PX4's failsafe seen on the GCS stream: AUTO.LAND (our NAV_LAND never arrived) — or,
        # on a loaded machine that saw it late, already down: disarmed on the ground, where
        # PX4 puts the mode back to the last one the user chose (OFFBOARD).
        assert o["exit_safe"] and "GCS stream" in o["exit"], o
        assert "LAND" in o["exit"] or o["exit"].startswith("on the ground, disarmed"), o
    assert sum("set to 4 (land)" in n for n in info.notes) == N
