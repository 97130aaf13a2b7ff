"""VT tracking law (offboard.control, offboard.yaw): algebra, derivatives, limits, guards."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from offboard import frames
from offboard.control import (
    AttitudePredictor,
    ConsistentVelocity,
    ControllerConfig,
    RateThrustCommand,
    TargetState,
    VehicleState,
    VirtualTarget,
    VTController,
)
from offboard.yaw import FaceVelocity, FixedHeading, HoldHeading, PointAt
from planner.bernstein import Bernstein
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

E3 = np.array([0.0, 0.0, 1.0])
BIG_RATES = (1e6, 1e6, 1e6)


def vee(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def state(p=(0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0), R=None, w=(0.0, 0.0, 0.0), t=0.0):
    return VehicleState(np.array(p, float), np.array(v, float),
                        np.eye(3) if R is None else np.asarray(R, float), np.array(w, float), t)


def random_curve(rng, N=7, t0=0.0, tf=6.0, scale=3.0):
    return Bernstein(scale * rng.standard_normal((3, N + 1)), t0, tf)


# --------------------------------------------------------------------------- virtual target
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_virtual_target_chain_rule_matches_finite_differences(seed):
    """(2.13)/(2.14): the target's v, a, j are the t-derivatives of p_d(γ(t))."""
    rng = np.random.default_rng(seed)
    vt = VirtualTarget([random_curve(rng)])
    # γ(t) = 0.8 t + 0.3 sin(1.3 t): smooth, monotone, with all derivatives non-zero.
    def gam(t):
        return (0.8 * t + 0.3 * math.sin(1.3 * t), 0.8 + 0.39 * math.cos(1.3 * t),
                -0.507 * math.sin(1.3 * t), -0.6591 * math.cos(1.3 * t))
    h = 1e-3
    for t in (0.7, 2.0, 4.1):
        target = vt.at(*gam(t))
        p = [vt.at(gam(t + k * h)[0]).p_enu for k in (-2, -1, 0, 1, 2)]
        v_fd = (p[3] - p[1]) / (2 * h)
        a_fd = (p[3] - 2 * p[2] + p[1]) / h**2
        j_fd = (p[4] - 2 * p[3] + 2 * p[1] - p[0]) / (2 * h**3)
        np.testing.assert_allclose(target.p_enu, p[2], atol=1e-12)
        np.testing.assert_allclose(target.v_enu, v_fd, atol=1e-5)
        np.testing.assert_allclose(target.a_enu, a_fd, atol=1e-3)
        np.testing.assert_allclose(target.j_enu, j_fd, atol=5e-2)


def test_virtual_target_joined_segments_and_rest_outside():
    rng = np.random.default_rng(3)
    full = random_curve(rng, N=6, t0=0.0, tf=4.0)
    left, right = full.split(1.5)
    vt = VirtualTarget([left, right])
    for g in (0.3, 1.4999, 1.5, 1.5001, 3.9):
        a, b = vt.at(g, 1.2, 0.1), VirtualTarget([full]).at(g, 1.2, 0.1)
        for name in ("p_enu", "v_enu", "a_enu", "j_enu"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-8)
    before, after = vt.at(-1.0), vt.at(10.0)
    np.testing.assert_allclose(before.p_enu, full(0.0))
    np.testing.assert_allclose(after.p_enu, full(4.0))
    for s in (before, after):
        assert not s.v_enu.any() and not s.a_enu.any() and not s.j_enu.any()


def test_virtual_target_low_degree_has_zero_high_derivatives():
    line = Bernstein(np.array([[0.0, 2.0], [0.0, 0.0], [1.0, 1.0]]), 0.0, 2.0)
    s = VirtualTarget([line]).at(1.0, 2.0)
    np.testing.assert_allclose(s.v_enu, [2.0, 0.0, 0.0])
    assert not s.a_enu.any() and not s.j_enu.any()


@pytest.mark.parametrize(
    ("segments", "needle"),
    [
        ([], "at least one"),
        ([Bernstein(np.zeros((2, 3)), 0, 1)], r"segments\[0\]"),
        ([Bernstein(np.zeros((3, 3)), 0, 1), Bernstein(np.zeros((3, 3)), 1.5, 2)],
         r"segments\[1\]\.t0"),
    ],
)
def test_virtual_target_rejects_bad_segments(segments, needle):
    with pytest.raises(ValueError, match=needle):
        VirtualTarget(segments)


def test_virtual_target_rejects_non_finite_gamma():
    vt = VirtualTarget([Bernstein(np.zeros((3, 3)), 0, 1)])
    with pytest.raises(ValueError, match="gamma"):
        vt.at(float("nan"))


