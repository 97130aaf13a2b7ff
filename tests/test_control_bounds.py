"""Lemma 2's rate λ_pf and Lemma 3's ultimate bound ρ (offboard.tracking_bounds) against the
printed conditions (B.24)/(B.25)/(5.14)–(5.21) and against closed-loop flights of the VT law.

The flights use gains for which the printed conditions can be met at all (k_p = k_v = 10,
k_R = 50 at m = 1 kg; the thesis's 3, 3, 5 cannot, see the first test) on the ideal model
(5.1) (`sitl_mock` with its ideal inner loop and ample thrust), started inside Ω_pf (5.15).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard import frames
from offboard.control import ControllerConfig, VehicleState, VirtualTarget, VTController
from offboard.tracking_bounds import (
    DEFAULT_RATE_ERROR_RADPS,
    DEFAULT_THRUST_ERROR_N_PER_KG,
    VTGains,
    convergence_rate,
    lyapunov_matrices,
    min_attitude_gain,
    ultimate_bound,
)
from offboard.yaw import FixedHeading
from planner.bernstein import Bernstein
from planner.cli import main as plan_main
from sitl_mock.dynamics import QuadrotorParams, QuadrotorSim

BIG_RATES = (1e3, 1e3, 1e3)
STRONG = ControllerConfig(mass_kg=1.0, kp=10.0, kv=10.0, kR=50.0, hover_thrust_norm=0.2,
                          max_rate_flu=BIG_RATES)


def test_thesis_gains_do_not_satisfy_lemma_2():
    """With k_p = k_v = 3, m = 1 (B.24) gives the e_p–e_v block [[2c₁, −(4c₁ + 1)/2],
    [−(4c₁ + 1)/2, 2 − c₁]] at c² → 0, whose determinant 2c₁ − 6c₁² − 1/4 peaks at −1/12
    (c₁ = 1/6): no c₁ makes Q positive definite, so (B.25) has no solution for any k_R.
    Per unit mass on a 1.5 kg vehicle (k_p = k_v = 4.5 N/m) the block can be positive, but
    k_R must exceed ≈ 203 1/s, forty times the thesis's 5."""
    thesis = VTGains.from_config(ControllerConfig(mass_kg=1.0))
    for c1 in np.linspace(0.01, 1.7, 50):
        A = lyapunov_matrices(thesis, c1, 0.0, 0.0)[0][:2, :2]
        assert np.linalg.det(A) == pytest.approx(2 * c1 - 6 * c1**2 - 0.25)
        assert np.linalg.det(A) <= -1 / 12 + 1e-12
    assert math.isinf(min_attitude_gain(thesis))
    b = ultimate_bound(thesis, 0.0, 0.0)
    assert not b.feasible and math.isinf(b.rho_m) and "not positive definite" in b.reason
    assert convergence_rate(thesis, 0.5, 0.1).lambda_pf == 0.0
    heavy = VTGains.from_config(ControllerConfig(mass_kg=1.5))
    assert min_attitude_gain(heavy) == pytest.approx(203.4, rel=1e-3)
    assert "needs k_R > 203.4" in ultimate_bound(heavy, 0.0, 0.0).reason


