"""VehicleAgent staging and safety logic against the scripted MAVLink peer of test_link.

Fast (real sockets, short phases): refused OFFBOARD, arm NACK, an OFFBOARD that never
shows, heartbeat loss and stale telemetry mid-flight (hold, wait, resume or land — never
abandon), the pre-stream rule, the transit segment's boundary conditions and bounds, and
one thread serving several agents.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import all as mavlink
from scipy.spatial.transform import Rotation
from test_link import MISSION_ORIGIN, FakeVehicle
from timing import lateness

from coordination.coordinator import OpenLoopCoordinator
from offboard.agent import (
    PX4_SIH_INNER_LOOP_DELAY_S,
    AgentConfig,
    Phase,
    VehicleAgent,
    run_agents,
    staging_segments,
    transit_segment,
)
from offboard.clock import ManualClock, MonotonicClock
from offboard.control import TargetState
from offboard.cycle_log import CycleLog, read_cycle_log
from offboard.link import Px4Mode, VehicleLink
from planner.bernstein import Bernstein

FAST = AgentConfig(prestream_s=0.3, command_timeout_s=1.0, transit_min_s=2.0)


def _line() -> Bernstein:
    return Bernstein(np.array([[0.0, 1.0, 2.0], [0.0, 0.0, 0.0], [2.0, 2.0, 2.0]]), 0.0, 4.0)


def _agent(peer: FakeVehicle, tmp_path=None, *, background: bool = True,
           config: AgentConfig = FAST, clock=None, **link_kw) -> VehicleAgent:
    clock = clock if clock is not None else MonotonicClock()
    link = VehicleLink(f"udpout://127.0.0.1:{peer.port}", clock=clock,
                       mission_origin=MISSION_ORIGIN, ack_timeout_s=0.1, **link_kw)
    link.connect(3.0, background=background)
    log = CycleLog(tmp_path / f"agent{peer.sysid}.jsonl") if tmp_path is not None else None
    return VehicleAgent(link, _line(), clock, config=config, log=log)


def _commands(peer: FakeVehicle, command: int) -> list:
    return [m for m in peer.of_type("COMMAND_LONG") if m.command == command]


def test_refused_offboard_aborts_before_arming_and_stops_streaming(tmp_path):
    with FakeVehicle() as peer:
        peer.results[mavlink.MAV_CMD_DO_SET_MODE] = [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
        agent = _agent(peer, tmp_path)
        report = agent.run(timeout_s=5.0)
        agent.link.close()
        assert report.phase is Phase.ABORTED
        assert "OFFBOARD refused" in report.reason
        assert "MAV_RESULT_TEMPORARILY_REJECTED" in report.reason
        assert _commands(peer, mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == []
        # PX4 needs a live stream before OFFBOARD: setpoints flowed for prestream_s first.
        sps = peer.of_type("SET_ATTITUDE_TARGET")
        mode_cmd = _commands(peer, mavlink.MAV_CMD_DO_SET_MODE)[0]
        before = [m for m in sps if m.t_rx < mode_cmd.t_rx]
        assert mode_cmd.t_rx - before[0].t_rx >= FAST.prestream_s - 0.02
        assert len(before) >= 0.8 * FAST.prestream_s * FAST.rate_hz
        # Nothing is sent once the agent has given up.
        n = len(peer.of_type("SET_ATTITUDE_TARGET"))
        time.sleep(0.1)
        assert len(peer.of_type("SET_ATTITUDE_TARGET")) == n
    _, events = read_cycle_log(tmp_path / "agent1.jsonl")
    assert events[-1]["event"] == "stop" and "TEMPORARILY_REJECTED" in events[-1]["detail"]


def test_arm_nack_aborts_naming_the_result():
    with FakeVehicle() as peer:
        peer.results[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [mavlink.MAV_RESULT_DENIED]
        agent = _agent(peer)
        report = agent.run(timeout_s=5.0)
        agent.link.close()
        assert report.phase is Phase.ABORTED
        assert "arm refused" in report.reason and "MAV_RESULT_DENIED" in report.reason


def test_offboard_accepted_but_never_shown_aborts():
    with FakeVehicle() as peer:
        peer.mode_refused_after_ack = True
        agent = _agent(peer)
        report = agent.run(timeout_s=5.0)
        agent.link.close()
        assert report.phase is Phase.ABORTED
        assert "OFFBOARD not entered" in report.reason


def _fly_to(agent: VehicleAgent, phase: Phase, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while agent.phase is not phase:
        assert not agent.done, agent.reason
        assert time.monotonic() < deadline, f"stuck in {agent.phase}"
        agent.step()
        agent.clock.sleep_until(agent.next_cycle_t)


WAIT = AgentConfig(prestream_s=0.3, command_timeout_s=1.0, transit_min_s=2.0,
                   telemetry_wait_s=0.6)


def _mode_commands(peer: FakeVehicle) -> list[tuple[float, float, float]]:
    return [(m.param1, m.param2, m.param3)
            for m in _commands(peer, mavlink.MAV_CMD_DO_SET_MODE)]


def test_heartbeat_loss_in_flight_holds_then_lands_never_abandons():
    """A vehicle lost in the air: setpoints stop at once, PX4 is asked to HOLD, and when
    nothing came back within telemetry_wait_s NAV_LAND goes out and the agent ends as a
    FAILSAFE saying PX4's own failsafe is in charge (it was not simply dropped)."""
    seen: list = []
    with FakeVehicle() as peer:
        agent = _agent(peer, heartbeat_timeout_s=0.3, config=WAIT, on_event=seen.append)
        _fly_to(agent, Phase.TRANSIT)
        peer.heartbeats = False
        t0 = time.monotonic()
        steps = []  # when each step began, on the agent's clock
        deadline = time.monotonic() + 30.0  # a hang guard, not the check
        while agent.phase is not Phase.STALE:
            assert not agent.done and time.monotonic() < deadline, (agent.phase, agent.reason)
            steps.append(agent.clock.now())
            agent.step()
            agent.clock.sleep_until(agent.next_cycle_t)
        # At once: the step that went STALE is the first to begin after the link reported
        # the loss (the link's own promptness: test_link), whatever the load made of the
        # cycle's pace.
        (lost,) = [e.t for e in seen if e.kind == "lost"]
        assert [t for t in steps[:-1] if t > lost] == [], (lost, steps[-3:])
        n = agent.link.stats().tx_setpoints
        _fly_to_end(agent)
        assert agent.link.stats().tx_setpoints == n  # never flown blind
        assert agent.phase is Phase.FAILSAFE
        assert "heartbeat lost" in agent.reason and "NAV_LAND sent" in agent.reason
        assert time.monotonic() - t0 >= WAIT.telemetry_wait_s
        assert _until(lambda: _commands(peer, mavlink.MAV_CMD_NAV_LAND))
        assert (1.0, 4.0, 3.0) in _mode_commands(peer)  # HOLD first
        agent.link.close()