# --------------------------------------------------------------------------- the law
def test_hover_at_target_commands_hover():
    c = ControllerConfig(mass_kg=1.7, hover_thrust_norm=0.42)
    cmd = VTController(c, FixedHeading(0.0)).step(state(), TargetState.hover([0.0, 0.0, 1.0]))
    assert isinstance(cmd, RateThrustCommand) and not cmd.hold
    assert cmd.thrust_n == pytest.approx(1.7 * c.g_mps2)
    assert cmd.thrust_norm == pytest.approx(0.42)
    np.testing.assert_allclose(cmd.omega_flu, 0.0, atol=1e-12)
    np.testing.assert_allclose(cmd.R_enu_flu_c, np.eye(3), atol=1e-12)
    assert cmd.errors.psi_R == pytest.approx(0.0, abs=1e-12)


def test_feedforward_on_a_perfectly_tracked_accelerating_target():
    """Zero errors and R = R_c: thrust m‖g e3 + p̈_d‖ (5.11), b̂3D ∥ g e3 + p̈_d (5.5)."""
    c = ControllerConfig(mass_kg=1.2, max_rate_flu=BIG_RATES)
    ctl = VTController(c, FixedHeading(0.4))
    a = np.array([1.0, -0.5, 0.7])
    target = TargetState(np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.2, 0.0]), a, np.zeros(3))
    s0 = state(p=target.p_enu, v=target.v_enu)
    R_c = ctl.step(s0, target).R_enu_flu_c
    cmd = ctl.step(state(p=target.p_enu, v=target.v_enu, R=R_c), target)
    f = c.g_mps2 * E3 + a
    assert cmd.thrust_n == pytest.approx(1.2 * np.linalg.norm(f))
    np.testing.assert_allclose(cmd.R_enu_flu_c[:, 2], f / np.linalg.norm(f), atol=1e-12)
    np.testing.assert_allclose(cmd.R_enu_flu_c.T @ cmd.R_enu_flu_c, np.eye(3), atol=1e-12)
    assert np.linalg.det(cmd.R_enu_flu_c) == pytest.approx(1.0)
    # heading: b̂1D is b̂1r projected on the plane normal to b̂3D (b̂2D ⟂ b̂1r)
    b1r = np.array([math.cos(0.4), math.sin(0.4), 0.0])
    b1, b2, b3 = cmd.R_enu_flu_c.T
    assert b2 @ b1r == pytest.approx(0.0, abs=1e-12) and b1 @ b1r > 0.0
    np.testing.assert_allclose(b1, (b1r - (b1r @ b3) * b3) / np.linalg.norm(b1r - (b1r @ b3) * b3))
    # zero jerk, constant heading and zero errors → constant R_c → zero rates
    np.testing.assert_allclose(cmd.omega_flu, 0.0, atol=1e-12)


def policies():
    return [
        FixedHeading(-2.0),
        FaceVelocity(),
        PointAt.constant_velocity([5.0, -3.0, 0.0], [0.4, 0.4, 0.0]),
    ]


def omega_d_by_differences(ctl, p, v, R, t, target_at, h=1e-4):
    """(R_cᵀ Ṙ_c)^∨ by Richardson-extrapolated central differences of R_c along a motion
    consistent with the model m v̇ = −m g e3 + T R e3 − k_d v (R held: F and b̂1r do not
    depend on it, Ṙ does not enter ω_D)."""
    c = ctl.config
    cmd = ctl.step(state(p, v, R=R, t=t), target_at(0.0))
    v_dot = (cmd.thrust_n * R[:, 2] - c.drag_n_s_per_m * v) / c.mass_kg - c.g_mps2 * E3

    def central(h):
        R_pm = []
        for k in (1.0, -1.0):
            s = state(p + k * h * v + 0.5 * h * h * v_dot, v + k * h * v_dot, R=R, t=t + k * h)
            R_pm.append(ctl.step(s, target_at(k * h)).R_enu_flu_c)
        return vee(cmd.R_enu_flu_c.T @ (R_pm[0] - R_pm[1]) / (2 * h))

    # Richardson: the central difference errs by O(h²), which at a 42 rad/s yaw rate is
    # 1.5e-3 rad/s at h = 1e-4; combining h and h/2 leaves O(h⁴).
    return (4.0 * central(h / 2) - central(h)) / 3.0


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0, 1, 2]), st.floats(0.05, 4.0),
       st.sampled_from([0.0, 0.9]), st.sampled_from(["printed", "saturated"]))
