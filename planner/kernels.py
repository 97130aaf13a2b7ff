"""The planner's compiled kernels (Appendix A.2), from whichever build is present: the
ahead-of-time extension, else numba's JIT.

`planner._search_kernels` holds the kernels' one source, numba functions. Two builds of it:

- ahead of time (`planner.aot`): `python -m planner.jit` (`make` runs it) compiles the
  kernels with `numba.pycc` into a plain CPython extension module that needs numpy only.
  Loading it costs a millisecond; a planning process then never imports numba, whose import
  and CPU-target set-up (~1 s, more than the ch. 4 plan itself) dominated `coopmav plan`
  (issue 16). The extension is found by a hash of the kernels' source, of this module (the
  signatures, the constants) and of the numpy version, so a stale build is never used;
- numba JIT with its on-disk cache (`planner.jit`): the fallback when no fresh extension is
  there (an installed wheel before `python -m planner.jit`, a numba without pycc). It
  compiles once, announcing it on stderr, and loads from its cache afterwards.

Both run the same LLVM code of the same source without fast-math, so their results are
identical (tests/test_kernels.py checks it on every kernel). Callers use
`kernels.<name>(...)` for the entry points of `SIGNATURES` and the constants below;
`backend()` says which build answered; COOPMAV_KERNELS=jit (or =aot) forces one.
"""

from __future__ import annotations

import operator
import os
from collections.abc import Callable
from typing import Any

import numpy as np

#: Boxes narrower than this (in normalised time) are not split further.
MIN_WIDTH = 2.0**-50
#: Frontier size at which subdivision stops (a tolerance below rounding resolution);
#: the bracket stays certified but may be wider than asked.
MAX_BOXES = 4096
EPS = float(np.finfo(np.float64).eps)

BOUND_HULL = 0
BOUND_RATIO = 1
BOUND_POLYTOPE = 2

#: GJK iteration cap inside the polytope bound (`gjk.gjk_distance`'s default).
GJK_MAX_ITER = 200
#: GJK tolerance relative to the largest coordinate magnitude (`gjk.gjk_distance`'s default).
GJK_REL_TOL = 1e-12

THR_PLAIN = 0
THR_FIXED = 1
THR_NORM = 2
THR_MAX_NORM = 3

#: Entry points: name -> (return type, argument types), numba's type syntax. The JIT
#: compiles each entry point for exactly these types (its callers pass them); the
#: ahead-of-time build exports it with them, and its callers' arguments are converted to
#: them (`_converter`): an extension module does not check the arrays it is given.
SIGNATURES: dict[str, tuple[str, tuple[str, ...]]] = {
    "threshold_value": ("f8", ("i8", "f8[::1]", "f8")),
    "split": ("UniTuple(f8[:, ::1], 2)", ("f8[:, ::1]", "f8")),
    "gjk": ("Tuple((f8[::1], f8[::1], f8, f8, i8))", ("f8[:, ::1]", "f8[:, ::1]", "f8", "i8")),
    "scalar_search": (
        "Tuple((f8[::1], f8[::1], f8[::1], b1[::1]))",
        ("f8[:, :, ::1]", "i8", "i8", "f8[:, ::1]", "f8[::1]", "f8[:, ::1]", "f8[:, ::1]",
         "f8[::1]", "f8[:, ::1]")),
    "norm_search": (
        "Tuple((f8[::1], f8[::1], f8[:, ::1], f8[::1]))",
        ("f8[:, :, ::1]", "f8[::1]", "f8", "f8", "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]",
         "f8[::1]")),
    "spatial_search": (
        "Tuple((f8, f8, f8, f8, b1, f8[::1], f8[::1]))",
        ("f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[::1]",
         "f8[:, ::1]", "f8[::1]", "f8", "f8")),
}


def numba_signature(name: str) -> str:
    """The entry point's signature as numba parses it, e.g. "f8(i8, f8[::1], f8)"."""
    ret, args = SIGNATURES[name]
    return f"{ret}({', '.join(args)})"


def _array(ndim: int) -> Callable[[Any], np.ndarray]:
    def convert(a: Any) -> np.ndarray:
        out = np.ascontiguousarray(a, dtype=np.float64)
        if out.ndim != ndim:
            raise TypeError(f"expected a {ndim}-d array, got shape {out.shape}")
        return out
    return convert


def _converter(arg: str) -> Callable[[Any], Any]:
    """Conversion of one argument to its declared type: C-contiguous float64 of the
    declared dimension (a copy only when needed), a float, an exact int."""
    if "[" in arg:
        return _array(arg.count(",") + 1)
    return float if arg == "f8" else operator.index


def _checked(fn: Callable[..., Any], args: tuple[str, ...]) -> Callable[..., Any]:
    """fn called with its arguments converted to the declared types."""
    convert = tuple(_converter(a) for a in args)

    def call(*values: Any) -> Any:
        if len(values) != len(convert):
            raise TypeError(f"{fn.__name__} takes {len(convert)} arguments, got {len(values)}")
        return fn(*[c(v) for c, v in zip(convert, values, strict=True)])

    call.__name__ = call.__qualname__ = fn.__name__
    call.__doc__ = fn.__doc__
    return call


def jit_entry_points() -> dict[str, Callable[..., Any]]:
    """The numba JIT dispatchers of `planner._search_kernels` (imports numba)."""
    from planner import _search_kernels

    return {name: getattr(_search_kernels, name) for name in SIGNATURES}


def aot_entry_points() -> dict[str, Callable[..., Any]] | None:
    """The ahead-of-time build's entry points, argument-checked, or None when no build of
    the current source is present (never compiles)."""
    from planner import aot

    module = aot.load()
    if module is None:
        return None
    return {name: _checked(getattr(module, name), SIGNATURES[name][1]) for name in SIGNATURES}


_backend: str | None = None


def _resolve() -> None:
    """Bind the entry points: COOPMAV_KERNELS=jit forces numba's JIT, =aot requires the
    ahead-of-time build; unset, the build when fresh, else the JIT."""
    global _backend
    choice = os.environ.get("COOPMAV_KERNELS", "")
    if choice not in ("", "aot", "jit"):
        raise ValueError(f"COOPMAV_KERNELS={choice!r}: expected 'aot' or 'jit'")
    entries = None if choice == "jit" else aot_entry_points()
    if entries is None and choice == "aot":
        raise RuntimeError("COOPMAV_KERNELS=aot but no ahead-of-time build of the current "
                           "kernels is present: run python -m planner.jit")
    _backend = "jit" if entries is None else "aot"
    globals().update(jit_entry_points() if entries is None else entries)


def backend() -> str:
    """"aot" or "jit": which build the entry points come from (resolved on first use)."""
    if _backend is None:
        _resolve()
    assert _backend is not None
    return _backend


def __getattr__(name: str) -> Any:
    """An entry point, resolved on first use (the ahead-of-time build when fresh)."""
    if name in SIGNATURES and _backend is None:
        _resolve()
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
