"""Rational Bernstein functions and certified bounds of the unicycle turn rate (eq. 3.18).

A rational function r(t) = n(t) / q(t) with n, q scalar Bernstein polynomials of the same
degree N on [t0, tf]. Where q > 0, r(tau) = sum_i w_i(tau) (n_i / q_i) with convex weights
w_i = q_i B_{i,N}(tau) / sum_j q_j B_{j,N}(tau): r lies between the smallest and largest
ratio of coefficients (the rational form of Property 2). Subdividing n and q together
(Property 3) tightens these bounds, and the branch and bound of `planner.extrema` turns
them into a certified [lower, upper] bracket of the minimum and of the maximum.

The unicycle turn rate of a planar path p(t) = (x(t), y(t)) (thesis eq. 3.18) is
omega = (x' y'' - x'' y') / (x'^2 + y'^2): a rational Bernstein function in rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.bernstein import Bernstein
from planner.extrema import (
    EPS,
    Extremum,
    check_scalar,
    check_tol,
    fixed_threshold,
    minimize_coefficients,
    plain_threshold,
    time_at,
)
from planner.kernels import BOUND_RATIO

#: Relative size below which the denominator counts as vanishing.
DEN_RELATIVE_FLOOR = 1e-12


class Rational:
    """r(t) = num(t) / den(t) on [t0, tf], num and den scalar Bernstein polynomials.

    Both are elevated to a common degree (Property 4). Values are in the units of
    num / den. Bounds need den of one sign on the whole interval.
    """

    __slots__ = ("_num", "_den")

    def __init__(self, num: Bernstein, den: Bernstein):
        num, den = check_scalar(num, "num"), check_scalar(den, "den")
        if (num.t0, num.tf) != (den.t0, den.tf):
            raise ValueError(
                f"num on [{num.t0}, {num.tf}] and den on [{den.t0}, {den.tf}] "
                "must share one interval"
            )
        n = max(num.degree, den.degree)
        self._num = num.elevate(n - num.degree)
        self._den = den.elevate(n - den.degree)

    @property
    def num(self) -> Bernstein:
        return self._num

    @property
    def den(self) -> Bernstein:
        return self._den

    @property
    def t0(self) -> float:
        return self._num.t0

    @property
    def tf(self) -> float:
        return self._num.tf

    def __repr__(self) -> str:
        return f"Rational(degree={self._num.degree}, interval=[{self.t0:g}, {self.tf:g}])"

    def __call__(self, t):
        """Value at time(s) t (scalar -> float, array (k,) -> (k,)); ValueError where den = 0."""
        n, q = self._num(t), self._den(t)
        if np.any(q == 0.0):
            raise ValueError("den vanishes at a requested t; the ratio is undefined there")
        out = n[0] / q[0]
        return float(out) if np.ndim(t) == 0 else out

    def _positive_form(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) coefficients with den certified > 0 (signs flipped if den < 0)."""
        q = self._den.cpts[0]
        sign = 1.0 if q[0] > 0.0 else -1.0
        floor = np.array([DEN_RELATIVE_FLOOR * float(np.abs(q).max())])
        # certified positivity of sign * den: every box clears the floor, or a sample is below
        res = minimize_coefficients((sign * q)[None, None], fixed_threshold(floor),
                                    stop_below=floor)
        if res.hit[0] or not float(res.lower[0]) > 0.0:
            t = float(time_at(self.t0, self.tf, res.tau[0]))
            raise ValueError(
                f"den must not vanish on [{self.t0}, {self.tf}]: "
                f"|den| falls to {float(res.value[0]):g} near t={t:g}"
            )
        return sign * self._num.cpts[0], sign * q

    def _extremum(self, tol: float, sign: float) -> Extremum:
        num, den = self._positive_form()
        coef = np.stack([sign * num, den])[None]  # (1, 2, N+1)
        res = minimize_coefficients(coef, plain_threshold(tol), bound=BOUND_RATIO)
        # subdivided coefficients and their ratios carry rounding of relative size
        # ~ (N+1) eps; |r| <= max |num_i / den_i| (Property 2), so widen by that much
        margin = 4.0 * len(num) * EPS * float(np.abs(num / den).max())
        value, lower = float(res.value[0]), float(res.lower[0]) - margin
        t = float(time_at(self.t0, self.tf, res.tau[0]))
        if sign > 0:
            return Extremum(value=value, t=t, lower=lower, upper=value)
        return Extremum(value=-value, t=t, lower=-value, upper=-lower)

    def minimize(self, tol: float = 1e-9) -> Extremum:
        """Certified minimum over [t0, tf], upper - lower <= tol."""
        return self._extremum(check_tol(tol), 1.0)

    def maximize(self, tol: float = 1e-9) -> Extremum:
        """Certified maximum over [t0, tf], upper - lower <= tol."""
        return self._extremum(check_tol(tol), -1.0)


@dataclass(frozen=True)
class TurnRateBounds:
    """Certified extrema of the turn rate omega(t) (rad/s) of a planar path (eq. 3.18)."""

    minimum: Extremum
    maximum: Extremum

    @property
    def max_abs(self) -> float:
        """Certified upper bound of max_t |omega(t)| in rad/s."""
        return max(self.maximum.upper, -self.minimum.lower)


def turn_rate(curve: Bernstein) -> Rational:
    """omega = (x' y'' - x'' y') / (x'^2 + y'^2) (eq. 3.18) of a 2-D curve, in rad/s."""
    if not isinstance(curve, Bernstein):
        raise ValueError(f"curve must be a Bernstein polynomial, got {type(curve).__name__}")
    if curve.dim != 2:
        raise ValueError(f"curve must be planar (dim 2), got dim {curve.dim}")
    vel, acc = curve.diff(), curve.diff(2)
    num = vel[0] * acc[1] - acc[0] * vel[1]
    return Rational(num, vel.norm_sq())


def turn_rate_bounds(curve: Bernstein, tol: float = 1e-6) -> TurnRateBounds:
    """Certified min and max of the turn rate (rad/s) along the whole 2-D curve.

    Raises ValueError if the speed vanishes somewhere (omega is then undefined).
    """
    omega = turn_rate(curve)
    tol = check_tol(tol)
    try:
        return TurnRateBounds(minimum=omega.minimize(tol), maximum=omega.maximize(tol))
    except ValueError as err:
        raise ValueError(f"curve: speed vanishes, turn rate unbounded ({err})") from None