def _until(predicate, timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not predicate():
        time.sleep(0.01)
    return bool(predicate())


def _poll_until_position(link: VehicleLink) -> None:
    deadline = time.monotonic() + 2.0
    while not math.isfinite(link.state().t_position) or not math.isfinite(
            link.state().t_attitude):
        assert time.monotonic() < deadline, "no telemetry from the peer"
        link.poll(0.01)


def test_telemetry_age_counts_from_the_first_cycle_not_from_before_it():
    # A link nobody polled for a while (staging work, a collector pause) holds no fresh
    # position at the agent's first cycle: that is not yet staleness. Fresh telemetry
    # within telemetry_timeout_s of the first cycle keeps the agent going ...
    with FakeVehicle() as peer:
        agent = _agent(peer, background=False)
        _poll_until_position(agent.link)
        peer.telemetry = False
        time.sleep(2 * FAST.telemetry_timeout_s)
        agent.link.poll()
        assert agent.link.state().position_age(agent.clock.now()) > FAST.telemetry_timeout_s
        peer.telemetry = True
        for _ in range(10):
            agent.link.poll()
            agent.step()
            assert not agent.done, agent.reason
            agent.clock.sleep_until(agent.next_cycle_t)
        assert agent.cycles >= 9  # streaming setpoints, not waiting for a first position
        agent.link.close()
    # ... and none stops its setpoints telemetry_timeout_s after that first cycle.
    with FakeVehicle() as peer:
        agent = _agent(peer, background=False)
        _poll_until_position(agent.link)
        peer.telemetry = False
        time.sleep(2 * FAST.telemetry_timeout_s)
        t_first = agent.clock.now()
        steps = [t_first]
        while agent.phase not in (Phase.STALE, Phase.ABORTED):
            agent.link.poll()
            agent.step()
            steps.append(agent.clock.now())
            agent.clock.sleep_until(agent.next_cycle_t)
        # It stops the setpoints at the first cycle past the timeout: within a period, plus
        # the worst lateness this loop measured of itself.
        period = 1.0 / FAST.rate_hz
        waited = steps[-1] - t_first
        assert FAST.telemetry_timeout_s - 1e-6 <= waited
        assert waited <= FAST.telemetry_timeout_s + period + lateness(steps, period)
        agent.link.close()


def test_stale_telemetry_in_flight_holds_then_resumes_where_it_stopped():
    """Telemetry stalls mid-track (the autopilot process paused): no setpoint is flown on
    stale data, PX4 is asked to HOLD; when telemetry returns with the vehicle in that HOLD,
    the agent streams a hover for prestream_s, asks for OFFBOARD again and goes on tracking
    from the γ it stopped at (the stall did not advance γ)."""
    with FakeVehicle() as peer:
        agent = _agent(peer, config=WAIT)
        _fly_to(agent, Phase.TRACK, timeout=8.0)
        for _ in range(10):
            agent.step()
            agent.clock.sleep_until(agent.next_cycle_t)
        peer.telemetry = False
        _fly_to(agent, Phase.STALE)
        gamma_stop = agent._gamma.gamma
        n = agent.link.stats().tx_setpoints
        assert _until(lambda: (1.0, 4.0, 3.0) in _mode_commands(peer))
        t_stall = agent.clock.now()
        while agent.clock.now() - t_stall < 0.4:  # within telemetry_wait_s
            agent.step()
            agent.clock.sleep_until(agent.next_cycle_t)
        assert agent.phase is Phase.STALE and agent.link.stats().tx_setpoints == n
        peer.telemetry = True
        _fly_to(agent, Phase.RESUME)
        # When it entered RESUME on its own clock, in time.monotonic() (the peer's receive
        # times): not when this thread got to read the time after the step.
        t_resume = agent.clock.monotonic_at_zero + agent._t_phase
        _fly_to(agent, Phase.TRACK)
        offboard = _commands(peer, mavlink.MAV_CMD_DO_SET_MODE)[-1]
        assert (offboard.param2, offboard.param3) == (6.0, 0.0)
        hover = [m for m in peer.of_type("SET_ATTITUDE_TARGET") if m.t_rx < offboard.t_rx]
        assert offboard.t_rx - t_resume >= WAIT.prestream_s - 1e-3 and len(hover) > n
        agent.step()
        # γ went on from where it stopped, not from where the clock says it would be.
        assert agent._gamma.gamma == pytest.approx(gamma_stop, abs=0.05)
        assert agent.clock.now() - t_stall > 0.7
        agent.link.close()


def test_stale_telemetry_that_does_not_return_lands_the_vehicle():
    with FakeVehicle() as peer:
        agent = _agent(peer, config=WAIT)
        _fly_to(agent, Phase.TRANSIT)
        peer.telemetry = False  # heartbeats go on: the vehicle hears us
        _fly_to(agent, Phase.LANDING, timeout=3.0)
        assert "no usable telemetry" in agent.reason
        assert _until(lambda: _commands(peer, mavlink.MAV_CMD_NAV_LAND))
        agent.link.close()


def test_vehicle_taken_by_px4_during_a_stall_is_left_to_it():
    # Telemetry comes back showing a mode we did not ask for (PX4's failsafe, a pilot):
    # the agent does not fight it.
    with FakeVehicle() as peer:
        agent = _agent(peer, config=WAIT)
        _fly_to(agent, Phase.TRANSIT)
        peer.telemetry = False
        _fly_to(agent, Phase.STALE)
        peer.results[mavlink.MAV_CMD_DO_SET_MODE] = [None]  # our HOLD never arrives
        peer.custom_mode = Px4Mode.POSCTL.value[0] << 16
        peer.telemetry = True
        _fly_to_end(agent)
        assert agent.phase is Phase.FAILSAFE and "POSCTL" in agent.reason
        agent.link.close()


def _fly_to_end(agent: VehicleAgent, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not agent.done and time.monotonic() < deadline:
        agent.step()
        agent.clock.sleep_until(agent.next_cycle_t)


def test_a_navigation_sensor_unhealthy_in_flight_lands_the_vehicle_where_it_is():
    """PX4 reports the barometer unhealthy in flight (SYS_STATUS): the link says so at once
    (a "health" event); a report cleared within sensor_fault_s is ridden out, one that
    lasts lands the vehicle (NAV_LAND): an abort that names the sensor. A battery fault
    (not a navigation sensor) is left to PX4."""
    seen: list = []
    config = dataclasses.replace(FAST, sensor_fault_s=1.0)
    with FakeVehicle() as peer:
        agent = _agent(peer, config=config, on_event=seen.append)
        _fly_to(agent, Phase.TRANSIT)

        def fly_until(predicate) -> None:
            deadline = time.monotonic() + 10.0  # a hang guard, not the check
            while not predicate():
                assert not agent.done and time.monotonic() < deadline, agent.reason
                agent.step()
                agent.clock.sleep_until(agent.next_cycle_t)

        def health() -> list[str]:
            return [e.detail for e in seen if e.kind == "health"]

        peer.unhealthy = 0x08 | 0x2000000  # barometer, battery
        fly_until(lambda: len(health()) == 1)
        peer.unhealthy = 0x2000000
        fly_until(lambda: len(health()) == 2)
        assert health() == ["unhealthy: barometer, battery", "unhealthy: battery"]
        t_bad, t_good = [e.t for e in seen if e.kind == "health"]
        assert t_good - t_bad < config.sensor_fault_s  # the premise of "ridden out"
        t_end = agent.clock.now() + 2 * config.sensor_fault_s
        fly_until(lambda: agent.clock.now() >= t_end)  # the battery alone: flies on
        assert agent.phase is Phase.TRANSIT
        peer.unhealthy = 0x08
        fly_until(lambda: agent.done)
        assert health()[2:] == ["unhealthy: barometer"]
        assert agent.phase is Phase.ABORTED
        assert agent.reason.startswith("PX4 reports barometer unhealthy (for "), agent.reason
        assert agent.reason.endswith("landing where it is"), agent.reason
        t_bad = [e.t for e in seen if e.kind == "health"][-1]
        assert agent.stopped_at - t_bad >= config.sensor_fault_s
        assert _until(lambda: _commands(peer, mavlink.MAV_CMD_NAV_LAND))
        agent.link.close()


def test_a_starved_control_loop_lands_the_vehicle_where_it_is():
    """The agent's own loop runs at 10 Hz of its 50 (a starved machine) while it flies the
    vehicle: once that lasted loop_window_s it lands the vehicle (NAV_LAND), an abort that
    says the rate it measured; before the window is full it flies on."""
    config = dataclasses.replace(FAST, loop_window_s=1.0)
    with FakeVehicle() as peer:
        agent = _agent(peer, config=config)
        _fly_to(agent, Phase.TRANSIT)
        t0 = agent.clock.now()
        deadline = time.monotonic() + 10.0  # a hang guard, not the check
        while not agent.done:
            assert time.monotonic() < deadline
            if agent.clock.now() - t0 < config.loop_window_s - 0.15:
                assert agent.phase is Phase.TRANSIT
            agent.step()
            time.sleep(0.1)
        assert agent.phase is Phase.ABORTED
        assert agent.stopped_at - t0 >= config.loop_window_s - 0.1  # a late first slow step
        assert agent.reason.startswith("control loop at ") and agent.reason.endswith(
            " Hz over the last 1 s (fewer than 20 of 50): landing where it is"), agent.reason
        rate = float(agent.reason.split()[3])
        assert rate < 20.0
        assert _until(lambda: _commands(peer, mavlink.MAV_CMD_NAV_LAND))
        agent.link.close()


class _InterruptingClock(MonotonicClock):
    """Real time, but the n-th sleep raises KeyboardInterrupt (a Ctrl-C mid-flight)."""

    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = n

    def sleep_until(self, t: float) -> None:
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt
        super().sleep_until(t)


def test_ctrl_c_in_flight_lands_the_vehicle():
    with FakeVehicle() as peer:
        clock = _InterruptingClock(10**9)
        agent = _agent(peer, clock=clock)
        _fly_to(agent, Phase.TRANSIT)
        clock.n = 10  # Ctrl-C 0.2 s later
        with pytest.raises(KeyboardInterrupt):
            agent.run()
        assert agent.phase is Phase.ABORTED and agent.reason == "interrupted"
        assert _until(lambda: _commands(peer, mavlink.MAV_CMD_NAV_LAND))
        agent.link.close()


def test_one_thread_serves_several_agents(tmp_path):
    with FakeVehicle(1) as a, FakeVehicle(2) as b:
        agents = [_agent(a, tmp_path, background=False), _agent(b, tmp_path, background=False)]
        reports = run_agents(agents, agents[0].clock, timeout_s=1.5)
        for agent in agents:
            agent.link.close()
    for r in reports:
        assert r.phase is Phase.ABORTED and "timeout" in r.reason
    for sysid in (1, 2):
        cycles, events = read_cycle_log(tmp_path / f"agent{sysid}.jsonl")
        phases = [e["detail"] for e in events if e["event"] == "phase"]
        assert phases[:3] == ["offboard", "arming", "transit"]
        # 50 Hz, each agent, from one thread: every cycle was due a whole number of periods
        # after the one before (a cycle too late for its slot is skipped, so a loaded
        # machine shows 40 ms steps, never 30), and started when due up to the lateness
        # the loop measured of itself.
        t, jitter = cycles["t"], cycles["jitter_s"]
        assert len(t) >= 10
        due_steps = np.diff(t - jitter) / 0.02
        assert np.all(np.rint(due_steps) >= 1), due_steps
        assert np.abs(due_steps - np.rint(due_steps)).max() < 1e-6, due_steps
        assert np.median(np.diff(t)) == pytest.approx(
            0.02 * np.median(np.rint(due_steps)),
            abs=0.003 + float(np.median(np.abs(np.diff(jitter)))))
    assert {m.target_system for m in a.of_type("SET_ATTITUDE_TARGET")} == {1}
    assert {m.target_system for m in b.of_type("SET_ATTITUDE_TARGET")} == {2}


def _roll_rates_streamed(config: AgentConfig, cycles: int = 12) -> np.ndarray:
    """The roll rates an agent streams in PRESTREAM (hovering where it is) at a vehicle
    that keeps reporting 10° of roll (it never turns: only the commands change)."""
    with FakeVehicle() as peer:
        peer.q_wxyz = tuple(Rotation.from_euler("x", 10.0, degrees=True).as_quat()[[3, 0, 1, 2]])
        agent = _agent(peer, config=config)
        try:
            assert _until(lambda: math.isfinite(agent.link.state().t_attitude))
            for _ in range(cycles):
                agent.step()
                time.sleep(1.0 / config.rate_hz)
            assert _until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) >= cycles)
        finally:
            agent.abort("test over")
            agent.link.close()
        return np.array([m.body_roll_rate for m in peer.of_type("SET_ATTITUDE_TARGET")])


