"""The fault exits against the real PX4 SITL (SIH): SIGTERM to `coopmav fly` lands both
vehicles; with the offboard links cut, PX4's own offboard-loss failsafe (made to land by
the ground station before arming) brings them down and the ground station reports it from
the GCS stream. Each test boots two fresh PX4 instances in a network namespace of its own.

Needs root, iproute2 and the px4-sitl launcher: set COOPMAV_PX4_SITL to its path and
COOPMAV_PX4_FIRST to the first of two instance numbers nobody else on the machine uses
(PX4 locks /tmp/px4_lock-i per instance number). Skipped otherwise.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import threading
from pathlib import Path

import pytest
from faultkit import GcsWatch, Relay, coopmav, lanes, stop

from groundstation.report import read_run_info
from sitl_mock.endpoint import free_udp_ports

LAUNCHER = os.environ.get("COOPMAV_PX4_SITL", "")
FIRST = int(os.environ.get("COOPMAV_PX4_FIRST", "0"))
N = 2
GCS_PORT = 14550  # where every PX4 SITL instance sends its GCS link
CLONE_NEWNET = 0x40000000

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (LAUNCHER and Path(LAUNCHER).is_file() and shutil.which("ip")
                            and os.geteuid() == 0),
                       reason="PX4 SITL not configured (COOPMAV_PX4_SITL), or not root"),
]


def in_netns(netns: str, make):
    """make() run on a thread inside network namespace `netns`: the sockets it creates
    live there (a socket stays in the namespace it was made in, whoever uses it)."""
    out: dict = {}

    def run() -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
        try:
            if libc.setns(fd, CLONE_NEWNET) != 0:
                raise OSError(ctypes.get_errno(), f"setns {netns}")
        finally:
            os.close(fd)
        try:
            out["value"] = make()
        except BaseException as exc:  # re-raised in the caller
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


@pytest.fixture
def px4(tmp_path):
    """Two PX4 SITL instances (homes 4 m apart east, as `faultkit.lanes` flies), booted
    in a namespace of their own; stopped and the namespace deleted afterwards."""
    netns = f"coopmav-faults-{os.getpid()}"
    env = {**os.environ, "PX4_SITL_NETNS": netns, "PX4_SITL_STATE": str(tmp_path / "px4"),
           "PX4_SITL_FIRST": str(FIRST), "PX4_SITL_HOMES_ENU": "0,0;4,0"}
    try:
        subprocess.run([LAUNCHER, "start", str(N)], env=env, check=True, capture_output=True)
        subprocess.run([LAUNCHER, "wait"], env=env, check=True, capture_output=True,
                       timeout=180)
        yield netns
    finally:
        subprocess.run([LAUNCHER, "stop"], env=env, capture_output=True)
        subprocess.run(["ip", "netns", "delete", netns], capture_output=True)


def _fly(netns, mission, plan, urls, out, *extra):
    args = ["fly", str(mission), "--plan", str(plan), "--out", str(out), "--no-live",
            "--hold", "0.5", "--land-wait", "60"]
    for url in urls:
        args += ["--connect", url]
    return coopmav(*args, *extra, netns=netns)


def test_sigterm_to_fly_lands_both_px4_vehicles(tmp_path, px4):
    mission, plan = lanes(tmp_path, N, first_id=FIRST + 1)  # PX4: sysid = instance + 1
    watch = in_netns(px4, lambda: GcsWatch(GCS_PORT))
    out = tmp_path / "run"
    fly = _fly(px4, mission, plan, [f"udpin://127.0.0.1:{14540 + FIRST + k}" for k in range(N)],
               out, "--tlog-port", "0")
    try:
        watch.wait(lambda v: watch.all_flying(N), 120.0, "both flying")
        fly.send_signal(signal.SIGTERM)
        out_text, err = fly.communicate(timeout=120)
        assert fly.returncode == 143, out_text + err
        watch.wait(lambda v: watch.all_down(N), 60.0, "both disarmed on the ground")
    finally:
        stop(fly)
        watch.close()
    info = read_run_info(out)
    assert all(o["exit_safe"] for o in info.outcomes.values()), info.outcomes
    assert any("interrupted (SIGTERM)" in n for n in info.notes)
    assert json.loads((out / "summary.json").read_text())["vehicles"] == N


def test_cut_links_land_px4_by_its_own_failsafe_and_it_is_reported(tmp_path, px4):
    mission, plan = lanes(tmp_path, N, first_id=FIRST + 1)  # PX4: sysid = instance + 1
    link_ports = free_udp_ports(N + 1)
    forward = link_ports.pop()
    relays = in_netns(px4, lambda: [Relay(14540 + FIRST + k, link_ports[k]) for k in range(N)])
    watch = in_netns(px4, lambda: GcsWatch(forward))
    out = tmp_path / "run"
    fly = _fly(px4, mission, plan, [f"udpin://127.0.0.1:{p}" for p in link_ports], out,
               "--tlog-port", str(GCS_PORT), "--gcs-forward", f"127.0.0.1:{forward}")
    try:
        watch.wait(lambda v: watch.all_flying(N), 120.0, "both flying")
        for r in relays:
            r.cut.set()
        out_text, err = fly.communicate(timeout=180)
        assert fly.returncode == 1, out_text + err
        watch.close()
        watch = in_netns(px4, lambda: GcsWatch(GCS_PORT))
        watch.wait(lambda v: watch.all_down(N), 60.0, "both disarmed on the ground")
    finally:
        stop(fly)
        watch.close()
        for r in relays:
            r.close()
    info = read_run_info(out)
    for o in info.outcomes.values():
        assert o["phase"] == "failsafe", o
        # PX4's failsafe seen on the GCS stream: AUTO.LAND (our NAV_LAND never arrived).
        assert o["exit_safe"] and "GCS stream" in o["exit"] and "LAND" in o["exit"], o
    assert sum("set to 4 (land)" in n for n in info.notes) == N
