"""Shared test configuration: one Hypothesis profile for the whole suite, and the real PX4
SITL fleet of the `px4` tests (`px4_sitl`)."""

import os

import pytest
from hypothesis import settings
from px4_sitl import Px4Fleet, locate_launcher, unavailable_reason

settings.register_profile("coopmav", max_examples=40, deadline=None)
settings.load_profile("coopmav")


@pytest.fixture(scope="module")
def px4_fleet(request, tmp_path_factory):
    """One PX4 SITL fleet per test module, booted at the module's `PX4_HOMES_ENU` ((east,
    north) metres from `px4_sitl.PX4_HOME`, one per vehicle) in a network namespace of its
    own, stopped and removed after the module; skipped where PX4 SITL cannot run
    (`px4_sitl.unavailable_reason`). PX4's console logs land in the module's tmp dir.
    $COOPMAV_PX4_SPEED (default 1) runs PX4's simulated time and the clients' mission clock
    slower than real time, for a machine too loaded to serve the fleet in real time."""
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