def test_agent_answers_the_attitude_predicted_over_the_rate_loop_delay():
    """The law reads `AttitudePredictor`'s R(t + d), not the attitude as received: the roll
    rate commanded back towards level shrinks from one cycle to the next as the predicted
    attitude turns with the commands already sent (the vehicle reports the same 10° all
    along); without the predictor (inner_loop_delay_s None, the default) every command
    is the same. The velocity is taken as reported (blend 0) and the position as sampled
    (no prediction over its age), so nothing else changes between cycles."""
    plain = dataclasses.replace(FAST, velocity_blend_rad_s=0.0, position_prediction_max_s=0.0)
    assert plain.inner_loop_delay_s is None
    fixed = _roll_rates_streamed(plain)
    predicted = _roll_rates_streamed(dataclasses.replace(
        plain, inner_loop_delay_s=PX4_SIH_INNER_LOOP_DELAY_S))
    assert abs(fixed[0]) > 0.3                      # back towards level, FRD roll
    np.testing.assert_allclose(fixed, fixed[0], rtol=1e-6)
    assert predicted[0] == pytest.approx(fixed[0], rel=1e-6)   # nothing sent before it
    assert np.all(np.abs(np.diff(np.abs(predicted[:4]))) > 0)
    assert abs(predicted[-1]) < 0.9 * abs(fixed[0])


