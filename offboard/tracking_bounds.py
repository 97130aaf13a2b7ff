"""Guarantees of the VT law from its proofs: Lemma 2's rate λ_pf and Lemma 3's bound ρ (ch. 5).

Numeric core, no I/O. The thesis proves, for the law (5.5)/(5.11)/(5.12) with force gains
k_p (N/m), k_v (N·s/m), attitude gain k_R (1/s) and mass m, with the Lyapunov function
(B.16) V = k_p/2 ‖e_p‖² + m/2 ‖e_v‖² + Ψ(R̃) + c₁ e_pᵀ e_v and free parameters c₁ > 0,
c² < 1/2, e_p,max > 0:

- Lemma 2 (ideal autopilot): if Q − 2 λ_pf W₂ ⪰ 0 (B.25), with Q of (B.24) and W₁, W₂ of
  (5.17), then ‖x_pf(t)‖ ≤ k_pf ‖x_pf(0)‖ e^{−λ_pf t} on Ω_pf = {Ψ ≤ c², ‖e_p‖ ≤ e_p,max}
  (5.15), k_pf = √(λ_max(W₂)/λ_min(W₁)) (5.16), and λ_pf < c₁(1 − c²)/m (5.14);
- Lemma 3 (autopilot errors |T_c − T| ≤ γ_T, ‖ω_c − ω‖ ≤ γ_ω): if in addition
  B = ((c₁/m + 1) γ_T + γ_ω) / (λ_pf λ_min(W₂) δ_λ) ≤ min(e_p,max, (1 − c²) c²) (5.18),
  0 < δ_λ < 1, then x_pf is ultimately bounded by ρ = k_pf B (5.21), where
  x_pf = [e_p; e_v; e_R̃] (5.13) — so ‖e_p‖ ≤ ρ too.

The lemmas only claim that suitable gains exist; this module evaluates the printed
conditions for given gains: `convergence_rate` finds the largest λ_pf (B.25) allows for a
domain (e_p,max, c²), `ultimate_bound` the least ρ over (c₁, c², e_p,max) on a grid (any
feasible point gives a valid bound; the grid only affects how tight it is), and
`min_attitude_gain` the least k_R for which (B.25) has any solution. Q (B.24) is used as
printed, including the thesis's bound (B.15) ‖e_R̃‖ ≤ c², which is looser than what Ψ ≤ c²
gives (‖e_R̃‖² = Ψ(2 − Ψ) ≤ 2c²): the numbers are the thesis's, not a re-derivation.

The conditions are conservative — ‖X‖ ≤ (… + 2 m g)‖e_R̃‖ (B.21) puts m g into Q's
off-diagonal — and the thesis's own gains (k_p = k_v = 3, k_R = 5 at m = 1 kg) satisfy
neither (B.25) nor even positivity of its e_p–e_v block, although the closed loop converges
(tests/test_control_closed_loop.py). Gains use the thesis's units; `VTGains.from_config`
converts a `ControllerConfig` (whose kp, kv are per unit mass).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from offboard.controller_config import ControllerConfig

FloatArray = NDArray[np.float64]

DEFAULT_THRUST_ERROR_N_PER_KG = 0.02
"""γ_T per kg of vehicle that `coopmav plan` assumes: an undelayed thrust loop (30 ms lag)
stays below it on smooth plans (tests/test_control_bounds.py)."""
DEFAULT_RATE_ERROR_RADPS = 0.02
"""γ_ω that `coopmav plan` assumes: an undelayed rate loop (50 ms lag) stays below it on
smooth plans (tests/test_control_bounds.py). PX4 SITL's inner loop as measured (the mock's
default `sitl_mock.dynamics.QuadrotorParams`: 32 ms delay on roll/pitch) does worse."""


@dataclass(frozen=True)
class VTGains:
    """Gains of (5.5)/(5.12) in the thesis's units: mass_kg, kp_n_per_m (k_p),
    kv_n_s_per_m (k_v), kR_per_s (k_R), g_mps2."""

    mass_kg: float
    kp_n_per_m: float
    kv_n_s_per_m: float
    kR_per_s: float
    g_mps2: float = 9.80665

    def __post_init__(self) -> None:
        for name in ("mass_kg", "kp_n_per_m", "kv_n_s_per_m", "kR_per_s", "g_mps2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"VTGains.{name} must be a finite number > 0, got {value!r}")

    @classmethod
    def from_config(cls, config: ControllerConfig) -> VTGains:
        """The gains a `ControllerConfig` flies: k_p = m kp, k_v = m kv, k_R = kR."""
        return cls(config.mass_kg, config.kp_n_per_m, config.kv_n_s_per_m, config.kR,
                   config.g_mps2)


def lyapunov_matrices(gains: VTGains, c1: float, c_sq: float,
                      e_p_max: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(Q, W₁, W₂): Q of (B.24) and W₁, W₂ of (5.17), each (3, 3), acting on
    (‖e_p‖, ‖e_v‖, ‖e_R̃‖)."""
    Q, W1, W2 = _matrices(gains, np.asarray(c1, float), np.asarray(c_sq, float),
                          np.asarray(e_p_max, float))
    return Q, W1, W2