def test_omega_d_is_the_derivative_of_R_c(seed, policy_index, err_scale, drag, law):
    """ω_D from the jerk and the model (5.12) equals (R_cᵀ Ṙ_c)^∨ by central differences of R_c
    — for every heading policy, both forms of (5.5) (for the saturated one inside and outside
    its saturation balls), with and without drag compensation. The rotors are sized (hover at
    20 % thrust) so that the printed law's thrust is not clamped at these errors."""
    rng = np.random.default_rng(seed)
    c = ControllerConfig(mass_kg=1.3, hover_thrust_norm=0.2, max_rate_flu=BIG_RATES,
                         drag_n_s_per_m=drag, law=law)
    ctl = VTController(c, policies()[policy_index])
    vt = VirtualTarget([random_curve(rng, scale=1.0)])
    t = float(rng.uniform(1.0, 5.0))

    def target_at(dt):  # γ(t + dt) = t + 1.1 dt + 0.1 dt² − dt³/60 and its derivatives
        return vt.at(t + 1.1 * dt + 0.1 * dt**2 - dt**3 / 60, 1.1 + 0.2 * dt - dt**2 / 20,
                     0.2 - dt / 10, -0.1)

    target = target_at(0.0)
    p = target.p_enu + err_scale * rng.standard_normal(3)
    v = target.v_enu + err_scale * rng.standard_normal(3)
    R_c = ctl.step(state(p, v, t=t), target).R_enu_flu_c
    cmd = ctl.step(state(p, v, R=R_c, t=t), target)       # R = R_c ⇒ ω_c = ω_D
    np.testing.assert_allclose(cmd.R_enu_flu_c, R_c, atol=1e-12)
    assert cmd.errors.psi_R == pytest.approx(0.0, abs=1e-12)
    assert 0.0 < cmd.thrust_n <= c.max_thrust_n  # the printed law may reach the rotors' limit
    omega_fd = omega_d_by_differences(ctl, p, v, R_c, t, target_at)
    np.testing.assert_allclose(cmd.omega_flu, omega_fd, atol=1e-5 * (1 + np.abs(omega_fd).max()))


@pytest.mark.parametrize("kR", [5.0, 10.0], ids=["printed-5.12", "B.3.4-reading"])
@pytest.mark.parametrize("slow_yaw", [False, True], ids=["one-kR", "slow-yaw"])
@pytest.mark.parametrize("rotvec", [(0.3, -0.2, 0.5), (1.2, 0.4, -2.0), (0.0, 0.0, 3.0)])
def test_commanded_rates_decrease_the_attitude_error(rotvec, kR, slow_yaw):
    """Ψ̇ = e_R̃ · (ω − R̃ᵀ ω_D) (5.9) = −e_R̃ᵀ K_R e_R̃ for the commanded ω of (5.12) as
    printed, K_R = diag(k_R, k_R, k_R,yaw): −k_R ‖e_R̃‖² with the thesis's one gain, the rate
    (B.23)/(B.24) use. The proof of Lemma 3 (B.3.4) substitutes −2 k_R e_R̃ instead: that
    reading is the printed law with k_R doubled, so kR = 10 flies it for the thesis's
    k_R = 5, and its Ψ̇ is −2·5 ‖e_R̃‖²."""
    c = ControllerConfig(mass_kg=1.0, max_rate_flu=BIG_RATES, kR=kR,
                         kR_yaw=1.4 if slow_yaw else kR)
    ctl = VTController(c, PointAt.constant_velocity([4.0, 1.0, 0.0], [0.4, 0.4, 0.0]))
    R = Rotation.from_rotvec(rotvec).as_matrix()
    p, v = np.array([0.2, -0.1, 1.3]), np.array([0.3, 0.2, -0.1])
    p0, v0 = np.array([0.0, 0.0, 1.0]), np.array([0.5, 0.0, 0.0])
    a0, j0 = np.array([0.0, 0.3, 0.0]), np.array([0.1, 0.0, 0.0])

    def target_at(dt):  # a target with constant jerk
        return TargetState(p0 + dt * v0 + dt**2 / 2 * a0 + dt**3 / 6 * j0,
                           v0 + dt * a0 + dt**2 / 2 * j0, a0 + dt * j0, j0)

    cmd = ctl.step(state(p, v, R=R), target_at(0.0))
    R_t = cmd.R_enu_flu_c.T @ R
    e_R = 0.5 * vee(R_t - R_t.T)
    np.testing.assert_allclose(cmd.errors.e_R, e_R, atol=1e-12)
    assert cmd.errors.psi_R == pytest.approx(0.5 * np.trace(np.eye(3) - R_t))
    assert e_R @ e_R == pytest.approx(cmd.errors.psi_R * (2 - cmd.errors.psi_R))
    omega_d = omega_d_by_differences(ctl, p, v, R, 0.0, target_at)
    psi_dot = e_R @ (cmd.omega_flu - R_t.T @ omega_d)
    K = np.diag([c.kR, c.kR, c.kR_yaw])
    assert psi_dot == pytest.approx(-e_R @ K @ e_R, rel=1e-5, abs=1e-9)
    assert psi_dot <= -min(c.kR, c.kR_yaw) * (e_R @ e_R) * (1 - 1e-4)  # Ψ̇ ≤ −k_min ‖e‖²


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-1e4, 1e4)] * 3), st.tuples(*[st.floats(-1e3, 1e3)] * 3),
       st.floats(0.0, 1.0), st.floats(0.0, 2 * math.pi), st.floats(0.0, math.pi))
