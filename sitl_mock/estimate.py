"""EKF2-like estimate error for the mock — numeric core, no I/O.

PX4 does not report its true state: LOCAL_POSITION_NED and ATTITUDE carry EKF2's estimate,
which on SIH's simulated sensors wanders around the truth for seconds at a time. The mock
reproduces that with independent first-order Gauss–Markov (Ornstein–Uhlenbeck) errors, per
vehicle and axis,

    ė = −e / τ + σ √(2 / τ) w          (w white, unit intensity)

stationary with standard deviation σ and autocorrelation exp(−|Δt| / τ), on

- position (NED, m): horizontal and vertical axes each have their own σ and τ;
- velocity (NED, m/s): likewise;
- attitude: a small rotation vector δ (FRD, rad) with R̂ = R exp(δ^): roll/pitch and yaw.

The estimate is reported (and used by the mock's own position controller, as PX4's
controllers use EKF2's output) as truth + error; nothing is added to the truth itself.
What the model leaves out: in flight PX4's v̂ was biased against its own d/dt p̂ and
against the truth by ≈ −0.13 m/s east on all four vehicles (not on the ground), and its
position error is smoother than first-order (see `PX4_LIKE`).

The errors are stepped exactly (``e ← φ e + σ √(1 − φ²) n``, φ = exp(−dt / τ)), so the
statistics do not depend on the physics step. Each vehicle draws from its own
``numpy.random.default_rng((seed, 2, vehicle))``: a run is the same for the same seed, and
a vehicle's error does not change when the fleet grows.

``fit_gauss_markov(dt_s, e)`` is the estimator used both to fit `PX4_LIKE` from PX4
captures (``bench/capture_px4_estimate.py``) and by the unit test of this model.

Public API::

    EstimateErrorParams(...)        σ and τ of each error (PX4_LIKE, IDEAL)
    EstimateError(n, params, seed)  .step(dt_s) / .apply(p_ned, v_ned, R_ned_frd)
    fit_gauss_markov(dt_s, e)       → (σ, τ) of uniformly sampled series
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class EstimateErrorParams:
    """Standard deviations σ and correlation times τ of the estimate errors (SI units).

    A σ of 0 turns that error off; `IDEAL` (all 0) reports the truth exactly.
    """

    sigma_p_xy_m: float = 0.0
    tau_p_xy_s: float = 1.0
    sigma_p_z_m: float = 0.0
    tau_p_z_s: float = 1.0
    sigma_v_xy_mps: float = 0.0
    tau_v_xy_s: float = 1.0
    sigma_v_z_mps: float = 0.0
    tau_v_z_s: float = 1.0
    sigma_tilt_rad: float = 0.0
    """Roll and pitch error (x and y of δ, FRD)."""
    tau_tilt_s: float = 1.0
    sigma_yaw_rad: float = 0.0
    tau_yaw_s: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"EstimateErrorParams.{f.name} must be a finite number")
            if f.name.startswith("tau") and value <= 0.0:
                raise ValueError(f"EstimateErrorParams.{f.name} must be > 0, got {value}")
            if value < 0.0:
                raise ValueError(f"EstimateErrorParams.{f.name} must be >= 0, got {value}")

    @property
    def ideal(self) -> bool:
        """True when every σ is 0: the estimate is the truth."""
        return not any(getattr(self, f.name) for f in fields(self) if f.name.startswith("sigma"))

    def sigma_tau(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(σ (9,), τ (9,)) for the 9 error components p_ned, v_ned, δ_frd in that order."""
        sigma = [self.sigma_p_xy_m] * 2 + [self.sigma_p_z_m] \
            + [self.sigma_v_xy_mps] * 2 + [self.sigma_v_z_mps] \
            + [self.sigma_tilt_rad] * 2 + [self.sigma_yaw_rad]
        tau = [self.tau_p_xy_s] * 2 + [self.tau_p_z_s] + [self.tau_v_xy_s] * 2 \
            + [self.tau_v_z_s] + [self.tau_tilt_s] * 2 + [self.tau_yaw_s]
        return np.array(sigma), np.array(tau)


IDEAL = EstimateErrorParams()
"""The estimate is the truth (controller proofs, unit tests that need exactness)."""

PX4_LIKE = EstimateErrorParams(
    sigma_p_xy_m=0.096, tau_p_xy_s=9.0, sigma_p_z_m=0.17, tau_p_z_s=15.0,
    sigma_v_xy_mps=0.15, tau_v_xy_s=1.7, sigma_v_z_mps=0.12, tau_v_z_s=1.4,
    sigma_tilt_rad=math.radians(0.8), tau_tilt_s=3.0,
    sigma_yaw_rad=math.radians(2.5), tau_yaw_s=10.0)