def _matrices(gains: VTGains, c1: FloatArray, c_sq: FloatArray, e: FloatArray):
    """Batched (…, 3, 3) Q (B.24), W₁, W₂ (5.17) over broadcast c1, c_sq, e (W₁, W₂ over
    broadcast c1, c_sq only)."""
    m, kp, kv, kR, g = (gains.mass_kg, gains.kp_n_per_m, gains.kv_n_s_per_m, gains.kR_per_s,
                        gains.g_mps2)
    c1_w, c_sq_w = np.broadcast_arrays(c1, c_sq)
    W1 = np.zeros(c1_w.shape + (3, 3))
    W1[..., 0, 0] = 0.5 * kp
    W1[..., 0, 1] = W1[..., 1, 0] = -0.5 * c1_w
    W1[..., 1, 1] = 0.5 * m
    W1[..., 2, 2] = 1.0
    W2 = W1.copy()
    W2[..., 2, 2] = 1.0 / (1.0 - c_sq_w)
    c1, c_sq, e = np.broadcast_arrays(c1, c_sq, e)
    Q = np.zeros(c1.shape + (3, 3))
    Q[..., 0, 0] = c1 * (kp - 1.0) / m * (1.0 - c_sq)
    Q[..., 0, 1] = Q[..., 1, 0] = -0.5 * (c1 * (kv + 1.0) / m * (1.0 + c_sq) + 1.0)
    Q[..., 0, 2] = Q[..., 2, 0] = -g * c1
    Q[..., 1, 1] = (kv - 1.0) * (1.0 - c_sq) - c1
    Q[..., 1, 2] = Q[..., 2, 1] = -0.5 * (kp + 1.0) * e - m * g
    Q[..., 2, 2] = kR
    return Q, W1, W2


