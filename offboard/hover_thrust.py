"""Online estimate of the hover thrust: the thrust fraction that balances gravity.

The thrust mapping of the VT law (`ControllerConfig.max_thrust_n`, the T_max of (5.11)
turned into PX4's normalised collective thrust) takes the hover thrust from PX4's
``MPC_THR_HOVER``; the law (5.5) has no integral action, so a vehicle whose true hover
thrust differs by δ flies a steady vertical error e_z ≈ −g δ / (u_h k_p) (PX4 SIH:
``MPC_THR_HOVER`` 0.5, true hover ≈ 0.49, e_z ≈ −25 mm at k_p = 6 1/s²). This module
estimates the true hover thrust from what the vehicle did with the thrust it was given,
so the mapping can use it; the law itself is unchanged.

It follows PX4's own estimator, ``src/modules/mc_hover_thrust_estimator/
zero_order_hover_thrust_ekf.cpp`` (state, measurement model, adaptive measurement noise,
innovation gate and recovery) and ``MulticopterHoverThrustEstimator.cpp`` (when it runs,
the noise scaling with speed, validity with a 2 s hysteresis), with its default
parameters (``hover_thrust_estimator_params.c``: HTE_HT_NOISE 0.0036, HTE_HT_ERR_INIT 0.1,
HTE_ACC_GATE 3, HTE_VZ_THR 2 m/s, HTE_VXY_THR 10 m/s). A one-state Kalman filter, the
state x_h (hover thrust) constant up to process noise, measuring the vertical
acceleration::

    a_up = g x_up / x_h − g,    H = ∂a_up/∂x_h = −g x_up / x_h²

a_up (m/s², ENU up positive) is the vehicle's vertical acceleration that the thrust
produced (what the caller measured, with any modelled drag added back), x_up the
commanded collective thrust's up component on the force-linear scale (thrust / T_max:
the normalised thrust through PX4's THR_MDL_FAC curve, times b̂3 · e3). The measurement
noise R is learnt from the residuals (R ← (1 − α) R + α (r² + H P H), α = dt/(2 s + dt),
clamped to [1, 400] m²/s⁴, after Akhlaghi et al. 2017 as PX4 cites it), scaled by
max(1, |v_up| − 2 + 1, ‖v_xy‖ − 10 + 1)² so that fast vertical motion (drag, prop wash)
weighs less. Numeric core, no I/O: the agent feeds it one sample per telemetry sample
while the vehicle flies and applies the estimate (`offboard.agent`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from offboard.controller_config import G_MPS2


@dataclass(frozen=True)
class HoverThrustParams:
    """PX4's hover-thrust-estimator tuning (``hover_thrust_estimator_params.c`` defaults).

    process_noise: HTE_HT_NOISE (thrust fraction per second; the state's random walk).
    initial_std: HTE_HT_ERR_INIT (thrust fraction; the prior's standard deviation).
    gate: HTE_ACC_GATE (innovation gate in standard deviations). vz_thr_mps /
    vxy_thr_mps: HTE_VZ_THR / HTE_VXY_THR (speeds above which the measurement noise grows).
    min_hover, max_hover: where the state is clamped (PX4's [0.1, 0.9]).
    valid_var: the variance under which the estimate becomes valid (PX4: 0.001), after
    valid_hold_s of it (PX4's hysteresis, 2 s).
    """

    process_noise: float = 0.0036
    initial_std: float = 0.1
    gate: float = 3.0
    vz_thr_mps: float = 2.0
    vxy_thr_mps: float = 10.0
    min_hover: float = 0.1
    max_hover: float = 0.9
    valid_var: float = 0.001
    valid_hold_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("process_noise", "initial_std", "gate", "vz_thr_mps", "vxy_thr_mps",
                     "valid_var"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"HoverThrustParams.{name} must be finite and > 0, "
                                 f"got {value!r}")
        if not 0.0 < self.min_hover < self.max_hover < 1.0:
            raise ValueError("HoverThrustParams needs 0 < min_hover < max_hover < 1, got "
                             f"{self.min_hover!r}, {self.max_hover!r}")
        if not (math.isfinite(self.valid_hold_s) and self.valid_hold_s >= 0.0):
            raise ValueError(f"HoverThrustParams.valid_hold_s must be finite and >= 0, "
                             f"got {self.valid_hold_s!r}")


_NOISE_TIME_CONSTANT_S = 2.0  # PX4 _noise_learning_time_constant
_LPF_TIME_CONSTANT_S = 1.0  # PX4 _lpf_time_constant
_ACC_VAR_INIT = 5.0  # PX4 resetAccelNoise(), m²/s⁴
_ACC_VAR_MIN, _ACC_VAR_MAX = 1.0, 400.0


class HoverThrustEstimator:
    """PX4's zero-order hover thrust EKF (see the module docstring) on the force-linear
    thrust scale.

    `update(dt_s, a_up_mps2, thrust_up, v_up_mps, v_xy_mps, airborne)` fuses one sample:
    dt_s since the previous sample (s, of the vehicle's clock), the vertical acceleration
    and thrust as in the module docstring, the vertical and horizontal speeds (for the
    noise scaling). Not `airborne` (on the ground, taking off, landing) nothing is fused
    and the estimate is no longer valid, but kept (PX4 resets only on disarm: `reset`). A
    sample with a non-finite value, a non-positive thrust or dt outside PX4's (1 ms, 1 s)
    is rejected and changes nothing. Returns whether the sample was fused.

    `hover_thrust` is the estimate (thrust fraction, in [min_hover, max_hover]),
    `variance` its variance, `valid` PX4's validity: variance under `valid_var` for
    `valid_hold_s` of fused samples (the first time also with the last innovation inside
    the gate). `accel_noise_var` is the learnt R (m²/s⁴).
    """

    def __init__(self, initial_hover_thrust: float,
                 params: HoverThrustParams | None = None) -> None:
        self.params = params if params is not None else HoverThrustParams()
        self.initial_hover_thrust = float(initial_hover_thrust)
        if not (self.params.min_hover <= self.initial_hover_thrust <= self.params.max_hover):
            raise ValueError(f"initial hover thrust {initial_hover_thrust!r} outside "
                             f"[{self.params.min_hover}, {self.params.max_hover}]")
        self.reset()

    def reset(self) -> None:
        """Back to the prior: the initial hover thrust with HTE_HT_ERR_INIT, R = 5."""
        p = self.params
        self.hover_thrust = self.initial_hover_thrust
        self.variance = p.initial_std ** 2
        self.accel_noise_var = _ACC_VAR_INIT
        self.innovation = 0.0
        self.test_ratio = 0.0
        self.fused = 0
        self.rejected = 0
        self.valid = False
        self._residual_lpf = 0.0
        self._signed_ratio_lpf = 0.0
        self._valid_for_s = 0.0

    def update(self, dt_s: float, a_up_mps2: float, thrust_up: float, v_up_mps: float,
               v_xy_mps: float, airborne: bool) -> bool:
        p = self.params
        if not airborne:
            self.valid = False
            self._valid_for_s = 0.0
            return False
        if not (math.isfinite(a_up_mps2) and math.isfinite(thrust_up)
                and math.isfinite(v_up_mps) and math.isfinite(v_xy_mps)
                and 0.001 < dt_s < 1.0 and thrust_up > 0.0):
            self.rejected += 1
            return False
        g = G_MPS2
        # predict: the state is constant, its variance grows (PX4: q dt²)
        self.variance += p.process_noise ** 2 * dt_s * dt_s
        scale = max(abs(v_up_mps) - p.vz_thr_mps + 1.0, v_xy_mps - p.vxy_thr_mps + 1.0, 1.0)
        R = self.accel_noise_var * scale * scale
        x_h = self.hover_thrust
        H = -g * thrust_up / (x_h * x_h)
        innov_var = max(H * self.variance * H + R, R)
        innov = a_up_mps2 - (g * thrust_up / x_h - g)
        ratio = innov * innov / (p.gate * p.gate * innov_var)
        residual = innov
        if ratio < 1.0:
            K = self.variance * H / innov_var
            self.hover_thrust = min(max(x_h + K * innov, p.min_hover), p.max_hover)
            self.variance = min(max((1.0 - K * H) * self.variance, 1e-10), 1.0)
            residual = a_up_mps2 - (g * thrust_up / self.hover_thrust - g)
        elif abs(self._signed_ratio_lpf) > 0.2:
            # Rejecting for a while: the hover thrust changed or the filter diverged.
            self.variance += 1e3 * p.process_noise ** 2 * dt_s
        alpha = dt_s / (_LPF_TIME_CONSTANT_S + dt_s)
        self._residual_lpf = (1.0 - alpha) * self._residual_lpf + alpha * residual
        self._signed_ratio_lpf = ((1.0 - alpha) * self._signed_ratio_lpf
                                  + alpha * math.copysign(min(ratio, 1.0), innov))
        beta = dt_s / (_NOISE_TIME_CONSTANT_S + dt_s)
        unbiased = residual - self._residual_lpf
        self.accel_noise_var = min(max(
            (1.0 - beta) * self.accel_noise_var
            + beta * (unbiased * unbiased + H * self.variance * H),
            _ACC_VAR_MIN), _ACC_VAR_MAX)
        self.innovation, self.test_ratio = innov, ratio
        self.fused += 1
        good = self.variance < p.valid_var and (self.valid or ratio < 1.0)
        self._valid_for_s = self._valid_for_s + dt_s if good else 0.0
        self.valid = self._valid_for_s >= p.valid_hold_s
        return True


__all__ = ["HoverThrustEstimator", "HoverThrustParams"]
