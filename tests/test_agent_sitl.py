"""Acceptance: VehicleAgent flies sitl_mock over real MAVLink/UDP on loopback.

In-process `sitl_mock.Fleet`s on random free ports, all at 1× speed; the agents run on the
fleet's simulated time (`Fleet.clock()`), so a loaded machine slows the mock and the mission
together, and timing bounds add what the loop measured of its own lateness:
- one vehicle takes off, flies a 3-D Bernstein figure, holds and lands (error ≤ 0.3 m);
- a GCS switches the vehicle to LAND mid-flight: the agent stops at once, PX4 lands it;
- the uplink is cut mid-flight: PX4's offboard-loss failsafe fires after COM_OF_LOSS_T,
  the agent sees the mode change, reports it and sends nothing more;
- two vehicles spawned 10 m apart come out 10 m apart in the mission frame;
- a vehicle hovering on 0.48 whose MPC_THR_HOVER says 0.5 flies its figure ~6 cm high,
  unless the agent estimates its hover thrust (then ≤ 1.5 cm once valid), and one the agent
  must not trust leaves MPC_THR_HOVER in force.
"""

from __future__ import annotations

import dataclasses
import math
import select
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import all as mavlink
from timing import lateness

from groundstation.fly import AIRFRAME_PARAMS, controller_for, default_agent_config
from offboard.agent import AgentConfig, Phase, VehicleAgent, run_agents
from offboard.cycle_log import CycleLog, read_cycle_log
from offboard.frames import GeodeticPoint
from offboard.link import (
    DEFAULT_PARAMS,
    STATE_STREAM_HZ,
    Px4Mode,
    VehicleLink,
    quiet_streams,
)
from planner.bernstein import Bernstein
from sitl_mock.defaults import BOOT_S
from sitl_mock.dynamics import QuadrotorParams
from sitl_mock.endpoint import PortPlan
from sitl_mock.estimate import IDEAL, PX4_LIKE
from sitl_mock.fleet import DEFAULT_ORIGIN, Fleet, FleetConfig

MISSION_ORIGIN = GeodeticPoint(DEFAULT_ORIGIN.lat_deg, DEFAULT_ORIGIN.lon_deg, DEFAULT_ORIGIN.alt_m)
PHYSICS = QuadrotorParams()  # linear drag 0.9 N s/m on 1 kg, 50 ms rate loop, 30 ms thrust lag
SPAWN_NE = (3.0, -2.0)  # the vehicle's home: 3 m north, 2 m west of the mission origin


def figure(center_enu, radius: float, period: float, climb: float) -> Bernstein:
    """A circle-ish 3-D loop: the Bernstein approximation (A.7, N = 14) of a circle of
    `radius` about `center_enu` with a vertical wave of ± climb/2, over [0, period]."""
    c = np.asarray(center_enu, dtype=float)

    def f(t: float) -> np.ndarray:
        w = 2.0 * math.pi * t / period
        return c + np.array([radius * math.sin(w), radius * (1.0 - math.cos(w)),
                             0.5 * climb * math.sin(2.0 * w)])

    return Bernstein.approximate(f, 14, 0.0, period)


#: Boot time (sim s) of the mock in the flights about something other than the start: the
#: agent's wait for a booting vehicle is flown by the Bernstein figure (the mock's default).
BOOTED = 0.0


def _start(speed: float, gcs_port: int | None = None, estimate=PX4_LIKE, physics=PHYSICS,
           px4_params: tuple[tuple[str, float], ...] = (), boot_s: float = BOOT_S, **link_kw):
    plan = PortPlan.random_free(1, gcs_link=gcs_port is not None)
    if gcs_port is not None:
        plan = PortPlan(api_bind_base=plan.api_bind_base, api_send_base=plan.api_send_base,
                        gcs_bind_base=plan.gcs_bind_base, gcs_send_port=gcs_port,
                        api_send_max_offset=None, gcs_link=True)
    fleet = Fleet(FleetConfig(n_vehicles=1, spawn_ne=(SPAWN_NE,), ports=plan,
                              speed_factor=speed, physics=physics, origin=DEFAULT_ORIGIN,
                              estimate=estimate, params=px4_params, boot_s=boot_s))
    clock = fleet.clock()
    link = VehicleLink(fleet.urls()[0], clock=clock, mission_origin=MISSION_ORIGIN, **link_kw)
    link.open()  # bind our udpin port before the vehicle starts sending to it
    fleet.start()
    return fleet, link, clock


