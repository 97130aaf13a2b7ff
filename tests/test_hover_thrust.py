"""The hover thrust estimator (`offboard.hover_thrust`, PX4's zero-order hover thrust EKF):
it converges to a known hover thrust from noisy accelerations, rejects non-finite and
out-of-range samples without a trace, holds its estimate when not airborne, stays in its
bounds and recovers from a step in the hover thrust (PX4's recovery logic); and the
thrust-curve helpers it is used with invert each other."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from offboard.controller_config import G_MPS2, ControllerConfig
from offboard.hover_thrust import HoverThrustEstimator, HoverThrustParams

DT_S = 0.02  # a 50 Hz velocity stream


def _fly(est: HoverThrustEstimator, true_hover: float, seconds: float, rng, *,
         accel_std: float = 1.5, airborne: bool = True) -> None:
    """Feed `seconds` of samples: thrust around the true hover (± 10 %), the acceleration
    it gives, a_up = g x / x_h − g, plus white noise of `accel_std` m/s²."""
    for _ in range(round(seconds / DT_S)):
        thrust_up = true_hover * (1.0 + 0.1 * rng.standard_normal())
        a_up = G_MPS2 * thrust_up / true_hover - G_MPS2 + accel_std * rng.standard_normal()
        est.update(DT_S, a_up, thrust_up, 0.3 * rng.standard_normal(), 1.0, airborne)


@pytest.mark.parametrize("true_hover", [0.35, 0.49, 0.62])
@pytest.mark.parametrize("seed", [0, 1])
def test_converges_to_a_known_hover_thrust_under_noise(true_hover, seed):
    rng = np.random.default_rng(seed)
    est = HoverThrustEstimator(0.5)
    _fly(est, true_hover, 20.0, rng)
    assert est.valid
    assert est.hover_thrust == pytest.approx(true_hover, abs=0.004)
    # The learnt measurement noise is the injected one (R of 1.5² m²/s⁴, within 40 %).
    assert est.accel_noise_var == pytest.approx(1.5 ** 2, rel=0.4)
    assert math.sqrt(est.variance) < 0.004


def test_noise_free_samples_give_the_hover_thrust_exactly():
    est = HoverThrustEstimator(0.5)
    for k in range(500):
        thrust_up = 0.45 + 0.03 * math.sin(0.05 * k)
        est.update(DT_S, G_MPS2 * thrust_up / 0.47 - G_MPS2, thrust_up, 0.0, 0.0, True)
    assert est.hover_thrust == pytest.approx(0.47, abs=1e-4)


def test_not_valid_until_it_has_converged_for_the_hold_time():
    """PX4's validity: variance under HTE's 0.001 for 2 s of fused samples."""
    est = HoverThrustEstimator(0.5)
    rng = np.random.default_rng(3)
    assert not est.valid
    t_valid = None
    for k in range(round(5.0 / DT_S)):
        _fly(est, 0.49, DT_S, rng)
        if est.valid and t_valid is None:
            t_valid = (k + 1) * DT_S
    assert t_valid is not None and t_valid >= est.params.valid_hold_s


def _snapshot(est: HoverThrustEstimator) -> tuple:
    return (est.hover_thrust, est.variance, est.accel_noise_var, est.fused,
            est._residual_lpf, est._signed_ratio_lpf)


@pytest.mark.parametrize("sample", [
    (DT_S, math.nan, 0.5, 0.0, 0.0), (DT_S, 0.0, math.nan, 0.0, 0.0),
    (DT_S, 0.0, 0.5, math.nan, 0.0), (DT_S, 0.0, 0.5, 0.0, math.inf),
    (math.nan, 0.0, 0.5, 0.0, 0.0), (0.0, 0.0, 0.5, 0.0, 0.0), (1.5, 0.0, 0.5, 0.0, 0.0),
    (DT_S, 0.0, 0.0, 0.0, 0.0), (DT_S, 0.0, -0.2, 0.0, 0.0)])
def test_rejects_non_finite_and_out_of_range_samples(sample):
    est = HoverThrustEstimator(0.5)
    _fly(est, 0.45, 3.0, np.random.default_rng(0))
    before = _snapshot(est)
    assert est.update(*sample, True) is False
    assert _snapshot(est) == before and est.rejected == 1


def test_holds_its_estimate_when_not_airborne():
    rng = np.random.default_rng(1)
    est = HoverThrustEstimator(0.5)
    _fly(est, 0.46, 10.0, rng)
    assert est.valid
    before = _snapshot(est)
    # On the ground the thrust does not lift the vehicle: a_up = 0 at any thrust would read
    # as a hover thrust far above the truth if it were fused.
    for _ in range(200):
        assert est.update(DT_S, 0.0, 0.3, 0.0, 0.0, False) is False
    assert _snapshot(est) == before
    assert not est.valid  # no longer valid, but kept: the next flight starts from it
    _fly(est, 0.46, 0.1, rng)
    assert est.hover_thrust == pytest.approx(0.46, abs=0.004)


def test_reset_returns_to_the_prior():
    est = HoverThrustEstimator(0.5)
    _fly(est, 0.4, 10.0, np.random.default_rng(2))
    est.reset()
    assert (est.hover_thrust, est.variance, est.valid) == (0.5, 0.1 ** 2, False)


def test_stays_within_its_bounds():
    params = HoverThrustParams(min_hover=0.3, max_hover=0.7)
    est = HoverThrustEstimator(0.5, params)
    rng = np.random.default_rng(4)
    _fly(est, 0.8, 30.0, rng)
    assert est.hover_thrust == 0.7
    _fly(est, 0.15, 30.0, rng)
    assert est.hover_thrust == 0.3


def test_recovers_from_a_step_in_the_hover_thrust():
    """A payload picked up: the innovations leave the gate, the filter's variance is bumped
    (PX4's recovery) and it converges to the new hover thrust."""
    rng = np.random.default_rng(5)
    est = HoverThrustEstimator(0.5)
    _fly(est, 0.45, 15.0, rng)
    assert est.hover_thrust == pytest.approx(0.45, abs=0.004)
    _fly(est, 0.6, 15.0, rng)
    assert est.hover_thrust == pytest.approx(0.6, abs=0.01)


def test_fast_vertical_motion_weighs_less():
    """Above HTE_VZ_THR the measurement noise is scaled up (PX4: drag, prop wash): the same
    biased sample moves the estimate less."""
    slow, fast = HoverThrustEstimator(0.5), HoverThrustEstimator(0.5)
    for est, v_up in ((slow, 0.5), (fast, 5.0)):
        est.update(DT_S, 0.5, 0.5, v_up, 0.0, True)
    assert 0.5 - fast.hover_thrust < 0.5 * (0.5 - slow.hover_thrust)


def test_params_are_validated():
    with pytest.raises(ValueError):
        HoverThrustParams(min_hover=0.6, max_hover=0.4)
    with pytest.raises(ValueError):
        HoverThrustParams(gate=math.nan)
    with pytest.raises(ValueError):
        HoverThrustEstimator(0.95)


@given(u=st.floats(0.0, 1.0), a=st.floats(0.0, 1.0))
def test_thrust_fraction_and_its_inverse_round_trip(u, a):
    c = ControllerConfig(mass_kg=1.0, thrust_model_factor=a)
    assert c.thrust_norm_from_fraction(c.thrust_fraction(u)) == pytest.approx(u, abs=1e-9)
    assert c.thrust_norm_from_n(c.max_thrust_n * c.thrust_fraction(u)) == pytest.approx(
        u, abs=1e-9)
