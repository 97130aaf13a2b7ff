"""The coordination law (6.5), its bounds (2.16)/(2.19), anti-windup, offsets and leader."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordination.law import (
    CoordinationGains,
    CoordinationLaw,
    CoordinationState,
    GammaLimits,
    alpha_bar,
    alpha_bar_one,
    coordination_error,
    disagreement,
)
from coordination.topology import laplacian, ring

GAINS = CoordinationGains(a=1.5, b=3.6, delta=3.0)


def _unit(v):
    return v / np.linalg.norm(v)


# --- bounds (2.16) from (2.19) ----------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    v_d_max=st.floats(0.5, 20.0),
    a_d_max=st.floats(0.0, 5.0),
    speed_margin=st.floats(1.0, 3.0),
    accel_margin=st.floats(1.05, 4.0),
    s_gd=st.floats(0.0, 1.0),
    s_gdd=st.floats(-1.0, 1.0),
    frac_v=st.floats(0.0, 1.0),
    frac_a=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_admissible_gamma_keeps_vehicle_within_its_limits(
    v_d_max, a_d_max, speed_margin, accel_margin, s_gd, s_gdd, frac_v, frac_a, seed
):
    """Any γ̇, γ̈ inside (2.16) gives ‖ṗ_d‖ ≤ v_max and ‖p̈_d‖ ≤ a_max (2.13)/(2.14)."""
    v_max = speed_margin * v_d_max
    gamma_dot_max = v_max / v_d_max
    a_max = accel_margin * max(a_d_max * gamma_dot_max**2, 0.1)
    lim = GammaLimits.from_vehicle_limits(v_max, a_max, v_d_max, a_d_max)
    rng = np.random.default_rng(seed)
    p1 = frac_v * v_d_max * _unit(rng.normal(size=3))  # p_d'(γ), any direction
    p2 = frac_a * a_d_max * _unit(rng.normal(size=3))  # p_d''(γ)
    gd = lim.gamma_dot_min + s_gd * (lim.gamma_dot_max - lim.gamma_dot_min)
    gdd = s_gdd * lim.gamma_ddot_max
    assert np.linalg.norm(p1 * gd) <= v_max * (1 + 1e-12)
    assert np.linalg.norm(p2 * gd**2 + p1 * gdd) <= a_max * (1 + 1e-9)


def test_acceleration_bound_is_tight():
    """At γ̇_max with p_d', p_d'' aligned at their maxima the bound is reached, not exceeded."""
    lim = GammaLimits.from_vehicle_limits(v_max=10.0, a_max=6.0, v_d_max=5.0, a_d_max=1.0)
    assert lim.gamma_dot_max == pytest.approx(2.0)
    e = np.array([1.0, 0.0, 0.0])
    acc = 1.0 * e * lim.gamma_dot_max**2 + 5.0 * e * lim.gamma_ddot_max
    assert np.linalg.norm(acc) == pytest.approx(6.0)


def test_minimum_rate_from_minimum_speed():
    lim = GammaLimits.from_vehicle_limits(32.0, 5.0, 25.0, 0.5, v_min=15.0, v_d_min=20.0)
    assert lim.gamma_dot_min == pytest.approx(0.75)
    assert lim.gamma_dot_max == pytest.approx(32.0 / 25.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"v_max": -1.0, "a_max": 5.0, "v_d_max": 2.0, "a_d_max": 1.0}, "v_max"),
        ({"v_max": 5.0, "a_max": 5.0, "v_d_max": 0.0, "a_d_max": 1.0}, "v_d_max"),
        ({"v_max": 5.0, "a_max": float("nan"), "v_d_max": 2.0, "a_d_max": 1.0}, "a_max"),
        ({"v_max": 5.0, "a_max": 1.0, "v_d_max": 2.0, "a_d_max": 1.0}, "a_max"),
        ({"v_max": 1.0, "a_max": 5.0, "v_d_max": 2.0, "a_d_max": 1.0}, "gamma_dot"),
        (
            {"v_max": 5.0, "a_max": 5.0, "v_d_max": 2.0, "a_d_max": 1.0, "v_min": 1.0},
            "v_d_min",
        ),
    ],
)
def test_bad_limits_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        GammaLimits.from_vehicle_limits(**kwargs)


