"""Position samples on the agent's clock: `offboard.sample_clock.SampleClock`, the link's
`LinkState.t_position_sampled`, and the agent's law tracking the position at its own time.

A cycle that sees a sample one telemetry period fresher or staler than the last would
move e_p by v × period in one cycle (0.14 m at 7 m/s and 50 Hz): the demo's worst track
errors on the mock were such jumps. Deterministic: manual clocks, loopback sockets.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from test_agent import FAST, _agent
from test_link import FakeVehicle

from offboard.clock import ManualClock
from offboard.cycle_log import read_cycle_log
from offboard.sample_clock import SampleClock


def test_sample_times_sit_on_the_latency_floor():
    """Stamps 50 Hz on a clock 1000 s off, delivered 1–15 ms late (every 10th at the 1 ms
    floor): each sample is mapped to when it was taken plus the floor, within what the
    floor may rise between floor samples (leak × 0.2 s), never earlier (its age is never
    overstated) and never after its receipt."""
    rng = np.random.default_rng(7)
    clock = SampleClock()
    errors = []
    for k in range(500):
        taken = 5.0 + 0.02 * k
        delay = 0.001 if k % 10 == 0 else float(rng.uniform(0.001, 0.015))
        t = clock.sample_time(taken - 1000.0, taken + delay)
        assert t <= taken + delay
        errors.append(t - taken)
    assert min(errors) >= 0.001 - 1e-9
    # Once the window is full: the floor rises by at most (leak + the drift's noise, the
    # delays' spread over the window) × the 0.2 s between floor samples.
    noise = 0.014 / clock.window_s
    assert max(errors[100:]) <= 0.001 + (clock.leak + noise) * 0.2


@pytest.mark.parametrize("rate", [1.0, 1.0 - 1e-3, 0.5, 1.0 + 1e-3])
def test_a_drifting_clock_is_followed_and_a_late_sample_still_seen(rate):
    """The autopilot's clock at `rate` × ours (PX4 SIH in lockstep slows under load: 0.5),
    samples 2 ms in transit: on-time samples are mapped to when they were taken (not
    taken for late as the offset grows), and one 10 ms late is taken for late by all but
    drift × 10 ms + leak × its 30 ms since the last receipt (never by more)."""
    clock = SampleClock()
    for k in range(300):
        taken = 0.02 * k
        late = 0.010 if k in (150, 250) else 0.0
        t = clock.sample_time(3.0 + taken * rate, taken + 0.002 + late)
        if k >= 2:
            drift = 1.0 - rate
            slack = (max(drift, 0.0) * late + clock.leak * (0.02 + late) + abs(drift) * 0.02
                     if late else 0.0) + 1e-9
            assert taken + 0.002 - 1e-9 <= t <= taken + 0.002 + slack, (k, t - taken)


def test_a_restarted_or_unstamped_clock_maps_samples_to_their_receipt():
    clock = SampleClock()
    for k in range(10):
        clock.sample_time(100.0 + 0.02 * k, 10.0 + 0.02 * k)
    assert clock.sample_time(0.02, 10.5) == 10.5          # rebooted: stamps start again
    for k in range(2, 10):                                 # on time after the reboot
        assert clock.sample_time(0.02 * k, 10.48 + 0.02 * k) == pytest.approx(10.48 + 0.02 * k)
    assert clock.sample_time(0.2, 10.69) == pytest.approx(10.68, abs=1e-3)  # 10 ms late
    for t in (11.0, 11.5, 12.0):                           # never stamped: all 0
        assert SampleClock().sample_time(0.0, t) == t
        assert clock.sample_time(0.0, t) == t
    assert clock.sample_time(math.nan, 13.0) == 13.0
    with pytest.raises(ValueError, match="window_s"):
        SampleClock(window_s=0.0)
    with pytest.raises(ValueError, match="leak"):
        SampleClock(leak=-1.0)


def _send_position(peer: FakeVehicle, stamp_ms: int, v_north: float) -> None:
    peer.mav.local_position_ned_send(stamp_ms, 1.0, 2.0, -3.0, v_north, 0.0, 0.0)


def _poll_until(link, stamp_ms: int) -> None:
    for _ in range(300):
        link.poll(0.01)
        if link.state().time_boot_ms == stamp_ms:
            return
    raise AssertionError(f"position stamped {stamp_ms} ms never arrived")


def test_link_and_agent_take_a_late_sample_at_the_time_it_was_taken(tmp_path):
    """On a manual clock: 10 samples arrive as they are taken, then one 15 ms late. The link
    maps the late one to about 15 ms before its receipt (`t_position_sampled`). The agent
    runs its law at t: it tracks the sample moved on by v × age (v 2 m/s north, ENU y), so
    e_p = p_d − p is −v × age (the rest target is the first raw sample); an age over
    position_prediction_max_s is moved on by that bound, and with 0 the law tracks the
    sample as it is."""
    ages: list[float] = []

    def flown(max_s: float) -> list[np.ndarray]:
        clock = ManualClock(50.0)
        (tmp_path / str(max_s)).mkdir()
        config = dataclasses.replace(FAST, velocity_blend_rad_s=0.0,
                                     position_prediction_max_s=max_s)
        with FakeVehicle() as peer:
            agent = _agent(peer, tmp_path / str(max_s), background=False, config=config,
                           clock=clock)
            peer.telemetry = False
            link = agent.link
            for k in range(1, 11):         # on time: the latency floor is 0
                clock.sleep_until(50.0 + 0.02 * k)
                _send_position(peer, 7000 + 20 * k, 2.0)
                _poll_until(link, 7000 + 20 * k)
            assert link.state().t_position_sampled == pytest.approx(clock.now())
            peer.mav.attitude_quaternion_send(0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            for _ in range(300):
                if link.state().t_attitude == clock.now():
                    break
                link.poll(0.01)
            agent.step()                   # rest target: this sample as it is
            for k, late_s, run_after_s in ((11, 0.015, 0.0), (12, 0.0, 0.005),
                                           (13, 0.0, 0.3)):
                taken = 50.0 + 0.02 * k
                clock.sleep_until(taken + late_s)
                _send_position(peer, 7000 + 20 * k, 2.0)
                _poll_until(link, 7000 + 20 * k)
                sampled = link.state().t_position_sampled   # late: all but leak × 35 ms
                assert taken <= sampled <= taken + SampleClock().leak * (0.02 + late_s)
                clock.advance(run_after_s)
                ages.append(clock.now() - sampled)
                agent.step()
            agent.abort("test over")
            link.close()
        cycles, _ = read_cycle_log(tmp_path / str(max_s) / "agent1.jsonl")
        return list(cycles["e_p_enu"])

    moved = flown(0.1)
    assert len(moved) == 4
    np.testing.assert_allclose(ages, (0.015, 0.005, 0.3), atol=1e-3)
    np.testing.assert_allclose(moved[0], 0.0, atol=1e-12)
    for e, age in zip(moved[1:], ages, strict=True):
        np.testing.assert_allclose(e, [0.0, -2.0 * min(age, 0.1), 0.0], atol=1e-9)
    for e in flown(0.0):
        np.testing.assert_allclose(e, 0.0, atol=1e-12)
