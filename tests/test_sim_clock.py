"""`Fleet.clock()`: mission time that is the mock's simulated time while its loop runs."""

from __future__ import annotations

import time

import pytest

from offboard.clock import Clock
from sitl_mock.endpoint import PortPlan
from sitl_mock.fleet import Fleet, FleetConfig


def _fleet(speed: float) -> Fleet:
    return Fleet(FleetConfig(n_vehicles=1, ports=PortPlan.random_free(1), speed_factor=speed))


def test_sim_clock_is_the_fleets_time_and_never_goes_back():
    fleet = _fleet(4.0)
    clock = fleet.clock()
    assert isinstance(clock, Clock)   # the bridge's protocol, without importing it
    t0 = clock.now()
    time.sleep(0.05)   # not stepping yet: time runs at speed_factor × wall time
    t1 = clock.now()
    assert t1 - t0 >= 4.0 * 0.04
    fleet.start()
    try:
        clock.sleep_until(t1 + 1.0)
        sim_before, t2, sim_after = fleet.sim.t_s, clock.now(), fleet.sim.t_s
        assert t2 >= t1 + 1.0
        # While the loop steps, the clock moves with the simulation (offset: the time it
        # had reached when the loop started, between t1 and the first tick).
        offset = t2 - sim_before
        assert t1 <= offset + (sim_after - sim_before) and offset - t1 < 0.5
        clock.sleep_until(t2 + 0.5)
        sim_before, t_next, sim_after = fleet.sim.t_s, clock.now(), fleet.sim.t_s
        assert sim_before + offset - 1e-9 <= t_next <= sim_after + offset + 1e-9
        assert fleet.running
    finally:
        fleet.stop()
    t3 = clock.now()
    assert t3 >= t2 and not fleet.running
    clock.sleep_until(t3 + 0.2)   # stopped: waits still end (on the wall clock)
    assert clock.now() >= t3 + 0.2
    # The fleet could not step faster than its pace; on a busy machine it steps slower.
    assert 0.0 < fleet.realtime_factor <= 1.05


def test_sim_clock_refuses_nan():
    with pytest.raises(ValueError, match="NaN"):
        _fleet(1.0).clock().sleep_until(float("nan"))