class _Rates:
    """λ(c₁, c², e) = the largest λ with Q − 2λW₂ ⪰ 0 (B.25), capped by (5.14), on a grid of
    (c₁, c²) cells (W₁ and W₂ do not depend on e: factor them once). NaN where W₁ is not
    positive definite. Also λ_min(W₂) and k_pf (5.16) per cell."""

    def __init__(self, gains: VTGains, c1: FloatArray, c_sq: FloatArray) -> None:
        self.gains, self.c1, self.c_sq = gains, np.asarray(c1, float), np.asarray(c_sq, float)
        _, W1, W2 = _matrices(gains, self.c1, self.c_sq, np.zeros(()))
        w1, w2 = np.linalg.eigvalsh(W1), np.linalg.eigvalsh(W2)
        self.ok = w1[..., 0] > 0.0
        # W₂ = L Lᵀ: λ_min(L⁻¹ Q L⁻ᵀ) / 2 is the largest λ with Q − 2λW₂ ⪰ 0
        self.Li = np.linalg.inv(np.linalg.cholesky(
            np.where(self.ok[..., None, None], W2, np.eye(3))))
        self.w2_min = w2[..., 0]
        self.k_pf = np.sqrt(w2[..., -1] / np.where(self.ok, w1[..., 0], np.nan))

    def __call__(self, e: FloatArray) -> FloatArray:
        """λ for e_p,max = e, broadcast against the cells (trailing axes allowed)."""
        e = np.asarray(e, float)
        extra = e.ndim - self.c1.ndim if e.ndim > self.c1.ndim else 0
        c1, c_sq = (x.reshape(x.shape + (1,) * extra) for x in (self.c1, self.c_sq))
        Li = self.Li.reshape(self.Li.shape[:-2] + (1,) * extra + (3, 3))
        Q = _matrices(self.gains, c1, c_sq, e)[0]
        lam = 0.5 * np.linalg.eigvalsh(Li @ Q @ np.swapaxes(Li, -1, -2))[..., 0]
        lam = np.minimum(lam, c1 * (1.0 - c_sq) / self.gains.mass_kg)
        ok = self.ok.reshape(self.ok.shape + (1,) * extra)
        return np.where(ok, lam, np.nan)


@dataclass(frozen=True)
class ConvergenceRate:
    """Lemma 2 for one domain Ω_pf (5.15): rate lambda_pf (1/s), overshoot k_pf (5.16), and
    the free parameter c1 that achieves them; lambda_pf = 0 (k_pf, c1 NaN) when (B.25) has
    no solution."""

    lambda_pf: float
    k_pf: float
    c1: float
    c_sq: float
    e_p_max_m: float


def _bounded_minimum(f: Callable[[float], float], a: float, b: float) -> tuple[float, float]:
    """(x, f(x)) at the minimum of f on [a, b] to 1e-10 in x (bounded Brent). scipy.optimize
    is imported here, when a grid minimum is refined, not with the module: it takes longer
    to import than `coopmav plan` takes to solve (and gains without a solution of (B.25)
    never get here)."""
    from scipy.optimize import minimize_scalar

    res = minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-10})
    return float(res.x), float(res.fun)


def _c1_range(gains: VTGains) -> tuple[float, float]:
    """c₁ ∈ (0, √(k_p m)) keeps W₁ positive definite."""
    return 1e-9, math.sqrt(gains.kp_n_per_m * gains.mass_kg) * (1.0 - 1e-9)


def convergence_rate(gains: VTGains, e_p_max_m: float, c_sq: float) -> ConvergenceRate:
    """The largest λ_pf Lemma 2 guarantees on Ω_pf = {Ψ ≤ c_sq, ‖e_p‖ ≤ e_p_max_m}."""
    if not (math.isfinite(e_p_max_m) and e_p_max_m > 0.0):
        raise ValueError(f"e_p_max_m must be finite and > 0, got {e_p_max_m}")
    if not 0.0 < c_sq < 0.5:
        raise ValueError(f"c_sq must be in (0, 1/2), got {c_sq}")
    lo, hi = _c1_range(gains)
    c1_grid = np.geomspace(lo * 1e3, hi, 400)
    lam = _Rates(gains, c1_grid, np.full_like(c1_grid, c_sq))(np.full_like(c1_grid, e_p_max_m))
    k = int(np.nanargmax(lam))

    def rate(c1: float) -> _Rates:
        return _Rates(gains, np.array([c1]), np.array([c_sq]))

    def neg(c1: float) -> float:
        return -float(rate(c1)(np.array([e_p_max_m]))[0])

    a, b = c1_grid[max(k - 1, 0)], c1_grid[min(k + 1, c1_grid.size - 1)]
    x, f = _bounded_minimum(neg, a, b)
    c1 = x if -f > lam[k] else float(c1_grid[k])
    cell = rate(c1)
    lam_best = float(cell(np.array([e_p_max_m]))[0])
    if not lam_best > 0.0:
        return ConvergenceRate(0.0, math.nan, math.nan, c_sq, e_p_max_m)
    return ConvergenceRate(lam_best, float(cell.k_pf[0]), c1, c_sq, e_p_max_m)


