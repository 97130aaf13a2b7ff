"""Coordination with tracking errors: law (6.5) + VT controller + mock quadrotor dynamics.

Thesis §6.3.3 / Fig. 6.7: the 8-vehicle square swap with initial γ = (2, 0, 0, 3, 0, 1, 0,
1.5), the vehicles starting at rest at their plan start points, so every virtual target
with γ_i(0) > 0 starts metres ahead of its vehicle (up to 11 m). The loop runs in-process at
50 Hz: the coordination law over the simulated network, one `offboard.control.VTController`
per vehicle (the printed law (5.5)/(5.11)/(5.12), thesis gains), and
`sitl_mock.dynamics.QuadrotorSim` (rate and thrust lags, linear drag, compensated) in
NED/FRD, going through `offboard.frames` both ways.

The plan is the planner's own solution of `scenarios/square_swap_8.yaml` (the session
fixture `square_swap_plan`): certified temporal separation E = 1 m between the *targets*,
hover to hover. The assertions are the thesis's claims checked on measured quantities:

- coordination error converges and the tracking errors vanish, with and without ᾱ;
- ᾱ slows the targets that ran ahead and so reduces the tracking error (Remark 14);
- Fig. 6.7, minimum distance (6.11) with and without ᾱ, under the thesis's range-limited
  links (≤ 20 m, as in §6.3.2–6.3.3) and all-to-all (`test_fig_6_7_*`);
- separation: a minimum-time plan keeps the *targets* only E apart where its separation
  constraint is active, so all it can guarantee for the flown distance is (triangle
  inequality on the certified target distance, plus how far a target moves between two
  virtual times; it holds for every γ since targets rest outside [0, t_f])

      ‖p_i − p_j‖ ≥ E − e_i − e_j − L·|γ_i − γ_j|,   L ≥ max ‖p_d'‖ (hull of p_d', P2),

  asserted at every sample of every flight (it fails if the plan does not keep E between
  targets). With the γ offsets of Fig. 6.7 that bound is void while the errors are metres;
  a flight without offsets shows the regime the guarantee is for: e_max ≪ E/2, so
  E − 2 e_max − L·max spread > 0 is a real guarantee, and it is kept.
"""

from dataclasses import dataclass

import numpy as np
import pytest

from coordination.gamma_sim import (
    CH6_GAMMA0,
    CurvePaths,
    FleetRun,
    SimulatedNetwork,
    simulate_fleet,
)
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState
from coordination.topology import AllToAll, RangeLimited
from offboard import frames
from offboard.control import ControllerConfig, VehicleState, VirtualTarget, VTController
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

DT = 0.02  # 50 Hz, the flight tests' setpoint rate
CONVERGED_S = 0.05  # coordination error (s) below which the fleet counts as coordinated


def _quadrotor_tracker(targets: list[VirtualTarget]):
    n = len(targets)
    # The thesis's gains (k_R = 5 1/s on every axis, Chapter 6) on an undelayed inner loop
    # (50 ms rate lag): PX4's measured loop, the mock's default, limit-cycles in yaw at
    # k_R,yaw = 5 (sitl_mock.dynamics.QuadrotorParams).
    params = QuadrotorParams(rate_time_constant_s=0.05, yaw_rate_time_constant_s=0.05,
                             input_delay_s=0.0, yaw_input_delay_s=0.0,
                             thrust_input_delay_s=0.0)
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


def _fly(plan, gamma0, use_alpha: bool | None, links=None) -> _Flight:
    """Fly the plan closed loop; use_alpha None means ideal tracking (p = p_d(γ))."""
    targets = [VirtualTarget([c]) for c in plan.curves]
    paths = CurvePaths(plan.curves)
    run = simulate_fleet(
        CoordinationLaw(CoordinationGains(a=1.5, b=3.6, delta=3.0)),
        paths,
        SimulatedNetwork(len(targets), AllToAll() if links is None else links,
                         send_period_s=DT),
        CoordinationState.initial(gamma0),
        plan.t_final + 3.0,
        dt=DT,
        tracker=None if use_alpha is None else _quadrotor_tracker(targets),
        use_alpha=bool(use_alpha),
    )
    p_d = np.array([paths.position(g) for g in run.gamma])
    return _Flight(run, np.linalg.norm(run.p_enu - p_d, axis=2), _pairwise(run.p_enu))


@pytest.fixture(scope="module")
def plan(square_swap_plan):
    return square_swap_plan


@pytest.fixture(scope="module")
def flights(plan):
    """The Fig. 6.7 pair over all-to-all links: initial γ offsets, with and without ᾱ."""
    return {"alpha": _fly(plan, CH6_GAMMA0, True), "no_alpha": _fly(plan, CH6_GAMMA0, False)}


