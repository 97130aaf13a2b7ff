"""Chapter 6 proofs in simulation: the 8-vehicle square swap, QoS, rates vs λ_cd, bounds."""

import numpy as np
import pytest

from coordination.gamma_sim import CH6_GAMMA0, SimulatedNetwork, simulate_fleet, square_swap
from coordination.law import CoordinationGains, CoordinationLaw, CoordinationState, GammaLimits
from coordination.topology import (
    AllToAll,
    RandomGraphs,
    RandomLoss,
    RangeLimited,
    Switching,
    lambda_cd,
    path_edges,
)

GAINS = CoordinationGains(a=1.5, b=3.6, delta=3.0)  # thesis chapter 6
SWAP = square_swap(side_m=40.0, t_final=8.8)
TOL = 0.05  # coordinated: max|γ_i − γ_j| and max|γ̇_i − 1| below this


def _ch6(links, t_final=10.0, limits=None, **net):
    law = CoordinationLaw(GAINS, limits)
    network = SimulatedNetwork(8, links, **net)
    return simulate_fleet(law, SWAP, network, CoordinationState.initial(CH6_GAMMA0), t_final)


def test_all_to_all_coordinates_within_three_seconds():
    run = _ch6(AllToAll())
    t_c = run.coordination_time(TOL)
    assert 1.0 < t_c <= 3.0  # thesis: ≈ 2 s
    assert run.spread[0] == pytest.approx(3.0)
    after = run.t >= t_c
    assert run.spread[after].max() < TOL and run.rate_error[after].max() < TOL


def test_range_limited_links_coordinate_slower_with_best_qos_mid_mission():
    full = _ch6(AllToAll())
    ranged = _ch6(RangeLimited(20.0))
    t_c = ranged.coordination_time(TOL)
    assert full.coordination_time(TOL) < t_c < SWAP.t_final  # thesis: ≈ 4 s
    thirds = np.array_split(np.arange(ranged.t.size)[ranged.t <= SWAP.t_final], 3)
    mu = [np.nanmean(ranged.mu_hat[idx]) for idx in thirds]
    assert mu[1] > mu[0] and mu[1] > mu[2]  # the fleet is densest crossing the centre
    assert np.nanmax(ranged.mu_hat) == pytest.approx(1.0)  # all within range mid-mission


def _fitted_rate(t, x, t_start):
    keep = (t >= t_start) & (x > 1e-9)
    slope = np.polyfit(t[keep], np.log(x[keep]), 1)[0]
    return -slope


@pytest.mark.parametrize(
    ("name", "links", "net", "t_final"),
    [
        ("70% loss, 50 ms timeout", RandomLoss(AllToAll(), 0.7), {"timeout_s": 0.05}, 12.0),
        ("random graphs", RandomGraphs(8, p_edge=0.25, dwell_s=0.2, seed=3), {}, 20.0),
        ("random graphs, 50% loss", RandomLoss(RandomGraphs(8, 0.4, 0.2, 4), 0.5), {}, 20.0),
        ("one path edge at a time", Switching(path_edges(8), 0.1), {"timeout_s": 0.05}, 30.0),
    ],
)
def test_convergence_rate_is_at_least_lambda_cd_for_the_measured_qos(name, links, net, t_final):
    run = _ch6(links, t_final=t_final, seed=11, **net)
    window = 1.0
    mu_min = float(np.nanmin(run.mu_hat[run.t >= window]))
    assert mu_min > 0.0, name
    bound = lambda_cd(GAINS.a, GAINS.b, mu_min, window, 8)
    rate = _fitted_rate(run.t, run.x_cd_norm, window)
    assert rate >= bound, f"{name}: rate {rate:.4f} < λ_cd {bound:.4f}"
    assert run.x_cd_norm[-1] < run.x_cd_norm[0] * np.exp(-bound * (run.t[-1] - window))


def test_saturation_bounds_hold_throughout_and_the_fleet_still_coordinates():
    v_d_max = float(np.linalg.norm(SWAP.velocity(np.zeros(8)), axis=1).max())
    limits = GammaLimits.from_vehicle_limits(v_max=12.0, a_max=4.0, v_d_max=v_d_max, a_d_max=0.0)
    run = _ch6(AllToAll(), t_final=12.0, limits=limits)
    assert run.gamma_dot.min() >= limits.gamma_dot_min
    assert run.gamma_dot.max() <= limits.gamma_dot_max
    assert np.abs(run.gamma_ddot).max() <= limits.gamma_ddot_max * (1 + 1e-12)
    assert run.saturated.any()  # the bounds were active, not vacuous
    speed = np.linalg.norm(SWAP.velocity(np.zeros(8)), axis=1)[None, :] * run.gamma_dot
    assert speed.max() <= 12.0 * (1 + 1e-12)
    assert run.coordination_time(TOL) < 12.0
