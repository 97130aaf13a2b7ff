"""Closed-loop flights of the VT law against `sitl_mock.dynamics` in-process (thesis ch. 5).

The controller works in ENU/FLU and the mock in NED/FRD, like PX4: every cycle goes through
`offboard.frames` both ways, so these flights also exercise the frame boundary. No sockets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy import signal

from groundstation.fly import controller_for
from offboard import frames
from offboard.agent import PX4_SIH_INNER_LOOP_DELAY_S, AgentConfig
from offboard.control import (
    AttitudePredictor,
    ConsistentVelocity,
    ControllerConfig,
    TargetState,
    VehicleState,
    VirtualTarget,
    VTController,
)
from offboard.yaw import FaceVelocity, FixedHeading, PointAt, YawPolicy
from planner.bernstein import Bernstein
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim
from sitl_mock.estimate import PX4_LIKE, EstimateError

SIMPLE_INNER_LOOP = {"rate_time_constant_s": 0.05, "yaw_rate_time_constant_s": 0.05,
                     "input_delay_s": 0.02, "yaw_input_delay_s": 0.02,
                     "thrust_input_delay_s": 0.02}
"""The thesis's "simple inner-loop autopilot" with "transmission delays" (§5.3): 50 ms rate
lag on every axis (thrust 30 ms, the default) and one 20 ms delay on every command — not
PX4's measured loop (the mock's defaults), whose yaw the thesis's k_R = 5 1/s destabilises."""


@dataclass(frozen=True)
class Flight:
    """Per-cycle log: time t (s), true errors ‖e_p‖ (m), ‖e_v‖ (m/s), Ψ(R̃), heading error to
    a tracked point (rad, NaN if none), and whether the command was a hold."""

    t: np.ndarray
    e_p: np.ndarray
    e_v: np.ndarray
    psi: np.ndarray
    heading_err: np.ndarray
    holds: int

    def window(self, t_from: float, t_to: float = math.inf) -> np.ndarray:
        return (self.t >= t_from) & (self.t <= t_to)


def measured_state(s) -> VehicleState:
    """A sitl_mock NED/FRD state → the controller's ENU/FLU VehicleState."""
    return VehicleState(frames.ned_to_enu(s.p_ned), frames.ned_to_enu(s.v_ned),
                        frames.R_enu_flu_from_R_ned_frd(s.R_ned_frd),
                        frames.omega_frd_to_flu(s.omega_frd), s.t_s)


def fly(sim: QuadrotorSim, ctl: VTController, vt: VirtualTarget, duration_s: float,
        rate_hz: float, noisy: bool = False, look_at=None) -> Flight:
    """Run the loop: observe → VehicleState (ENU) → step → rates FRD + thrust_norm → sim."""
    dt = 1.0 / rate_hz
    rows = []
    holds = 0
    for _ in range(int(round(duration_s * rate_hz))):
        truth = measured_state(sim.state(0))
        seen = measured_state(sim.observe(0)) if noisy else truth
        target = vt.at(truth.t)
        cmd = ctl.step(seen, target)
        holds += cmd.hold
        R_t = cmd.R_enu_flu_c.T @ truth.R_enu_flu
        heading_err = math.nan
        if look_at is not None:
            los = look_at(truth.t)[0] - truth.p_enu
            b1 = truth.R_enu_flu[:, 0]
            heading_err = abs(math.remainder(math.atan2(los[1], los[0])
                                             - math.atan2(b1[1], b1[0]), 2 * math.pi))
        rows.append((truth.t, np.linalg.norm(truth.p_enu - target.p_enu),
                     np.linalg.norm(truth.v_enu - target.v_enu),
                     0.5 * (3.0 - np.trace(R_t)), heading_err))
        sim.step(dt, frames.omega_flu_to_frd(cmd.omega_flu)[None, :], [cmd.thrust_norm])
    log = np.array(rows)
    return Flight(*log.T, holds=holds)


def start_sim(params: QuadrotorParams, p_enu, yaw_enu: float, ideal: bool, seed: int = 0):
    sim = QuadrotorSim(1, params, seed=seed, ideal_inner_loop=ideal)
    sim.reset(0, frames.enu_to_ned(p_enu), frames.yaw_ned_from_yaw_enu(yaw_enu))
    return sim