class _StubLink:
    def poll(self) -> int:
        return 0


class _TimedAgent:
    """Just what run_agents uses; each step takes `costs[round % len(costs)]` s of a
    ManualClock and records (clock time, scheduled time)."""

    def __init__(self, clock: ManualClock, costs: list[float], rounds: int) -> None:
        self.clock, self.costs, self.rounds = clock, costs, rounds
        self.link, self.log, self.seen = _StubLink(), None, []
        self.done = False

    def step(self, t_sched: float) -> None:
        self.seen.append((self.clock.now(), t_sched))
        self.clock.advance(self.costs[len(self.seen) % len(self.costs)])
        self.done = len(self.seen) >= self.rounds

    def abort(self, reason: str) -> None:
        self.done = True

    def close(self) -> None:
        pass

    def report(self) -> list:
        return self.seen


def test_run_agents_serves_each_agent_in_its_own_slot():
    # 4 agents at 50 Hz: slots 5 ms apart. Agent 0's cost swings between 1 and 4 ms; the
    # others still start exactly on their slots, so their setpoint periods stay 20 ms.
    clock = ManualClock(100.0)
    agents = [_TimedAgent(clock, [0.001, 0.004], 20)] + [
        _TimedAgent(clock, [0.001], 20) for _ in range(3)]
    seen = run_agents(agents, clock, rate_hz=50.0)
    for k, s in enumerate(seen):
        t, t_sched = np.array(s).T
        np.testing.assert_allclose(t, t_sched, atol=1e-9)       # on time
        np.testing.assert_allclose(t - t[0], 0.02 * np.arange(20), atol=1e-9)
        assert t[0] == pytest.approx(100.0 + 0.005 * k)
    # An agent that overruns its slot delays the next one, which then starts at once.
    clock = ManualClock(0.0)
    agents = [_TimedAgent(clock, [0.012], 3), _TimedAgent(clock, [0.001], 3)]
    t1 = np.array(run_agents(agents, clock, rate_hz=50.0)[1])[:, 0]
    np.testing.assert_allclose(t1, [0.012, 0.032, 0.052], atol=1e-9)


