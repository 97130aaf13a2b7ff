"""MAVSDK 4.x (native C++ core) flies a mock vehicle end to end on loopback. Never skipped."""

import asyncio
import math
import time

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from sitl_mock.endpoint import PortPlan
from sitl_mock.estimate import IDEAL
from sitl_mock.fleet import Fleet, FleetConfig

G = 9.80665
SPEED = 2.0


async def _first(gen, cond=lambda _x: True, limit_s=20.0):
    async with asyncio.timeout(limit_s):
        async for item in gen:
            if cond(item):
                return item


class Latest:
    """Keeps the newest position/velocity and attitude from MAVSDK subscriptions."""

    def __init__(self, tel: TelemetryAsync):
        self.tel = tel
        self.pv = None
        self.att = None
        self.ready = asyncio.Event()

    async def run_pv(self):
        async for pv in self.tel.subscribe_position_velocity_ned():
            self.pv = pv
            if self.att is not None:
                self.ready.set()

    async def run_att(self):
        async for att in self.tel.subscribe_attitude_euler():
            self.att = att


def hover_law(latest: Latest, p0, hover=0.5):
    """Rate + thrust hover law (PD on NED position, P on tilt); MAVSDK wants deg/s."""
    pos, vel = latest.pv.position, latest.pv.velocity
    err = (pos.north_m - p0[0], pos.east_m - p0[1], pos.down_m - p0[2])
    v = (vel.north_m_s, vel.east_m_s, vel.down_m_s)
    a = [-1.5 * e - 2.0 * w for e, w in zip(err, v, strict=True)]
    roll, pitch = math.radians(latest.att.roll_deg), math.radians(latest.att.pitch_deg)
    yaw = math.radians(latest.att.yaw_deg)
    thrust = hover * (1.0 - a[2] / G) / max(0.5, math.cos(roll) * math.cos(pitch))
    rates = (4.0 * (a[1] / G - roll), 4.0 * (-a[0] / G - pitch), -1.0 * yaw)
    return AttitudeRate(*(math.degrees(r) for r in rates), min(max(thrust, 0.0), 1.0)), \
        math.sqrt(sum(e * e for e in err))


async def _fly(url: str, fleet: Fleet):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        # telemetry: position, attitude, armed, flight mode, landed state, health
        pos = await _first(tel.subscribe_position(), lambda p: not math.isnan(p.latitude_deg))
        assert abs(pos.latitude_deg - 47.397742) < 1e-3 and abs(pos.relative_altitude_m) < 0.1
        att = await _first(tel.subscribe_attitude_euler())
        assert abs(att.roll_deg) < 1.0 and abs(att.pitch_deg) < 1.0
        assert await _first(tel.subscribe_armed()) is False
        assert await _first(tel.subscribe_flight_mode()) == FlightMode.HOLD
        assert await _first(tel.subscribe_landed_state()) == LandedState.ON_GROUND
        health = await _first(tel.subscribe_health())
        assert health.is_armable and health.is_global_position_ok and health.is_home_position_ok

        latest = Latest(tel)
        tasks = [asyncio.create_task(latest.run_pv()), asyncio.create_task(latest.run_att())]
        try:
            await action.arm()
            await _first(tel.subscribe_armed(), lambda a: a)
            await action.takeoff()
            await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.IN_AIR)
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
            await asyncio.wait_for(latest.ready.wait(), 10.0)
            p = latest.pv.position
            p0 = (p.north_m, p.east_m, p.down_m)
            assert p0[2] < -2.0                                  # MIS_TAKEOFF_ALT 2.5 m

            # offboard with attitude-rate setpoints after pre-streaming them
            for _ in range(20):
                await offboard.set_attitude_rate(hover_law(latest, p0)[0])
                await asyncio.sleep(0.025)
            await offboard.start()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
            assert fleet.commanders[0].mode_name() == "OFFBOARD"
            worst, t_end = 0.0, fleet.t_s + 5.0
            wall_end = time.monotonic() + 60.0
            while fleet.t_s < t_end:                             # 5 s of vehicle time
                assert fleet.error is None and time.monotonic() < wall_end
                sp, err = hover_law(latest, p0)
                worst = max(worst, err)
                await offboard.set_attitude_rate(sp)
                await asyncio.sleep(0.02)
            assert worst < 0.5, worst
            await offboard.stop()

            await action.land()
            await _first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 40)
            await _first(tel.subscribe_armed(), lambda a: not a, 20)   # auto-disarm
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


@pytest.mark.slow  # a 2x flight: 23 s at load 12
def test_mavsdk_arm_takeoff_offboard_rates_hover_land():
    plan = PortPlan.random_free(1)
    # IDEAL: the flight's positions and altitudes are checked to centimetres.
    fleet = Fleet(FleetConfig(n_vehicles=1, ports=plan, speed_factor=SPEED, estimate=IDEAL))
    with fleet:
        asyncio.run(_fly(plan.client_url(0), fleet))
    assert fleet.error is None
    assert fleet.endpoints[0].api.counters.dropped == 0