def smooth_curve(rng: np.random.Generator, duration_s: float, N: int = 6) -> Bernstein:
    """A random degree-N curve at 1.5–3.5 m altitude whose acceleration (hull bound, P2)
    respects the Lemma 1 margin of the default gains."""
    cpts = np.vstack([rng.uniform(-2.0, 2.0, (2, N + 1)), rng.uniform(1.5, 3.5, (1, N + 1))])
    curve = Bernstein(cpts, 0.0, duration_s)
    lo, hi = curve.diff(2).hull_bounds()
    assert np.linalg.norm(np.maximum(abs(lo), abs(hi))) < ControllerConfig(1.0).accel_margin_mps2
    return curve


def decay_rate(t: np.ndarray, x: np.ndarray, hi: float, lo: float) -> float:
    """Least-squares exponential rate λ of x ≈ C e^{−λ t} over the samples with lo < x < hi
    after x first drops below hi."""
    start = np.argmax(x < hi)
    keep = (np.arange(len(x)) >= start) & (x > lo) & (x < hi)
    assert keep.sum() > 20, "too few samples in the fitting window"
    return -np.polyfit(t[keep], np.log(x[keep]), 1)[0]


# --------------------------------------------------------------------------- ideal inner loop
def test_ideal_inner_loop_errors_converge_exponentially():
    """With ω and T applied exactly (the plant of eq. 5.1, no drag), e_p, e_v decay at the
    rate of ë = −k_p e − k_v ė (slowest Re λ = k_v/2 for k_v² < 4 k_p) once the attitude has
    converged, and Ψ(R̃) decays as Ψ̇ = −k_R Ψ (2 − Ψ) (5.12) (rate → 2 k_R). Fitted rates must be
    positive and the same across random trajectories, start offsets and headings."""
    cfg = ControllerConfig(mass_kg=1.0)
    params = QuadrotorParams(linear_drag_n_s_per_m=0.0)
    rates_pv, rates_psi = [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        curve = smooth_curve(rng, 12.0)
        start = curve(0.0) + rng.uniform(0.3, 0.8, 3) * rng.choice([-1, 1], 3)
        yaw: YawPolicy = FaceVelocity() if seed % 2 else FixedHeading(rng.uniform(-3, 3))
        sim = start_sim(params, start, rng.uniform(-math.pi, math.pi), ideal=True)
        flight = fly(sim, VTController(cfg, yaw), VirtualTarget([curve]), 9.0, 250.0)
        assert flight.holds == 0
        w = flight.e_p + flight.e_v
        rates_pv.append(decay_rate(flight.t, w, hi=0.1 * w.max(), lo=1e-4))
        rates_psi.append(decay_rate(flight.t, flight.psi, hi=1e-2, lo=1e-8))
        # converged to (numerically) zero, not just bounded
        late = flight.window(8.0)
        assert flight.e_p[late].max() < 1e-3 and flight.psi[late].max() < 1e-6
    rates_pv, rates_psi = np.array(rates_pv), np.array(rates_psi)
    expected_pv, expected_psi = cfg.kv / 2.0, 2.0 * cfg.kR
    msg = f"fitted rates: e_p+e_v {rates_pv.round(3)}, Ψ {rates_psi.round(2)}"
    print(msg, f"(theory: {expected_pv}, {expected_psi})")
    assert np.all(rates_pv > 0) and np.all(rates_psi > 0), msg
    assert rates_pv.max() / rates_pv.min() < 1.2, msg                 # stable across seeds
    assert np.all(abs(rates_pv - expected_pv) < 0.2 * expected_pv), msg
    assert np.all(abs(rates_psi - expected_psi) < 0.2 * expected_psi), msg


# --------------------------------------------------------------------------- non-ideal loop
@pytest.mark.parametrize("gust_std_mps", [0.0, 0.3], ids=["calm", "gusts"])
def test_non_ideal_inner_loop_with_noise_and_delay_is_ultimately_bounded(gust_std_mps):
    """Rate/thrust lags (50/30 ms), a 20 ms command delay and sensor noise at a 100 Hz control
    rate, with the mock's drag compensated: errors shrink from the initial offset and stay
    bounded (Lemma 3). With gusts the unmodelled gust drag k_d w adds a steady-state error of
    order k_d ‖w‖ / (m k_p); the bound is that budget at 4σ of the gust speed. The measured
    bounds are printed and reported in the assertion message."""
    params = QuadrotorParams(**SIMPLE_INNER_LOOP, gust_std_mps=gust_std_mps, noise_p_m=0.01,
                             noise_v_mps=0.03, noise_att_rad=0.005, noise_omega_radps=0.01)
    cfg = ControllerConfig(mass_kg=params.mass_kg, drag_n_s_per_m=params.linear_drag_n_s_per_m)
    budget_p = 0.05 + params.linear_drag_n_s_per_m * 4 * gust_std_mps / (cfg.mass_kg * cfg.kp)
    for seed in range(2):
        rng = np.random.default_rng(10 + seed)
        curve = smooth_curve(rng, 16.0)
        sim = start_sim(params, curve(0.0) + [1.0, -1.0, -0.5], 0.0, ideal=False, seed=seed)
        flight = fly(sim, VTController(cfg, FixedHeading(0.3)), VirtualTarget([curve]), 16.0,
                     100.0, noisy=True)
        assert flight.holds == 0
        middle, late = flight.window(5.0, 10.5), flight.window(10.5)
        settled = flight.window(5.0)
        bound_p, bound_v = flight.e_p[settled].max(), flight.e_v[settled].max()
        msg = (f"seed {seed}: ultimate bounds ‖e_p‖ ≤ {bound_p:.3f} m (budget {budget_p:.3f}),"
               f" ‖e_v‖ ≤ {bound_v:.3f} m/s, Ψ ≤ {flight.psi[settled].max():.2e}"
               f" (initial ‖e_p‖ {flight.e_p[0]:.2f} m)")
        print(msg)
        assert bound_p < budget_p and bound_v < 2 * cfg.kp * budget_p, msg
        assert bound_p < 0.25 * flight.e_p[0], msg
        # bounded, not drifting: the late window is no worse than the middle one (+ budget)
        assert flight.e_p[late].max() < flight.e_p[middle].max() + 0.5 * budget_p, msg


# --------------------------------------------------------------------------- PX4's rate loop
def _px4_like_flight(config: AgentConfig, seed: int, duration_s: float = 16.0):
    """The agent's loop on PX4's inner loop as the mock models it (`QuadrotorParams`
    defaults: roll/pitch rates delayed 32 ms and lagged 52 ms), with EKF2-like estimate
    errors (`PX4_LIKE`) and the flights' law (`controller_for`, SIH drag): 50 Hz, each
    cycle reading an estimate 10 ms old (half the 50 Hz telemetry period, what an agent
    polling at a random phase meets on average), its velocity through `ConsistentVelocity`
    and its attitude through `AttitudePredictor` as `VehicleAgent.step` does (none if
    config.inner_loop_delay_s is None). Returns (commanded roll/pitch rates (n, 2), ‖e_p‖
    against the estimate (n,)) after the first 2 s."""
    params = QuadrotorParams()
    rng = np.random.default_rng(seed)
    curve = smooth_curve(rng, duration_s)
    sim = start_sim(params, curve(0.0), 0.0, ideal=False, seed=seed)
    est = EstimateError(1, PX4_LIKE, seed=seed)
    ctl = controller_for({"SIH_KDV": params.linear_drag_n_s_per_m})
    vt = VirtualTarget([curve])
    velocity = ConsistentVelocity(config.velocity_blend_rad_s)
    delays = config.inner_loop_delay_s
    predictor = (None if delays is None
                 else AttitudePredictor(delays, config.inner_loop_tau_s))
    period, age = 1.0 / config.rate_hz, 0.010
    rates, errors = [], []

    def observe() -> VehicleState:
        s = sim.state(0)
        p, v, R = est.apply(s.p_ned[None], s.v_ned[None], s.R_ned_frd[None])
        return VehicleState(frames.ned_to_enu(p[0]), frames.ned_to_enu(v[0]),
                            frames.R_enu_flu_from_R_ned_frd(R[0]),
                            frames.omega_frd_to_flu(s.omega_frd), s.t_s)

    seen = observe()
    for _ in range(int(round(duration_s / period))):
        t = float(sim.t_s)
        R = (seen.R_enu_flu if predictor is None
             else predictor.predict(t, seen.R_enu_flu, t, 0.5 * period))
        state = VehicleState(seen.p_enu, velocity.update(seen.t, seen.p_enu, seen.v_enu), R,
                             seen.omega_flu, t)
        cmd = ctl.step(state, vt.at(t))
        assert not cmd.hold
        if predictor is not None:
            predictor.sent(t, cmd.omega_flu)
        rates.append(cmd.omega_flu[:2])
        errors.append(float(np.linalg.norm(cmd.errors.e_p_enu)))
        u = frames.omega_flu_to_frd(cmd.omega_flu)[None, :]
        sim.step(period - age, u, [cmd.thrust_norm])
        est.step(period - age)
        seen = observe()
        sim.step(age, u, [cmd.thrust_norm])
        est.step(age)
    skip = int(round(2.0 / period))
    return np.array(rates)[skip:], np.array(errors)[skip:]


def _band_fraction(x: np.ndarray, fs: float, lo: float, hi: float) -> float:
    f, pxx = signal.welch(signal.detrend(x, axis=0), fs=fs, nperseg=256, axis=0)
    total = pxx.sum(axis=1)
    return float(total[(f >= lo) & (f <= hi)].sum() / total[f > 0.2].sum())


@pytest.mark.parametrize("seed", [1, 2])
def test_predicted_attitude_removes_the_2_hz_oscillation_on_px4s_rate_loop(seed):
    """On PX4's rate loop (delay + lag ≈ 80 ms at 2 Hz) the flights' attitude loop
    (k_R = 10 1/s, plus k_v through ω_D) has almost no phase margin: the commanded rates
    oscillate at ≈ 2 Hz, > 1 rad/s rms with ≥ 85 % of their power in 1–4 Hz, as on every
    PX4 SIH flight. With the agent's `AttitudePredictor` at PX4 SIH's delays (the delay
    taken out of the loop) the oscillation is gone: rms about half, what remains mostly
    the law answering the estimate's noise, the 1–4 Hz band a minority; the tracking error
    (against the estimate) no worse here — on PX4 it was not better (docs/thesis.md)."""
    fs = AgentConfig().rate_hz
    w_off, e_off = _px4_like_flight(AgentConfig(), seed)
    w_on, e_on = _px4_like_flight(AgentConfig(inner_loop_delay_s=PX4_SIH_INNER_LOOP_DELAY_S),
                                  seed)
    rms_off, rms_on = (float(np.sqrt(np.mean(w ** 2))) * math.sqrt(2) for w in (w_off, w_on))
    band_off, band_on = (_band_fraction(w, fs, 1.0, 4.0) for w in (w_off, w_on))
    msg = (f"seed {seed}: rate rms {rms_off:.2f} -> {rms_on:.2f} rad/s, 1-4 Hz "
           f"{band_off:.0%} -> {band_on:.0%}, max e_p {e_off.max():.3f} -> {e_on.max():.3f} m")
    print(msg)
    assert rms_off > 1.0 and band_off > 0.85, msg        # the oscillation, without
    assert rms_on < 0.6 * rms_off and band_on < 0.7, msg  # gone, with
    assert e_on.max() < e_off.max() + 0.01, msg


# --------------------------------------------------------------------------- thesis §5.3
def _thesis_5_3_flight(ideal: bool, kR: float = 5.0) -> Flight:
    """§5.3 from the thesis's own initial condition: the UAS at p = (1, 0, 0.5) with
    R = diag(−1, −1, 1) (b̂1 along −x, b̂3 up), a ground vehicle from p_t = (0, 0, 0) at
    v_t = (0.4, 0.4, 0) m/s, b̂1D* = (p_t − p)/‖p_t − p‖ (Remark 10, `PointAt`), gains
    k_p = k_v = 3, k_R = 5 (m = 1 kg). The thesis does not print the UAS's trajectory (only
    Fig. 5.3): ours circles the moving ground vehicle at 2 m, climbing slowly, approximated
    by a Bernstein polynomial (A.7); it starts 1.12 m from the UAS, outside the radii where
    the printed and the saturated forms of (5.5) coincide."""
    cfg = ControllerConfig(mass_kg=1.0, kR=kR)
    ugv = PointAt.constant_velocity([0.0, 0.0, 0.0], [0.4, 0.4, 0.0])
    curve = Bernstein.approximate(
        lambda t: np.array([0.4 * t + 2.0 * math.cos(0.3 * t), 0.4 * t + 2.0 * math.sin(0.3 * t),
                            1.0 + 0.05 * t]), 14, 0.0, 20.0)
    if ideal:   # model (5.1): no drag ("atmospheric forces are negligible", §5.1.1)
        params = QuadrotorParams(linear_drag_n_s_per_m=0.0)
    else:   # "a simple inner-loop autopilot ... measurement noise and transmission delays"
        params = QuadrotorParams(linear_drag_n_s_per_m=0.0, **SIMPLE_INNER_LOOP,
                                 noise_p_m=0.01, noise_v_mps=0.03, noise_att_rad=0.005,
                                 noise_omega_radps=0.01)
    sim = start_sim(params, [1.0, 0.0, 0.5], math.pi, ideal=ideal)
    np.testing.assert_allclose(measured_state(sim.state(0)).R_enu_flu,
                               np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    return fly(sim, VTController(cfg, ugv), VirtualTarget([curve]), 14.0, 100.0,
               noisy=not ideal, look_at=ugv.track)


def _settling_time(flight: Flight, tol_m: float) -> float:
    """First t after which ‖e_p‖ stays below tol_m."""
    bad = np.flatnonzero(flight.e_p >= tol_m)
    if not bad.size:
        return float(flight.t[0])
    return float(flight.t[bad[-1] + 1]) if bad[-1] + 1 < flight.t.size else math.inf


@pytest.mark.parametrize("kR", [5.0, 10.0], ids=["printed-5.12", "B.3.4-reading"])
def test_thesis_5_3_point_at_ground_vehicle(kR):
    """§5.3 / Figs. 5.3–5.8: the errors reach a neighbourhood of zero at t ≈ 8 s while b̂1
    keeps pointing at the ground vehicle (Fig. 5.4), with both readings of (5.12) (k_R e_R̃
    as printed, 2 k_R e_R̃ as in B.3.4); with the non-ideal inner loop, noise and delay the
    error converges more slowly and to a larger neighbourhood (Fig. 5.8a vs 5.5a)."""
    ideal, real = _thesis_5_3_flight(True, kR), _thesis_5_3_flight(False, kR)
    for flight in (ideal, real):
        assert flight.holds == 0
        assert flight.e_p[0] > 1.0 and np.degrees(flight.heading_err[0]) < 1e-6
    after_i, after_r = ideal.window(8.0), real.window(8.0)
    heading_i, heading_r = np.degrees(ideal.heading_err), np.degrees(real.heading_err)
    msg = (f"after 8 s: ideal ‖e_p‖ ≤ {ideal.e_p[after_i].max():.2e} m, Ψ ≤ "
           f"{ideal.psi[after_i].max():.1e}; non-ideal ‖e_p‖ ≤ "
           f"{real.e_p[after_r].max():.4f} m; heading to the UGV ≤ {heading_i.max():.2f}° / "
           f"{heading_r.max():.2f}° throughout, ≤ {heading_i[after_i].max():.3f}° / "
           f"{heading_r[after_r].max():.3f}° after 8 s; settling to 5 cm "
           f"{_settling_time(ideal, 0.05):.2f} s vs {_settling_time(real, 0.05):.2f} s")
    print(msg)
    assert ideal.e_p[after_i].max() < 1e-3 and ideal.e_v[after_i].max() < 1e-3, msg
    assert ideal.psi[after_i].max() < 1e-6, msg
    assert heading_i.max() < 5.0 and heading_i[after_i].max() < 0.01, msg
    assert real.e_p[after_r].max() < 0.02 and real.e_v[after_r].max() < 0.05, msg
    assert heading_r.max() < 10.0 and heading_r[after_r].max() < 1.0, msg
    assert real.e_p[after_r].max() > 10 * ideal.e_p[after_i].max(), msg     # Fig. 5.8a
    assert _settling_time(real, 0.05) >= _settling_time(ideal, 0.05), msg
    assert _settling_time(ideal, 0.05) < 8.0, msg


# --------------------------------------------------------------------------- large errors
def _hover_step(law: str, hover_thrust_norm: float, distance_m: float = 11.0):
    """A target hovering distance_m east of a vehicle at rest (ideal inner loop, no drag,
    thesis gains, m = 1 kg). hover_thrust_norm sets the rotors: 0.5 gives T_max = 2 m g as
    PX4's SIH and the mock, 0.05 gives 20 m g, i.e. the unbounded thrust of model (5.1).
    Returns (time after which ‖e_p‖ < 0.1 m, peak speed, peak tilt (deg), altitude lost)."""
    params = QuadrotorParams(linear_drag_n_s_per_m=0.0, hover_thrust_norm=hover_thrust_norm)
    cfg = ControllerConfig(mass_kg=1.0, hover_thrust_norm=hover_thrust_norm, law=law)
    sim = start_sim(params, [0.0, 0.0, 20.0], 0.0, ideal=True)
    ctl = VTController(cfg, FixedHeading(0.0))
    target = TargetState.hover([distance_m, 0.0, 20.0])
    rate = 250.0
    t_ok, v_max, tilt, z_min = math.nan, 0.0, 0.0, 20.0
    for _ in range(int(20.0 * rate)):
        s = measured_state(sim.state(0))
        cmd = ctl.step(s, target)
        assert not cmd.hold, ctl.last_error
        e = np.linalg.norm(target.p_enu - s.p_enu)
        t_ok = (s.t if math.isnan(t_ok) else t_ok) if e < 0.1 else math.nan
        v_max = max(v_max, float(np.linalg.norm(s.v_enu)))
        tilt = max(tilt, math.degrees(math.acos(min(1.0, s.R_enu_flu[2, 2]))))
        z_min = min(z_min, float(s.p_enu[2]))
        sim.step(1.0 / rate, frames.omega_flu_to_frd(cmd.omega_flu)[None, :],
                 [cmd.thrust_norm])
    return t_ok, v_max, tilt, 20.0 - z_min


def test_large_error_printed_law_converges_as_its_linear_error_dynamics():
    """Once R = R_c the printed law makes T b̂3 = F, so m ë_p = −k_p e_p − k_v ė_p exactly
    (B.22 with X = 0): from 11 m at rest, ‖e_p‖ < 0.1 m after the time that linear system
    takes (2.71 s for k_p = k_v = 3, m = 1), plus the attitude loop's lag. With the rotors of
    PX4's SIH (T_max = 2 m g) the thrust clamps only while the vehicle tilts over, and the
    altitude lost stays below 5 cm."""
    w = math.sqrt(3.0 - 1.5**2)
    t = np.linspace(0.0, 10.0, 100001)
    e_lin = 11.0 * np.exp(-1.5 * t) * (np.cos(w * t) + 1.5 / w * np.sin(w * t))
    t_lin = float(t[np.flatnonzero(np.abs(e_lin) >= 0.1)[-1] + 1])
    assert t_lin == pytest.approx(2.71, abs=0.01)
    for hover in (0.05, 0.5):
        t_ok, v_max, tilt, sink = _hover_step("printed", hover)
        msg = (f"T_max = {1 / hover:.0f} m g: ‖e_p‖ < 0.1 m after {t_ok:.2f} s (linear "
               f"{t_lin:.2f} s), peak speed {v_max:.2f} m/s, peak tilt {tilt:.0f}°, "
               f"altitude lost {sink * 100:.1f} cm")
        print(msg)
        assert t_lin < t_ok < 1.15 * t_lin, msg
        assert v_max > 5.0 and tilt > 55.0 and sink < 0.05, msg


def test_large_error_saturated_variant_approaches_at_its_saturation_speed():
    """The named option law="saturated": beyond the radii the feedback is constant, so the
    vehicle approaches at k_p s_p / k_v = 1 m/s and needs ≈ (11 − 1) m / (1 m/s) plus the
    final linear transient — about four times as long as the printed law."""
    t_sat, v_sat, tilt, sink = _hover_step("saturated", 0.5)
    t_pr = _hover_step("printed", 0.5)[0]
    msg = (f"saturated: ‖e_p‖ < 0.1 m after {t_sat:.2f} s (printed {t_pr:.2f} s), peak speed "
           f"{v_sat:.3f} m/s, tilt {tilt:.1f}°")
    print(msg)
    assert v_sat == pytest.approx(1.0, abs=1e-3), msg
    assert t_sat > 10.0 and t_sat > 3.5 * t_pr, msg
    assert tilt < math.degrees(math.atan(2 * 3.0 / 9.80665)) and sink < 1e-3, msg


# --------------------------------------------------------------------------- Bézier drawing
def bezier_drawing(duration_per_segment_s: float) -> list[Bernstein]:
    """A "3"-shaped pen drawing in the vertical plane y = 0: four cubic Bézier segments joined
    with matching velocities (C¹ only: the acceleration jumps at the joins), starting and
    ending at rest. Knot velocities V_k give the inner control points a + V_a T/3, b − V_b T/3."""
    knots = np.array([[0.0, 0.0, 4.0], [2.0, 0.0, 3.5], [0.5, 0.0, 2.5], [2.0, 0.0, 1.5],
                      [0.0, 0.0, 1.0]])
    velocities = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -0.6], [0.0, 0.0, 0.0],
                           [0.0, 0.0, -0.6], [0.0, 0.0, 0.0]])
    T = duration_per_segment_s
    segments = []
    for k in range(4):
        a, b = knots[k], knots[k + 1]
        cpts = np.column_stack([a, a + velocities[k] * T / 3, b - velocities[k + 1] * T / 3, b])
        segments.append(Bernstein(cpts, k * T, (k + 1) * T))
    return segments


