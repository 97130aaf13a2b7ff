"""Coordination with tracking errors: law (6.5) + VT controller + mock quadrotor dynamics.

Thesis §6.3.3 / Fig. 6.7: the 8-vehicle square swap with initial γ = (2, 0, 0, 3, 0, 1, 0,
1.5), the vehicles starting at rest at their plan start points, so every virtual target
with γ_i(0) > 0 starts metres ahead of its vehicle. The loop runs in-process at 50 Hz: the
coordination law over the simulated all-to-all network, one `offboard.control.VTController`
per vehicle, and `sitl_mock.dynamics.QuadrotorSim` (rate and thrust lags, linear drag) in
NED/FRD, going through `offboard.frames` both ways.

The plan is the planner's own solution of `scenarios/square_swap_8.yaml`
(`planner.solve.plan`, under a second): certified temporal separation E between the
*targets*, hover to hover. The assertions are the thesis's claims checked on measured
quantities, not figures of one plan:

- coordination error converges and the tracking errors vanish, with and without ᾱ;
- ᾱ slows the targets that ran ahead and so reduces the tracking error (Fig. 6.7);
- separation: a minimum-time plan keeps the *targets* only E apart where its separation
  constraint is active, so all it can guarantee for the flown distance is (triangle
  inequality on the certified target distance, plus how far a target moves between two
  virtual times; it holds for every γ since targets rest outside [0, t_f])

      ‖p_i − p_j‖ ≥ E − e_i − e_j − L·|γ_i − γ_j|,   L ≥ max ‖p_d'‖ (hull of p_d', P2).

  With the γ offsets of Fig. 6.7 the errors are metres and ξ still spread by tenths of a
  second when the vehicles cross the centre (the VT law closes a gap at about s_v = 1 m/s,
  its Lemma 1 saturation), so the bound is void there: the flown minimum (0.25 to 0.5 m
  with two versions of the optimal plan, with ᾱ once larger and once smaller than without)
  is luck, not a claim, and is not asserted — nor is "more than E", which the stale plan
  of an older planner happened to give. The bound itself is asserted at every sample of
  every flight (it fails if the plan does not keep E between targets), and a flight
  without offsets shows the regime the guarantee is for: e_max ≪ E/2, so
  E − 2 e_max − L·max spread > 0 is a real guarantee, and it is kept.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from coordination.gamma_sim import CH6_GAMMA0, FleetRun, SimulatedNetwork, simulate_fleet
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState
from offboard import frames
from offboard.control import ControllerConfig, VehicleState, VirtualTarget, VTController
from planner.mission import load_mission
from planner.solve import plan as plan_mission
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

SCENARIO = Path(__file__).parents[1] / "scenarios" / "square_swap_8.yaml"
DT = 0.02  # 50 Hz, the flight tests' setpoint rate
CONVERGED_S = 0.05  # coordination error (s) below which the fleet counts as coordinated


class _PlanPaths:
    """`coordination.simulate.Trajectories` over the plan's virtual targets."""

    def __init__(self, targets: list[VirtualTarget]) -> None:
        self.targets = targets

    def position(self, gamma):
        return np.array([vt.at(g).p_enu for vt, g in zip(self.targets, gamma, strict=True)])

    def velocity(self, gamma):
        return np.array([vt.at(g).v_enu for vt, g in zip(self.targets, gamma, strict=True)])


def _quadrotor_tracker(targets: list[VirtualTarget]):
    n = len(targets)
    params = QuadrotorParams()
    sim = QuadrotorSim(n, params, seed=0)
    for i, vt in enumerate(targets):
        sim.reset(i, frames.enu_to_ned(vt.at(0.0).p_enu), 0.0)
    config = ControllerConfig(
        mass_kg=params.mass_kg,
        hover_thrust_norm=params.hover_thrust_norm,
        drag_n_s_per_m=params.linear_drag_n_s_per_m,
    )
    controllers = [VTController(config) for _ in range(n)]

    def tracker(t, dt, state):
        omega_frd, thrust, p_enu = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3))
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
            target = targets[i].at(state.gamma[i], state.gamma_dot[i], state.gamma_ddot[i])
            cmd = ctl.step(seen, target)
            assert not cmd.hold, ctl.last_error
            omega_frd[i] = frames.omega_flu_to_frd(cmd.omega_flu)
            thrust[i] = cmd.thrust_norm
        sim.step(dt, omega_frd, thrust)
        return p_enu

    return tracker


@dataclass(frozen=True)
class _Flight:
    run: FleetRun
    e_p: np.ndarray  # ‖p_d(γ) − p‖, (K, n) m
    d: np.ndarray  # flown pairwise distances, (K, n, n) m, inf on the diagonal


def _pairwise(p: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)
    n = d.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return d


def _fly(plan, gamma0, use_alpha: bool) -> _Flight:
    targets = [VirtualTarget([c]) for c in plan.curves]
    paths = _PlanPaths(targets)
    run = simulate_fleet(
        CoordinationLaw(CoordinationGains(a=1.5, b=3.6, delta=3.0)),
        paths,
        SimulatedNetwork(len(targets), send_period_s=DT),
        CoordinationState.initial(gamma0),
        plan.t_final + 3.0,
        dt=DT,
        tracker=_quadrotor_tracker(targets),
        use_alpha=use_alpha,
    )
    p_d = np.array([paths.position(g) for g in run.gamma])
    return _Flight(run, np.linalg.norm(run.p_enu - p_d, axis=2), _pairwise(run.p_enu))


