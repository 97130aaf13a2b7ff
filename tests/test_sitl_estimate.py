"""The mock's EKF2-like estimate error (sitl_mock.estimate): its statistics are the
parameters' (σ, correlation time τ of a first-order Gauss–Markov process), it is
deterministic per seed and vehicle, and IDEAL reports the truth exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_mock.estimate import (
    IDEAL,
    PX4_LIKE,
    EstimateError,
    EstimateErrorParams,
    fit_gauss_markov,
)

PARAMS = EstimateErrorParams(sigma_p_xy_m=0.05, tau_p_xy_s=2.0, sigma_p_z_m=0.02,
                             tau_p_z_s=0.5, sigma_v_xy_mps=0.1, tau_v_xy_s=0.3,
                             sigma_v_z_mps=0.03, tau_v_z_s=1.0, sigma_tilt_rad=0.02,
                             tau_tilt_s=4.0, sigma_yaw_rad=0.01, tau_yaw_s=1.5)


def record(params, dt_s, duration_s, n=1, seed=0):
    model = EstimateError(n, params, seed=seed)
    out = np.empty((round(duration_s / dt_s), n, 9))
    for k in range(out.shape[0]):
        model.step(dt_s)
        out[k] = model.e
    return out


@pytest.mark.parametrize("dt_s", [1 / 100, 1 / 25])
def test_sigma_and_correlation_time_are_the_parameters(dt_s):
    # 4 vehicles × 2000 s: each component spans ≥ 500 correlation times, so the sample σ
    # is within ≈ sqrt(τ/T) ≈ 4.5 % (1σ) and the 1/e crossing of the ACF within ≈ 10 %
    # of τ; 20 % and 25 % are > 3 standard errors of the pooled estimate.
    e = record(PARAMS, dt_s, 2000.0, n=4, seed=3)[:, :, :]
    sigma, tau = PARAMS.sigma_tau()
    for j in range(9):
        fits = [fit_gauss_markov(dt_s, e[:, i, j]) for i in range(4)]
        s = math.sqrt(np.mean([f[0] ** 2 for f in fits]))
        t = float(np.mean([f[1] for f in fits]))
        assert s == pytest.approx(sigma[j], rel=0.1), j
        assert t == pytest.approx(tau[j], rel=0.2), j


def test_components_are_independent():
    e = record(PARAMS, 0.02, 1000.0, n=2, seed=1)
    flat = e.reshape(e.shape[0], -1)
    corr = np.corrcoef(flat.T)
    off = corr[~np.eye(corr.shape[0], dtype=bool)]
    # 1000 s / τ ≤ 4 s: ≥ 250 independent samples, |r| < 4 / sqrt(250) ≈ 0.25
    assert np.abs(off).max() < 0.25


def test_estimate_is_truth_plus_error_and_ideal_is_exact():
    rng = np.random.default_rng(0)
    p, v = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    R = np.repeat(np.eye(3)[None], 3, axis=0)
    ideal = EstimateError(3, IDEAL)
    ideal.step(0.1)
    p_hat, v_hat, R_hat = ideal.apply(p, v, R)
    assert np.array_equal(p_hat, p) and np.array_equal(v_hat, v) and np.array_equal(R_hat, R)
    model = EstimateError(3, PARAMS)
    model.step(0.1)
    p_hat, v_hat, R_hat = model.apply(p, v, R)
    np.testing.assert_allclose(p_hat - p, model.p_ned)
    np.testing.assert_allclose(v_hat - v, model.v_ned)
    # R̂ = R exp(δ^): the angle of RᵀR̂ is |δ|
    angle = np.arccos((np.trace(R_hat, axis1=1, axis2=2) - 1.0) / 2.0)
    np.testing.assert_allclose(angle, np.linalg.norm(model.delta_frd, axis=1), atol=1e-9)


def test_deterministic_per_seed_and_vehicle():
    a = record(PARAMS, 0.02, 10.0, n=2, seed=5)
    b = record(PARAMS, 0.02, 10.0, n=4, seed=5)
    c = record(PARAMS, 0.02, 10.0, n=2, seed=6)
    np.testing.assert_array_equal(a, b[:, :2])   # a vehicle's error does not depend on n
    assert not np.allclose(a, c)
    assert not np.allclose(a[:, 0], a[:, 1])


def test_px4_like_is_noisy_and_ideal_is_not():
    assert IDEAL.ideal and not PX4_LIKE.ideal


@pytest.mark.parametrize("field", ["sigma_p_xy_m", "tau_v_z_s"])
def test_bad_parameters_name_the_field(field):
    with pytest.raises(ValueError, match=field):
        EstimateErrorParams(**{field: -1.0})
    with pytest.raises(ValueError, match=field):
        EstimateErrorParams(**{field: math.nan})


def test_fit_rejects_a_record_shorter_than_its_correlation():
    with pytest.raises(ValueError, match="1/e"):
        fit_gauss_markov(0.01, np.linspace(0.0, 1.0, 100))