def min_attitude_gain(gains: VTGains) -> float:
    """The least k_R (1/s) for which (B.25) has a solution with these k_p, k_v, m (inf when
    the e_p–e_v block of Q is not positive definite for any c₁). Q worsens as c² and
    e_p,max grow, so the infimum is taken at c², e_p,max → 0 and λ_pf → 0: k_R must exceed
    the Schur complement uᵀA⁻¹u of Q's upper-left block A with its third column u."""
    lo, hi = _c1_range(gains)

    def needs(c1: FloatArray) -> FloatArray:
        """uᵀA⁻¹u per c₁ (inf where A is not positive definite), batched over c₁."""
        Q = _matrices(gains, c1, np.zeros(()), np.zeros(()))[0]
        A, u = Q[..., :2, :2], Q[..., :2, 2]
        out = np.full(c1.shape, math.inf)
        pd = np.linalg.eigvalsh(A)[..., 0] > 0.0
        out[pd] = np.sum(u[pd] * np.linalg.solve(A[pd], u[pd][..., None])[..., 0], axis=-1)
        return out

    def need(c1: float) -> float:
        return float(needs(np.array([c1]))[0])

    grid = np.geomspace(lo * 1e3, hi, 400)
    values = needs(grid)  # one batched call: `coopmav plan` prints this bound every run
    if not np.isfinite(values).any():
        return math.inf
    k = int(np.argmin(values))
    _, f = _bounded_minimum(need, grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)])
    return float(min(f, values[k]))


@dataclass(frozen=True)
class TrackingBound:
    """Lemma 3's ultimate bound for autopilot errors gamma_T_n (N), gamma_omega_radps (rad/s).

    feasible: (B.25) and (5.18) hold at the parameters found; then ‖x_pf(t)‖ ≤ rho_m for
    t ≥ T_b from any x_pf(0) in Ω_pf (c_sq, e_p_max_m), converging at
    λ_pf (1 − δ_λ) before. Otherwise rho_m is inf and reason says what fails;
    error_scale is the factor by which (γ_T, γ_ω) would have to shrink for (5.18) to hold
    (inf when (B.25) itself has no solution). min_kR_per_s: `min_attitude_gain`.
    """

    feasible: bool
    rho_m: float
    lambda_pf: float
    k_pf: float
    c1: float
    c_sq: float
    e_p_max_m: float
    delta_lambda: float
    gamma_T_n: float
    gamma_omega_radps: float
    error_scale: float
    min_kR_per_s: float
    reason: str