def test_saturated_law_thrust_vector_points_up_for_any_error(e_p, e_v, a_frac, az, el):
    """The saturated variant: with ‖p̈_d‖ ≤ g − k_p s_p − k_v s_v the desired thrust axis has
    b̂3D·e3 > 0 for every error (its version of Lemma 1)."""
    c = ControllerConfig(mass_kg=2.0, law="saturated")
    a = a_frac * c.accel_margin_mps2 * np.array(
        [math.sin(el) * math.cos(az), math.sin(el) * math.sin(az), math.cos(el)])
    target = TargetState(np.zeros(3), np.zeros(3), a * 0.999, np.zeros(3))
    cmd = VTController(c).step(state(p=e_p, v=e_v), target)    # level vehicle, R = I
    assert not cmd.hold
    assert cmd.R_enu_flu_c[2, 2] > 0.0
    # F·e3 ≥ m (g − ‖p̈_d‖ − k_p s_p − k_v s_v), and with R = I the thrust (5.11) is F·e3
    lower = c.mass_kg * (c.g_mps2 - np.linalg.norm(target.a_enu) - c.kp * c.s_p - c.kv * c.s_v)
    assert cmd.thrust_n >= min(lower, c.max_thrust_n) - 1e-9


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-50.0, 50.0)] * 3), st.floats(0.0, 0.999),
       st.floats(0.0, 2 * math.pi), st.floats(0.0, math.pi), st.floats(0.5, 3.0))
def test_printed_law_lemma1_sign_terms_act_only_where_the_thrust_vector_vanishes(
        e_p, a_frac, az, el, mass):
    """(5.5) as printed: e_v is chosen so that F₀ = k_p e_p + k_v e_v + m g e3 + m p̈_d = 0
    (k_p = m kp, k_v = m kv). Then s_p = sign(e_p·e3), s_v = sign(e_v·e3) switch on and
    (Appendix B.3.1, ‖p̈_d‖ < g) F = s_p e_p + s_v e_v has F·e3 = |e_p·e3| + |e_v·e3| > 0: the
    frame is defined and no hold is needed. A nudge of e_v off that point switches them off:
    b̂3D is then F₀/‖F₀‖ exactly."""
    c = ControllerConfig(mass_kg=mass, hover_thrust_norm=0.05, max_rate_flu=BIG_RATES)
    e_p = np.array(e_p)
    a = a_frac * c.g_mps2 * np.array(
        [math.sin(el) * math.cos(az), math.sin(el) * math.sin(az), math.cos(el)])
    e_v = -(c.kp_n_per_m * e_p + c.mass_kg * (c.g_mps2 * E3 + a)) / c.kv_n_s_per_m
    target = TargetState(np.zeros(3), np.zeros(3), a, np.zeros(3))
    ctl = VTController(c, FixedHeading(0.0))
    cmd = ctl.step(state(p=-e_p, v=-e_v), target)            # e_p = p_d − p with p_d = 0
    assert not cmd.hold, ctl.last_error
    F = np.sign(e_p[2]) * e_p + np.sign(e_v[2]) * e_v
    assert F[2] == pytest.approx(abs(e_p[2]) + abs(e_v[2])) and F[2] > 0.0
    np.testing.assert_allclose(cmd.R_enu_flu_c[:, 2], F / np.linalg.norm(F), atol=1e-9)
    nudge = e_v + np.array([0.0, 0.0, 1e-3])
    cmd = ctl.step(state(p=-e_p, v=-nudge), target)
    F0 = c.kp_n_per_m * e_p + c.kv_n_s_per_m * nudge + c.mass_kg * (c.g_mps2 * E3 + a)
    np.testing.assert_allclose(cmd.R_enu_flu_c[:, 2], F0 / np.linalg.norm(F0), atol=1e-9)


@pytest.mark.parametrize("law", ["printed", "saturated"])
def test_laws_agree_inside_the_saturation_radii_and_differ_outside(law):
    """For ‖e_p‖ ≤ s_p and ‖e_v‖ ≤ s_v the saturated variant is the printed law; outside, the
    printed feedback grows linearly with the error while the saturated one stays at
    m (k_p s_p + k_v s_v) at most."""
    other = "saturated" if law == "printed" else "printed"

    def mk(name):
        return VTController(ControllerConfig(mass_kg=1.4, hover_thrust_norm=0.1, law=name),
                            FixedHeading(0.3))

    target = TargetState.hover([0.0, 0.0, 5.0])
    near = state(p=(0.3, -0.4, 5.2), v=(0.2, 0.1, -0.3))
    a, b = mk(law).step(near, target), mk(other).step(near, target)
    np.testing.assert_allclose(a.R_enu_flu_c, b.R_enu_flu_c, atol=1e-12)
    np.testing.assert_allclose(a.omega_flu, b.omega_flu, atol=1e-12)
    assert a.thrust_n == pytest.approx(b.thrust_n)
    far = state(p=(-11.0, 0.0, 5.0))
    tilt = {name: math.degrees(math.acos(mk(name).step(far, target).R_enu_flu_c[2, 2]))
            for name in ("printed", "saturated")}
    assert tilt["printed"] == pytest.approx(math.degrees(math.atan2(3.0 * 11.0, 9.80665)))
    assert tilt["saturated"] == pytest.approx(math.degrees(math.atan2(3.0, 9.80665)))