def test_run_agents_makes_up_a_late_round_and_starts_again_after_a_stall():
    # A round 5 ms late (a 25 ms step at 50 Hz) is made up: the next starts at once and the
    # one after is back on the 20 ms grid, no cycle lost.
    clock = ManualClock(0.0)
    late = _TimedAgent(clock, [0.001, 0.025, 0.001, 0.001, 0.001], 5)
    t = np.array(run_agents([late], clock, rate_hz=50.0)[0])[:, 0]
    np.testing.assert_allclose(t, [0.0, 0.025, 0.04, 0.06, 0.08], atol=1e-9)
    # A 50 ms stall (more than a period behind): the grid starts again from its end, one
    # round at once, not a burst of the rounds missed.
    clock = ManualClock(0.0)
    stalled = _TimedAgent(clock, [0.001, 0.05, 0.001, 0.001], 4)
    t = np.array(run_agents([stalled], clock, rate_hz=50.0)[0])[:, 0]
    np.testing.assert_allclose(t, [0.0, 0.05, 0.07, 0.09], atol=1e-9)


def test_run_agents_gives_its_idle_time_to_the_hook_and_nothing_of_a_late_round():
    # 2 agents at 50 Hz (slots 10 ms apart), 1 ms steps, but agent 0's third step takes
    # 25 ms: that round's gap before agent 1 and its end are late (no call); the round made
    # up after it starts at once, its gap before agent 1 shorter, but there.
    clock = ManualClock(0.0)
    calls: list[tuple[float, float]] = []

    def idle(deadline: float) -> None:
        calls.append((clock.now(), deadline))

    agents = [_TimedAgent(clock, [0.001, 0.001, 0.001, 0.025], 5),
              _TimedAgent(clock, [0.001], 5)]
    run_agents(agents, clock, rate_hz=50.0, idle=idle)
    assert all(now < deadline for now, deadline in calls)
    deadlines = [d for _, d in calls]
    np.testing.assert_allclose(deadlines, [0.01, 0.02, 0.03, 0.04, 0.07, 0.08, 0.09, 0.1],
                               atol=1e-9)
    # Every call came after a step, and its deadline is when the next step began (the last:
    # the end of the last round).
    starts = sorted(t for a in agents for t, _ in a.seen)
    for now, deadline in calls[:-1]:
        assert min(t for t in starts if t > now) == pytest.approx(deadline)


