"""Ahead-of-time build of the planner's kernels: `planner._search_kernels` compiled by
`numba.pycc` into a CPython extension module that needs numpy only (no numba at run time).

`build` (run by `python -m planner.jit`, which `make` runs after installing) writes
`_coopmav_kernels_<key><ext>` into the kernels' cache directory (`planner.jit`: the
package's __pycache__ when writable, else the user cache directory); `load` imports it,
in a millisecond, when one built from the current source is there. The key is a checksum
of what the build depends on (`_SOURCES`, `planner.kernels`' signatures and constants), the
numpy version (the C API it was built against) and the CPU (the code is compiled for the
host's instruction set, like numba's JIT), so a stale or foreign build is never loaded
(`module_name`). Without a fresh build,
`planner.kernels` falls back to numba's JIT.

numba.pycc needs setuptools and a C compiler (it compiles a small C glue module and links
with it); numba has marked it "pending deprecation" since 0.57 without a replacement yet.
Where it is missing or fails, `build` says why on stderr and returns None, and planning
runs on the JIT (the `coopmav plan` start-up is then ~1 s longer).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import inspect
import os
import platform
import sys
import time
import warnings
import zlib
from functools import lru_cache
from pathlib import Path
from types import ModuleType

import numpy as np

from planner import jit

#: Cold build of the extension, seconds, on the project's 2-core reference machine
#: (`python -m planner.jit` prints the real figure).
BUILD_ESTIMATE_S = 40
PREFIX = "_coopmav_kernels_"
_HERE = Path(__file__).resolve().parent
#: What the compiled code depends on besides `planner.kernels`' constants and signatures
#: (its upper-case names, keyed by value): the kernels and this build.
_SOURCES = ("_search_kernels.py", "aot.py")


def _cpu() -> bytes:
    """The host CPU's model and feature flags (Linux: /proc/cpuinfo), else the machine type."""
    try:
        with open("/proc/cpuinfo", "rb") as f:
            lines = f.read(65536).splitlines()
    except OSError:
        return platform.machine().encode()
    keep = [ln for ln in lines if ln.startswith((b"model name", b"flags"))]
    return b"\n".join(keep[:2]) or platform.machine().encode()


@lru_cache(maxsize=1)
def module_name() -> str:
    """`_coopmav_kernels_<key>`: the extension's module name for the current sources. The
    key is a 64-bit checksum (CRC-32 and Adler-32) of what the build depends on, not a
    cryptographic hash: it tells builds apart, it does not authenticate one (whoever can
    write the cache directory can write numba's cache too), and hashlib's OpenSSL load
    would be a measurable part of `coopmav plan`'s start-up."""
    from planner import kernels

    types = repr(sorted((k, v) for k, v in vars(kernels).items() if k.isupper()))
    data = b"\0".join([*((_HERE / name).read_bytes() for name in _SOURCES),
                       types.encode(), np.__version__.encode(), _cpu()])
    return PREFIX + f"{zlib.crc32(data):08x}{zlib.adler32(data):08x}"


def file_name() -> str:
    """The extension's file name (module name + this interpreter's extension suffix)."""
    return module_name() + importlib.machinery.EXTENSION_SUFFIXES[0]


def find() -> Path | None:
    """The fresh build's path in one of the cache directories, or None."""
    for directory in jit.iter_cache_candidates():
        path = directory / file_name()
        if path.is_file():
            return path
    return None


def load() -> ModuleType | None:
    """The fresh build, imported (once per process), or None when there is none."""
    name = module_name()
    if name in sys.modules:
        return sys.modules[name]
    path = find()
    if path is None:
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


def _trampoline(name: str, target, entry) -> object:
    """A plain function `name(*args, *array_results)` that calls the JIT dispatcher target,
    copies its array results into the caller's arrays and returns its scalar results
    (`planner.kernels.EntryPoint`). Also, pycc compiles an exported function with its
    default (Python) error model, the kernels want numpy's: the dispatcher keeps its own
    options when called from compiled code."""
    params = list(inspect.signature(target.py_func).parameters)
    is_array = entry.is_array()
    outs = [f"_out{i}" for i, a in enumerate(is_array) if a]
    lines = [f"def {name}({', '.join(params + outs)}):",
             f"    r = _target({', '.join(params)})"]
    if not entry.tuple_result:
        lines.append("    return r")
    else:
        lines += [f"    _out{i}[...] = r[{i}]" for i, a in enumerate(is_array) if a]
        scalars = [f"r[{i}]" for i, a in enumerate(is_array) if not a]
        if scalars:
            lines.append(f"    return ({', '.join(scalars)},)")
    namespace = {"_target": target}
    exec("\n".join(lines) + "\n", namespace)  # noqa: S102
    return namespace[name]


def build(out_dir: Path | None = None) -> Path | None:
    """Build the extension of the current sources into out_dir (default: the kernels' cache
    directory) unless it is already there; remove older builds from that directory.
    Returns its path, or None (reason on stderr) when numba.pycc is unavailable or fails."""
    jit.configure()
    out_dir = jit.cache_dir() if out_dir is None else out_dir
    target = out_dir / file_name()
    if target.is_file():
        return target
    print(f"building the planner kernels ahead of time (numba.pycc, ~{BUILD_ESTIMATE_S} s on "
          f"an idle machine) into {target}...", file=sys.stderr, flush=True)
    start = time.perf_counter()
    try:
        import tempfile  # noqa: PLC0415  (not on a plan's path, which only loads the build)

        from numba.core.errors import NumbaPendingDeprecationWarning

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumbaPendingDeprecationWarning)
            from numba.pycc import CC

        from planner import kernels

        entries = kernels.jit_entry_points()
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out_dir, prefix=".aot-build-") as tmp:
            cc = CC(module_name())
            cc.output_dir = tmp
            cc.target_cpu = "host"
            for name, dispatcher in entries.items():
                entry = kernels.SIGNATURES[name]
                cc.export(name, entry.aot_signature())(_trampoline(name, dispatcher, entry))
            cc.compile()
            os.replace(Path(tmp) / file_name(), target)  # atomic: no half-written module
    except Exception as exc:  # pycc, setuptools or the C compiler: planning keeps the JIT
        print(f"ahead-of-time build failed ({type(exc).__name__}: {exc}); planning will use "
              f"numba's JIT cache instead", file=sys.stderr, flush=True)
        return None
    for old in out_dir.glob(PREFIX + "*"):
        if old.name != target.name:
            old.unlink(missing_ok=True)
    print(f"  built in {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
    return target