def test_drag_compensation_cancels_linear_drag():
    """With k_d set, F gains k_d v: a perfectly tracked target moving at constant velocity
    needs thrust m g e3 + k_d v, i.e. the drag force is fed forward."""
    c = ControllerConfig(mass_kg=1.0, drag_n_s_per_m=0.9)
    v = np.array([1.0, -0.5, 0.2])
    target = TargetState(np.zeros(3), v, np.zeros(3), np.zeros(3))
    ctl = VTController(c, FixedHeading(0.0))
    R_c = ctl.step(state(p=(0, 0, 0), v=v), target).R_enu_flu_c
    cmd = ctl.step(state(p=(0, 0, 0), v=v, R=R_c), target)
    f = c.mass_kg * c.g_mps2 * E3 + 0.9 * v
    assert cmd.thrust_n == pytest.approx(np.linalg.norm(f))
    np.testing.assert_allclose(R_c[:, 2], f / np.linalg.norm(f), atol=1e-12)


def test_translational_gains_scale_with_mass():
    target = TargetState.hover([0.0, 0.0, 2.0])
    s = state(p=(0.3, -0.2, 1.6), v=(0.1, 0.0, -0.2))
    light = VTController(ControllerConfig(mass_kg=1.0), FixedHeading(0.0)).step(s, target)
    heavy = VTController(ControllerConfig(mass_kg=3.0), FixedHeading(0.0)).step(s, target)
    assert heavy.thrust_n == pytest.approx(3.0 * light.thrust_n)
    assert heavy.thrust_norm == pytest.approx(light.thrust_norm)
    np.testing.assert_allclose(heavy.omega_flu, light.omega_flu, atol=1e-12)
    np.testing.assert_allclose(heavy.R_enu_flu_c, light.R_enu_flu_c, atol=1e-12)


# --------------------------------------------------------------------------- thrust and limits
@pytest.mark.parametrize("factor", [0.0, 0.4, 1.0])
@pytest.mark.parametrize("hover", [0.3, 0.5, 0.71])
def test_thrust_norm_inverts_the_px4_thrust_curve(factor, hover):
    """thrust_norm is the inverse of the mock's THR_MDL_FAC curve with the same MPC_THR_HOVER."""
    mock = QuadrotorParams(mass_kg=1.4, hover_thrust_norm=hover, thrust_model_factor=factor)
    c = ControllerConfig(mass_kg=1.4, hover_thrust_norm=hover, thrust_model_factor=factor)
    assert c.max_thrust_n == pytest.approx(mock.max_thrust_n)
    assert c.thrust_norm_from_n(1.4 * c.g_mps2) == pytest.approx(hover)
    for u in np.linspace(0.0, 1.0, 11):
        assert c.thrust_norm_from_n(float(mock.thrust_curve(u))) == pytest.approx(u, abs=1e-12)
    assert c.thrust_norm_from_n(-5.0) == 0.0
    assert c.thrust_norm_from_n(10 * c.max_thrust_n) == pytest.approx(1.0, abs=1e-12)


def test_thrust_and_rates_are_clamped():
    c = ControllerConfig(mass_kg=1.0, max_rate_flu=(1.0, 1.5, 0.5))
    ctl = VTController(c, FixedHeading(math.pi))
    R = Rotation.from_euler("xyz", [2.5, -1.0, 0.3]).as_matrix()   # far from R_c
    cmd = ctl.step(state(p=(0, 0, -50.0), v=(0, 0, -30.0), R=R), TargetState.hover([0, 0, 10]))
    assert np.all(np.abs(cmd.omega_flu) <= np.array(c.max_rate_flu) + 1e-15)
    assert np.any(np.isclose(np.abs(cmd.omega_flu), c.max_rate_flu))
    assert 0.0 <= cmd.thrust_norm <= 1.0 and 0.0 <= cmd.thrust_n <= c.max_thrust_n
    upside_down = Rotation.from_euler("x", math.pi).as_matrix()
    cmd = ctl.step(state(R=upside_down), TargetState.hover([0, 0, 1.0]))
    assert cmd.thrust_n == 0.0 and cmd.thrust_norm == 0.0   # no thrust pushing it down
    big = ctl.step(state(p=(0, 0, -50.0), v=(0, 0, -30.0)), TargetState.hover([0, 0, 10]))
    assert big.thrust_norm <= 1.0


# --------------------------------------------------------------------------- guards
def _finite_command(cmd):
    return (np.isfinite(cmd.omega_flu).all() and math.isfinite(cmd.thrust_n)
            and math.isfinite(cmd.thrust_norm) and np.isfinite(cmd.R_enu_flu_c).all())


