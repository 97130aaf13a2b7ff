"""Bernstein polynomials (Bézier curves) on a time interval [t0, tf] (thesis Appendix A.2).

`Bernstein` is an immutable d-dimensional polynomial of degree N with coefficients
(control points) of shape (d, N+1) in the units of the curve (metres for positions) and
times in seconds. The array work is done by `planner.bernstein_ops`; extrema and minimum
distances live in `planner.extrema` and `planner.distance`.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from math import isfinite
from numbers import Real

import numpy as np

from planner import bernstein_ops as ops

#: Bases kept by the evaluation cache (most recently used first out last), and their
#: total size cap in bytes; a basis larger than the cap is computed but not kept.
BASIS_CACHE_ENTRIES = 64
BASIS_CACHE_BYTES = 32 * 2**20


def _check_interval(t0: float, tf: float) -> tuple[float, float]:
    t0, tf = float(t0), float(tf)
    if not (isfinite(t0) and isfinite(tf)):
        raise ValueError(f"interval [t0, tf] must be finite, got t0={t0}, tf={tf}")
    if not tf > t0:
        raise ValueError(f"tf must be greater than t0, got t0={t0}, tf={tf}")
    return t0, tf


def _check_scalar(value, name: str) -> float:
    value = float(value)
    if not isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


class _BasisCache:
    """Basis rows (N+1, k) of degree N at times t (k,) on [t0, tf], kept per
    (N, t0, tf, t): a hit needs the very same times (compared byte for byte), so a
    changed array never reuses a stale basis. LRU, bounded in entries and bytes."""

    def __init__(self) -> None:
        self._entries: OrderedDict[tuple, tuple[bytes, np.ndarray]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def rows(self, N: int, t0: float, tf: float, t: np.ndarray) -> np.ndarray:
        key = (N, t0, tf, t.size, t[0], t[-1]) if t.size else None
        raw = t.tobytes()
        entry = self._entries.get(key) if key is not None else None  # a hit takes no lock
        if key is not None and entry is not None and entry[0] == raw:
            try:
                self._entries.move_to_end(key)
            except KeyError:  # evicted by another thread meanwhile
                pass
            return entry[1]
        if not np.isfinite(t).all():
            raise ValueError("t must be finite")
        basis = ops.basis_rows(N, (t - t0) / (tf - t0))
        basis.setflags(write=False)
        if key is not None and basis.nbytes <= BASIS_CACHE_BYTES:
            with self._lock:
                old = self._entries.pop(key, None)
                if old is not None:
                    self._bytes -= old[1].nbytes
                self._entries[key] = (raw, basis)
                self._bytes += basis.nbytes
                while len(self._entries) > BASIS_CACHE_ENTRIES or self._bytes > BASIS_CACHE_BYTES:
                    self._bytes -= self._entries.popitem(last=False)[1][1].nbytes
        return basis


_BASES = _BasisCache()
_FLOAT64 = np.dtype(np.float64)  # a singleton: `t.dtype is _FLOAT64` for native float arrays


class Bernstein:
    """A d-dimensional Bernstein polynomial of degree N on [t0, tf].

    p(t) = sum_j cpts[:, j] B_{j,N}((t - t0) / (tf - t0))  (A.1)

    Args:
        cpts: control points, shape (d, N+1); a 1-D array is one scalar polynomial (d = 1).
        t0, tf: interval end times in seconds, tf > t0.
    """

    __slots__ = ("_cpts", "_t0", "_tf", "_bounds")
    _bounds: tuple[np.ndarray, np.ndarray] | None

    def __init__(self, cpts: np.ndarray, t0: float = 0.0, tf: float = 1.0):
        arr = np.array(cpts, dtype=float, order="C")
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[1] < 1 or arr.shape[0] < 1:
            raise ValueError(f"cpts must have shape (d, N+1), got {np.shape(cpts)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("cpts must be finite (found NaN or inf)")
        arr.setflags(write=False)
        self._cpts = arr
        self._t0, self._tf = _check_interval(t0, tf)
        self._bounds = None

    @classmethod
    def _trusted(cls, cpts: np.ndarray, t0: float, tf: float) -> Bernstein:
        """Unchecked constructor for the results of this class's own operations.

        cpts: a C-contiguous float64 array (d, N+1), d, N+1 >= 1, that nothing else
        writes to (a fresh result, or a view of another curve's read-only control points),
        finite because it was computed from finite control points and checked scalars;
        t0 < tf finite floats. It is made read-only here. User input never comes this way:
        it goes through `Bernstein(...)`.
        """
        curve = object.__new__(cls)
        cpts.setflags(write=False)
        curve._cpts = cpts
        curve._t0 = t0
        curve._tf = tf
        curve._bounds = None
        return curve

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

    def _new(self, cpts: np.ndarray) -> Bernstein:
        """A curve on the same interval from an internally computed cpts (`_trusted`)."""
        return Bernstein._trusted(cpts, self._t0, self._tf)

    def _tau(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(t)):
            raise ValueError("t must be finite")
        return (t - self._t0) / self.duration

    # --- evaluation (A.1, Properties 1 and 3) -----------------------------------------
    def __call__(self, t):
        """Value at time(s) t: scalar t -> (d,), array t of shape (k,) -> (d, k).

        For a 1-D float array the basis matrix is cached per (degree, interval, times):
        sampling at the same times again costs one matrix product `cpts @ B`.
        """
        if type(t) is np.ndarray and t.ndim == 1 and t.dtype is _FLOAT64:
            return self._cpts @ _BASES.rows(self._cpts.shape[1] - 1, self._t0, self._tf, t)
        if isinstance(t, Real):
            t = _check_scalar(t, "t")
            tau = (t - self._t0) / (self._tf - self._t0)
            return self._cpts @ ops.basis_vector(self._cpts.shape[1] - 1, tau)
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
        if r == 0:
            return self
        return self._new(self._cpts @ ops.elevation_matrix(self.degree, r))

    def _check_compatible(self, other: Bernstein, name: str = "other") -> None:
        """TypeError/ValueError unless other is a polynomial on the same interval whose
        dimension matches (or one of the two is 1)."""
        if not isinstance(other, Bernstein):
            raise TypeError(f"{name} must be a Bernstein polynomial, got {type(other).__name__}")
        if other._t0 != self._t0 or other._tf != self._tf:
            raise ValueError(
                f"{name} is defined on [{other.t0}, {other.tf}], "
                f"expected [{self._t0}, {self._tf}]"
            )
        if other.dim != self.dim and 1 not in (other.dim, self.dim):
            raise ValueError(f"{name} has dimension {other.dim}, expected {self.dim} (or 1)")

    def _aligned(self, other: Bernstein, name: str = "other") -> tuple[np.ndarray, np.ndarray]:
        """Coefficients of self and other at a common degree, after checks."""
        self._check_compatible(other, name)
        n = max(self.degree, other.degree)
        return self.elevate(n - self.degree)._cpts, other.elevate(n - other.degree)._cpts

    def __add__(self, other):
        if isinstance(other, Real):  # partition of unity (Property 2)
            return self._new(self._cpts + _check_scalar(other, "other"))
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
            return self._new(self._cpts * _check_scalar(other, "other"))
        self._check_compatible(other)
        return self._new(ops.product(self._cpts, other._cpts))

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
        rows = self._cpts[i].reshape(-1, self._cpts.shape[1])
        if rows.shape[0] < 1:
            raise ValueError(f"index {i!r} selects no row of a {self.dim}-D polynomial")
        return self._new(np.ascontiguousarray(rows))

    # --- subdivision and re-parameterisation (Property 3) --------------------------------
    def split(self, t: float) -> tuple[Bernstein, Bernstein]:
        """The pieces on [t0, t] and [t, tf] (de Casteljau, Property 3)."""
        t = float(t)
        if not self._t0 < t < self._tf:
            raise ValueError(f"t must lie strictly inside ({self._t0}, {self._tf}), got {t}")
        left, right = ops.split(self._cpts, (t - self._t0) / (self._tf - self._t0))
        return Bernstein._trusted(left, self._t0, t), Bernstein._trusted(right, t, self._tf)

    def reparam(self, t0: float, tf: float) -> Bernstein:
        """The same control points (same geometric curve) on a new interval [t0, tf]."""
        return Bernstein._trusted(self._cpts, *_check_interval(t0, tf))

    def segment(self, ta: float, tb: float) -> Bernstein:
        """The piece on [ta, tb] as a polynomial of the same degree on that interval."""
        ta, tb = _check_interval(ta, tb)
        if ta < self._t0 or tb > self._tf:
            raise ValueError(f"[ta, tb] = [{ta}, {tb}] must lie in [{self._t0}, {self._tf}]")
        cpts = self._cpts
        if ta > self._t0:
            cpts = ops.split(cpts, (ta - self._t0) / (self._tf - self._t0))[1]
        if tb < self._tf:
            cpts = ops.split(cpts, (tb - ta) / (self._tf - ta))[0]
        return Bernstein._trusted(cpts, ta, tb)

    # --- bounds (Property 2) ----------------------------------------------------------
    def hull_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis lower and upper bounds (d,) from the convex hull of the control points;
        read-only, computed once (the curve is immutable)."""
        if self._bounds is None:
            lo, hi = self._cpts.min(axis=1), self._cpts.max(axis=1)
            lo.setflags(write=False)
            hi.setflags(write=False)
            self._bounds = (lo, hi)
        return self._bounds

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
