"""`coopmav fly` against a real PX4 SITL (SIH, `px4_sitl.Px4Fleet`, run as a user runs it
inside the fleet's network namespace): nothing arms on a mission with no usable origin, a
vehicle heard under another system id is named, a booting PX4 is waited for (and the user
told), and an arm PX4 refuses shows PX4's reason next to coopmav's."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
import yaml
from px4_sitl import Px4Fleet, locate_launcher, mission_origin, unavailable_reason

from planner.mission import mission_from_dict
from scenarios.generate import straight_plan

pytestmark = [pytest.mark.px4, pytest.mark.slow]

PX4_HOMES_ENU = ((0.0, 0.0),)  # one vehicle, sysid 1, at PX4's default home
TIMEOUT_S = 120.0


def _mission(tmp: Path, name: str, vid: int, origin: dict | None) -> list[str]:
    """`MISSION --plan PLAN` of one vehicle `vid` from 2 m above PX4's home to 4 m east of
    it in 4 s (a straight plan: no planning in the test)."""
    data = {"name": name, "dynamics": {"model": "multirotor"},
            "timing": {"kind": "fixed", "t_final": 4.0}, "cost": {"time": 0.0, "energy": 1.0},
            "vehicles": [{"id": vid, "start": [0.0, 0.0, 2.0], "goal": [4.0, 0.0, 2.0]}]}
    if origin is not None:
        data["origin"] = origin
    mission, plan = tmp / f"{name}.yaml", tmp / f"{name}.plan.json"
    mission.write_text(yaml.safe_dump(data))
    straight_plan(mission_from_dict(data)).save(plan)
    return [str(mission), "--plan", str(plan)]


def _fly(fleet: Px4Fleet, mission: list[str], out: Path, *extra: str) -> list[str]:
    return ["fly", *mission, "--connect", fleet.urls[0], "--tlog-port", "0", "--no-live",
            "--out", str(out), *fleet.speed_args, *extra]


def _px4_log(fleet: Px4Fleet) -> str:
    """PX4's console so far (the launcher's log of instance 0)."""
    logs = [fleet.state_dir / "logs", fleet.log_dir]
    return "".join(p.read_text(errors="replace") for d in logs if d and d.is_dir()
                   for p in d.glob("px4_0.log"))


def test_no_usable_origin_is_refused_before_anything_arms(px4_fleet, tmp_path):
    """The issue's case: a mission left at the default origin is 5,335 km from PX4's home;
    one whose origin is 1.1 km off is refused by the vehicle's EKF origin; neither arms."""
    timeout = TIMEOUT_S / px4_fleet.speed_factor
    r = px4_fleet.run_coopmav(_fly(px4_fleet, _mission(tmp_path, "no_origin", 1, None),
                                   tmp_path / "a"), timeout=timeout)
    assert r.returncode == 2 and "origin is left at its default (0, 0, 0)" in r.stderr, r
    off = {**mission_origin(), "lat_deg": mission_origin()["lat_deg"] + 0.01}
    r = px4_fleet.run_coopmav(_fly(px4_fleet, _mission(tmp_path, "far_origin", 1, off),
                                   tmp_path / "b"), timeout=timeout)
    assert r.returncode == 2, r
    assert "vehicle 1: its EKF origin" in r.stderr and "from the mission origin" in r.stderr
    assert "Armed by external command" not in _px4_log(px4_fleet)


def test_a_wrong_system_id_is_named(px4_fleet, tmp_path):
    r = px4_fleet.run_coopmav(_fly(px4_fleet, _mission(tmp_path, "wrong_id", 2, mission_origin()),
                                   tmp_path, "--connect-timeout", "3"),
                              timeout=TIMEOUT_S / px4_fleet.speed_factor)
    assert r.returncode == 2
    assert ("heartbeats arrive from sysid 1, compid 1 on this link, not the mission's "
            "vehicle 2") in r.stderr, r.stderr


def test_booting_px4_is_waited_for_and_its_refusal_reason_shown(tmp_path):
    """COM_ARM_AUTH_REQ = 1 and no arm authorizer: PX4 passes its pre-flight checks but
    refuses the arm once its authorization times out ("Arm auth: No response"). coopmav
    listens before PX4 starts, so it meets PX4 booting (UNINIT) and must wait; then it
    stages, is refused, and shows PX4's words next to its own (stderr, report)."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    fleet = Px4Fleet(locate_launcher(), PX4_HOMES_ENU, tmp_path / "px4-logs",
                     params={"COM_ARM_AUTH_REQ": 1})
    mission = _mission(tmp_path, "auth", 1, mission_origin())
    procs: list[subprocess.Popen] = []

    def listen_first() -> None:
        procs.append(fleet.popen_coopmav(_fly(fleet, mission, tmp_path / "run",
                                              "--connect-timeout", "60")))
        port = f":{fleet.urls[0].rpartition(':')[2]}"
        deadline = time.monotonic() + 60.0
        while port not in subprocess.run(fleet.exec(["ss", "-Hlun"]), capture_output=True,
                                         text=True).stdout:
            assert procs[0].poll() is None and time.monotonic() < deadline, \
                procs[0].communicate()
            time.sleep(0.1)

    try:
        fleet.start(before_boot=listen_first)
        out, err = procs[0].communicate(timeout=TIMEOUT_S / fleet.speed_factor)
        log = _px4_log(fleet)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
        fleet.stop()
    assert "vehicle 1: PX4 still booting (system_status UNINIT), waiting up to" in out, \
        out + err
    assert procs[0].returncode == 1, out + err
    line = next(x for x in err.splitlines() if "vehicle 1: aborted" in x)
    assert "arm refused" in line and "TEMPORARILY_REJECTED" in line
    assert "PX4 says: " in line and "Arm auth: No response" in line, line
    row = next(x for x in (tmp_path / "run" / "report.md").read_text().splitlines()
               if x.startswith("| 1 |"))
    assert "arm refused" in row and "Arm auth: No response" in row
    assert "Armed by external command" not in log