def ultimate_bound(gains: VTGains, gamma_T_n: float, gamma_omega_radps: float,
                   delta_lambda: float = 0.9) -> TrackingBound:
    """The least ρ (5.21) over a grid of (c₁, c², e_p,max) satisfying (B.25) and (5.18).

    delta_lambda: δ_λ ∈ (0, 1) of Lemma 3 (larger: smaller ρ, slower approach to it)."""
    for name, value in (("gamma_T_n", gamma_T_n), ("gamma_omega_radps", gamma_omega_radps)):
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if not 0.0 < delta_lambda < 1.0:
        raise ValueError(f"delta_lambda must be in (0, 1), got {delta_lambda}")
    kR_min = min_attitude_gain(gains)

    def fail(reason: str, scale: float) -> TrackingBound:
        return TrackingBound(False, math.inf, math.nan, math.nan, math.nan, math.nan,
                             math.nan, delta_lambda, gamma_T_n, gamma_omega_radps, scale,
                             kR_min, reason)

    if math.isinf(kR_min):
        return fail("(B.25) has no solution: the e_p–e_v block of Q (B.24) is not positive "
                    f"definite for any c1 with k_p = {gains.kp_n_per_m:g} N/m, "
                    f"k_v = {gains.kv_n_s_per_m:g} N·s/m, m = {gains.mass_kg:g} kg", math.inf)
    if gains.kR_per_s <= kR_min:
        return fail(f"(B.25) has no solution: k_R = {gains.kR_per_s:g} 1/s, it needs "
                    f"k_R > {kR_min:.4g} 1/s with these k_p, k_v, m", math.inf)
    lo, hi = _c1_range(gains)
    c1, c_sq = (a.ravel() for a in np.meshgrid(np.geomspace(lo * 1e6, hi, 48),
                                               np.linspace(0.005, 0.495, 32), indexing="ij"))
    cap = (1.0 - c_sq) * c_sq  # (5.18): B ≤ min(e_p,max, (1 − c²) c²)
    # B grows with e_p,max (Q's (2, 3) entry does): per (c₁, c²) cell find the least e on a
    # coarse grid with B(e) ≤ e, then bisect between it and the grid point before.
    e_grid = np.geomspace(1e-7, 1e2, 28)
    rates = _Rates(gains, c1, c_sq)
    B, lam = _lemma3_B(rates, gamma_T_n, gamma_omega_radps, delta_lambda,
                       np.broadcast_to(e_grid, (c1.size, e_grid.size)))
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = float(np.nan_to_num(np.minimum(e_grid, cap[:, None]) / B, nan=0.0,
                                    posinf=np.inf).max())
    fits = (B <= e_grid) & (B <= cap[:, None])
    if not fits.any():
        return fail(f"(5.18) fails: the autopilot error bounds γ_T = {gamma_T_n:g} N, "
                    f"γ_ω = {gamma_omega_radps:g} rad/s would have to be {1 / scale:.3g} "
                    "times smaller", scale)
    cells = np.flatnonzero(fits.any(axis=1))
    first = np.argmax(fits[cells], axis=1)
    hi_e = e_grid[first]
    lo_e = np.where(first > 0, e_grid[np.maximum(first - 1, 0)], 0.0)
    rates = _Rates(gains, c1[cells], c_sq[cells])
    for _ in range(40):
        mid = 0.5 * (lo_e + hi_e)
        good = _lemma3_B(rates, gamma_T_n, gamma_omega_radps, delta_lambda, mid)[0] <= mid
        hi_e, lo_e = np.where(good, mid, hi_e), np.where(good, lo_e, mid)
    B, lam = _lemma3_B(rates, gamma_T_n, gamma_omega_radps, delta_lambda, hi_e)
    rho = rates.k_pf * B
    best = int(np.lexsort((-lam, rho))[0])  # the least ρ, then the fastest approach
    return TrackingBound(True, float(rho[best]), float(lam[best]), float(rates.k_pf[best]),
                         float(rates.c1[best]), float(rates.c_sq[best]), float(hi_e[best]),
                         delta_lambda, gamma_T_n, gamma_omega_radps, scale, kR_min, "")


def _lemma3_B(rates: _Rates, gamma_T_n: float, gamma_omega_radps: float, delta_lambda: float,
              e: FloatArray) -> tuple[FloatArray, FloatArray]:
    """B = ((c₁/m + 1) γ_T + γ_ω) / (λ_pf λ_min(W₂) δ_λ) of (5.18) and λ_pf, per cell at
    e_p,max = e ((cells,) or (cells, k)); B = inf where (B.25) has no λ_pf > 0."""
    lam = rates(e)
    shape = (-1,) + (1,) * (np.ndim(e) - 1)
    drive = (rates.c1 / rates.gains.mass_kg + 1.0) * gamma_T_n + gamma_omega_radps
    den = lam * rates.w2_min.reshape(shape) * delta_lambda
    with np.errstate(divide="ignore", invalid="ignore"):
        B = np.where(den > 0.0, drive.reshape(shape) / den, np.inf)
    return B, lam