def test_rate_and_bound_meet_the_printed_conditions():
    """At the parameters returned: Q − 2λ_pf W₂ ⪰ 0 (B.25) with λ_pf maximal (a 1 % larger
    rate breaks it), λ_pf < c₁(1 − c²)/m (5.14), W₁ ≻ 0; (5.18) B ≤ min(e_p,max, (1 − c²)c²)
    and ρ = k_pf B (5.21) with k_pf of (5.16)."""
    g = VTGains.from_config(STRONG)
    rate = convergence_rate(g, 0.3, 0.1)
    Q, W1, W2 = lyapunov_matrices(g, rate.c1, 0.1, 0.3)
    assert rate.lambda_pf > 0.0
    assert np.linalg.eigvalsh(Q - 2 * rate.lambda_pf * W2)[0] >= -1e-9
    assert np.linalg.eigvalsh(Q - 2 * 1.01 * rate.lambda_pf * W2)[0] < 0.0
    assert rate.lambda_pf < rate.c1 * 0.9 / g.mass_kg and np.linalg.eigvalsh(W1)[0] > 0.0
    assert rate.k_pf == pytest.approx(
        math.sqrt(np.linalg.eigvalsh(W2)[-1] / np.linalg.eigvalsh(W1)[0]))
    b = ultimate_bound(g, 0.001, 0.001, delta_lambda=0.9)
    assert b.feasible, b.reason
    Q, W1, W2 = lyapunov_matrices(g, b.c1, b.c_sq, b.e_p_max_m)
    assert np.linalg.eigvalsh(Q - 2 * b.lambda_pf * W2)[0] >= -1e-9
    B = ((b.c1 / g.mass_kg + 1) * 0.001 + 0.001) / (
        b.lambda_pf * np.linalg.eigvalsh(W2)[0] * 0.9)
    assert B <= min(b.e_p_max_m, (1 - b.c_sq) * b.c_sq) * (1 + 1e-9)
    assert b.rho_m == pytest.approx(b.k_pf * B)
    # error_scale: the factor of (γ_T, γ_ω) that (5.18) still admits on the same grid
    assert ultimate_bound(g, 0.001 * 0.99 * b.error_scale, 0.001 * 0.99 * b.error_scale).feasible
    worse = ultimate_bound(g, 0.001 * 1.01 * b.error_scale, 0.001 * 1.01 * b.error_scale)
    assert not worse.feasible and "times smaller" in worse.reason