@pytest.fixture(scope="module")
def plan():
    p = plan_mission(load_mission(SCENARIO))
    assert p.certified, p.failures()
    return p


@pytest.fixture(scope="module")
def flights(plan):
    """The Fig. 6.7 pair: initial γ offsets, with and without the ᾱ term of (6.5)."""
    return {"alpha": _fly(plan, CH6_GAMMA0, True), "no_alpha": _fly(plan, CH6_GAMMA0, False)}


@pytest.fixture(scope="module")
def nominal(plan):
    """All γ_i(0) = 0, with ᾱ: the coordinated fleet the plan's separation is made for."""
    return _fly(plan, np.zeros(len(plan.curves)), True)


def _hull_speed(plan) -> float:
    """L: an upper bound of ‖p_d'(γ)‖ over every curve (convex hull of p_d', P2), m/s."""
    return max(float(np.linalg.norm(c.diff(1).cpts, axis=0).max()) for c in plan.curves)


def _guaranteed_separation(flight: _Flight, E: float, L: float) -> np.ndarray:
    """E − e_i − e_j − L·|γ_i − γ_j| at every sample and pair, (K, n, n) m."""
    e, gamma = flight.e_p, flight.run.gamma
    return (E - e[:, :, None] - e[:, None, :]
            - L * np.abs(gamma[:, :, None] - gamma[:, None, :]))


def test_targets_start_ahead_of_their_vehicles(flights, plan):
    """The Fig. 6.7 set-up: every vehicle with γ_i(0) > 0 starts behind its target by the
    length of plan it skipped, more than E, so no separation guarantee holds at first."""
    ahead = np.asarray(CH6_GAMMA0) > 0.0
    for name, f in flights.items():
        skipped = [np.linalg.norm(c(g) - c.start) for c, g in zip(plan.curves, CH6_GAMMA0,
                                                                         strict=True)]
        np.testing.assert_allclose(f.e_p[0], skipped, atol=1e-9, err_msg=name)
        assert np.all(f.e_p[0, ahead] > 0.0) and np.all(f.e_p[0, ~ahead] == 0.0), name
        assert f.e_p[0].max() > plan.mission.separation.distance, name


def test_coordination_converges_and_tracking_errors_vanish(flights):
    for name, f in flights.items():
        run = f.run
        assert run.spread[-1] < CONVERGED_S and run.rate_error[-1] < CONVERGED_S, name
        assert run.x_cd_norm[-1] < 0.01 * run.x_cd_norm[0], name
        assert f.e_p[-1].max() < 0.1, name  # every vehicle back on its target


def test_alpha_term_slows_the_targets_that_ran_ahead(flights):
    """VTs ahead of their vehicles (γ_i(0) > 0) decelerate more with ᾱ (§6.3.3)."""
    run_a, run_n = flights["alpha"].run, flights["no_alpha"].run
    k = int(round(1.0 / DT))
    ahead = np.asarray(CH6_GAMMA0) > 0.0
    assert np.all(run_a.gamma[k, ahead] < run_n.gamma[k, ahead])


def test_alpha_term_bounds_and_reduces_the_tracking_error(flights):
    """Fig. 6.7: with ᾱ a target waits for its vehicle, so the error never grows much past
    its initial value (it may while γ̇ brakes from 1: a few centimetres) and the fleet's
    tracking error is smaller than with consensus alone (measured: 65 to 75 % of it)."""
    e_a, e_n = flights["alpha"].e_p, flights["no_alpha"].e_p
    assert e_a.max() <= 1.05 * e_a[0].max()
    assert e_a.mean() < e_n.mean(), f"mean ‖e_p‖ with ᾱ {e_a.mean():.3f} m, " \
        f"without {e_n.mean():.3f} m"


def test_flown_separation_keeps_what_the_plan_guarantees(flights, nominal, plan):
    """‖p_i − p_j‖ ≥ E − e_i − e_j − L|γ_i − γ_j| at every sample of every flight."""
    E, L = plan.mission.separation.distance, _hull_speed(plan)
    for name, f in {**flights, "nominal": nominal}.items():
        slack = f.d - _guaranteed_separation(f, E, L)
        assert slack.min() >= -1e-6, f"{name}: flown {slack.min():.3g} m below the bound"


def test_coordinated_fleet_is_guaranteed_and_keeps_separation(nominal, plan):
    """Without γ offsets the VT law keeps e_max ≪ E/2 and ξ together, so the plan's E
    becomes a real guarantee E − 2 e_max − L·max spread > 0, and the fleet keeps it."""
    E, L = plan.mission.separation.distance, _hull_speed(plan)
    guaranteed = E - 2.0 * nominal.e_p.max() - L * nominal.run.spread.max()
    assert guaranteed > 0.5 * E, f"e_max {nominal.e_p.max():.3f} m"
    assert nominal.d.min() >= guaranteed
