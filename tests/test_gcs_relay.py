"""Watching a coopmav flight with MAVProxy through the ground station's GCS relay
(`coopmav fly --tlog-port P --gcs-forward HOST:PORT`, README "Watching with QGroundControl
or MAVProxy"): a real MAVProxy, listening as a GCS, sees every vehicle of a mock fleet
(`coopmav sim`, a process of its own) — its mode going OFFBOARD and its position moving from
start to goal — while the ground station records the same stream as telemetry.tlog."""

from __future__ import annotations

import math

import numpy as np
import pytest
from faultkit import MOCK_ALTITUDE_M, coopmav, lanes, stop, wait_for_line
from pymavlink import mavutil
from test_sitl_mavproxy import MavProxy, _mavproxy_installed

from offboard.frames import GeodeticPoint, geodetic_to_enu
from planner.plan import Plan
from sitl_mock.endpoint import PortPlan, free_udp_ports

N = 3
PX4_OFFBOARD = 6  # PX4 custom main mode (custom_mode >> 16 & 0xFF)


def _seen_by_mavproxy(tlog) -> dict[int, dict]:
    """Per system id, what MAVProxy's own log (mav.tlog) holds: the PX4 main modes of its
    heartbeats and its GLOBAL_POSITION_INT fixes (lat, lon in degrees)."""
    seen: dict[int, dict] = {}
    log = mavutil.mavlink_connection(str(tlog))
    try:
        while (m := log.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"])) is not None:
            if m.get_srcComponent() != 1:
                continue
            v = seen.setdefault(m.get_srcSystem(), {"modes": set(), "fixes": []})
            if m.get_type() == "HEARTBEAT":
                v["modes"].add((m.custom_mode >> 16) & 0xFF)
            else:
                v["fixes"].append((m.lat * 1e-7, m.lon * 1e-7))
    finally:
        log.close()
    return seen


@pytest.mark.slow
@pytest.mark.skipif(not _mavproxy_installed(), reason="MAVProxy is not installed")
def test_mavproxy_through_the_relay_sees_every_vehicle_fly(tmp_path):
    mission, plan_path = lanes(tmp_path, N, altitude=MOCK_ALTITUDE_M)
    plan = Plan.load(plan_path)
    ports = PortPlan.random_free(N, gcs_link=True)
    (mavproxy_port,) = free_udp_ports(1)
    sim = coopmav("sim", "--vehicles", str(N), "--layout", "line:4",
                  "--api-bind-base", str(ports.api_bind_base),
                  "--api-send-base", str(ports.api_send_base),
                  "--gcs-bind-base", str(ports.gcs_bind_base),
                  "--gcs-port", str(ports.gcs_send_port), "--boot", "0")
    mp = MavProxy(mavproxy_port, tmp_path)
    out = tmp_path / "run"
    args = ["fly", str(mission), "--plan", str(plan_path), "--out", str(out), "--no-live",
            "--hold", "0.5", "--tlog-port", str(ports.gcs_send_port),
            "--gcs-forward", f"127.0.0.1:{mavproxy_port}"]
    for i in range(N):
        args += ["--connect", ports.client_url(i)]
    fly = None
    try:
        wait_for_line(sim, "serving")
        fly = coopmav(*args)
        text, err = fly.communicate(timeout=240)
        assert fly.returncode == 0, text + err
        for vid in range(1, N + 1):  # MAVProxy's console named each vehicle it heard
            mp.wait_for(f"Detected vehicle {vid}:1", 10.0)
    finally:
        if fly is not None:
            stop(fly)
        mp.close()
        stop(sim)
    seen = _seen_by_mavproxy(next(tmp_path.rglob("mav.tlog")))
    assert sorted(seen) == list(range(1, N + 1)), sorted(seen)
    o = plan.mission.origin
    origin = GeodeticPoint(o.lat_deg, o.lon_deg, o.alt_m)
    for vehicle in plan.mission.vehicles:
        v = seen[vehicle.id]
        assert PX4_OFFBOARD in v["modes"], (vehicle.id, v["modes"])
        fixes_en = np.array([geodetic_to_enu(GeodeticPoint(lat, lon, o.alt_m), origin)[:2]
                             for lat, lon in v["fixes"]])  # (east, north) m, mission frame
        start_en, goal_en = np.array(vehicle.start[:2]), np.array(vehicle.goal[:2])
        assert math.dist(start_en, goal_en) > 5.0
        for where in (start_en, goal_en):  # seen above its start and above its goal
            assert np.min(np.linalg.norm(fixes_en - where, axis=1)) < 0.5, (vehicle.id, where)
    assert (out / "telemetry.tlog").stat().st_size > 0  # the ground station recorded it too