@pytest.mark.slow
def test_flies_a_bernstein_figure_from_takeoff_to_landing_at_1x(tmp_path):
    fleet, link, clock = _start(1.0, estimate=IDEAL)  # the home is compared to 5 cm
    try:
        link.connect(5.0)
        home = link.state().p_enu
        # The vehicle's own local origin is its home: it must appear at its spawn point.
        np.testing.assert_allclose(home[:2], [SPAWN_NE[1], SPAWN_NE[0]], atol=0.05)
        # Up first, then aside to the figure's start (two staging segments), at the ground
        # station's transit bounds (`default_agent_config`).
        curve = figure(home + [0.5, 0.5, 1.5], radius=1.5, period=14.0, climb=1.0)
        log = CycleLog(tmp_path / "cycles.jsonl")
        agent = VehicleAgent(link, curve, clock, log=log,
                             config=default_agent_config(rate_hz=50.0, hold_s=0.2,
                                                         climb_first=True))
        report = agent.run(timeout_s=60.0)
        assert report.phase is Phase.DONE, report.reason
        st = link.state()
        assert not st.armed or st.landed_state.name == "ON_GROUND"
    finally:
        link.close()
        fleet.stop()

    cycles, events = read_cycle_log(tmp_path / "cycles.jsonl")
    phases = [e["detail"] for e in events if e["event"] == "phase"]
    assert phases == ["offboard", "arming", "transit", "track", "hold", "landing", "done"]
    t, phase = cycles["t"], cycles["phase"]
    track = phase == "track"
    # The whole figure, on the loop's 50 Hz schedule (late cycles are skipped, not bunched).
    assert t[track][-1] - t[track][0] >= 14.0 - 1.0 / 50.0
    assert np.median(np.diff(t[track])) == pytest.approx(1.0 / 50.0, rel=0.05)
    # γ̇ ≡ 1 (open loop): γ advanced with the clock over the figure.
    np.testing.assert_allclose(np.diff(cycles["gamma"][track]), np.diff(t[track]), atol=1e-9)
    # The figure was flown: the path spans what the curve spans, on every axis.
    p = cycles["p_enu"][track]
    p_curve = curve(np.linspace(0.0, 14.0, 200))
    np.testing.assert_allclose(np.ptp(p, axis=0), np.ptp(p_curve, axis=1), atol=0.25)
    # Tracking error after convergence (the transit already ends on the plan's start state,
    # so allow 2 s). The law (5.11) has no integral action; the mock's linear drag c_d v is
    # an unmodelled force, so by Lemma 3 the error is ultimately bounded by about
    # c_d v_max / (m k_p) (plus the inner-loop lag) — the figure keeps v_max < 0.8 m/s.
    v_max = float(np.linalg.norm(curve.diff()(np.linspace(0.0, 14.0, 200)), axis=0).max())
    drag_bound = PHYSICS.linear_drag_n_s_per_m * v_max / (PHYSICS.mass_kg * 3.0)
    settled = track & (t > t[track][0] + 2.0)
    err = np.linalg.norm(cycles["e_p_enu"][settled], axis=1)
    # A setpoint computed τ late from telemetry τ' old lets the vehicle run ≈ v (τ + τ')
    # past what the law assumed: allow that for the worst delays this loop measured.
    tau = float(np.max(cycles["jitter_s"][settled]) + np.max(cycles["pos_age_s"][settled]))
    assert err.max() <= 0.3 + v_max * tau
    assert err.max() <= drag_bound + 0.1 + v_max * tau
    assert not cycles["hold"].any()  # the law never fell back to its NaN hold
    # Setpoints stopped once PX4 flew the landing itself.
    assert not (phase == "landing").any()