"""EKF2 on PX4 SITL (SIH, PX4 commit 752ecd3d, default EKF2/SIH parameters) as fitted by
``bench/capture_px4_estimate.py``: LOCAL_POSITION_NED and ATTITUDE against SIH's ground
truth (HIL_STATE_QUATERNION), 4 vehicles, 50 Hz, with `fit_gauss_markov`.

- σ of position and velocity: the 4-vehicle crossing (coopmav flying, ≈ 15 s airborne per
  vehicle, rms over vehicles and axes): p_xy 0.096 m (0.050–0.147 per axis and vehicle),
  p_z 0.17 m (0.13–0.23), v_xy 0.15 m/s (0.10–0.21), v_z 0.12 m/s (0.08–0.19). On the
  ground the same EKF2 is far quieter (p_xy 0.045, p_z 0.069 m, v 0.017–0.024 m/s): the
  error grows with the motion, so the flight values are the ones a mission meets.
- τ: the flights are too short to resolve them fully (searched up to 30 % of the record they
  give p_xy 2.1 s, p_z 2.3 s, v_xy 1.7 s, v_z 1.4 s, biased low by the mean the short record
  absorbs); 120 s on the ground give p_xy 3.2 s, p_z 5.7 s. Velocity takes the flight
  values: their increments match PX4's (rms of e_v(t + h) − e_v(t) over √2 at h = 0.1, 0.4,
  1, 2 s: PX4 0.059, 0.064, 0.093, 0.133 m/s in xy; the model 0.036, 0.069, 0.100, 0.125).
  EKF2's position error is smoother than a first-order process: its increments grow
  linearly with h (0.006, 0.021, 0.044, 0.075 m in xy at h = 0.1, 0.4, 1, 2 s; z 0.008,
  0.028, 0.063, 0.110 m), a first-order process grows as √h, so no one τ matches all h.
  Position takes the σ of the flights and the τ whose increment at h = 0.4 s — the time
  scale the tracking loop reacts on — is PX4's: τ = 9 s (xy: 0.010, 0.020, 0.031, 0.043 m)
  and 15 s (z: 0.028 m at 0.4 s). With the ground's τ = 3 s the increments at 0.4 s were
  1.7× PX4's and the mock tracked about twice as badly as PX4 (``bench/bench_px4.py``).
- attitude: the in-flight error averaged over 1 s (the raw error is dominated by the ≈ 2 Hz
  attitude motion against the truth's receive-time stamps): tilt 0.46–1.1° (rms 0.77°),
  yaw 1.5–4.0° (rms 2.7°), τ 0.9–4.1 s (tilt) and ≈ 2 s (yaw, the record's limit); on the
  ground τ is 2.6–5.9 s (tilt) and 10–15 s (yaw). Taken: tilt 0.8° / 3 s, yaw 2.5° / 10 s.
- lag: the shift of the truth that best matches v̂ was −30…+70 ms across the vehicles,
  inside the uncertainty of the receive-time stamps: no estimate lag is modelled.
"""


class EstimateError:
    """The estimate errors of ``n`` vehicles (see the module docstring)."""

    def __init__(self, n: int, params: EstimateErrorParams = PX4_LIKE, seed: int = 0) -> None:
        if not isinstance(params, EstimateErrorParams):
            raise ValueError("params must be an EstimateErrorParams")
        self.n = n
        self.params = params
        self._sigma, self._tau = params.sigma_tau()
        self._rngs = [np.random.default_rng((seed, 2, i)) for i in range(n)]
        # Start stationary: the estimate has been wandering since boot.
        self.e = self._sigma * np.array([r.standard_normal(9) for r in self._rngs])
        self._dt_s = math.nan
        self._phi = np.ones(9)
        self._kick = np.zeros(9)

    @property
    def p_ned(self) -> NDArray[np.float64]:
        """Position errors (n, 3), m."""
        return self.e[:, 0:3]

    @property
    def v_ned(self) -> NDArray[np.float64]:
        """Velocity errors (n, 3), m/s."""
        return self.e[:, 3:6]

    @property
    def delta_frd(self) -> NDArray[np.float64]:
        """Attitude errors (n, 3): rotation vectors, rad, R̂ = R exp(δ^)."""
        return self.e[:, 6:9]

    def step(self, dt_s: float) -> None:
        """Advance every error by ``dt_s`` seconds (exact discretisation)."""
        if self.params.ideal:
            return
        if dt_s != self._dt_s:
            self._dt_s = dt_s
            self._phi = np.exp(-dt_s / self._tau)
            self._kick = self._sigma * np.sqrt(1.0 - self._phi ** 2)
        noise = np.array([r.standard_normal(9) for r in self._rngs])
        self.e = self._phi * self.e + self._kick * noise

    def apply(self, p_ned: NDArray[np.float64], v_ned: NDArray[np.float64],
              R_ned_frd: NDArray[np.float64]):
        """(p̂, v̂, R̂) = truth + error for arrays (n, 3), (n, 3), (n, 3, 3); new arrays."""
        if self.params.ideal:
            return p_ned, v_ned, R_ned_frd
        return (p_ned + self.p_ned, v_ned + self.v_ned,
                R_ned_frd @ Rotation.from_rotvec(self.delta_frd).as_matrix())


def fit_gauss_markov(dt_s: float, e: NDArray[np.float64],
                     max_lag_fraction: float = 0.1) -> tuple[float, float]:
    """(σ, τ) of a first-order Gauss–Markov process from samples ``e`` (k,) taken every
    ``dt_s``: σ the standard deviation about the mean, τ where the autocorrelation first
    falls to 1/e (linear interpolation between lags). The ACF is searched up to a tenth of
    the record only (beyond, few products remain); ValueError if it does not fall to 1/e
    there: the record is shorter than ≈ 10 τ. A record of a few tens of τ still
    underestimates both a little (the mean absorbs the slowest part)."""
    x = np.asarray(e, dtype=float)
    if x.ndim != 1 or x.size < 4 or not np.all(np.isfinite(x)):
        raise ValueError("e must be a 1-D series of >= 4 finite samples")
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    x = x - x.mean()
    var = float(np.mean(x * x))
    if var == 0.0:
        return 0.0, math.nan
    k = x.size
    spec = np.fft.rfft(x, 2 * k)
    acf = np.fft.irfft(spec * np.conj(spec))[:k] / (var * np.arange(k, 0, -1))
    below = np.flatnonzero(acf[: max(2, int(k * max_lag_fraction))] < math.exp(-1.0))
    if not below.size:
        raise ValueError("the autocorrelation never falls to 1/e: record too short")
    j = int(below[0])
    a, b = acf[j - 1], acf[j]
    lag = (j - 1) + (a - math.exp(-1.0)) / (a - b)
    return math.sqrt(var), lag * dt_s