@pytest.mark.parametrize("field", ["p_enu", "v_enu", "R_enu_flu", "omega_flu", "t",
                                   "target.p_enu", "target.v_enu", "target.a_enu",
                                   "target.j_enu"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_give_a_safe_hold(field, bad):
    c = ControllerConfig(mass_kg=1.5, hover_thrust_norm=0.45)
    ctl = VTController(c, FaceVelocity())
    yaw = 0.7
    R = Rotation.from_euler("ZYX", [yaw, 0.2, 0.1]).as_matrix()
    kwargs = dict(p=np.array([1.0, 2.0, 3.0]), v=np.array([0.1, 0.0, 0.0]), R=R.copy(),
                  w=np.zeros(3), t=1.0)
    tgt = {k: np.zeros(3) for k in ("p_enu", "v_enu", "a_enu", "j_enu")}
    if field.startswith("target."):
        tgt[field.split(".")[1]][1] = bad
    elif field == "t":
        kwargs["t"] = bad
    else:
        key = {"p_enu": "p", "v_enu": "v", "R_enu_flu": "R", "omega_flu": "w"}[field]
        kwargs[key].flat[1] = bad
    cmd = ctl.step(state(**kwargs), TargetState(**tgt))
    assert cmd.hold and ctl.error_count == 1 and ctl.last_error
    assert _finite_command(cmd)
    assert cmd.thrust_norm == 0.45 and cmd.thrust_n == pytest.approx(1.5 * c.g_mps2)
    np.testing.assert_array_equal(cmd.omega_flu, 0.0)
    R_level = cmd.R_enu_flu_c
    assert R_level[2, 2] == 1.0
    if field != "R_enu_flu":      # level at the current heading
        assert math.atan2(R_level[1, 0], R_level[0, 0]) == pytest.approx(yaw)
    ok = ctl.step(state(), TargetState.hover([0, 0, 1.0]))
    assert not ok.hold and ctl.error_count == 1


def test_point_at_tracked_point_returning_nan_holds():
    ctl = VTController(ControllerConfig(mass_kg=1.0),
                       PointAt(lambda t: (np.array([np.nan, 0, 0]), np.zeros(3))))
    cmd = ctl.step(state(), TargetState.hover([0, 0, 1.0]))
    assert cmd.hold and ctl.error_count == 1 and _finite_command(cmd)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        (dict(mass_kg=0.0), "mass_kg"),
        (dict(mass_kg=1.0, kp=-1.0), "kp"),
        (dict(mass_kg=1.0, hover_thrust_norm=1.2), "hover_thrust_norm"),
        (dict(mass_kg=1.0, thrust_model_factor=2.0), "thrust_model_factor"),
        (dict(mass_kg=1.0, s_p=3.0, law="saturated"), "Lemma 1"),
        (dict(mass_kg=1.0, law="bounded"), "law"),
        (dict(mass_kg=1.0, max_rate_flu=(1.0, 0.0, 1.0)), "max_rate_flu"),
        (dict(mass_kg=1.0, drag_n_s_per_m=-0.1), "drag_n_s_per_m"),
    ],
)
def test_config_validation(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        ControllerConfig(**kwargs)


def test_record_shapes_are_checked():
    with pytest.raises(ValueError, match="VehicleState.R_enu_flu"):
        VehicleState(np.zeros(3), np.zeros(3), np.eye(2), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="TargetState.j_enu"):
        TargetState(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(4))


def test_default_config_matches_thesis_gains():
    c = ControllerConfig(mass_kg=1.0)
    assert (c.kp, c.kv, c.kR) == (3.0, 3.0, 5.0) and c.law == "printed"
    assert (c.kp_n_per_m, c.kv_n_s_per_m) == (3.0, 3.0)   # (5.5)'s k_p, k_v at m = 1 kg
    assert c.accel_margin_mps2 == c.g_mps2                # Lemma 1: ‖p̈_d‖ < g
    # s_p = 3 m is only a radius of the saturated variant: the printed law accepts it
    assert ControllerConfig(mass_kg=1.0, s_p=3.0).law == "printed"
    assert ControllerConfig(mass_kg=1.0, law="saturated").accel_margin_mps2 > 3.0


# --------------------------------------------------------------------------- heading policies
def test_fixed_heading_north():
    cmd = VTController(ControllerConfig(mass_kg=1.0), FixedHeading(math.pi / 2)).step(
        state(), TargetState.hover([0, 0, 1.0]))
    np.testing.assert_allclose(cmd.R_enu_flu_c[:, 0], [0, 1, 0], atol=1e-12)


def test_face_velocity_and_its_fallback():
    ctl = VTController(ControllerConfig(mass_kg=1.0), FaceVelocity(min_speed_mps=0.2))
    moving = TargetState(np.zeros(3), np.array([0.0, -2.0, 0.5]), np.zeros(3), np.zeros(3))
    cmd = ctl.step(state(p=(0, 0, 0), v=(0, -2.0, 0.5)), moving)
    b1 = cmd.R_enu_flu_c[:, 0]
    assert math.atan2(b1[1], b1[0]) == pytest.approx(-math.pi / 2)
    R_yawed = Rotation.from_euler("z", 2.0).as_matrix()
    still = ctl.step(state(R=R_yawed), TargetState.hover([0, 0, 1.0]))
    b1 = still.R_enu_flu_c[:, 0]
    assert math.atan2(b1[1], b1[0]) == pytest.approx(2.0)
    np.testing.assert_allclose(still.omega_flu, 0.0, atol=1e-12)


def test_point_at_faces_the_target_and_falls_back_when_overhead():
    ctl = VTController(ControllerConfig(mass_kg=1.0),
                       PointAt.constant_velocity([3.0, 3.0, 0.0], [0.4, 0.4, 0.0], t0=0.0))
    cmd = ctl.step(state(p=(0, 0, 1), t=5.0), TargetState.hover([0, 0, 1.0]))
    b1 = cmd.R_enu_flu_c[:, 0]           # target now at (5, 5, 0): bearing 45°
    assert math.atan2(b1[1], b1[0]) == pytest.approx(math.pi / 4)
    # the line of sight turns as the target passes: ω_D's yaw component is non-zero
    cmd = ctl.step(state(p=(5.0, 0.0, 1.0), t=0.0), TargetState.hover([5.0, 0.0, 1.0]))
    assert abs(cmd.omega_flu[2]) > 1e-3
    R_yawed = Rotation.from_euler("z", -1.0).as_matrix()
    over = ctl.step(state(p=(5.0, 5.0, 3.0), R=R_yawed, t=5.0), TargetState.hover([5, 5, 3.0]))
    b1 = over.R_enu_flu_c[:, 0]
    assert math.atan2(b1[1], b1[0]) == pytest.approx(-1.0)


def test_hold_heading_keeps_the_first_heading_and_commands_no_yaw():
    ctl = VTController(ControllerConfig(mass_kg=1.0), HoldHeading())
    R0 = Rotation.from_euler("z", 0.7).as_matrix()
    first = ctl.step(state(R=R0), TargetState.hover([0, 0, 1.0]))
    b1 = first.R_enu_flu_c[:, 0]
    assert math.atan2(b1[1], b1[0]) == pytest.approx(0.7)
    # later, yawed away and with a target racing off sideways: the reference stays at 0.7
    R1 = Rotation.from_euler("z", 0.2).as_matrix()
    moving = TargetState(np.array([0.0, 0.0, 1.0]), np.array([-2.0, 1.0, 0.0]),
                         np.array([0.0, 1.5, 0.0]), np.zeros(3))
    later = ctl.step(state(R=R1), moving)
    b1r_kept = np.array([math.cos(0.7), math.sin(0.7), 0.0])
    assert later.R_enu_flu_c[:, 1] @ b1r_kept == pytest.approx(0.0, abs=1e-12)  # b̂2D ⟂ b̂1r
    assert later.omega_flu[2] > 0.0      # yaws back toward 0.7 (counter-clockwise)
    hold = HoldHeading()
    b1r, rate = hold.heading(state(R=R0), moving)
    assert hold.heading(state(R=R1), moving) == (b1r, rate) and rate == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda: FixedHeading(math.nan), "yaw_enu"),
        (lambda: FaceVelocity(0.0), "min_speed_mps"),
        (lambda: PointAt(42), "track"),
        (lambda: PointAt.constant_velocity([0, 0], [0, 0, 0]), "p0_enu"),
    ],
)
def test_policy_validation(call, needle):
    with pytest.raises(ValueError, match=needle):
        call()