def test_run_agents_calls_the_hook_in_every_gap_of_an_on_time_round():
    clock = ManualClock(0.0)
    calls: list[float] = []
    agents = [_TimedAgent(clock, [0.001], 4) for _ in range(4)]
    run_agents(agents, clock, rate_hz=50.0, idle=calls.append)
    # 4 gaps a round (3 between the slots, 1 at its end; the last round's end too).
    assert len(calls) == 4 * 4
    np.testing.assert_allclose(calls, 0.005 * np.arange(1, 17), atol=1e-9)


def test_idle_reports_come_at_their_rate_in_mission_time_and_skip_late_rounds():
    """The agent workers' live reports (`groundstation.workers.IdleReports`) in run_agents'
    idle time: 3 agents at 50 Hz, reports of 3 parts (0.2 ms each) at 10 Hz. For 15
    rounds in the middle agent 0's step takes 19.5 ms: every round is late, no gap, and
    no report work is done then; before and after, reports start every 0.1 s of mission
    time (within a slot), and no hook call ever ends past its deadline."""
    from groundstation.workers import IdleReports

    clock = ManualClock(0.0)
    parts: list[float] = []  # clock time each part was taken
    sends: list[tuple[float, list]] = []

    def part(k: int) -> int:
        parts.append(clock.now())
        clock.advance(0.0002)
        return k

    def send(report: list) -> bool:
        sends.append((clock.now(), report))
        return True

    reports = IdleReports(clock, 10.0, 3, part, send)
    overran: list[float] = []

    def idle(deadline: float) -> None:
        reports.idle(deadline)
        if clock.now() > deadline + 1e-12:
            overran.append(clock.now() - deadline)

    costs = [0.001] * 25 + [0.0195] * 15 + [0.001] * 30
    agents = [_TimedAgent(clock, costs, 70)] + [_TimedAgent(clock, [0.001], 70)
                                                 for _ in range(2)]
    run_agents(agents, clock, rate_hz=50.0, idle=idle)
    assert overran == []
    assert all(report == [0, 1, 2] for _, report in sends)
    starts = np.array(parts[::3])  # each report's first part
    assert len(parts) == 3 * len(sends) and reports.reports == len(sends)
    # The slow rounds: from agent 0's first slow step (its 25th) to its next fast one.
    t0 = np.array([t for t, _ in agents[0].seen])
    slow = (t0[24], t0[39])
    assert not any(slow[0] <= t < slow[1] for t in parts)
    before, after = starts[starts < slow[0]], starts[starts >= slow[1]]
    slot = 0.02 / 3
    np.testing.assert_allclose(before, 0.1 * np.arange(len(before)), atol=slot)
    assert len(before) == 5  # 0 … 0.4 s; agent 0's slow steps begin at 0.48 s
    gaps = np.diff(after)
    assert len(after) >= 3 and np.all(gaps >= 0.1 - 1e-9) and np.all(gaps <= 0.1 + slot)
    assert after[0] - slow[1] <= slot  # the report due during the slow rounds comes first