def test_bad_inputs_name_the_argument():
    law = CoordinationLaw(GAINS)
    state = CoordinationState.initial([0.0, 1.0])
    with pytest.raises(ValueError, match="dt"):
        law.step(state, 0.0, [0.0, 0.0])
    with pytest.raises(ValueError, match="disagreement_s"):
        law.step(state, 0.01, [0.0, np.nan])
    with pytest.raises(ValueError, match="disagreement_s"):
        law.step(state, 0.01, [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="gamma0"):
        CoordinationState.initial([0.0, np.inf])
    with pytest.raises(ValueError, match="b must"):
        CoordinationGains(a=1.0, b=0.0)
    with pytest.raises(ValueError, match="e_p_enu"):
        alpha_bar(np.zeros((2, 3)), np.zeros((3, 3)), 3.0)


# --- the ᾱ term ----------------------------------------------------------------------


@pytest.mark.parametrize("lag_m", [0.5, 2.0, 10.0])
def test_vehicle_lagging_behind_its_target_slows_the_target(lag_m):
    """§6.3.3: the VT of a vehicle behind it decelerates; one ahead accelerates."""
    law = CoordinationLaw(GAINS)
    v_d = np.array([[3.0, 4.0, 0.0]])
    p_d = np.array([[10.0, 0.0, 5.0]])
    behind = p_d - lag_m * _unit(v_d)  # the vehicle trails its target along the path
    ahead = p_d + lag_m * _unit(v_d)
    state = CoordinationState.initial([0.0])
    slow = law.step(state, 0.01, [0.0], alpha_bar(v_d, p_d - behind, GAINS.delta))
    fast = law.step(state, 0.01, [0.0], alpha_bar(v_d, p_d - ahead, GAINS.delta))
    assert slow.gamma_ddot[0] < 0.0 and slow.gamma_dot[0] < 1.0
    assert fast.gamma_ddot[0] > 0.0 and fast.gamma_dot[0] > 1.0
    # ᾱ ≈ ‖e_p‖‖ṗ_d‖/(‖ṗ_d‖ + δ) when the error is along the path (6.5)
    assert -slow.gamma_ddot[0] == pytest.approx(lag_m * 5.0 / (5.0 + 3.0))


def test_cross_track_error_does_not_change_the_rate():
    v_d = np.array([[2.0, 0.0, 0.0]])
    e_p = np.array([[0.0, 3.0, -1.0]])
    assert alpha_bar(v_d, e_p, 3.0)[0] == 0.0


# --- saturation and anti-windup ------------------------------------------------------


def test_saturated_law_does_not_wind_up():
    """Held on its bound for 5 s, γ̇ leaves it on the first step the command turns back."""
    lim = GammaLimits(gamma_dot_min=0.5, gamma_dot_max=1.5, gamma_ddot_max=0.8)
    law = CoordinationLaw(GAINS, lim)
    dt = 0.01
    state = CoordinationState.initial([0.0])
    for _ in range(500):  # neighbours 10 s ahead: pushes γ̇ up as hard as it can
        state = law.step(state, dt, [-10.0])
        assert state.gamma_dot[0] <= lim.gamma_dot_max
        assert abs(state.gamma_ddot[0]) <= lim.gamma_ddot_max + 1e-12
    assert state.gamma_dot[0] == lim.gamma_dot_max and state.saturated[0]
    # command reverses (neighbours now behind): no stored excess to unwind
    after = law.step(state, dt, [+10.0])
    assert after.gamma_dot[0] == pytest.approx(lim.gamma_dot_max - dt * lim.gamma_ddot_max)
    # and it decelerates at the full admissible rate until the lower bound is reached
    for _ in range(200):
        after = law.step(after, dt, [+10.0])
    assert after.gamma_dot[0] == lim.gamma_dot_min


def test_unbounded_is_unbounded_and_monotone_is_the_named_clamp():
    """`unbounded()` is (6.5) with no bound: a target far ahead of its neighbours is driven to
    γ̇ < 0 (it runs back along its path). `monotone()` is the clamp γ̇ ≥ 0 — (2.16) with
    γ̇_min = 0 — and holds it at rest instead, flagged as saturated. The default is
    unbounded."""
    state = CoordinationState.initial([0.0])
    results = {}
    for name, law in (("default", CoordinationLaw(GAINS)),
                      ("unbounded", CoordinationLaw(GAINS, GammaLimits.unbounded())),
                      ("monotone", CoordinationLaw(GAINS, GammaLimits.monotone()))):
        s = state
        for _ in range(100):  # neighbours 3 s behind for 1 s
            s = law.step(s, 0.01, [3.0])
        results[name] = s
    assert results["default"].gamma_dot[0] == results["unbounded"].gamma_dot[0] < 0.0
    assert not results["unbounded"].saturated[0]
    assert results["monotone"].gamma_dot[0] == 0.0 and results["monotone"].saturated[0]
    with pytest.raises(ValueError, match="gamma_dot_min"):
        GammaLimits(-1.0, 2.0, 1.0)


def test_saturation_flags_only_when_a_bound_is_active():
    lim = GammaLimits(0.0, 2.0, 1.0)
    law = CoordinationLaw(GAINS, lim)
    state = CoordinationState.initial([0.0, 0.0])
    nxt = law.step(state, 0.01, [0.1, -10.0])
    assert not nxt.saturated[0] and nxt.saturated[1]
    assert nxt.gamma_ddot[1] == pytest.approx(1.0)


# --- consensus ----------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(
    n=st.integers(3, 8),
    seed=st.integers(0, 2**31 - 1),
    p_extra=st.floats(0.0, 0.5),
)
def test_connected_fixed_graph_reaches_consensus_at_the_predicted_value(n, seed, p_extra):
    """Any connected undirected graph coordinates; while γ̇ never touches its floor 0, the
    sum Σγ − nt is conserved up to the b-decay of Σ(γ̇ − 1), fixing the consensus value
    γ_i − t → (Σγ(0) + Σ(γ̇(0) − 1)(1 − b dt)/b)/n of the semi-implicit Euler scheme."""
    rng = np.random.default_rng(seed)
    extra = np.triu(rng.random((n, n)) < p_extra, 1)
    lap = laplacian(ring(n) | extra | extra.T)
    law = CoordinationLaw(GAINS)
    g0 = rng.uniform(-1.0, 1.0, n)
    gd0 = rng.uniform(0.5, 1.5, n)
    state = CoordinationState.initial(g0, gd0)
    dt, steps = 0.01, 4000
    ever_saturated = False
    for _ in range(steps):
        state = law.step(state, dt, lap @ state.gamma)
        ever_saturated |= bool(state.saturated.any())
    t = steps * dt
    assert coordination_error(state.gamma, state.gamma_dot) < 1e-3
    if not ever_saturated:
        b = GAINS.b
        expected = (g0.sum() + (gd0 - 1.0).sum() * (1.0 - b * dt) / b) / n
        np.testing.assert_allclose(state.gamma - t, expected, atol=1e-3)


