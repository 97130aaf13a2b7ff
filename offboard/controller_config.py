"""Per-vehicle parameters and gains of the VT law (`offboard.control`, thesis ch. 5):
`ControllerConfig`, the law's form (`VTLaw`) and gravity.

Plain values, numpy only: `coopmav plan` reads the default gains for Lemma 3's bound
(`offboard.tracking_bounds`) without loading the law itself (issue 16).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

G_MPS2 = 9.80665
"""Standard gravity, m/s² (PX4 ``CONSTANTS_ONE_G``)."""

VTLaw = Literal["printed", "saturated"]
"""Which form of (5.5) the controller evaluates (`offboard.control`'s docstring): the
thesis's, with the sign terms of Lemma 1, or coopmav's variant with saturation radii."""
LAWS: tuple[str, ...] = ("printed", "saturated")


@dataclass(frozen=True)
class ControllerConfig:
    """Per-vehicle parameters and gains of the VT law (SI units, rad).

    mass_kg: vehicle mass. hover_thrust_norm: PX4 ``MPC_THR_HOVER`` (normalised thrust that
    balances gravity). thrust_model_factor: PX4 ``THR_MDL_FAC`` (0 linear, 1 quadratic
    thrust curve). kp (1/s²), kv (1/s): translational gains per unit mass; the thesis's
    force gains are k_p = m kp, k_v = m kv (thesis: 3, 3 at m = 1 kg). kR (1/s): attitude
    gain of (5.12) as printed on the roll and pitch axes (thesis: 5); kR_yaw (1/s): on the
    yaw axis (K_R of (5.12) in `offboard.control`'s docstring; the thesis has one k_R).
    law: "printed" (5.5) with Lemma 1's sign terms, or "saturated" (`offboard.control`'s
    docstring). s_p (m), s_v (m/s): saturation radii of the "saturated" law only (the
    printed law's s_p, s_v are sign terms, not parameters).
    max_rate_flu: per-axis body-rate limits, rad/s (default PX4 MC_ROLLRATE_MAX /
    MC_PITCHRATE_MAX 220°/s, MC_YAWRATE_MAX 200°/s). g_mps2: gravity.
    drag_n_s_per_m: linear drag coefficient k_d to compensate (N·s/m; 0 = the thesis law;
    PX4 SIH ``SIH_KDV``).
    """

    mass_kg: float
    hover_thrust_norm: float = 0.5
    thrust_model_factor: float = 0.0
    kp: float = 3.0
    kv: float = 3.0
    kR: float = 5.0
    kR_yaw: float = 5.0
    s_p: float = 1.0
    s_v: float = 1.0
    max_rate_flu: tuple[float, float, float] = (
        math.radians(220.0), math.radians(220.0), math.radians(200.0))
    g_mps2: float = G_MPS2
    drag_n_s_per_m: float = 0.0
    law: VTLaw = "printed"

    def __post_init__(self) -> None:
        if self.law not in LAWS:
            raise ValueError(f"ControllerConfig.law must be one of {LAWS}, got {self.law!r}")
        for name in ("mass_kg", "kp", "kv", "kR", "kR_yaw", "s_p", "s_v", "g_mps2"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"ControllerConfig.{name} must be a finite number > 0, "
                                 f"got {value!r}")
        k_d = self.drag_n_s_per_m
        if not isinstance(k_d, (int, float)) or not math.isfinite(k_d) or k_d < 0:
            raise ValueError(f"ControllerConfig.drag_n_s_per_m must be finite and >= 0, "
                             f"got {k_d!r}")
        if not 0.0 < self.hover_thrust_norm < 1.0:
            raise ValueError("ControllerConfig.hover_thrust_norm (MPC_THR_HOVER) must be in "
                             f"(0, 1), got {self.hover_thrust_norm!r}")
        if not 0.0 <= self.thrust_model_factor <= 1.0:
            raise ValueError("ControllerConfig.thrust_model_factor (THR_MDL_FAC) must be in "
                             f"[0, 1], got {self.thrust_model_factor!r}")
        rates = np.asarray(self.max_rate_flu, dtype=float)
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or np.any(rates <= 0):
            raise ValueError("ControllerConfig.max_rate_flu must be 3 finite numbers > 0, "
                             f"got {self.max_rate_flu!r}")
        object.__setattr__(self, "max_rate_flu", tuple(float(r) for r in rates))
        if self.accel_margin_mps2 <= 0.0:
            raise ValueError(
                "ControllerConfig violates Lemma 1 (law 'saturated'): kp*s_p + kv*s_v must "
                f"be < g (got {self.kp * self.s_p + self.kv * self.s_v:.3g} >= "
                f"{self.g_mps2:.3g})")

    @property
    def accel_margin_mps2(self) -> float:
        """Lemma 1's bound on ‖p̈_d‖ keeping b̂3D defined, m/s²: g for the printed law
        (Appendix B.3.1 with (2.18)), g − k_p s_p − k_v s_v for the saturated one."""
        if self.law == "printed":
            return self.g_mps2
        return self.g_mps2 - self.kp * self.s_p - self.kv * self.s_v

    @property
    def kp_n_per_m(self) -> float:
        """The thesis's position gain k_p of (5.5), N/m: m · kp."""
        return self.mass_kg * self.kp

    @property
    def kv_n_s_per_m(self) -> float:
        """The thesis's velocity gain k_v of (5.5), N·s/m: m · kv."""
        return self.mass_kg * self.kv

    @property
    def max_thrust_n(self) -> float:
        """Thrust at thrust_norm = 1, N: T_max ((1 − a) u_h + a u_h²) = m g."""
        a, uh = self.thrust_model_factor, self.hover_thrust_norm
        return self.mass_kg * self.g_mps2 / ((1.0 - a) * uh + a * uh * uh)

    def thrust_fraction(self, thrust_norm: float) -> float:
        """T / T_max at normalised thrust u: (1 − a) u + a u² (the force-linear scale)."""
        a = self.thrust_model_factor
        return (1.0 - a) * thrust_norm + a * thrust_norm * thrust_norm

    def thrust_norm_from_n(self, thrust_n: float) -> float:
        """Invert T = T_max ((1 − a) u + a u²) for u ∈ [0, 1]; thrust_n is clamped first."""
        return self.thrust_norm_from_fraction(thrust_n / self.max_thrust_n)

    def thrust_norm_from_fraction(self, fraction: float) -> float:
        """Invert x = (1 − a) u + a u² for u ∈ [0, 1]; x is clamped to [0, 1] first. The
        root as 2x / ((1 − a) + √((1 − a)² + 4ax)): no cancellation at small a (a = 0: x;
        a = 1, x = 0: 0)."""
        x = min(max(fraction, 0.0), 1.0)
        a = self.thrust_model_factor
        b = 1.0 - a
        denominator = b + math.sqrt(b * b + 4.0 * a * x)
        return 2.0 * x / denominator if denominator > 0.0 else 0.0
