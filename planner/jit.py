"""Where the planner's compiled kernels are cached, and compiling them ahead of time.

The branch-and-bound kernels (`planner._search_kernels`) are numba functions cached on
disk: the first process compiles them (see `COMPILE_ESTIMATE_S`), later ones load the
machine code (a fraction of a second). This module

- picks a writable cache directory for them (`configure`, `cache_location`): the user's
  NUMBA_CACHE_DIR if set; else numba's default, the package's own __pycache__, when it is
  writable (a source checkout, an editable install); else the user cache directory
  $XDG_CACHE_HOME/coopmav/numba (~/.cache/coopmav/numba) for a read-only install, or a
  per-user directory under the system temp dir if that is not writable either. The last
  two are given to numba (its `config.CACHE_DIR`, what NUMBA_CACHE_DIR sets) only while
  the planner's kernels are decorated: the environment and other numba users keep theirs;
- says so on stderr whenever a planner kernel really compiles (a cache miss): one line
  "compiling planner kernels (first run, ~N s)..." per process, then one per kernel as it
  finishes. A warm cache prints nothing;
- compiles every kernel ahead of time: `python -m planner.jit` (`make` runs it right after
  installing), so that no planning run waits for the compiler: into the JIT cache and into
  the extension module of `planner.aot`, which planning then loads without numba.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

#: Cold compile of all kernels, seconds, measured by `bench/bench_bernstein.py` on the
#: project's 2-core reference machine (the figure quoted in the first-run notice).
COMPILE_ESTIMATE_S = 20

_KERNELS_MODULE = "planner._search_kernels"
_PACKAGE_CACHE = Path(__file__).resolve().parent / "__pycache__"


def _writable(directory: Path) -> bool:
    """True if directory exists or can be made, and a file can be written in it (numba's
    own test of a cache location)."""
    import tempfile  # noqa: PLC0415  (with shutil and random: not on a plan's path)

    try:
        directory.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=directory).close()
    except OSError:
        return False
    return True


def user_cache_dir() -> Path:
    """$XDG_CACHE_HOME/coopmav/numba, ~/.cache/coopmav/numba when XDG_CACHE_HOME is unset."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "coopmav" / "numba"


def cache_candidates(package_cache: Path = _PACKAGE_CACHE) -> list[Path]:
    """The directories the kernels may be cached in, in the order they are tried:
    NUMBA_CACHE_DIR alone when set; else package_cache (numba's default), the user cache
    directory, a per-user directory under the system temp dir. Writes no file."""
    return list(iter_cache_candidates(package_cache))