def _fly(cfg: ControllerConfig, gamma_T_n: float, gamma_omega_radps: float, rate_hz: float,
         duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ideal model (5.1) tracking a climbing circle from 4 cm off the target at rest, with
    autopilot errors of exactly the given size pushed against the law: the thrust error
    opposes e_v along b̂3, the rate error points along e_R̃. Returns t, ‖x_pf‖, ‖e_p‖."""
    params = QuadrotorParams(linear_drag_n_s_per_m=0.0, hover_thrust_norm=cfg.hover_thrust_norm,
                             max_rate_frd=BIG_RATES)
    curve = Bernstein.approximate(
        lambda t: np.array([2 * math.cos(0.2 * t), 2 * math.sin(0.2 * t), 3 + 0.05 * t]),
        10, 0.0, 12.0)
    vt = VirtualTarget([curve])
    sim = QuadrotorSim(1, params, ideal_inner_loop=True)
    sim.reset(0, frames.enu_to_ned(curve(0.0) + [0.02, -0.03, 0.02]),
              frames.yaw_ned_from_yaw_enu(0.3))
    ctl = VTController(cfg, FixedHeading(0.3))
    rows = []
    for _ in range(int(duration_s * rate_hz)):
        s = sim.state(0)
        state = VehicleState(frames.ned_to_enu(s.p_ned), frames.ned_to_enu(s.v_ned),
                             frames.R_enu_flu_from_R_ned_frd(s.R_ned_frd),
                             frames.omega_frd_to_flu(s.omega_frd), s.t_s)
        cmd = ctl.step(state, vt.at(state.t))
        assert not cmd.hold
        err = cmd.errors
        rows.append((state.t, np.linalg.norm(np.concatenate([err.e_p_enu, err.e_v_enu,
                                                             err.e_R])),
                     np.linalg.norm(err.e_p_enu)))
        along = float(err.e_v_enu @ state.R_enu_flu[:, 2])
        d_thrust = -gamma_T_n * (1.0 if along >= 0.0 else -1.0)
        n_R = float(np.linalg.norm(err.e_R))
        d_omega = gamma_omega_radps * (err.e_R / n_R if n_R > 1e-12 else np.array([1.0, 0, 0]))
        sim.step(1.0 / rate_hz, frames.omega_flu_to_frd(cmd.omega_flu + d_omega)[None, :],
                 [cfg.thrust_norm_from_n(cmd.thrust_n + d_thrust)])
    t, x, e_p = np.array(rows).T
    return t, x, e_p


def test_lemma2_envelope_holds_on_the_ideal_model():
    """(5.16): ‖x_pf(t)‖ ≤ k_pf ‖x_pf(0)‖ e^{−λ_pf t} for all t from x_pf(0) in Ω_pf, with the
    λ_pf, k_pf computed for that domain (e_p,max = 5 cm, c² = 0.1). The flight converges much
    faster than λ_pf: the lemma is a (very) conservative guarantee."""
    t, x, e_p = _fly(STRONG, 0.0, 0.0, 500.0, 4.0)
    rate = convergence_rate(VTGains.from_config(STRONG), 0.05, 0.1)
    assert e_p[0] <= 0.05 and rate.lambda_pf > 0.0
    envelope = rate.k_pf * x[0] * np.exp(-rate.lambda_pf * t)
    slack = float((envelope - x).min())
    fitted = -np.polyfit(t[(t > 0.5) & (x > 1e-9)], np.log(x[(t > 0.5) & (x > 1e-9)]), 1)[0]
    print(f"λ_pf = {rate.lambda_pf:.3f}/s (k_pf {rate.k_pf:.2f}), flown decay "
          f"{fitted:.2f}/s, min envelope slack {slack:.3g}")
    assert slack >= 0.0
    assert fitted > rate.lambda_pf


def test_lemma3_bound_holds_with_autopilot_errors_at_the_bound():
    """Lemma 3 with |T_c − T| = γ_T = 1 mN and ‖ω_c − ω‖ = γ_ω = 1 mrad/s, pushed against the
    law all the time: after the transient (5.19) ‖x_pf‖ stays below ρ (5.20), and so does
    ‖e_p‖. Measured: the flown bound is a small fraction of ρ."""
    b = ultimate_bound(VTGains.from_config(STRONG), 0.001, 0.001)
    assert b.feasible, b.reason
    t, x, e_p = _fly(STRONG, 0.001, 0.001, 500.0, 6.0)
    envelope = np.maximum(b.k_pf * x[0] * np.exp(-b.lambda_pf * (1 - b.delta_lambda) * t),
                          b.rho_m)
    late = t > 3.0
    print(f"ρ = {b.rho_m:.3f} m (λ_pf {b.lambda_pf:.3f}/s, k_pf {b.k_pf:.2f}, e_p,max "
          f"{b.e_p_max_m:.3f} m, c² {b.c_sq:.3f}); flown after 3 s ‖x_pf‖ ≤ "
          f"{x[late].max():.4f}, ‖e_p‖ ≤ {e_p[late].max():.5f} m")
    assert e_p[0] <= b.e_p_max_m                              # x_pf(0) in Ω_pf (5.15)
    assert np.all(x <= envelope)
    assert x[late].max() < b.rho_m and e_p[late].max() < b.rho_m
    assert x[late].max() > 0.0


def test_cli_defaults_cover_the_mock_autopilot():
    """The disturbance bound `coopmav plan` assumes by default (γ_T = 0.02 N per kg,
    γ_ω = 0.02 rad/s) is what an undelayed inner loop (rate lag 50 ms on every axis, thrust
    lag 30 ms, drag compensated — the mock's before it took PX4's measured loop) achieves on
    smooth plans: |T_c − T| and ‖ω_c − ω‖, the command of one cycle against the state the
    next cycle measures, stay below it. PX4's measured loop (the mock's defaults: 32 ms
    delay on roll/pitch, 120 ms + 325 ms lag on yaw) does not: 0.025 N and 0.41 rad/s here
    with kR_yaw = MC_YAW_P / 2, and the thesis's kR_yaw = 5 1/s limit-cycles in yaw."""
    params = QuadrotorParams(rate_time_constant_s=0.05, yaw_rate_time_constant_s=0.05,
                             input_delay_s=0.0, yaw_input_delay_s=0.0, thrust_input_delay_s=0.0)
    cfg = ControllerConfig(mass_kg=params.mass_kg, drag_n_s_per_m=params.linear_drag_n_s_per_m)
    worst_T = worst_w = 0.0
    for seed in range(3):
        rng = np.random.default_rng(10 + seed)
        cpts = np.vstack([rng.uniform(-2.0, 2.0, (2, 7)), rng.uniform(1.5, 3.5, (1, 7))])
        vt = VirtualTarget([Bernstein(cpts, 0.0, 16.0)])
        sim = QuadrotorSim(1, params, seed=seed)
        sim.reset(0, frames.enu_to_ned(cpts[:, 0]), 0.0)
        ctl = VTController(cfg, FixedHeading(0.3))
        last = None
        for k in range(1600):
            s = sim.state(0)
            omega_flu = frames.omega_frd_to_flu(s.omega_frd)
            state = VehicleState(frames.ned_to_enu(s.p_ned), frames.ned_to_enu(s.v_ned),
                                 frames.R_enu_flu_from_R_ned_frd(s.R_ned_frd), omega_flu, s.t_s)
            if last is not None and k > 100:   # after the first second's transient
                worst_T = max(worst_T, abs(last.thrust_n - s.thrust_n))
                worst_w = max(worst_w, float(np.linalg.norm(last.omega_flu - omega_flu)))
            last = ctl.step(state, vt.at(state.t))
            sim.step(0.01, frames.omega_flu_to_frd(last.omega_flu)[None, :], [last.thrust_norm])
    print(f"mock autopilot: max |T_c − T| {worst_T:.4f} N, max ‖ω_c − ω‖ {worst_w:.4f} rad/s")
    assert 0.0 < worst_T < DEFAULT_THRUST_ERROR_N_PER_KG * params.mass_kg
    assert 0.0 < worst_w < DEFAULT_RATE_ERROR_RADPS