def test_disagreement_matches_laplacian_row():
    rng = np.random.default_rng(3)
    xi = rng.normal(size=6)
    adj = rng.random((6, 6)) < 0.5
    np.fill_diagonal(adj, False)
    lap = laplacian(adj)
    for i in range(6):
        assert disagreement(xi[i], xi[adj[i]]) == pytest.approx((lap @ xi)[i])


# --- schedules and the absolute-time term ------------------------------------------


def _run(law, lap, state, offsets, seconds, dt=0.01, gamma_ref=None, t0=0.0, leader=None):
    for k in range(int(round(seconds / dt))):
        t = t0 + k * dt
        ref = gamma_ref(t) if gamma_ref else None
        state = law.step(state, dt, lap @ (state.gamma - offsets), 0.0, offsets, ref, leader)
    return state


def test_offsets_hold_a_schedule_and_can_change_on_line():
    """Sequential arrival: γ_i − γ_j → offset_i − offset_j; a new offset is re-acquired."""
    law = CoordinationLaw(GAINS)
    lap = laplacian(ring(4))
    offsets = np.array([0.0, -2.0, -4.0, -6.0])  # vehicle k runs 2k s behind vehicle 0
    state = _run(law, lap, CoordinationState.initial(np.zeros(4)), offsets, 20.0)
    np.testing.assert_allclose(state.gamma - state.gamma[0], offsets, atol=1e-3)
    np.testing.assert_allclose(state.gamma_dot, 1.0, atol=1e-3)
    offsets = np.array([0.0, -2.0, -1.0, -6.0])  # vehicle 2 is rescheduled in flight
    state = _run(law, lap, state, offsets, 25.0)
    np.testing.assert_allclose(
        state.gamma - state.gamma.mean(), offsets - offsets.mean(), atol=1e-3
    )