def iter_cache_candidates(package_cache: Path = _PACKAGE_CACHE) -> Iterable[Path]:
    """`cache_candidates`, each made when asked for: the temp dir is looked up (tempfile
    tries to write in its candidates) only when the earlier directories did not do."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        yield Path(os.environ["NUMBA_CACHE_DIR"])
        return
    yield package_cache
    yield user_cache_dir()
    import tempfile  # noqa: PLC0415

    uid = os.getuid() if hasattr(os, "getuid") else "user"
    yield Path(tempfile.gettempdir()) / f"coopmav-numba-{uid}"


def choose_cache_dir(package_cache: Path = _PACKAGE_CACHE) -> Path | None:
    """The directory NUMBA_CACHE_DIR must name for the kernels to be cached, or None when
    numba's default (package_cache, next to the source) is writable or NUMBA_CACHE_DIR is
    already set. Raises OSError if no candidate is writable."""
    if os.environ.get("NUMBA_CACHE_DIR") or _writable(package_cache):
        return None
    for candidate in cache_candidates(package_cache)[1:]:
        if _writable(candidate):
            return candidate
    raise OSError(
        f"no writable directory for the compiled planner kernels: {package_cache} is "
        f"read-only and so are {user_cache_dir()} and the temp dir; set NUMBA_CACHE_DIR"
    )


_chosen: Path | None = None  # set by `configure` when numba's default is read-only


def cache_dir() -> Path:
    """Root of the directory the kernels are cached in (after `configure`)."""
    return _chosen or Path(os.environ.get("NUMBA_CACHE_DIR") or _PACKAGE_CACHE)


@contextmanager
def cache_location() -> Iterator[None]:
    """Inside: numba caches the functions decorated with cache=True in `cache_dir()`
    (numba reads its CACHE_DIR when a function is decorated; restored on exit)."""
    if _chosen is None:
        yield
        return
    from numba.core import config as numba_config

    config: Any = numba_config  # its settings are module globals made from the environment
    saved = config.CACHE_DIR
    config.CACHE_DIR = str(_chosen)
    try:
        yield
    finally:
        config.CACHE_DIR = saved


class _CompileNotice:
    """numba 'numba:compile' listener: a stderr line when a planner kernel compiles."""

    def __init__(self) -> None:
        self._depth = 0
        self._announced = False
        self._start = 0.0

    @staticmethod
    def _ours(event) -> bool:
        return getattr(event.data["dispatcher"].py_func, "__module__", "") == _KERNELS_MODULE

    def notify(self, event) -> None:
        if not self._ours(event):
            return
        if event.is_start:
            self._depth += 1
            if self._depth == 1:
                if not self._announced:
                    self._announced = True
                    print(f"compiling planner kernels (first run, ~{COMPILE_ESTIMATE_S} s on an "
                          f"idle machine; cached in {cache_dir()})...", file=sys.stderr,
                          flush=True)
                self._start = time.perf_counter()
            return
        self._depth -= 1
        if self._depth == 0:
            name = event.data["dispatcher"].py_func.__name__
            print(f"  compiled {name} in {time.perf_counter() - self._start:.1f} s",
                  file=sys.stderr, flush=True)


_configured = False


def configure() -> None:
    """Choose the cache directory (`cache_location` applies it) and register the compile
    notice. Called by `planner._search_kernels` before it decorates its kernels;
    idempotent."""
    global _configured, _chosen
    if _configured:
        return
    _chosen = choose_cache_dir()
    from numba.core import event

    notice = _CompileNotice()

    class Listener(event.Listener):
        def on_start(self, ev):
            notice.notify(ev)

        def on_end(self, ev):
            notice.notify(ev)

    event.register("numba:compile", Listener())
    _configured = True


def warm_up() -> None:
    """Make the first call of every kernel, with the argument types the public API uses,
    so that each is compiled (or loaded from the cache) now."""
    import numpy as np

    from planner.bernstein import Bernstein
    from planner.distance import (
        Polytope,
        Sphere,
        collides,
        curve_obstacle_distance,
        curve_point_distance,
        pairwise_collisions,
        pairwise_temporal_distance,
        spatial_distance,
        temporal_distance,
    )
    from planner.extrema import max_speed, min_speed, plain_threshold
    from planner.gjk import gjk_distance
    from planner.rational import turn_rate_bounds

    c = Bernstein(np.array([[0.0, 1.0, 3.0, 4.0], [0.0, 2.0, 2.0, 0.0], [0.0, 1.0, 1.0, 0.0]]))
    o = Bernstein(c.cpts + 3.0)
    c.split(0.5)  # split
    curve_point_distance(c, np.zeros(3))  # norm_search_one
    temporal_distance(c, o)
    max_speed(c)  # scalar_search (hull)
    min_speed(c)
    turn_rate_bounds(Bernstein(c.cpts[:2]))  # scalar_search (ratio)
    curve_obstacle_distance(c, Polytope(np.eye(3) + 5.0))  # scalar_search (polytope), gjk
    collides(c, Sphere(np.array([0.0, 0.0, 9.0]), 1.0), 1.0)
    spatial_distance(c, o)  # spatial_search
    collides(c, o, 0.5, spatial=True)
    pairwise_temporal_distance([c, o])  # norm_search
    pairwise_collisions([c, o], 1.0)
    gjk_distance(c.cpts.T, o.cpts.T)
    plain_threshold(1e-6)(0.0)  # threshold_value


def main() -> None:
    """`python -m planner.jit`: build the kernels' ahead-of-time extension (`planner.aot`;
    the numba JIT compiles them on the way), then make the first call of every kernel
    through the public API (`warm_up`: a smoke test of the build planning will use, or
    the JIT's compile when there is no extension) and say how long it took."""
    from planner import aot, kernels

    start = time.perf_counter()
    aot.build()
    warm_up()
    print(f"planner kernels ready in {time.perf_counter() - start:.1f} s ({kernels.backend()}; "
          f"cache: {cache_dir()})", file=sys.stderr)


if __name__ == "__main__":
    main()
