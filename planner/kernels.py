"""The planner's compiled kernels (Appendix A.2), from whichever build is present: the
ahead-of-time extension, else numba's JIT.

`planner._search_kernels` holds the kernels' one source, numba functions. Two builds of it:

- ahead of time (`planner.aot`): `python -m planner.jit` (`make` runs it) compiles the
  kernels with `numba.pycc` into a plain CPython extension module that needs numpy only.
  Loading it costs a millisecond; a planning process then never imports numba, whose import
  and CPU-target set-up (~1 s, more than the ch. 4 plan itself) dominated `coopmav plan`
  (issue 16). The extension is found by a checksum of the kernels' source, of this module
  (the signatures, the constants), of numpy's version and of the CPU, so a stale build is
  never used;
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
from typing import Any, NamedTuple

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


class EntryPoint(NamedTuple):
    """One kernel entry point's types (numba's type syntax).

    args: argument types; the JIT compiles each entry point for exactly these (its callers
    pass them). results: the result types, a tuple of them unless tuple_result is False.
    shapes: the shapes of the array results, Python expressions of the arguments a0, a1, ...
    The ahead-of-time build exports `name(*args, *array_results) -> scalar results`: the
    caller allocates the arrays (`_checked`), because an extension module built by pycc
    unpickles the ndarray type for every array it returns (~2 µs each, as long as the
    small kernels themselves); it also does not check the arrays it is given, so its
    callers' arguments are converted to the declared types first.
    """

    args: tuple[str, ...]
    results: tuple[str, ...]
    shapes: tuple[str, ...] = ()
    tuple_result: bool = True

    def is_array(self) -> tuple[bool, ...]:
        """Per result: an array (allocated by the caller of the ahead-of-time build)."""
        return tuple("[" in r for r in self.results)

    def aot_signature(self) -> str:
        """The ahead-of-time export's signature: the arguments, then one output array per
        array result; returns the scalar results (a tuple, or the one scalar)."""
        arrays = [r for r, a in zip(self.results, self.is_array(), strict=True) if a]
        scalars = [r for r, a in zip(self.results, self.is_array(), strict=True) if not a]
        if not self.tuple_result:
            ret = scalars[0]
        else:
            ret = f"Tuple(({', '.join(scalars)},))" if scalars else "none"
        return f"{ret}({', '.join(self.args + tuple(arrays))})"


#: The entry points of `planner._search_kernels`.
SIGNATURES: dict[str, EntryPoint] = {
    "threshold_value": EntryPoint(("i8", "f8[::1]", "f8"), ("f8",), tuple_result=False),
    "split": EntryPoint(("f8[:, ::1]", "f8"), ("f8[:, ::1]", "f8[:, ::1]"),
                        ("a0.shape", "a0.shape")),
    "gjk": EntryPoint(("f8[:, ::1]", "f8[:, ::1]", "f8", "i8"),
                      ("f8[::1]", "f8[::1]", "f8", "f8", "i8"),
                      ("a0.shape[:1]", "a1.shape[:1]")),
    "scalar_search": EntryPoint(
        ("f8[:, :, ::1]", "i8", "i8", "f8[:, ::1]", "f8[::1]", "f8[:, ::1]", "f8[:, ::1]",
         "f8[::1]", "f8[:, ::1]"),
        ("f8[::1]", "f8[::1]", "f8[::1]", "b1[::1]"),
        ("a0.shape[:1]",) * 4),
    "norm_search": EntryPoint(
        ("f8[:, :, ::1]", "f8[:, :, ::1]", "i8[::1]", "i8[::1]", "f8", "f8", "f8", "f8",
         "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[::1]"),
        ("f8[::1]", "f8[::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[::1]"),
        ("a2.shape", "a2.shape", "(a2.shape[0], a0.shape[1])", "(a2.shape[0], a0.shape[1])",
         "a2.shape")),
    "norm_search_one": EntryPoint(
        ("f8[:, ::1]", "f8[::1]", "f8", "f8", "f8", "f8", "f8[:, ::1]", "f8[:, ::1]",
         "f8[:, ::1]", "f8[::1]"),
        ("f8", "f8", "f8", "f8[::1]", "f8[::1]"),
        ("a0.shape[:1]", "a0.shape[:1]")),
    "spatial_search": EntryPoint(
        ("f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[:, ::1]", "f8[::1]",
         "f8[:, ::1]", "f8[::1]", "f8", "f8"),
        ("f8", "f8", "f8", "f8", "b1", "f8[::1]", "f8[::1]"),
        ("a0.shape[:1]", "a0.shape[:1]")),
}

_DTYPES = {"f8": "float64", "b1": "bool_", "i8": "int64"}


def _wrong_ndim(name: str, k: int, a: np.ndarray, ndim: int) -> TypeError:
    return TypeError(f"{name}: argument {k} must be a {ndim}-d array, got shape {a.shape}")


def _checked(name: str, fn: Callable[..., Any], entry: EntryPoint) -> Callable[..., Any]:
    """The ahead-of-time export fn (`EntryPoint.aot_signature`) called as the JIT kernel
    is: its arguments converted to the declared types (C-contiguous arrays of the declared
    dtype and dimension, copied only when needed; floats; exact ints), its array results
    allocated here, the results returned in the kernel's order. Generated source: this
    sits in every kernel call, and the plain statements cost a fraction of the loops'."""
    params = [f"a{k}" for k in range(len(entry.args))]
    body = []
    for k, arg in enumerate(entry.args):
        if "[" in arg:
            ndim = arg.count(",") + 1
            body += [f"a{k} = _asc(a{k}, _np.{_DTYPES[arg[:2]]})",
                     f"if a{k}.ndim != {ndim}: raise _wrong({name!r}, {k}, a{k}, {ndim})"]
        else:
            body.append(f"a{k} = {'_float' if arg == 'f8' else '_index'}(a{k})")
    is_array = entry.is_array()
    if not entry.tuple_result:
        body.append(f"return _fn({', '.join(params)})")
    else:
        outs, shapes = [], iter(entry.shapes)
        for i, (res, a) in enumerate(zip(entry.results, is_array, strict=True)):
            if a:
                outs.append(f"o{i}")
                body.append(f"o{i} = _np.empty({next(shapes)}, _np.{_DTYPES[res[:2]]})")
        body.append(f"s = _fn({', '.join(params + outs)})")
        n_scalar = 0
        parts = []
        for i, a in enumerate(is_array):
            parts.append(f"o{i}" if a else f"s[{n_scalar}]")
            n_scalar += not a
        body.append(f"return ({', '.join(parts)},)")
    source = f"def {name}({', '.join(params)}):\n" + "".join(f"    {ln}\n" for ln in body)
    namespace: dict[str, Any] = {"_np": np, "_asc": np.ascontiguousarray, "_float": float,
                                 "_index": operator.index, "_wrong": _wrong_ndim, "_fn": fn}
    exec(source, namespace)  # noqa: S102
    call = namespace[name]
    call.__doc__ = f"{name}{entry.aot_signature()}: the ahead-of-time build, argument-checked."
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
    return {name: _checked(name, getattr(module, name), entry)
            for name, entry in SIGNATURES.items()}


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