@pytest.fixture(scope="module")
def ranged(plan):
    """Fig. 6.7 as the thesis flies it: range-limited links (≤ 20 m, §6.3.2–6.3.3) — ideal
    tracking (blue line), tracking errors with ᾱ (green) and without (red)."""
    links = RangeLimited(20.0)
    return {"ideal": _fly(plan, CH6_GAMMA0, None, links),
            "alpha": _fly(plan, CH6_GAMMA0, True, links),
            "no_alpha": _fly(plan, CH6_GAMMA0, False, links)}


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
    """§6.3.3: "when the mission starts" the targets ahead of their vehicles (γ_i(0) > 0)
    decelerate harder with ᾱ than by consensus alone. Only at the start: the unbounded law
    drives their γ̇ below 0 within 0.1 s (the consensus term is −a Σ(γ_i − γ_j) ≈ −25/s for
    γ_4), and once a target runs backwards ṗ_d = p_d' γ̇ flips the sign of ᾱ, which then
    brakes the reversal instead."""
    run_a, run_n = flights["alpha"].run, flights["no_alpha"].run
    k = int(round(0.1 / DT))
    ahead = np.asarray(CH6_GAMMA0) > 0.0
    assert np.all(run_a.gamma_ddot[1, ahead] < run_n.gamma_ddot[1, ahead])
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


def _closest(flight: _Flight) -> tuple[float, float, float]:
    """(min over the run of (6.11), when, the γ spread max|ξ_i − ξ_j| at that time)."""
    d = flight.d.min(axis=(1, 2))
    k = int(np.argmin(d))
    return float(d[k]), float(flight.run.t[k]), float(flight.run.spread[k])


def test_fig_6_7_all_to_all_alpha_keeps_the_ideal_separation(flights, plan):
    """Over all-to-all links Fig. 6.7's claim holds: with ᾱ the vehicles stay close enough
    to their targets that the flown minimum distance (6.11) is that of the targets (within
    5 %), above E; without ᾱ the targets coordinate "without accounting for the actual
    position of the UASs" and the minimum shrinks (measured 1.72 m with ᾱ, 1.07 m without,
    E = 1 m)."""
    E = plan.mission.separation.distance
    ideal = _fly(plan, CH6_GAMMA0, None)
    (d_a, t_a, _), (d_n, t_n, _) = _closest(flights["alpha"]), _closest(flights["no_alpha"])
    d_i = _closest(ideal)[0]
    msg = (f"min distance: ideal tracking {d_i:.3f} m, with ᾱ {d_a:.3f} m (t = {t_a:.2f} s), "
           f"without {d_n:.3f} m (t = {t_n:.2f} s), E = {E} m")
    print(msg)
    assert d_a >= E and d_a > 0.95 * d_i, msg
    assert d_n < d_a - 0.2, msg


def test_fig_6_7_range_limited_alpha_costs_coordination_and_separation(ranged, plan):
    """Fig. 6.7 in the thesis's setting (range ≤ 20 m). The thesis: ideal tracking keeps the
    planned separation; with ᾱ the vehicles keep it despite tracking errors; without ᾱ they
    "would keep coordinating ... without accounting for the actual position of the UASs,
    thus leading to potential collisions". Measured with the printed laws: E is kept in all
    three cases, but ᾱ does *not* help here — 1.52 m with ᾱ against 1.69 m without. ᾱ is an
    input to the consensus dynamics (Theorem 5: ‖x_cd‖ ≤ κ₁e^{−λ_cd t}‖x_cd(0)‖ +
    κ₂ sup‖e_p‖); with the sparse graph of the first seconds (μ̂ ≈ 0.05) the coordination
    error it injects is not removed before the fleet meets at the centre, so the ᾱ run
    crosses less coordinated (γ spread at the closest approach 0.06 s against 0.006 s,
    coordination 4.3 s against 3.2 s), and the spread costs more distance there than ᾱ
    gains in tracking (mean ‖e_p‖ 0.415 m in both runs). The thesis's claim does not hold in
    this set-up: ᾱ helps over all-to-all links only."""
    E = plan.mission.separation.distance
    (d_i, _, _), (d_a, t_a, sp_a), (d_n, t_n, sp_n) = (
        _closest(ranged["ideal"]), _closest(ranged["alpha"]), _closest(ranged["no_alpha"]))
    tc_a = ranged["alpha"].run.coordination_time(CONVERGED_S)
    tc_n = ranged["no_alpha"].run.coordination_time(CONVERGED_S)
    msg = (f"min distance: ideal {d_i:.3f} m, with ᾱ {d_a:.3f} m (t = {t_a:.2f} s, spread "
           f"{sp_a:.3f} s), without {d_n:.3f} m (t = {t_n:.2f} s, spread {sp_n:.3f} s); "
           f"coordinated at {tc_a:.2f} s / {tc_n:.2f} s; E = {E} m")
    print(msg)
    assert min(d_i, d_a, d_n) >= E, msg                       # E is kept in all three
    assert d_a < d_n, msg                                     # ... but ᾱ does not help
    assert sp_a > 3 * sp_n and tc_a > tc_n, msg               # it costs coordination
