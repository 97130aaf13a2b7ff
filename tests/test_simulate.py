"""In-process closed loop (offboard.simulate): mock dynamics + VT law + γ law (6.5) + network.

Missions are short abreast lines (`planner.scenarios.abreast`, rest to rest, quintic
Bernstein) so every run takes well
under a second; the assertions are the thesis's claims: coordination converges (ch. 6),
the ᾱ term slows the fleet for a disturbed vehicle (Fig. 6.7), separation is kept, the
tracking error stays near the drag/lag bound of the VT law (Lemma 3), faults are survived.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from coordination.coordinator import OffsetSchedule
from groundstation.report import build_report
from groundstation.simulate import SimConfig, Wind, simulate_plan, write_run
from offboard.control import VirtualTarget
from planner.mission import Timing
from scenarios.generate import abreast, straight_plan

PLAN = straight_plan(abreast(4))  # 3 m apart, 10 m in 6 s at 3 m altitude


def test_abreast_straight_plan_flies_its_lanes_rest_to_rest():
    plan = straight_plan(abreast(3, spacing=2.0, length=5.0, duration=4.0, altitude=1.5))
    assert plan.ids == (1, 2, 3) and plan.t_final == 4.0 and not plan.certified
    for k, c in enumerate(plan.curves):
        np.testing.assert_allclose(c.start, [0.0, 2.0 * k, 1.5])
        np.testing.assert_allclose(c.end, [5.0, 2.0 * k, 1.5])
        vt = VirtualTarget([c])
        for t in (0.0, 4.0):  # hover at both ends (P1, P6)
            np.testing.assert_allclose(vt.at(t).v_enu, 0.0, atol=1e-12)
            np.testing.assert_allclose(vt.at(t).a_enu, 0.0, atol=1e-12)
        y, z = c(np.linspace(0.0, 4.0, 9))[1:]  # straight along +x, in its lane
        np.testing.assert_allclose(y, 2.0 * k)
        np.testing.assert_allclose(z, 1.5)
    free = dataclasses.replace(plan.mission, timing=Timing("simultaneous", None, None))
    with pytest.raises(ValueError, match="timing.kind"):
        straight_plan(free)


def spread_at_arrival(r) -> float:
    a = r.arrival_t[~np.isnan(r.arrival_t)]
    return float(a.max() - a.min())


def test_nominal_run_arrives_together_and_tracks():
    r = simulate_plan(PLAN)
    dt = 1.0 / r.config.rate_hz
    assert np.all(~np.isnan(r.arrival_t))
    assert spread_at_arrival(r) <= dt + 1e-9
    # γ̇ stays at 1 when everyone tracks well (ᾱ small, no disagreement).
    assert np.abs(r.gamma_dot - 1.0).max() < 0.05
    # Lemma 3 style bound: the inner-loop lag leaves a small residual error at 4 m/s peaks.
    assert r.e_p_norm.max() < 0.5
    assert r.min_separation() >= PLAN.mission.separation.distance
    # The vehicles really went where the plan ends.
    np.testing.assert_allclose(r.p_enu[-1], np.array([c.end for c in PLAN.curves]), atol=0.2)


def test_initial_gamma_offsets_converge_exponentially():
    r = simulate_plan(PLAN, SimConfig(gamma0={1: 1.0, 2: 0.0, 3: 0.5, 4: 0.0}))
    xi = r.gamma - r.offsets
    spread = xi.max(axis=1) - xi.min(axis=1)
    assert spread[0] == pytest.approx(1.0)
    late = r.t >= 4.0
    assert spread[late].max() < 0.05
    assert spread_at_arrival(r) < 0.1


def test_thirty_percent_packet_loss_still_coordinates():
    cfg = SimConfig(loss_probability=0.3, gamma0={1: 0.5})
    r = simulate_plan(PLAN, cfg)
    assert np.all(~np.isnan(r.arrival_t))
    assert spread_at_arrival(r) < 0.1
    lost = 1.0 - r.packets_delivered / r.packets_sent
    assert 0.25 < lost < 0.35


def test_late_vehicle_makes_the_others_wait():
    r = simulate_plan(PLAN, SimConfig(late_start_s={2: 1.5}))
    others = [0, 2, 3]
    waiting = (r.t > 0.5) & (r.t < 1.5)
    assert r.gamma_dot[waiting][:, others].min() < 0.8  # the others slowed down
    assert spread_at_arrival(r) < 0.1
    assert r.min_separation() >= PLAN.mission.separation.distance


def test_head_wind_on_one_vehicle_slows_the_fleet_through_alpha_bar():
    wind = (Wind(1, (-6.0, 0.0, 0.0), 1.0, 4.0),)  # against the direction of travel
    with_alpha = simulate_plan(PLAN, SimConfig(wind=wind))
    without = simulate_plan(PLAN, SimConfig(wind=wind, use_alpha=False))
    windy = (with_alpha.t > 1.5) & (with_alpha.t < 4.0)
    # The pushed-back vehicle lags its target; ᾱ slows that target and the consensus term
    # slows the others with it (Fig. 6.7). Without ᾱ nobody knows, and γ̇ stays 1.
    assert without.e_p_norm[(without.t > 1.5) & (without.t < 4.0), 0].max() > 2.0
    assert with_alpha.gamma_dot[windy][:, 1:].min() < 0.97
    assert np.abs(without.gamma_dot - 1.0).max() < 1e-6
    xi = with_alpha.gamma
    assert (xi.max(axis=1) - xi.min(axis=1)).max() < 0.2  # still coordinated
    assert with_alpha.min_separation() >= PLAN.mission.separation.distance


def test_vehicle_whose_link_dies_is_dropped_and_the_rest_finish():
    r = simulate_plan(PLAN, SimConfig(link_loss_s={3: 2.0}))
    assert math.isnan(r.arrival_t[2])
    assert np.all(~np.isnan(r.arrival_t[[0, 1, 3]]))
    heard = r.neighbours.sum(axis=2)  # how many each vehicle hears
    after = r.t > 2.0 + r.config.timeout_s + 0.05
    assert np.all(heard[after][:, [0, 1, 3]] == 2)
    # It hovers where its link died (the autopilot's failsafe).
    k = int(np.searchsorted(r.t, 2.0))
    np.testing.assert_allclose(r.p_enu[-1, 2], r.p_enu[k, 2], atol=0.5)


def test_on_line_offset_schedule_shifts_virtual_time():
    sched = OffsetSchedule((0.0, 1.0), (0.0, 0.5))
    r = simulate_plan(PLAN, SimConfig(schedules={2: sched}))
    late = r.t > 4.0
    lead = r.gamma[late, 1] - r.gamma[late, 0]
    np.testing.assert_allclose(lead[-50:], 0.5, atol=0.03)  # ξ agree, so γ_2 − γ_1 = 0.5
    assert r.arrival_t[1] < r.arrival_t[0] - 0.4


def test_deterministic_for_a_seed():
    cfg = SimConfig(loss_probability=0.2, seed=7)
    a, b = simulate_plan(PLAN, cfg), simulate_plan(PLAN, cfg)
    np.testing.assert_array_equal(a.gamma, b.gamma)
    np.testing.assert_array_equal(a.p_enu, b.p_enu)


def test_unknown_vehicle_in_config_is_a_clear_error():
    with pytest.raises(ValueError, match="late_start_s: no vehicle 9"):
        simulate_plan(PLAN, SimConfig(late_start_s={9: 1.0}))
    with pytest.raises(ValueError, match="rate_hz"):
        SimConfig(rate_hz=0.0)


def test_written_run_rebuilds_the_same_figures(tmp_path):
    r = simulate_plan(PLAN, SimConfig(gamma0={1: 0.3}))
    write_run(r, tmp_path)
    s = build_report(tmp_path)
    assert s["vehicles"] == s["vehicles_arrived"] == 4
    assert s["arrival_spread_s"] == pytest.approx(spread_at_arrival(r), abs=1e-9)
    assert s["min_separation_m"] == pytest.approx(r.min_separation(), abs=0.05)
    assert s["gamma_packets_lost"] == r.packets_sent - r.packets_delivered
    assert s["max_tracking_error_m"] == pytest.approx(r.e_p_norm.max(), rel=1e-6)
    assert 0.9 < s["min_mu_hat"] <= 1.0 + 1e-9  # all-to-all, no loss: μ̂ = 1


def test_range_limited_links_form_a_chain_and_still_converge():
    # 3 m spacing, 4 m range: each vehicle hears only its lane neighbours (a path graph).
    chain = simulate_plan(PLAN, SimConfig(range_m=4.0, gamma0={1: 1.0}))
    full = simulate_plan(PLAN, SimConfig(gamma0={1: 1.0}))
    np.testing.assert_array_equal(chain.neighbours[-1].sum(axis=1), [1, 2, 2, 1])
    assert 0.0 < chain.mu_hat[-1] < 0.5 < full.mu_hat[-1]  # worse connected (Assumption 1)

    def spread(r, t):
        k = int(np.searchsorted(r.t, t))
        xi = r.gamma[k] - r.offsets[k]
        return float(xi.max() - xi.min())

    # Exponential convergence in both, slower with the smaller μ (rate (6.8), Remark 13).
    assert spread(chain, 7.0) < 0.15 * spread(chain, 1.0)
    assert all(spread(chain, a) > spread(chain, a + 1.0) for a in range(1, 7))
    assert spread(full, 3.0) < 0.5 * spread(chain, 3.0)