# --------------------------------------------------------------------------- measured velocity
def _samples(dt: float, n: int, p0, v_of_t):
    """(t, p, v) of a trajectory whose position is the exact integral of v (trapezoid)."""
    t, p, out = 0.0, np.asarray(p0, float), []
    for _ in range(n):
        out.append((t, p.copy(), v_of_t(t)))
        p = p + 0.5 * (v_of_t(t) + v_of_t(t + dt)) * dt
        t += dt
    return out


def test_consistent_velocity_passes_a_velocity_that_is_the_positions_derivative():
    f = ConsistentVelocity(3.0)
    for t, p, v in _samples(0.02, 300, [1.0, 2.0, 3.0],
                            lambda t: np.array([math.sin(t), 2.0 - t, 0.3 * t * t])):
        np.testing.assert_allclose(f.update(t, p, v), v, atol=1e-12)


@pytest.mark.parametrize("k", [1.5, 3.0, 10.0])
def test_consistent_velocity_removes_a_slow_velocity_error_at_rate_k(k):
    """v̂ = ṗ + δ with a constant δ (the reported velocity disagrees with the reported
    position's derivative): the output tends to ṗ, the error decaying as e^(−k t); a fast
    component of v̂ (ω ≫ k) is passed."""
    delta = np.array([0.3, -0.2, 0.1])
    f = ConsistentVelocity(k)
    ts, errs = [], []
    for t, p, v in _samples(0.02, 400, [0.0, 0.0, 2.0], lambda t: np.array([1.0, 0.5, 0.0])):
        ts.append(t)
        errs.append(f.update(t, p, v + delta) - v)
    np.testing.assert_allclose(errs, np.exp(-k * np.array(ts))[:, None] * delta, atol=1e-12)
    fast = ConsistentVelocity(k)
    w = 60.0  # rad/s: a wiggle in v̂ that p̂ does not show
    out = [fast.update(t, p, v + 0.1 * math.cos(w * t) * np.array([1, 0, 0]))
           for t, p, v in _samples(0.005, 800, [0.0, 0.0, 0.0], lambda t: np.zeros(3))]
    assert np.abs(np.array(out)[400:, 0]).max() > 0.09