@pytest.mark.slow
def test_agent_stops_at_once_when_the_vehicle_fails_safe_mid_flight(tmp_path):
    """A GCS switches the vehicle to LAND mid-figure (as a failsafe or pilot would): the
    agent must stop streaming within a cycle, report why, and let PX4 land."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    # The mock has no THR_MDL_FAC: skip asking for it (the flight test above covers that).
    fleet, link, clock = _start(1.0, gcs_port=gcs.getsockname()[1], boot_s=BOOTED,
                                params=("MPC_THR_HOVER", "COM_OF_LOSS_T"))
    try:
        link.connect(5.0)
        home = link.state().p_enu
        curve = figure(home + [0.0, 0.0, 1.5], radius=1.0, period=20.0, climb=0.0)
        agent = VehicleAgent(link, curve, clock, log=CycleLog(tmp_path / "c.jsonl"),
                             config=AgentConfig(prestream_s=0.5, transit_min_s=1.5))
        while agent.phase is not Phase.TRACK:
            agent.step()
            clock.sleep_until(agent.next_cycle_t)
            assert not agent.done, agent.reason
        for _ in range(50):  # 1 s of the figure
            agent.step()
            clock.sleep_until(agent.next_cycle_t)
        acked: list[float] = []  # the GCS switches mode while the agent keeps streaming
        switch = threading.Thread(
            target=lambda: (_gcs_set_mode(gcs, Px4Mode.LAND), acked.append(clock.now())))
        switch.start()
        t_switch = clock.now()
        steps = _step_until_done(agent, clock, t_switch + 5.0)
        switch.join()
        assert acked, "the GCS mode switch was not acknowledged"
        assert agent.phase is Phase.FAILSAFE
        assert "left OFFBOARD" in agent.reason and "LAND" in agent.reason
        sent_at_stop = link.stats().tx_setpoints
        # CURRENT_MODE (asked for at STATE_STREAM_HZ) tells the mode PX4 switched to (before
        # it sent the ACK) without waiting for the 1 Hz heartbeat: within one of its periods,
        # plus a cycle and the agent's own worst lateness. EXTENDED_SYS_STATE may say
        # LANDING in the same cycle.
        modes = [e.detail for e in agent.report().events if e.kind == "mode"]
        assert modes[-1].startswith("LAND")
        assert steps[-1] - acked[0] <= (1.0 / STATE_STREAM_HZ + 1.0 / 50.0
                                        + lateness(steps, 1.0 / 50.0))
        agent.step()  # a finished agent sends nothing more
        # PX4 (the mock) lands the vehicle on its own; nobody fights it.
        deadline = clock.now() + 15.0
        while clock.now() < deadline and link.state().landed_state.name != "ON_GROUND":
            time.sleep(0.05)
        assert link.state().landed_state.name == "ON_GROUND"
        assert link.stats().tx_setpoints == sent_at_stop
        assert link.state().mode is Px4Mode.LAND
    finally:
        link.close()
        fleet.stop()
        gcs.close()
    _, events = read_cycle_log(tmp_path / "c.jsonl")
    assert any(e["event"] == "stop" and "LAND" in e["detail"] for e in events)


@pytest.mark.slow
def test_a_barometer_failed_mid_flight_lands_the_vehicle_where_it_is(tmp_path):
    """A GCS switches the barometer off mid-figure (MAV_CMD_INJECT_FAILURE, allowed by
    SYS_FAILURE_EN as on PX4): SYS_STATUS reports it unhealthy, and once that lasted
    sensor_fault_s the agent aborts naming it and lands the vehicle where it is."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    fleet, link, clock = _start(1.0, gcs_port=gcs.getsockname()[1], boot_s=BOOTED,
                                px4_params=(("SYS_FAILURE_EN", 1),),
                                params=("MPC_THR_HOVER", "COM_OF_LOSS_T"))
    try:
        link.connect(5.0)
        home = link.state().p_enu
        curve = figure(home + [0.0, 0.0, 1.5], radius=1.0, period=20.0, climb=0.0)
        config = AgentConfig(prestream_s=0.5, transit_min_s=1.5, sensor_fault_s=0.5)
        agent = VehicleAgent(link, curve, clock, log=CycleLog(tmp_path / "c.jsonl"),
                             config=config)
        while agent.phase is not Phase.TRACK:
            agent.step()
            clock.sleep_until(agent.next_cycle_t)
            assert not agent.done, agent.reason
        _gcs_command(gcs, mavlink.MAV_CMD_INJECT_FAILURE, 3, 1)  # FAILURE_UNIT_SENSOR_BARO, OFF
        t_off = clock.now()
        _step_until_done(agent, clock, t_off + 10.0)
        assert agent.phase is Phase.ABORTED, agent.reason
        assert agent.reason.startswith("PX4 reports barometer unhealthy"), agent.reason
        (t_bad,) = [e.t for e in agent.report().events if e.kind == "health"]
        assert t_bad >= t_off and agent.stopped_at - t_bad >= config.sensor_fault_s
        deadline = clock.now() + 15.0
        while clock.now() < deadline and link.state().landed_state.name != "ON_GROUND":
            time.sleep(0.05)
        assert link.state().landed_state.name == "ON_GROUND"
        landed = link.state().p_enu
    finally:
        link.close()
        fleet.stop()
        gcs.close()
    cycles, events = read_cycle_log(tmp_path / "c.jsonl")
    assert [e["detail"] for e in events if e["event"] == "command"][-1] == "LAND"
    at_abort = cycles["p_enu"][-1]  # where the last setpoint left it: it came down there
    assert np.hypot(*(landed - at_abort)[:2]) < 0.5, (landed, at_abort)