@pytest.fixture(scope="module")
def mission_file(tmp_path_factory):
    import yaml

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from mission_api import MISSION

    path = tmp_path_factory.mktemp("mission") / "m.yaml"
    path.write_text(yaml.safe_dump(MISSION))
    return path


def _plan_table(mission, out: Path, capsys, *extra: str) -> str:
    assert plan_main(["plan", str(mission), "-o", str(out), "-q", *extra]) == 0
    return " ".join(capsys.readouterr().out.split())   # the table, with its wrapping undone


def _margin(text: str) -> float:
    return float(text.split("separation margin covers 2ρ │ ")[1].split("margin over E ")[1]
                 .split()[0])


def test_coopmav_plan_reports_rho_and_whether_the_margin_covers_it(mission_file, tmp_path,
                                                                    capsys):
    """`coopmav plan` prints Lemma 3's ρ for the gains in use and whether the certified
    separation margin (min distance − E) covers 2ρ. The default gains have no guarantee
    (first test); gains that have one are judged against each plan's margin: the 2-vehicle
    swap's separation constraint is active (margin ≈ 0), the square swap keeps 0.73 m."""
    out = tmp_path / "plan.json"
    text = _plan_table(mission_file, out, capsys)
    assert "tracking bound ρ (Lemma 3)" in text and "no guarantee" in text
    assert "separation margin covers 2ρ │ no" in text and "2ρ = unknown" in text
    b = ultimate_bound(VTGains.from_config(STRONG), 0.001, 0.001)
    strong = ("--gains", "10", "10", "50", "--thrust-error", "0.001", "--rate-error", "0.001")
    for mission, covered in ((mission_file, False), ("square_swap_8", True)):
        text = _plan_table(mission, out, capsys, *strong)
        assert f"{b.rho_m:.4g} m" in text and f"2ρ = {2 * b.rho_m:.3g} m" in text
        assert (_margin(text) >= 2 * b.rho_m) is covered, text
        assert f"covers 2ρ │ {'yes' if covered else 'no'}" in text
    assert plan_main(["plan", str(mission_file), "-q", "--thrust-error", "-1"]) == 2


def test_tracking_allowance_is_planned_and_counted_in_the_margin(mission_file, tmp_path,
                                                                 capsys):
    """`separation.tracking_allowance` a: the curves are certified ≥ E + 2a apart (the swap's
    separation is active, so its certified minimum moves from ≈ E to ≈ E + 2a), the table
    says what is flown and what planned, and the margin over E counts the allowance."""
    import yaml

    from planner.plan import Plan

    data = yaml.safe_load(mission_file.read_text())
    E = float(data["separation"]["distance"])
    data["separation"]["tracking_allowance"] = 0.25
    padded = tmp_path / "padded.yaml"
    padded.write_text(yaml.safe_dump(data))
    plain_out, padded_out = tmp_path / "plain.json", tmp_path / "padded.json"
    _plan_table(mission_file, plain_out, capsys)
    text = _plan_table(padded, padded_out, capsys)
    assert f"E = {E:g} m flown; planned {E + 0.5:g} m" in text
    assert "allowance 0.25 m per vehicle" in text

    def closest(path: Path) -> float:
        plan = Plan.load(path)
        return min(c.lower for c in plan.certificates if c.kind in ("temporal", "spatial"))

    assert closest(plain_out) < E + 0.1   # active at E without the allowance
    assert closest(padded_out) >= E + 0.5 - 1e-6  # certified with it
    assert _margin(text) >= 0.5 - 1e-6