def test_idle_reports_forget_a_slow_part():
    # The first part takes 12 ms (a first call, a preemption), more than any gap of 3 agents
    # at 50 Hz (5.7 ms): parts wait until its duration is forgotten (FORGET_PERIODS report
    # periods), then reports go on at their rate.
    from groundstation.workers import IdleReports

    clock = ManualClock(0.0)
    parts: list[float] = []

    def part(k: int) -> int:
        parts.append(clock.now())
        clock.advance(0.012 if len(parts) == 1 else 0.0002)
        return k

    reports = IdleReports(clock, 10.0, 3, part, lambda report: True)
    agents = [_TimedAgent(clock, [0.001], 150) for _ in range(3)]
    run_agents(agents, clock, rate_hz=50.0, idle=reports.idle)
    forgotten = parts[0] + 0.012 + IdleReports.FORGET_PERIODS * 0.1
    slot = 0.02 / 3
    assert forgotten - 1e-9 <= parts[1] <= forgotten + slot  # the first report goes on
    starts = np.array(parts[3::3])  # the reports after it
    assert len(parts) % 3 == 0 and reports.reports == len(parts) // 3
    assert len(starts) >= 3 and np.all(np.diff(starts) <= 0.1 + slot)


def test_idle_reports_measure_what_a_part_takes_on_their_work_clock():
    # Every part and send is preempted (a loaded machine; the send wakes the ground
    # station): 12 ms pass on the mission clock, more than any gap of 3 agents at 50 Hz
    # (5.7 ms), for 0.2 ms of the thread's work. Measured on the mission clock (the
    # default) every report after the first waits until those durations are forgotten;
    # measured on the work clock the reports keep their rate.
    from groundstation.workers import IdleReports

    def flown(with_work_clock: bool) -> tuple[IdleReports, list[float]]:
        clock = ManualClock(0.0)
        work = [0.0]
        sent: list[float] = []

        def preempted() -> None:
            clock.advance(0.012)
            work[0] += 0.0002

        def send(report: list) -> bool:
            preempted()
            sent.append(clock.now())
            return True

        reports = IdleReports(clock, 10.0, 3, lambda k: preempted(), send,
                              work_clock=(lambda: work[0]) if with_work_clock else None)
        run_agents([_TimedAgent(clock, [0.001], 150) for _ in range(3)], clock,
                   rate_hz=50.0, idle=reports.idle)
        return reports, sent

    on_clock, sent_on_clock = flown(False)
    on_work, sent_on_work = flown(True)
    span = sent_on_work[-1] - sent_on_work[0]
    assert on_work.reports >= 0.9 * span * 10.0 and np.max(np.diff(sent_on_work)) < 0.2, \
        np.diff(sent_on_work)
    assert on_clock.reports <= on_work.reports / 3, (on_clock.reports, on_work.reports)


vec3 = st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3).map(np.array)


