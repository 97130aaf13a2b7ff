"""Shared test configuration: one Hypothesis profile for the whole suite, the chapter 6
plan as a session fixture (several modules fly it; planning it once saves seconds), and the
real PX4 SITL fleet of the `px4` tests (`px4_sitl`)."""

import os
import signal
import threading
from collections import Counter
from functools import partial

import pytest
from hypothesis import settings
from px4_sitl import Px4Fleet, locate_launcher, unavailable_reason

import scenarios
from planner.mission import load_mission
from planner.solve import plan as plan_mission

settings.register_profile("coopmav", max_examples=40, deadline=None)
settings.load_profile("coopmav")


@pytest.hookimpl(trylast=True)  # after `-m` deselected what this run leaves out
def pytest_collection_modifyitems(config, items):
    """The files with the most `slow` tests (flights, builds) first, then by number of
    tests; each file's tests keep their order. `make test` hands whole files to its workers
    in this order (`--dist loadfile --no-loadscope-reorder`: xdist's own order, by number
    of tests only, left the few-test flight files for last), so the longest start first and
    the short ones at the end let the workers finish together."""
    slow = Counter(item.path for item in items if item.get_closest_marker("slow"))
    total = Counter(item.path for item in items)
    items.sort(key=lambda item: (-slow[item.path], -total[item.path]))
    for item in items:
        if item.get_closest_marker("px4"):
            item.add_marker(pytest.mark.flaky(reruns=1, condition=partial(
                lambda item: bool(getattr(item, "px4_simulator_faults", ())), item)))


@pytest.fixture(scope="session")
def square_swap_plan():
    """The planner's certified solution of the chapter 6 mission (scenarios/square_swap_8):
    8 vehicles swap across a 40 m square, temporal separation E = 1 m between the targets."""
    plan = plan_mission(load_mission(scenarios.path("square_swap_8")))
    assert plan.certified, plan.failures()
    return plan


@pytest.fixture(scope="module")
def px4_fleet(request, tmp_path_factory):
    """One PX4 SITL fleet per test module, booted at the module's `PX4_HOMES_ENU` ((east,
    north) metres from `px4_sitl.PX4_HOME`, one per vehicle) in a network namespace of its
    own, stopped and removed after the module; skipped where PX4 SITL cannot run
    (`px4_sitl.unavailable_reason`). PX4's console logs land in the module's tmp dir.
    $COOPMAV_PX4_SPEED (default 1) runs PX4's simulated time and the clients' mission clock
    slower than real time. A failed test reports the speed and the load the fleet flew
    under (`pytest_runtest_makereport`)."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    homes = getattr(request.module, "PX4_HOMES_ENU", None)
    if not homes:
        raise pytest.UsageError(f"{request.module.__name__}: set PX4_HOMES_ENU to use px4_fleet")
    speed = float(os.environ.get("COOPMAV_PX4_SPEED", "1"))
    with Px4Fleet(locate_launcher(), homes, tmp_path_factory.mktemp("px4-logs"),
                  speed_factor=speed) as fleet:
        yield fleet


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test that flew on `px4_fleet` reports the load the fleet ran under
    (`Px4Fleet.load_note`: its speed factor, the idle cores and the fleet's own before each
    boot and flight, and once more right after the failure).

    A failed `px4` test on whose fleets (`px4_fleet`, or one it made) PX4's simulated
    sensors stopped (`Px4Fleet.simulator_faults`) did not test coopmav: it says so, the
    fleet is rebooted and the test runs once more (pytest-rerunfailures; the condition
    added in `pytest_collection_modifyitems`). A second failure stands."""
    if call.when == "setup":
        item.px4_fleets_before = len(Px4Fleet.made)
    report = yield
    fleet = getattr(item, "funcargs", {}).get("px4_fleet")
    if report.failed and isinstance(fleet, Px4Fleet):
        fleet.measure_load("after the failure")
        report.sections.append(("PX4 fleet load", fleet.load_note()))
    if report.failed and item.get_closest_marker("px4"):
        made = Px4Fleet.made[getattr(item, "px4_fleets_before", len(Px4Fleet.made)):]
        used = [*made, fleet] if isinstance(fleet, Px4Fleet) and fleet not in made else made
        faults = [line for one in used for line in one.simulator_faults()]
        if faults:
            item.px4_simulator_faults = faults
            healed = fleet.heal() if isinstance(fleet, Px4Fleet) else None
            report.sections.append(("PX4 simulator fault", "\n".join(
                [*faults[:6], healed or "the test's own fleet: stopped with the test"])))
    return report


@pytest.fixture(autouse=True)
def default_ctrl_c():
    """Every test starts with Python's own Ctrl-C handling (SIGINT → KeyboardInterrupt, and
    child processes start with SIGINT at its default), whatever an earlier test or a library
    left installed; what the test had before is put back afterwards. Tests that simulate
    Ctrl-C (`_thread.interrupt_main`, SIGINT to a child) depend on it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if before is not None:
            signal.signal(signal.SIGINT, before)