class _UplinkCut:
    """UDP relay between a link and a vehicle whose uplink (link → vehicle) can be cut
    while telemetry keeps flowing: a one-way radio fault."""

    def __init__(self, vehicle_port: int) -> None:
        self.near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.near.bind(("127.0.0.1", 0))
        self.far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.far.bind(("127.0.0.1", 0))
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.port = self.near.getsockname()[1]
        self.cut = False
        self._client = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.near, self.far], [], [], 0.02)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.near:
                    self._client = addr
                    if not self.cut:
                        self.far.sendto(data, self.vehicle)
                elif self._client is not None:
                    self.near.sendto(data, self._client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.near.close()
        self.far.close()


@pytest.mark.slow
def test_offboard_loss_failsafe_mid_flight_is_detected_and_not_fought():
    """The uplink dies mid-figure (telemetry still arrives): PX4's offboard-loss failsafe
    fires after COM_OF_LOSS_T and switches mode; the agent sees it, reports and stops."""
    fleet = Fleet(FleetConfig(n_vehicles=1, spawn_ne=(SPAWN_NE,), ports=PortPlan.random_free(1),
                              physics=PHYSICS, origin=DEFAULT_ORIGIN, boot_s=BOOTED))
    fleet.start()
    relay = _UplinkCut(fleet.endpoints[0].api.bind_port)
    clock = fleet.clock()
    link = VehicleLink(f"udpout://127.0.0.1:{relay.port}", clock=clock,
                       mission_origin=MISSION_ORIGIN, params=("MPC_THR_HOVER", "COM_OF_LOSS_T"))
    try:
        link.connect(5.0)
        loss_s = link.params["COM_OF_LOSS_T"]
        home = link.state().p_enu
        agent = VehicleAgent(link, figure(home + [0.0, 0.0, 1.5], 1.0, 20.0, 0.0), clock,
                             config=AgentConfig(prestream_s=0.5, transit_min_s=1.5))
        while agent.phase is not Phase.TRACK:
            agent.step()
            clock.sleep_until(agent.next_cycle_t)
            assert not agent.done, agent.reason
        relay.cut = True
        t_cut = clock.now()
        steps = _step_until_done(agent, clock, t_cut + loss_s + 4.0)
        assert agent.phase is Phase.FAILSAFE, agent.reason
        assert "left OFFBOARD" in agent.reason  # COM_OBL_RC_ACT 0: position mode
        # PX4 waits COM_OF_LOSS_T, then the 1 Hz heartbeat tells us (plus a cycle and the
        # loop's own worst lateness).
        late = lateness(steps, 1.0 / 50.0)
        assert loss_s - 0.1 < steps[-1] - t_cut <= loss_s + 1.0 + 1.0 / 50.0 + 0.1 + late
        texts = [e.detail for e in agent.report().events if e.kind == "statustext"]
        assert any("Failsafe" in text for text in texts)
        n = link.stats().tx_setpoints
        time.sleep(0.2)
        assert link.stats().tx_setpoints == n
    finally:
        link.close()
        relay.close()
        fleet.stop()


def _step_until_done(agent: VehicleAgent, clock, deadline: float) -> list[float]:
    """Step the agent on its schedule until it finishes or `deadline`; the step times."""
    steps = [clock.now()]
    while not agent.done and steps[-1] < deadline:
        agent.step()
        steps.append(clock.now())
        clock.sleep_until(agent.next_cycle_t)
    return steps


def _gcs_set_mode(sock: socket.socket, mode: Px4Mode) -> float:
    """Send DO_SET_MODE from a ground station on the vehicle's GCS link; return the time
    (monotonic) its ACCEPTED COMMAND_ACK arrived."""
    return _gcs_command(sock, mavlink.MAV_CMD_DO_SET_MODE, 1, *mode.value)


def _gcs_command(sock: socket.socket, command: int, *params: float) -> float:
    """Send COMMAND_LONG from a ground station on the vehicle's GCS link; return the time
    (monotonic) its ACCEPTED COMMAND_ACK arrived."""
    sock.settimeout(0.05)
    data, addr = sock.recvfrom(65535)  # the GCS link streams to us from boot
    sock.setblocking(False)
    try:  # drain the backlog so the ACK cannot be dropped by a full socket buffer
        while True:
            sock.recvfrom(65535)
    except BlockingIOError:
        pass
    sock.settimeout(0.05)
    out = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    p7 = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
    msg = out.command_long_encode(1, 1, command, 0, *p7)
    sock.sendto(msg.pack(out), addr)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        try:
            data, _ = sock.recvfrom(65535)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                assert m.result == mavlink.MAV_RESULT_ACCEPTED, m
                return time.monotonic()
    raise AssertionError(f"no COMMAND_ACK for the GCS's command {command}")


def test_two_mock_vehicles_spawned_10_m_apart_are_10_m_apart_in_the_mission_frame():
    """Each mock vehicle reports LOCAL_POSITION_NED from its own home, like PX4 SITL
    instances; the links map both into the one mission frame."""
    fleet = Fleet(FleetConfig(n_vehicles=2, spawn_ne=((0.0, 0.0), (0.0, 10.0)),
                              ports=PortPlan.random_free(2), origin=DEFAULT_ORIGIN,
                              estimate=IDEAL))   # frames compared to 5 cm, not EKF2
    links = [VehicleLink(url, mission_origin=MISSION_ORIGIN, params=()) for url in fleet.urls()]
    for link in links:
        link.open()
    fleet.start()
    try:
        for link in links:
            link.connect(5.0)
        a, b = (link.state() for link in links)
        assert (a.sysid, b.sysid) == (1, 2)
        np.testing.assert_allclose(a.p_ned, b.p_ned, atol=0.05)  # both at their own origin
        np.testing.assert_allclose(b.p_enu - a.p_enu, [10.0, 0.0, 0.0], atol=0.05)
    finally:
        for link in links:
            link.close()
        fleet.stop()


TRUE_HOVER = 0.48  # the mock vehicle's physics; its MPC_THR_HOVER stays PX4's default 0.5


#: The two arms of the hover thrust flight, each a vehicle of one fleet: the agent's
#: `hover_thrust_range` (the estimate lands 0.02 off MPC_THR_HOVER).
HOVER_ARMS = {"estimate": 0.15, "distrusted": 0.01}


@pytest.fixture(scope="module")
def hover_flight(tmp_path_factory):
    """Both arms of `test_hover_thrust_estimate_removes_the_vertical_offset` flown together:
    two vehicles 10 m apart of one mock fleet, hovering on TRUE_HOVER with MPC_THR_HOVER
    0.5, served by one `run_agents` loop as `coopmav fly` serves them (its agent settings,
    `default_agent_config`). Each figure starts straight above its home, so the climb is
    the whole transit. Per arm: (report, controller, cycles, events, IMU heard)."""
    tmp = tmp_path_factory.mktemp("hover")
    physics = dataclasses.replace(PHYSICS, hover_thrust_norm=TRUE_HOVER)
    spawns = (SPAWN_NE, (SPAWN_NE[0], SPAWN_NE[1] + 10.0))
    fleet = Fleet(FleetConfig(n_vehicles=len(HOVER_ARMS), spawn_ne=spawns,
                              ports=PortPlan.random_free(len(HOVER_ARMS)), physics=physics,
                              origin=DEFAULT_ORIGIN, estimate=IDEAL, boot_s=BOOTED,
                              params=(("MPC_THR_HOVER", 0.5),)))
    clock = fleet.clock()
    links = [VehicleLink(url, clock=clock, mission_origin=MISSION_ORIGIN,
                         params=DEFAULT_PARAMS[:1] + AIRFRAME_PARAMS,
                         quiet_streams=quiet_streams(imu=True)) for url in fleet.urls()]
    for link in links:
        link.open()  # bind our udpin ports before the vehicles start sending to them
    fleet.start()
    controllers, agents = [], []
    try:
        for link, (arm, hover_range) in zip(links, HOVER_ARMS.items(), strict=True):
            link.connect(5.0, background=False)
            assert link.params["MPC_THR_HOVER"] == 0.5
            curve = figure(link.state().p_enu + [0.0, 0.0, 1.5], radius=1.5, period=12.0,
                           climb=1.0)
            controllers.append(controller_for(link.params))
            agents.append(VehicleAgent(
                link, curve, clock, log=CycleLog(tmp / f"{arm}.jsonl"),
                controller=controllers[-1],
                config=default_agent_config(rate_hz=50.0, hold_s=0.2, climb_first=True,
                                            estimate_hover_thrust=True,
                                            hover_thrust_range=hover_range)))
        reports = run_agents(agents, clock, timeout_s=60.0)
        imu = [link.state().imu_time_usec > 0 for link in links]
    finally:
        for link in links:
            link.close()
        fleet.stop()
    return {arm: (report, controller, *read_cycle_log(tmp / f"{arm}.jsonl"), heard)
            for arm, report, controller, heard
            in zip(HOVER_ARMS, reports, controllers, imu, strict=True)}


@pytest.mark.slow
@pytest.mark.parametrize("arm", list(HOVER_ARMS))
def test_hover_thrust_estimate_removes_the_vertical_offset(hover_flight, arm):
    """The vehicle hovers on TRUE_HOVER but says MPC_THR_HOVER = 0.5 (PX4 SIH: 0.49 and
    0.5). The law (5.5) has no integral action: on MPC_THR_HOVER its thrust
    mapping is 4 % strong and the vehicle flies its figure high by e_z ≈ −0.04 g / k_p
    (k_p = 6 1/s² of the ground station's gains: 65 mm). Estimating the hover thrust on
    line ("estimate", `offboard.hover_thrust`) removes that; an estimate further from
    MPC_THR_HOVER than the agent's `hover_thrust_range` ("distrusted", 0.01 here) is not
    used: the parameter stays, with a warning, and so does the offset (a flight on the
    parameter alone would fly the same). Flown as `coopmav fly` flies it (`hover_flight`):
    the ground station's controller with the airframe's drag (`controller_for`)."""
    report, controller, cycles, events, imu_heard = hover_flight[arm]
    assert report.phase is Phase.DONE, report.reason
    assert imu_heard  # it measured PX4's specific force, not d/dt v̂
    # The estimate is fed from the start of the track and valid 2 s later: the second half.
    t, track = cycles["t"], cycles["phase"] == "track"
    settled = track & (t >= t[track][0] + 6.0)
    e_z = float(np.mean(cycles["e_p_enu"][settled][:, 2]))
    offset = -(0.5 - TRUE_HOVER) / 0.5 * controller.config.g_mps2 / controller.config.kp
    warnings = [e["detail"] for e in events if e["event"] == "warning"]
    if arm == "estimate":
        assert abs(e_z) <= 0.015, e_z
        assert controller.config.hover_thrust_norm == pytest.approx(TRUE_HOVER, abs=0.003)
        assert any(e["event"] == "hover" for e in events) and not warnings
    else:
        assert e_z == pytest.approx(offset, abs=0.02)  # ≈ −65 mm
        assert controller.config.hover_thrust_norm == 0.5
        assert len(warnings) == 1 and "keeping MPC_THR_HOVER" in warnings[0], warnings
