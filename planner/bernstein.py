"""Bernstein polynomials (Bézier curves) on a time interval [t0, tf] (thesis Appendix A.2).

`Bernstein` is an immutable d-dimensional polynomial of degree N with coefficients
(control points) of shape (d, N+1) in the units of the curve (metres for positions) and
times in seconds. The array work is done by `planner.bernstein_ops`; extrema and minimum
distances live in `planner.extrema` and `planner.distance`.
"""

from __future__ import annotations

from collections.abc import Callable
from numbers import Real

import numpy as np

from planner import bernstein_ops as ops


def _check_interval(t0: float, tf: float) -> tuple[float, float]:
    t0, tf = float(t0), float(tf)
    if not (np.isfinite(t0) and np.isfinite(tf)):
        raise ValueError(f"interval [t0, tf] must be finite, got t0={t0}, tf={tf}")
    if not tf > t0:
        raise ValueError(f"tf must be greater than t0, got t0={t0}, tf={tf}")
    return t0, tf


class Bernstein:
    """A d-dimensional Bernstein polynomial of degree N on [t0, tf].

    p(t) = sum_j cpts[:, j] B_{j,N}((t - t0) / (tf - t0))  (A.1)

    Args:
        cpts: control points, shape (d, N+1); a 1-D array is one scalar polynomial (d = 1).
        t0, tf: interval end times in seconds, tf > t0.
    """

    __slots__ = ("_cpts", "_t0", "_tf")

    def __init__(self, cpts: np.ndarray, t0: float = 0.0, tf: float = 1.0):
        arr = np.array(cpts, dtype=float)
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[1] < 1 or arr.shape[0] < 1:
            raise ValueError(f"cpts must have shape (d, N+1), got {np.shape(cpts)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("cpts must be finite (found NaN or inf)")
        arr.flags.writeable = False
        self._cpts = arr
        self._t0, self._tf = _check_interval(t0, tf)

    # --- basic attributes -------------------------------------------------------------
    @property
    def cpts(self) -> np.ndarray:
        """Read-only control points, shape (d, N+1)."""
        return self._cpts

    @property
    def t0(self) -> float:
        return self._t0

    @property
    def tf(self) -> float:
        return self._tf

    @property
    def duration(self) -> float:
        """tf - t0 in seconds."""
        return self._tf - self._t0

    @property
    def degree(self) -> int:
        return self._cpts.shape[1] - 1

    @property
    def dim(self) -> int:
        return self._cpts.shape[0]

    def __repr__(self) -> str:
        return (
            f"Bernstein(dim={self.dim}, degree={self.degree}, "
            f"interval=[{self._t0:g}, {self._tf:g}])"
        )

    def _new(self, cpts: np.ndarray, t0: float | None = None, tf: float | None = None):
        return Bernstein(cpts, self._t0 if t0 is None else t0, self._tf if tf is None else tf)

    def _tau(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(t)):
            raise ValueError("t must be finite")
        return (t - self._t0) / self.duration

    # --- evaluation (A.1, Properties 1 and 3) -----------------------------------------
    def __call__(self, t):
        """Value at time(s) t: scalar t -> (d,), array t of shape (k,) -> (d, k)."""
        tau = self._tau(t)
        values = ops.evaluate(self._cpts, tau.ravel())
        return values[:, 0] if tau.ndim == 0 else values

    def de_casteljau(self, t: float) -> np.ndarray:
        """Value at one time t by de Casteljau's algorithm (Property 3), shape (d,)."""
        return ops.de_casteljau(self._cpts, float(self._tau(t)))

    @property
    def start(self) -> np.ndarray:
        """p(t0) = first control point (Property 1), shape (d,)."""
        return self._cpts[:, 0]

    @property
    def end(self) -> np.ndarray:
        """p(tf) = last control point (Property 1), shape (d,)."""
        return self._cpts[:, -1]

    # --- calculus (Properties 6, 7; Remark 16) ----------------------------------------
    def diff(self, r: int = 1) -> Bernstein:
        """r-th time derivative as a degree N-r polynomial (Property 6); units per s^r."""
        r = self._check_order(r)
        if r > self.degree:
            return self._new(np.zeros((self.dim, 1)))
        return self._new(self._cpts @ ops.derivative_matrix(self.degree, self.duration, r))

    def diff_same_degree(self, r: int = 1) -> Bernstein:
        """r-th derivative expressed with degree N (Remark 16)."""
        r = self._check_order(r)
        if r > self.degree:
            return self._new(np.zeros((self.dim, self.degree + 1)))
        D = ops.same_degree_derivative_matrix(self.degree, self.duration, r)
        return self._new(self._cpts @ D)

    def integral(self) -> np.ndarray:
        """Definite integral over [t0, tf] (Property 7), shape (d,)."""
        return self._cpts @ ops.integral_weights(self.degree, self.duration)

    @staticmethod
    def _check_order(r: int) -> int:
        if int(r) != r or r < 0:
            raise ValueError(f"r must be a non-negative integer, got {r!r}")
        return int(r)

    # --- degree elevation and algebra (Properties 4, 5) ---------------------------------
    def elevate(self, r: int) -> Bernstein:
        """The same polynomial written with degree N + r (Property 4)."""
        r = self._check_order(r)
        return self._new(self._cpts @ ops.elevation_matrix(self.degree, r))

    def _aligned(self, other: Bernstein, name: str = "other") -> tuple[np.ndarray, np.ndarray]:
        """Coefficients of self and other at a common degree, after checks."""
        if not isinstance(other, Bernstein):
            raise TypeError(f"{name} must be a Bernstein polynomial, got {type(other).__name__}")
        if other.t0 != self._t0 or other.tf != self._tf:
            raise ValueError(
                f"{name} is defined on [{other.t0}, {other.tf}], "
                f"expected [{self._t0}, {self._tf}]"
            )
        if other.dim != self.dim and 1 not in (other.dim, self.dim):
            raise ValueError(f"{name} has dimension {other.dim}, expected {self.dim} (or 1)")
        n = max(self.degree, other.degree)
        return self.elevate(n - self.degree).cpts, other.elevate(n - other.degree).cpts

    def __add__(self, other):
        if isinstance(other, Real):
            return self._new(self._cpts + float(other))  # partition of unity (Property 2)
        a, b = self._aligned(other)
        return self._new(a + b)

    __radd__ = __add__

    def __neg__(self) -> Bernstein:
        return self._new(-self._cpts)

    def __sub__(self, other):
        return self + (-other)

    def __rsub__(self, other):
        return (-self) + other

    def __mul__(self, other):
        """Product by a scalar, or by another polynomial (Property 5): row-wise for equal
        dimensions, broadcast when one of them is 1-D. Degree N + M."""
        if isinstance(other, Real):
            return self._new(self._cpts * float(other))
        self._aligned(other)  # interval and dimension checks
        return self._new(ops.product(self._cpts, other.cpts))

    __rmul__ = __mul__

    def dot(self, other: Bernstein) -> Bernstein:
        """Scalar polynomial p(t) . q(t), degree N + M."""
        if not isinstance(other, Bernstein) or other.dim != self.dim:
            raise ValueError("other must be a Bernstein polynomial of the same dimension")
        return self._new(ops.product(self._cpts, other.cpts).sum(axis=0, keepdims=True))

    def norm_sq(self) -> Bernstein:
        """Scalar polynomial ||p(t)||^2, degree 2N."""
        return self.dot(self)

    def __getitem__(self, i) -> Bernstein:
        """Row(s) i as a polynomial: an int gives a 1-D polynomial."""
        rows = self._cpts[i]
        return self._new(rows.reshape(-1, self._cpts.shape[1]))

    # --- subdivision and re-parameterisation (Property 3) --------------------------------
    def split(self, t: float) -> tuple[Bernstein, Bernstein]:
        """The pieces on [t0, t] and [t, tf] (de Casteljau, Property 3)."""
        t = float(t)
        if not self._t0 < t < self._tf:
            raise ValueError(f"t must lie strictly inside ({self._t0}, {self._tf}), got {t}")
        left, right = ops.split(self._cpts, float(self._tau(t)))
        return self._new(left, tf=t), self._new(right, t0=t)

    def reparam(self, t0: float, tf: float) -> Bernstein:
        """The same control points (same geometric curve) on a new interval [t0, tf]."""
        return Bernstein(self._cpts, t0, tf)

    def segment(self, ta: float, tb: float) -> Bernstein:
        """The piece on [ta, tb] as a polynomial of the same degree on that interval."""
        ta, tb = _check_interval(ta, tb)
        if ta < self._t0 or tb > self._tf:
            raise ValueError(f"[ta, tb] = [{ta}, {tb}] must lie in [{self._t0}, {self._tf}]")
        cpts = self._cpts
        if ta > self._t0:
            cpts = ops.split(cpts, float(self._tau(ta)))[1]
        if tb < self._tf:
            cpts = ops.split(cpts, (tb - ta) / (self._tf - ta))[0]
        return Bernstein(cpts, ta, tb)

    # --- bounds (Property 2) ----------------------------------------------------------
    def hull_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis lower and upper bounds from the convex hull of the control points."""
        return self._cpts.min(axis=1), self._cpts.max(axis=1)

    # --- construction -----------------------------------------------------------------
    @classmethod
    def approximate(
        cls, f: Callable[[float], np.ndarray], N: int, t0: float = 0.0, tf: float = 1.0
    ) -> Bernstein:
        """Bernstein approximation of order N of f on [t0, tf] (A.7).

        `f(t)` returns shape (d,) or a scalar; converges uniformly as N grows.
        """
        if int(N) != N or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        t0, tf = _check_interval(t0, tf)
        return cls(ops.approximation_coefficients(f, int(N), t0, tf), t0, tf)
