"""Chapter 6 in simulation: the 8-vehicle square swap (§6.3.1, §6.3.2), QoS, rates vs λ_cd
(6.8), the bounds (2.16). Ideal tracking (p = p_d(γ)), so only the γ law and the network act.
"""

import numpy as np
import pytest

from coordination.gamma_sim import (
    CH6_GAMMA0,
    CurvePaths,
    SimulatedNetwork,
    simulate_fleet,
    square_swap,
)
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
DELTA_LAMBDA = 0.999  # δ_λ̄ of (6.8), close to 1: the strongest rate the theorem claims


def _ch6(links, t_final=10.0, limits=None, paths=SWAP, **net):
    law = CoordinationLaw(GAINS, limits)
    network = SimulatedNetwork(8, links, **net)
    return simulate_fleet(law, paths, network, CoordinationState.initial(CH6_GAMMA0), t_final)


def test_all_to_all_coordinates_within_three_seconds():
    """§6.3.1 (Fig. 6.3): (6.5) unbounded, as analysed, with the §6.3 initial γ: coordinated
    at t ≈ 2 s. Measured 2.8 s (max |γ_i − γ_j| and max |γ̇_i − 1| < 0.05)."""
    run = _ch6(AllToAll())
    t_c = run.coordination_time(TOL)
    assert 1.0 < t_c <= 3.0  # thesis: ≈ 2 s
    assert run.spread[0] == pytest.approx(3.0)
    after = run.t >= t_c
    assert run.spread[after].max() < TOL and run.rate_error[after].max() < TOL


def test_unbounded_law_lets_virtual_time_run_backwards_and_monotone_clamps_it():
    """(6.5) without any bound: the targets that start ahead (γ_i(0) = 3, 2) are pulled back
    hard enough that γ̇ < 0 — their targets reverse along the paths (measured γ̇ over
    [−2.85, 2.75]). The named option `GammaLimits.monotone()` (γ̇ ≥ 0, (2.16) with
    γ̇_min = 0) stops them instead and costs a few hundredths of a second of convergence.

    §6.3.1 says "vehicles 1, 4, 6 and 8 speed up, while 2, 3, 5 and 7 slow down"; (6.5)
    does the opposite with these γ(0) — 1, 4, 6, 8 start *ahead* and the consensus term
    −a Σ(γ_i − γ_j) brakes them — so the text has the two groups swapped."""
    free = _ch6(AllToAll(), limits=GammaLimits.unbounded())
    clamped = _ch6(AllToAll(), limits=GammaLimits.monotone())
    assert free.gamma_dot.min() < -2.0 and free.gamma_dot.max() > 2.0
    assert clamped.gamma_dot.min() == 0.0 and clamped.saturated.any()
    assert not free.saturated.any()
    assert clamped.coordination_time(TOL) < 3.0
    ahead = np.asarray(CH6_GAMMA0) > 0.0           # vehicles 1, 4, 6, 8
    k = int(round(0.2 / 0.01))
    assert np.all(free.gamma_dot[k, ahead] < 1.0) and np.all(free.gamma_dot[k, ~ahead] > 1.0)


def test_range_limited_links_on_the_planned_curves(square_swap_plan):
    """§6.3.2 (Figs. 6.2, 6.4) on the planner's square-swap curves, links when
    ‖p_i − p_j‖ ≤ 20 m: coordination at t ≈ 4 s, slower than all-to-all; μ̂ (n = 8,
    T = 1 s) is greatest at t ≈ 4–5 s with every vehicle near the centre (all in range:
    μ̂ = 1) and small at the beginning and the end, where each vehicle hears a few
    neighbours. Measured: 4.17 s; straight lines through the centre give 3.16 s."""
    paths = CurvePaths(square_swap_plan.curves)
    full = _ch6(AllToAll(), paths=paths)
    ranged = _ch6(RangeLimited(20.0), t_final=12.0, paths=paths)
    t_c = ranged.coordination_time(TOL)
    assert full.coordination_time(TOL) < t_c and 3.5 < t_c < 5.0  # thesis: ≈ 4 s
    t, mu = ranged.t, ranged.mu_hat
    mid = (t >= 4.0) & (t <= 5.0)
    np.testing.assert_allclose(mu[mid], 1.0, atol=1e-9)
    early, late = (t >= 1.0) & (t < 2.0), (t >= 8.0) & (t < 9.0)
    assert mu[early].mean() < 0.2 and mu[late].mean() < 0.2
    # corner and edge-midpoint neighbours start exactly 20 m apart: linked by "≤ 20 m"
    assert ranged.neighbour_count[0].min() >= 1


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
    bound = lambda_cd(GAINS.a, GAINS.b, mu_min, window, 8, delta_lambda=DELTA_LAMBDA)
    rate = _fitted_rate(run.t, run.x_cd_norm, window)
    assert rate >= bound, f"{name}: rate {rate:.4f} < λ_cd {bound:.4f}"
    assert run.x_cd_norm[-1] < run.x_cd_norm[0] * np.exp(-bound * (run.t[-1] - window))


@pytest.mark.parametrize("window", [0.25, 0.5, 1.0, 2.0])
def test_printed_6_8_overstates_the_rate_for_short_windows(window):
    """(6.8) is not dimensionally homogeneous: it pairs the normalised μ of (2.23) with a
    rate formula for the un-normalised PE constant ∫_t^{t+T} QLQᵀ ≥ μ_s I, μ_s = nμT/n = μT
    (B.4.1's source lemma). At T = 1 s the two agree; for T < 1 s the printed bound grows
    like 1/T and here exceeds the measured rate (70 % loss, T = 0.25 s: 2.80/s against
    1.82/s), while λ_cd evaluated with μ_s = μT (the homogeneous reading) stays below the
    measured rate at every T."""
    links, net = RandomLoss(AllToAll(), 0.7), {"timeout_s": 0.05}
    law = CoordinationLaw(GAINS, None)
    run = simulate_fleet(law, SWAP, SimulatedNetwork(8, links, seed=11, **net),
                         CoordinationState.initial(CH6_GAMMA0), 12.0, qos_window_s=window)
    mu_min = float(np.nanmin(run.mu_hat[run.t >= window]))
    rate = _fitted_rate(run.t, run.x_cd_norm, 1.0)
    printed = lambda_cd(GAINS.a, GAINS.b, mu_min, window, 8, delta_lambda=DELTA_LAMBDA)
    homogeneous = lambda_cd(GAINS.a, GAINS.b, mu_min * window, window, 8,
                            delta_lambda=DELTA_LAMBDA)
    msg = f"T = {window} s: μ̂ ≥ {mu_min:.3f}, rate {rate:.3f}, (6.8) {printed:.3f}, " \
          f"with μT {homogeneous:.3f}"
    print(msg)
    assert rate >= homogeneous, msg
    assert (rate >= printed) == (window >= 0.5), msg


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