def test_consistent_velocity_restarts_after_a_gap_or_a_bad_sample():
    f = ConsistentVelocity(2.0)
    f.update(0.0, np.zeros(3), np.zeros(3))
    assert f.update(0.02, np.ones(3), np.zeros(3))[0] > 0.0       # p̂ jumped: pulled
    v = np.array([0.5, 0.0, 0.0])
    np.testing.assert_array_equal(f.update(5.0, np.ones(3), v), v)   # 5 s gap: restart
    np.testing.assert_array_equal(f.update(5.0, np.ones(3), v), v)   # same sample again
    nan = np.full(3, np.nan)
    np.testing.assert_array_equal(f.update(5.02, nan, v), v)         # v̂ passed through
    np.testing.assert_array_equal(f.update(5.04, np.ones(3), v), v)  # restarted there
    assert np.all(np.isfinite(f.update(5.06, np.ones(3), v)))
    with pytest.raises(ValueError, match="k_rad_s"):
        ConsistentVelocity(-1.0)
    np.testing.assert_array_equal(ConsistentVelocity(0.0).update(1.0, np.ones(3), v), v)


def _angle(R_a, R_b) -> float:
    return float(Rotation.from_matrix(R_a.T @ R_b).magnitude())


def test_attitude_predictor_gives_the_attitude_the_inner_loop_reaches_one_delay_later():
    """Rate commands held at 50 Hz into the mock's PX4-like inner loop (roll/pitch delay d
    and lag τ of the `QuadrotorParams` defaults, the same on yaw here so that "the
    attitude at t + d" is one attitude): R_pred(t) from the attitude at t is the attitude
    the vehicle reaches at t + d, the rotation over the horizon (up to 0.1 rad) predicted
    to a few per cent, where the attitude as received is off by all of it."""
    base = QuadrotorParams()
    d, tau = base.input_delay_s, base.rate_time_constant_s
    params = QuadrotorParams(yaw_input_delay_s=d, yaw_rate_time_constant_s=tau)
    sim = QuadrotorSim(1, params)
    sim.reset(0, (0.0, 0.0, -20.0))
    pred = AttitudePredictor((d, d, d), (tau, tau, tau))
    rng = np.random.default_rng(3)
    dt, history = 0.02, []
    for k in range(150):
        t = float(sim.t_s)
        R_now = frames.R_enu_flu_from_R_ned_frd(sim.state(0).R_ned_frd)
        history.append((t, R_now, pred.predict(t, R_now, t)))
        if k % 5 == 0:   # large rates, a new one every 0.1 s
            u = rng.uniform(-3.0, 3.0, 3)
        pred.sent(t, u)
        sim.step(dt, frames.omega_flu_to_frd(u)[None, :], [0.5])
    times = np.array([h[0] for h in history])
    errors, rotations = [], []
    for t, R_now, R_pred in history[25:-5]:
        # the attitude at t + d (d is a whole number of 20 ms cycles away: interpolate)
        k = int(np.searchsorted(times, t + d))
        a = (t + d - times[k - 1]) / (times[k] - times[k - 1])
        R_k1, R_k = history[k - 1][1], history[k][1]
        R_later = R_k1 @ Rotation.from_rotvec(
            a * Rotation.from_matrix(R_k1.T @ R_k).as_rotvec()).as_matrix()
        errors.append(_angle(R_pred, R_later))
        rotations.append(_angle(R_now, R_later))
    errors, rotations = np.array(errors), np.array(rotations)
    big = rotations > 0.05
    assert big.sum() > 20
    ratio = errors[big] / rotations[big]
    assert np.median(ratio) < 0.03
    assert ratio.max() < 0.1


def test_attitude_predictor_returns_the_measurement_without_recent_commands():
    pred = AttitudePredictor((0.03, 0.03, 0.1), (0.05, 0.05, 0.3), max_age_s=0.5)
    R = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    assert pred.predict(1.0, R, 1.0) is R                  # nothing sent yet
    pred.sent(1.0, [0.0, 0.0, 2.0])                         # yaw at 2 rad/s
    R_pred = pred.predict(1.02, R, 1.02)
    assert _angle(R, R_pred) > 0.0
    axis = Rotation.from_matrix(R.T @ R_pred).as_rotvec()  # about the body z axis
    np.testing.assert_allclose(axis[:2], 0.0, atol=1e-12)
    assert axis[2] > 0.0
    assert pred.predict(2.0, R, 2.0) is R                   # setpoints stopped: dropped
    assert pred.predict(2.02, R, 2.02) is R
    with pytest.raises(ValueError, match="AttitudePredictor"):
        AttitudePredictor((0.03, 0.03), (0.05, 0.05, 0.3))
    with pytest.raises(ValueError, match="AttitudePredictor"):
        AttitudePredictor((0.03, 0.03, -0.1), (0.05, 0.05, 0.3))