@pytest.mark.parametrize(
    ("graph", "leader", "gain"),
    [
        ("ring", np.ones(8), 1.0),  # every vehicle follows the commanded clock
        ("complete", np.eye(8)[0], 8.0),  # only vehicle 0 does: a virtual leader
    ],
)
def test_leader_term_pins_the_fleet_to_the_commanded_clock(graph, leader, gain):
    """With c > 0, every γ_i → γ_ref(t) = t; without it the fleet agrees on its own drift."""
    adj = ring(8) if graph == "ring" else ~np.eye(8, dtype=bool)
    lap = laplacian(adj)
    g0 = np.array([2.0, 0.0, 0.0, 3.0, 0.0, 1.0, 0.0, 1.5])
    offsets = np.zeros(8)
    free = _run(CoordinationLaw(GAINS), lap, CoordinationState.initial(g0), offsets, 40.0)
    assert coordination_error(free.gamma, free.gamma_dot) < 1e-3  # agreed among themselves
    assert np.all(free.gamma - 40.0 > 0.5)  # ... on a virtual time ahead of the clock
    pinned_gains = CoordinationGains(1.5, 3.6, 3.0, leader_gain=gain)
    pinned = _run(
        CoordinationLaw(pinned_gains),
        lap,
        CoordinationState.initial(g0),
        offsets,
        40.0,
        gamma_ref=lambda t: t,
        leader=leader * gain,
    )
    np.testing.assert_allclose(pinned.gamma, 40.0, atol=1e-2)
    np.testing.assert_allclose(pinned.gamma_dot, 1.0, atol=1e-3)


# --- the single-vehicle float path equals the vectorised one --------------------------

_LIMITS = st.sampled_from([
    GammaLimits.unbounded(),
    GammaLimits.monotone(),
    GammaLimits(0.3, 1.4, 0.8),
    GammaLimits(0.0, 1.0, 0.05),
])
_REAL = st.floats(-50.0, 50.0)


@settings(max_examples=300, deadline=None)
@given(limits=_LIMITS, gamma=_REAL, gamma_dot=st.floats(-3.0, 3.0), dt=st.floats(1e-4, 0.5),
       dis=_REAL, alpha=_REAL, offset=_REAL, gamma_ref=st.none() | _REAL,
       leader_gain=st.none() | st.floats(0.0, 5.0), c_default=st.floats(0.0, 2.0))
def test_step_one_equals_vectorised_step(limits, gamma, gamma_dot, dt, dis, alpha, offset,
                                         gamma_ref, leader_gain, c_default):
    """`CoordinationLaw.step_one` (floats) and `step` at n = 1 (arrays) agree to 1e-12 on
    random states, inputs and bounds, saturation flag included."""
    gamma_dot = min(max(gamma_dot, limits.gamma_dot_min), limits.gamma_dot_max)
    law = CoordinationLaw(CoordinationGains(a=1.5, b=3.6, delta=3.0, leader_gain=c_default),
                          limits)
    state = CoordinationState.initial([gamma], gamma_dot)
    ref = law.step(state, dt, [dis], [alpha], [offset], gamma_ref,
                   None if leader_gain is None else [leader_gain])
    one = law.step_one(gamma, gamma_dot, dt, dis, alpha, offset, gamma_ref, leader_gain)
    for name in ("gamma", "gamma_dot", "gamma_ddot"):
        want = float(getattr(ref, name)[0])
        assert getattr(one, name) == pytest.approx(want, rel=1e-12, abs=1e-12), name
    assert one.saturated == bool(ref.saturated[0])
    assert all(type(x) is float for x in one[:3])


@settings(max_examples=300, deadline=None)
@given(v=st.tuples(_REAL, _REAL, _REAL), e=st.tuples(_REAL, _REAL, _REAL),
       delta=st.floats(0.01, 10.0))
def test_alpha_bar_one_equals_alpha_bar(v, e, delta):
    """`alpha_bar_one` (floats) equals `alpha_bar` for one vehicle to 1e-12."""
    want = float(alpha_bar(np.array(v), np.array(e), delta)[0])
    assert alpha_bar_one(v, e, delta) == pytest.approx(want, rel=1e-12, abs=1e-12)
