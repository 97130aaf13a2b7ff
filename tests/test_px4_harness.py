"""The PX4 harness's machine lock (`px4_sitl._MachineLock`): one PX4 fleet per machine
across processes (a second copy of the suite waits), shared by fleets nested in one
process; and the load a fleet records for its failure reports (`Px4Fleet.load_note`).
No PX4 is started."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import px4_sitl
import pytest

HERE = Path(__file__).resolve().parent

OTHER_PROCESS = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[1])
    from pathlib import Path
    import px4_sitl
    px4_sitl.MACHINE_LOCK = Path(sys.argv[2])
    lock = px4_sitl._MachineLock()
    t0 = time.monotonic()
    try:
        lock.acquire(float(sys.argv[3]))
    except px4_sitl.Px4SitlError as exc:
        print("refused", exc)
    else:
        print("took", time.monotonic() - t0)
""")


def _other(lock_path: Path, wait_s: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", OTHER_PROCESS, str(HERE), str(lock_path),
                             str(wait_s)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_another_process_waits_for_the_fleet_and_nested_fleets_share_it(tmp_path,
                                                                         monkeypatch):
    path = tmp_path / "px4.lock"
    monkeypatch.setattr(px4_sitl, "MACHINE_LOCK", path)
    lock = px4_sitl._MachineLock()
    lock.acquire(1.0)
    lock.acquire(1.0)  # a fleet nested in this process: no wait on itself
    out, err = _other(path, 0.5).communicate(timeout=60)
    assert out.startswith("refused") and "waiting for the PX4 fleet of pid" in err, (out, err)
    lock.release()  # the nested one ends; the outer still holds the machine
    out, _ = _other(path, 0.5).communicate(timeout=60)
    assert out.startswith("refused"), out
    waiting = _other(path, 60.0)
    lock.release()
    out, _ = waiting.communicate(timeout=60)
    assert out.startswith("took"), out


def test_a_fleet_that_cannot_get_the_machine_says_who_has_it(tmp_path, monkeypatch):
    path = tmp_path / "px4.lock"
    monkeypatch.setattr(px4_sitl, "MACHINE_LOCK", path)
    holder = px4_sitl._MachineLock()
    holder.acquire(1.0)
    try:
        assert path.read_text().strip() == str(os.getpid())
        with pytest.raises(px4_sitl.Px4SitlError, match="held"):
            # a fresh lock object opens its own file description: flock refuses it too
            px4_sitl._MachineLock().acquire(0.3)
    finally:
        holder.release()


STAT = ("cpu  {user} 5 {system} {idle} {iowait} 0 7 0 0 0\n"
        "cpu0 1 2 3 4 5 6 7 8 0 0\n")


def test_free_cores_are_the_idle_share_of_the_ticks_between_readings_times_the_cores():
    before = px4_sitl.cpu_jiffies(STAT.format(user=100, system=50, idle=800, iowait=40))
    assert before == (100 + 5 + 50 + 800 + 40 + 7, 840)
    # 200 ticks pass, 150 of them idle (iowait included): a quarter of the machine is busy
    after = px4_sitl.cpu_jiffies(STAT.format(user=130, system=70, idle=930, iowait=60))
    assert px4_sitl.free_cores(before, after, 2) == pytest.approx(1.5)
    assert px4_sitl.free_cores(before, after, 4) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="did not advance"):
        px4_sitl.free_cores(after, after, 2)
    with pytest.raises(ValueError, match="not /proc/stat"):
        px4_sitl.cpu_jiffies("intr 1 2 3\n")


def test_the_load_note_names_the_speed_and_what_was_measured_before_each_flight():
    fleet = px4_sitl.Px4Fleet(Path("px4-sitl"), [(0.0, 0.0)], Path("logs"), speed_factor=0.5)
    assert fleet.load_note().startswith("PX4 speed factor 0.5,")
    assert "no load measured" in fleet.load_note()
    fleet.measure_load("flight")  # no namespace yet: the fleet's own share is nil
    (what, idle, own, _), = fleet.load
    assert what == "flight" and own == 0.0 and 0.0 <= idle <= (os.cpu_count() or 1)
    assert f"flight: {idle:.2f} idle, fleet 0.00" in fleet.load_note()


FAULT = "WARN  [health_and_arming_checks] Preflight Fail: No valid data from Baro 0"


def test_a_fleet_names_the_console_lines_saying_its_simulated_sensors_stopped(tmp_path):
    fleet = px4_sitl.Px4Fleet(Path("px4-sitl"), [(0.0, 0.0), (4.0, 0.0)], tmp_path)
    (tmp_path / "px4_0.log").write_text("INFO  [commander] Ready for takeoff!\n")
    assert fleet.simulator_faults() == []
    (tmp_path / "px4_1.log").write_text(f"INFO  [commander] Takeoff detected\n{FAULT}\n")
    assert fleet.simulator_faults() == [f"px4_1: {FAULT}"]
    assert fleet.heal() is None  # not started: nothing to reboot


FLIGHTS = textwrap.dedent("""
    from pathlib import Path
    import px4_sitl, pytest

    @pytest.mark.px4
    @pytest.mark.parametrize("fault", ["sensors stop", "none"])
    def test_flight(fault, tmp_path):
        runs = Path(__file__).with_name("runs")
        with runs.open("a") as f:
            f.write(fault + "\\n")
        px4_sitl.Px4Fleet(Path("px4-sitl"), [(0.0, 0.0)], tmp_path)
        if fault != "none" and runs.read_text().count(fault) == 1:
            (tmp_path / "px4_0.log").write_text(px4_sitl.SIMULATOR_FAULT + " Baro 0\\n")
        assert fault != "none" and runs.read_text().count(fault) == 2, "tracked to 0.63 m"
""")


def test_a_px4_test_spoiled_by_a_simulator_fault_runs_once_more_and_no_other(tmp_path):
    """conftest's rerun condition: the flight whose PX4 console says the simulated sensors
    stopped runs a second time (and passes there); the one that failed without a fault is
    not rerun."""
    (tmp_path / "conftest.py").write_text((HERE / "conftest.py").read_text())
    (tmp_path / "test_flights.py").write_text(FLIGHTS)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), str(HERE.parent)])}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "-o", "addopts=", "-W", "ignore::pytest.PytestUnknownMarkWarning",
                        "test_flights.py"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert "1 failed, 1 passed, 1 rerun" in r.stdout, r.stdout + r.stderr
    assert "test_flight[none] - AssertionError: tracked to 0.63 m" in r.stdout, r.stdout
    assert (tmp_path / "runs").read_text().split("\n") == [
        "sensors stop", "sensors stop", "none", ""]
