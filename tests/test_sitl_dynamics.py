"""Physics of sitl_mock.dynamics against closed-form solutions of eq. 5.1 (NED/FRD)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sitl_mock.dynamics import G_MPS2, QuadrotorParams, QuadrotorSim, fit_delayed_lag
from sitl_mock.geo import EARTH_RADIUS_M, GeoOrigin

DT = 1.0 / 250.0


def _run(sim, seconds, omega, thrust):
    for _ in range(round(seconds / DT)):
        sim.step(DT, omega, thrust)


@pytest.mark.parametrize("factor", [0.0, 0.5, 1.0])
def test_hover_at_hover_thrust_keeps_altitude(factor):
    params = QuadrotorParams(thrust_model_factor=factor, hover_thrust_norm=0.4)
    sim = QuadrotorSim(1, params)
    sim.reset(0, (3.0, -2.0, -10.0), yaw_rad=1.0)
    _run(sim, 5.0, np.zeros(3), 0.4)
    s = sim.state(0)
    np.testing.assert_allclose(s.p_ned, [3.0, -2.0, -10.0], atol=1e-9)
    assert s.thrust_n == pytest.approx(params.mass_kg * G_MPS2)
    np.testing.assert_allclose(s.specific_force_frd, [0.0, 0.0, -G_MPS2], atol=1e-9)


def test_default_climb_matches_px4_figure_and_drag_solution():
    """Thrust 0.75 from the ground: ≈ 5 m/s after ≈ 3 s (as PX4 SITL with SIH was observed);
    v = a/k (1 − e^{−kt})."""
    p = QuadrotorParams()
    sim = QuadrotorSim(1, p)
    sim.reset(0)
    _run(sim, 3.0, np.zeros(3), 0.75)
    climb = -sim.state(0).v_ned[2]
    assert 4.5 < climb < 5.5
    k = p.linear_drag_n_s_per_m / p.mass_kg
    a = p.thrust_curve(0.75) / p.mass_kg - G_MPS2
    # thrust lag τ_T delays the response by about τ_T
    expected = a / k * (1.0 - math.exp(-k * (3.0 - p.thrust_time_constant_s)))
    assert climb == pytest.approx(expected, rel=0.01)


def test_free_fall_matches_g():
    sim = QuadrotorSim(1, QuadrotorParams(linear_drag_n_s_per_m=0.0), ideal_inner_loop=True)
    sim.reset(0, (0.0, 0.0, -100.0))
    _run(sim, 2.0, np.zeros(3), 0.0)
    s = sim.state(0)
    assert s.p_ned[2] == pytest.approx(-100.0 + 0.5 * G_MPS2 * 4.0, abs=1e-9)
    assert s.v_ned[2] == pytest.approx(2.0 * G_MPS2, abs=1e-9)
    np.testing.assert_allclose(s.specific_force_frd, 0.0, atol=1e-12)


def test_constant_rate_ideal_integrates_to_exponential():
    omega = np.array([0.3, -0.2, 0.5])
    sim = QuadrotorSim(1, ideal_inner_loop=True)
    sim.reset(0, (0.0, 0.0, -50.0))
    _run(sim, 1.5, omega, 0.5)
    expected = Rotation.from_rotvec(omega * 1.5).as_matrix()
    np.testing.assert_allclose(sim.state(0).R_ned_frd, expected, atol=1e-9)


@pytest.mark.parametrize("axis", [0, 2])
def test_constant_rate_first_order_loop_lags_by_tau(axis):
    """Roll/pitch and yaw have their own τ: a rate step integrates to t − τ (1 − e^{−t/τ})."""
    tau, tau_yaw = 0.05, 0.2
    sim = QuadrotorSim(1, QuadrotorParams(rate_time_constant_s=tau,
                                          yaw_rate_time_constant_s=tau_yaw,
                                          input_delay_s=0.0, yaw_input_delay_s=0.0))
    sim.reset(0, (0.0, 0.0, -50.0))
    omega = np.zeros(3)
    omega[axis] = 0.5
    _run(sim, 1.0, omega, 0.5)
    angle = Rotation.from_matrix(sim.state(0).R_ned_frd).as_rotvec()[axis]
    t = tau_yaw if axis == 2 else tau
    assert angle == pytest.approx(0.5 * (1.0 - t * (1.0 - math.exp(-1.0 / t))), abs=1e-6)


def test_rates_saturate_at_max_rate():
    sim = QuadrotorSim(1, ideal_inner_loop=True)
    sim.reset(0, (0.0, 0.0, -50.0))
    sim.step(DT, [100.0, -100.0, 100.0], 0.5)
    np.testing.assert_allclose(sim.state(0).omega_frd, np.multiply(QuadrotorParams().max_rate_frd,
                                                                    [1, -1, 1]))


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_attitude_stays_orthonormal(omega):
    sim = QuadrotorSim(1)
    sim.reset(0, (0.0, 0.0, -1e3))
    _run(sim, 2.0, omega, 0.5)
    R = sim.state(0).R_ned_frd
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-10)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_work_of_thrust_equals_energy_gain():
    """No drag, ideal loop: T·Δh = ΔKE + m g Δh for a vertical climb."""
    p = QuadrotorParams(linear_drag_n_s_per_m=0.0)
    sim = QuadrotorSim(1, p, ideal_inner_loop=True)
    sim.reset(0)
    _run(sim, 2.0, np.zeros(3), 0.7)
    s = sim.state(0)
    h = -s.p_ned[2]
    ke = 0.5 * p.mass_kg * float(s.v_ned @ s.v_ned)
    assert p.thrust_curve(0.7) * h == pytest.approx(ke + p.mass_kg * G_MPS2 * h, rel=1e-9)


def test_ground_contact_stops_sinking_and_lands_level():
    sim = QuadrotorSim(2)
    sim.reset(0)
    sim.reset(1, (0.0, 0.0, -5.0))
    _run(sim, 4.0, [0.0, 0.5, 0.0], 0.0)
    np.testing.assert_array_equal(sim.p_ned[:, 2], 0.0)
    np.testing.assert_array_equal(sim.v_ned, 0.0)
    assert sim.on_ground.all()
    np.testing.assert_allclose(sim.R_ned_frd[:, 2, 2], 1.0)
    np.testing.assert_allclose(sim.specific_force_frd()[:, 2], -G_MPS2)


def test_drift_converges_to_wind():
    wind = (2.0, -1.0, 0.0)
    sim = QuadrotorSim(1, QuadrotorParams(wind_ned=wind))
    sim.reset(0, (0.0, 0.0, -20.0))
    _run(sim, 10.0, np.zeros(3), 0.5)
    np.testing.assert_allclose(sim.state(0).v_ned, wind, atol=1e-3)


def test_gusts_are_deterministic_per_seed():
    p = QuadrotorParams(gust_std_mps=1.0, noise_p_m=0.1)

    def final(seed):
        sim = QuadrotorSim(2, p, seed=seed)
        for i in range(2):
            sim.reset(i, (0.0, 0.0, -20.0))
        _run(sim, 1.0, np.zeros(3), 0.5)
        return sim.p_ned.copy(), sim.observe(0).p_ned

    a, b, c = final(7), final(7), final(8)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])
    assert not np.allclose(a[0][0], a[0][1])  # vehicles get independent gusts


NO_DELAY = {"input_delay_s": 0.0, "yaw_input_delay_s": 0.0, "thrust_input_delay_s": 0.0}


@pytest.mark.parametrize(("field", "channels"), [("input_delay_s", [0, 1]),
                                                 ("yaw_input_delay_s", [2]),
                                                 ("thrust_input_delay_s", [3])])
def test_input_delay_holds_commands_back(field, channels):
    """Each delay holds back its own commands only (channels roll, pitch, yaw, thrust)."""
    delay = 0.1
    sim = QuadrotorSim(2, [QuadrotorParams(**{**NO_DELAY, field: delay}),
                           QuadrotorParams(**NO_DELAY)])
    for i in range(2):
        sim.reset(i, (0.0, 0.0, -20.0))
    omega = np.array([0.3, 0.3, 0.3])
    thrust = 0.8   # from hover (0.5)

    def response():
        return np.column_stack([sim.omega_frd, sim.thrust_n - G_MPS2])

    _run(sim, delay - DT, omega, thrust)
    held = np.isin(np.arange(4), channels)
    assert np.all(response()[0, held] == 0.0) and np.all(response()[1] > 0.0)
    assert np.all(response()[0, ~held] > 0.0)
    _run(sim, 2 * DT, omega, thrust)
    assert np.all(response()[0] > 0.0)


PX4_STEP_RESPONSE = {
    "roll": ((0.028, 0.044), (0.040, 0.060)),
    "pitch": ((0.032, 0.036), (0.045, 0.055)),
    "yaw": ((0.120, 0.128), (0.315, 0.330)),
    "thrust": ((0.0, 0.012), (0.020, 0.040)),
}
"""PX4 SITL's inner loop as bench/step_px4_rates.py measured it (commit 752ecd3d, SIH
quadrotor, default parameters; 4 flights, 3 with ± 1 rad/s and 1 with ± 0.3 rad/s rate
doublets; yaw and thrust from the last 3): ranges over the flights of the fitted delay d and
time constant τ (s) of ω = lag_τ(ω_sp(t − d)) from SET_ATTITUDE_TARGET body rates to
ATTITUDE, and of thrust to HIGHRES_IMU's z specific force."""