@pytest.mark.parametrize("drag_compensation", [False, True], ids=["thesis-law", "drag-comp"])
def test_bezier_drawing_is_tracked_with_bounded_error(drag_compensation):
    """The law tracks the whole drawing — including the acceleration jumps at the joins — with
    bounded error on the mock's non-ideal inner loop. The thesis law leaves the drag offset
    k_d ‖v‖ / (m k_p); compensating the drag removes it."""
    params = QuadrotorParams()
    k_d = params.linear_drag_n_s_per_m if drag_compensation else 0.0
    cfg = ControllerConfig(mass_kg=params.mass_kg, drag_n_s_per_m=k_d)
    segments = bezier_drawing(3.0)
    vt = VirtualTarget(segments)
    v_max = jump = 0.0
    for k, seg in enumerate(segments):   # Lemma 1 acceleration bound on every segment (P2)
        lo, hi = seg.diff(2).hull_bounds()
        assert np.linalg.norm(np.maximum(abs(lo), abs(hi))) < cfg.accel_margin_mps2
        v_max = max(v_max, *np.linalg.norm(seg.diff()(np.linspace(seg.t0, seg.tf, 50)), axis=0))
        if k:
            prev = segments[k - 1]
            np.testing.assert_allclose(seg.diff()(seg.t0), prev.diff()(seg.t0))
            jump = max(jump, np.linalg.norm(seg.diff(2)(seg.t0) - prev.diff(2)(seg.t0)))
    assert jump > 0.5   # the joins really are only C¹
    sim = start_sim(params, segments[0](0.0), 0.0, ideal=False)
    flight = fly(sim, VTController(cfg, FixedHeading(math.pi / 2)), vt, 16.0, 100.0)
    assert flight.holds == 0
    # error budget: the drag left uncompensated, plus the response of ë + k_v ė + k_p e = Δa
    # to the acceleration jumps (peak ≈ Δa / k_p), plus 2 cm for the inner-loop lags
    drag_offset = (params.linear_drag_n_s_per_m - k_d) * v_max / (cfg.mass_kg * cfg.kp)
    bound = drag_offset + jump / cfg.kp + 0.02
    msg = (f"max ‖e_p‖ {flight.e_p.max():.3f} m (bound {bound:.3f}), max ‖e_v‖ "
           f"{flight.e_v.max():.3f} m/s, rms ‖e_p‖ {np.sqrt(np.mean(flight.e_p ** 2)):.3f} m")
    print(msg)
    assert flight.e_p.max() < bound and flight.e_v.max() < 0.3, msg
    assert flight.e_p[flight.window(15.9)].max() < 0.02, msg   # settles at the end point