@settings(max_examples=40, deadline=None)
@given(p0=vec3, p1=vec3, v1=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
       a1=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_transit_segment_joins_rest_to_the_plan_start_within_limits(p0, p1, v1, a1):
    start = TargetState(p1, np.array(v1), np.array(a1), np.zeros(3))
    cfg = AgentConfig(transit_speed_mps=2.0, transit_accel_mps2=2.0, transit_min_s=2.0)
    seg = transit_segment(p0, start, 10.0, cfg)
    assert seg.t0 == 10.0 and seg.duration >= 2.0
    d1, d2 = seg.diff(1), seg.diff(2)
    np.testing.assert_allclose(seg(seg.t0), p0, atol=1e-9)
    np.testing.assert_allclose(d1(seg.t0), 0.0, atol=1e-9)
    np.testing.assert_allclose(d2(seg.t0), 0.0, atol=1e-9)
    np.testing.assert_allclose(seg(seg.tf), p1, atol=1e-9)
    np.testing.assert_allclose(d1(seg.tf), v1, atol=1e-9)
    np.testing.assert_allclose(d2(seg.tf), a1, atol=1e-9)
    # Sampled speed/acceleration respect what the hull certified (≤ limits when feasible).
    ts = np.linspace(seg.t0, seg.tf, 400)
    speed = np.linalg.norm(d1(ts), axis=0).max()
    accel = np.linalg.norm(d2(ts), axis=0).max()
    assert speed <= np.linalg.norm(d1.cpts, axis=0).max() + 1e-9
    assert accel <= np.linalg.norm(d2.cpts, axis=0).max() + 1e-9
    if np.linalg.norm(v1) < 0.4 and np.linalg.norm(a1) < 0.2:  # a slow start: feasible
        assert speed <= 2.0 + 1e-9 and accel <= 2.0 + 1e-9


def test_staging_from_the_ground_climbs_before_moving_sideways():
    start = TargetState(np.array([10.0, -4.0, 3.0]), np.array([0.5, 0.0, 0.0]), np.zeros(3),
                        np.zeros(3))
    cfg = AgentConfig()
    climb, move = staging_segments(np.zeros(3), start, 1.0, cfg, climb_first=True)
    assert climb.t0 == 1.0 and move.t0 == climb.tf
    ts = np.linspace(climb.t0, climb.tf, 50)
    np.testing.assert_allclose(climb(ts)[:2], 0.0, atol=1e-12)  # straight up
    np.testing.assert_allclose(climb.end, [0.0, 0.0, 3.0])
    np.testing.assert_allclose(move.end, start.p_enu)
    (direct,) = staging_segments(np.zeros(3), start, 1.0, cfg, climb_first=False)
    np.testing.assert_allclose(direct.start, 0.0)
    (late,) = staging_segments(np.array([0.0, 0.0, 3.0]), start, 1.0, cfg,
                               climb_first=True, start_t=60.0)
    assert late.tf == pytest.approx(60.0)  # stretched to begin the plan on time


def test_open_loop_coordinator_and_config_validation():
    c = OpenLoopCoordinator()
    with pytest.raises(RuntimeError):
        c.update(0.0, np.zeros(3), np.zeros(3))
    c.start(5.0, 2.0)
    g = c.update(7.5, np.ones(3), np.ones(3))
    assert (g.gamma, g.gamma_dot, g.gamma_ddot) == (4.5, 1.0, 0.0)
    with pytest.raises(ValueError, match="rate_hz"):
        AgentConfig(rate_hz=300.0)
    with pytest.raises(ValueError, match="hold_s"):
        AgentConfig(hold_s=math.nan)


def _cycle(log: CycleLog, t: float, gamma: float, p_enu) -> None:
    zero = [0.0, 0.0, 0.0]
    log.cycle(t=t, phase="track", gamma=gamma, gamma_dot=1.0, gamma_ddot=0.0, mode="OFFBOARD",
              armed=True, p_enu=p_enu, v_enu=zero, p_d_enu=zero, v_d_enu=zero, e_p_enu=zero,
              e_v_enu=zero, psi_R=0.0, omega_flu=zero, thrust_norm=0.5, hold=False,
              latency_s=0.0, jitter_s=0.0, pos_age_s=0.0)


def test_cycle_log_queues_records_until_flush_chunk_or_close(tmp_path):
    path = tmp_path / "c.jsonl"
    log = CycleLog(path, chunk=3)
    log.event(0.0, "phase", "prestream")
    _cycle(log, 0.01, math.nan, np.array([1.0, 2.0, 3.0]))
    assert not path.exists()  # queued, nothing encoded yet
    log.flush()
    cycles, events = read_cycle_log(path)
    assert math.isnan(cycles["gamma"][0]) and cycles["p_enu"].shape == (1, 3)
    assert events == [{"t": 0.0, "event": "phase", "detail": "prestream"}]
    for k in range(3):  # the third queued record fills the chunk: written without a flush
        _cycle(log, 0.02 + 0.01 * k, 0.0, [0.0] * 3)
    assert len(read_cycle_log(path)[0]["t"]) == 4
    _cycle(log, 0.05, 0.0, [0.0] * 3)
    log.close()
    np.testing.assert_allclose(read_cycle_log(path)[0]["t"], [0.01, 0.02, 0.03, 0.04, 0.05])
    with pytest.raises(ValueError, match="chunk"):
        CycleLog(path, chunk=0)