def test_default_inner_loop_has_px4s_measured_step_response():
    """The default mock's rate and thrust doublets, fitted as the bench fits PX4's, land in
    PX4's measured ranges (one physics step, 4 ms, of slack on d; 5 ms on τ)."""
    sim = QuadrotorSim(1)
    sim.reset(0, (0.0, 0.0, -50.0))
    hover = sim.params(0).hover_thrust_norm
    k = round(0.3 / DT)
    doublet = np.concatenate([np.zeros(k), np.ones(k), -np.ones(k), np.zeros(4 * k)])
    u = np.zeros((doublet.size, 4))
    y = np.zeros((doublet.size, 4))
    for channel in range(4):
        sim.reset(0, (0.0, 0.0, -50.0))
        for j, x in enumerate(doublet):
            cmd = np.zeros(4)
            cmd[channel] = x
            cmd[3] = hover + 0.08 * x if channel == 3 else hover
            sim.step(DT, cmd[:3], cmd[3])
            u[j, channel] = cmd[channel]
            y[j, channel] = (sim.specific_force_frd()[0, 2] if channel == 3
                             else sim.omega_frd[0, channel])
    for channel, axis in enumerate(("roll", "pitch", "yaw", "thrust")):
        d, tau, gain, _ = fit_delayed_lag(DT, u[:, channel], y[:, channel])
        (d_lo, d_hi), (tau_lo, tau_hi) = PX4_STEP_RESPONSE[axis]
        assert d_lo - DT <= d <= d_hi + DT, (axis, d)
        assert tau_lo - 0.005 <= tau <= tau_hi + 0.005, (axis, tau)
        if axis != "thrust":
            assert gain == pytest.approx(1.0, abs=0.02)


