"""Coordination with tracking errors: law (6.5) + VT controller + mock quadrotor dynamics.

Thesis §6.3.3 / Fig. 6.7: the 8-vehicle square swap with initial γ = (2, 0, 0, 3, 0, 1, 0,
1.5), the vehicles starting at rest at their plan start points, so every virtual target
with γ_i(0) > 0 starts metres ahead of its vehicle. The loop runs in-process at 50 Hz: the
coordination law over the simulated all-to-all network, one `offboard.control.VTController`
per vehicle, and `sitl_mock.dynamics.QuadrotorSim` (rate and thrust lags, linear drag) in
NED/FRD, going through `offboard.frames` both ways.

The plan is `tests/data/coordination_square_swap_8_plan.json`, produced by
`planner.flat.plan_mission(load_mission("scenarios/square_swap_8.yaml"))` (certified,
temporal separation E = 1 m, t_f ≈ 11.2 s) and stored because solving takes about a minute;
it is read through the public plan.json shape only.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState
from coordination.simulate import CH6_GAMMA0, FleetRun, SimulatedNetwork, simulate_fleet
from offboard import frames
from offboard.control import ControllerConfig, VehicleState, VirtualTarget, VTController
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

PLAN = Path(__file__).parent / "data" / "coordination_square_swap_8_plan.json"
DT = 0.02  # 50 Hz, the flight tests' setpoint rate


@dataclass(frozen=True)
class _Segment:
    cpts: np.ndarray
    t0: float
    tf: float


def _load_targets() -> tuple[list[VirtualTarget], float]:
    data = json.loads(PLAN.read_text())
    assert data["format"] == "coopmav-plan" and data["frame"] == "ENU"
    targets = [
        VirtualTarget([_Segment(np.array(v["control_points"]).T, v["t0"], v["tf"])])
        for v in data["vehicles"]
    ]
    return targets, float(data["t_final"])


TARGETS, T_FINAL = _load_targets()


class _PlanPaths:
    """`coordination.simulate.Trajectories` over the plan's virtual targets."""

    def position(self, gamma):
        return np.array([vt.at(g).p_enu for vt, g in zip(TARGETS, gamma, strict=True)])

    def velocity(self, gamma):
        return np.array([vt.at(g).v_enu for vt, g in zip(TARGETS, gamma, strict=True)])


def _quadrotor_tracker():
    params = QuadrotorParams()
    sim = QuadrotorSim(8, params, seed=0)
    for i, vt in enumerate(TARGETS):
        sim.reset(i, frames.enu_to_ned(vt.at(0.0).p_enu), 0.0)
    config = ControllerConfig(
        mass_kg=params.mass_kg,
        hover_thrust_norm=params.hover_thrust_norm,
        drag_n_s_per_m=params.linear_drag_n_s_per_m,
    )
    controllers = [VTController(config) for _ in range(8)]

    def tracker(t, dt, state):
        omega_frd, thrust, p_enu = np.zeros((8, 3)), np.zeros(8), np.zeros((8, 3))
        for i, ctl in enumerate(controllers):
            s = sim.state(i)
            seen = VehicleState(
                frames.ned_to_enu(s.p_ned),
                frames.ned_to_enu(s.v_ned),
                frames.R_enu_flu_from_R_ned_frd(s.R_ned_frd),
                frames.omega_frd_to_flu(s.omega_frd),
                s.t_s,
            )
            p_enu[i] = seen.p_enu
            target = TARGETS[i].at(state.gamma[i], state.gamma_dot[i], state.gamma_ddot[i])
            cmd = ctl.step(seen, target)
            assert not cmd.hold, ctl.last_error
            omega_frd[i] = frames.omega_flu_to_frd(cmd.omega_flu)
            thrust[i] = cmd.thrust_norm
        sim.step(dt, omega_frd, thrust)
        return p_enu

    return tracker


def _fly(use_alpha: bool) -> tuple[FleetRun, np.ndarray]:
    run = simulate_fleet(
        CoordinationLaw(CoordinationGains(a=1.5, b=3.6, delta=3.0)),
        _PlanPaths(),
        SimulatedNetwork(8, send_period_s=DT),
        CoordinationState.initial(CH6_GAMMA0),
        T_FINAL + 3.0,
        dt=DT,
        tracker=_quadrotor_tracker(),
        use_alpha=use_alpha,
    )
    p_d = np.array([_PlanPaths().position(g) for g in run.gamma])
    return run, np.linalg.norm(run.p_enu - p_d, axis=2)


@pytest.fixture(scope="module")
def flights():
    return {"alpha": _fly(True), "no_alpha": _fly(False)}


def test_tracking_and_coordination_errors_stay_bounded_and_vanish(flights):
    for name, (run, e_p) in flights.items():
        initial = e_p[0].max()  # the VT of vehicle 4 starts 3 s ahead of it
        assert initial > 5.0
        assert e_p.max() <= initial * 1.05, name  # never much worse than at the start
        assert e_p[-1].max() < 0.1, name  # and back on its target at the end
        assert run.spread[-1] < 0.05 and run.rate_error[-1] < 0.05, name


def test_alpha_term_slows_the_targets_that_ran_ahead(flights):
    """VTs ahead of their vehicles (γ_i(0) > 0) decelerate more with ᾱ (§6.3.3)."""
    run_a, _ = flights["alpha"]
    run_n, _ = flights["no_alpha"]
    k = int(round(1.0 / DT))
    ahead = np.asarray(CH6_GAMMA0) > 0.0
    assert np.all(run_a.gamma[k, ahead] < run_n.gamma[k, ahead])


def test_alpha_term_reduces_tracking_error_and_increases_separation(flights):
    """Fig. 6.7: with ᾱ the vehicles stay nearer their targets and further from each other."""
    run_a, e_a = flights["alpha"]
    run_n, e_n = flights["no_alpha"]
    assert e_a.mean() < 0.8 * e_n.mean()
    sep_a, sep_n = run_a.min_separation(), run_n.min_separation()
    assert sep_a > sep_n + 0.3, f"min separation with ᾱ {sep_a:.2f} m, without {sep_n:.2f} m"
    assert sep_a > 1.0  # the plan's E