def test_substeps_of_long_step_equal_fixed_steps():
    a, b = QuadrotorSim(1), QuadrotorSim(1)
    for sim in (a, b):
        sim.reset(0, (0.0, 0.0, -10.0))
    a.step(0.02, [0.1, 0.2, 0.3], 0.6)
    _run(b, 0.02, [0.1, 0.2, 0.3], 0.6)
    np.testing.assert_allclose(a.p_ned, b.p_ned, atol=1e-12)
    assert a.t_s == pytest.approx(0.02)


@pytest.mark.parametrize(
    ("omega", "thrust", "word"),
    [([np.nan, 0, 0], 0.5, "omega_sp_frd"), ([0, 0, 0], np.inf, "thrust_norm"),
     ([0, 0], 0.5, "omega_sp_frd"), ([0, 0, 0], [0.5, 0.5, 0.5], "thrust_norm")],
)
def test_bad_commands_raise_naming_argument(omega, thrust, word):
    sim = QuadrotorSim(2)
    with pytest.raises(ValueError, match=word):
        sim.step(DT, omega, thrust)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [({"mass_kg": 0.0}, "mass_kg"), ({"hover_thrust_norm": 1.2}, "hover_thrust_norm"),
     ({"wind_ned": (0, 0)}, "wind_ned"), ({"noise_p_m": -1.0}, "noise_p_m")],
)
def test_bad_params_raise_naming_field(kwargs, word):
    with pytest.raises(ValueError, match=word):
        QuadrotorParams(**kwargs)


def test_bad_sim_arguments():
    with pytest.raises(ValueError, match="dt_max_s"):
        QuadrotorSim(1, dt_max_s=0.01)
    with pytest.raises(ValueError, match="p_ned"):
        QuadrotorSim(1).reset(0, (0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="vehicle index"):
        QuadrotorSim(1).state(1)


@settings(max_examples=50, deadline=None)
@given(st.floats(-80.0, 80.0), st.floats(-179.0, 179.0),
       st.lists(st.floats(-5e4, 5e4), min_size=3, max_size=3))
def test_geo_round_trip(lat0, lon0, p_ned):
    origin = GeoOrigin(lat0, lon0, 488.0)
    lat, lon, alt = origin.to_geodetic(p_ned)
    np.testing.assert_allclose(origin.to_ned(lat, lon, alt), p_ned, atol=1e-5)


def test_geo_north_distance_is_arc_length():
    origin = GeoOrigin(47.397742, 8.545594, 488.0)
    p = origin.to_ned(47.397742 + 0.01, 8.545594, 500.0)
    np.testing.assert_allclose(p, [math.radians(0.01) * EARTH_RADIUS_M, 0.0, -12.0], atol=1e-6)
