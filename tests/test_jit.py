"""Where the compiled kernels are cached, the first-run notice, and ahead-of-time warm-up."""

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from planner import jit

REPO = Path(__file__).resolve().parents[1]


def run_python(code: str, env: dict, cwd: Path) -> subprocess.CompletedProcess:
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return out


def test_cache_dir_falls_back_to_the_user_cache_then_temp(tmp_path, monkeypatch):
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")  # a file: no directory can be made under it (even as root)
    read_only = blocker / "__pycache__"
    assert jit.choose_cache_dir(tmp_path / "pkg" / "__pycache__") is None  # writable: numba's
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    chosen = jit.choose_cache_dir(read_only)
    assert chosen == tmp_path / "xdg" / "coopmav" / "numba" and chosen.is_dir()
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    fallback = jit.choose_cache_dir(read_only)
    assert fallback.parent == tmp_path / "tmp" and fallback.name.startswith("coopmav-numba-")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "user-choice"))
    assert jit.choose_cache_dir(read_only) is None  # the user's setting stands


def test_read_only_install_compiles_into_the_user_cache_once(tmp_path):
    """A copy of the package whose __pycache__ cannot be created (a file stands in its
    way): the first process says it compiles and caches under $XDG_CACHE_HOME; the next
    loads from there silently."""
    site = tmp_path / "site"
    shutil.copytree(REPO / "planner", site / "planner",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (site / "planner" / "__pycache__").write_text("")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "xdg"))
    code = ("import os, numpy as np; from planner import bernstein_ops as ops; "
            "ops.split(np.eye(3), 0.5); from planner import jit; print(jit.cache_dir()); "
            "print(os.environ.get('NUMBA_CACHE_DIR'))")
    first = run_python(code, env, tmp_path)
    cache = tmp_path / "xdg" / "coopmav" / "numba"
    assert first.stdout.split() == [str(cache), "None"]  # the environment is left alone
    assert "compiling planner kernels (first run" in first.stderr
    assert "compiled split in" in first.stderr
    assert any(cache.rglob("*split*.nbi")), "no numba index written in the user cache"
    second = run_python(code, env, tmp_path)
    assert "compiling" not in second.stderr


@pytest.mark.slow
def test_warm_up_compiles_every_signature_the_public_api_uses(tmp_path):
    """After `jit.warm_up()`, a broad set of public calls (dimensions 1-3, polytopes in
    2-D and 3-D, read-only and writable inputs, batches) needs no new kernel signature:
    compiling ahead of time leaves nothing for a planning run to compile."""
    code = """
import numpy as np
from planner import _search_kernels as kernels, jit
jit.warm_up()
dispatchers = {n: d for n, d in vars(kernels).items() if hasattr(d, "signatures")}
before = {n: set(d.signatures) for n, d in dispatchers.items()}
from planner.bernstein import Bernstein
from planner import distance as D, extrema as E, rational as R, gjk as G
rng = np.random.default_rng(0)
for dim in (1, 2, 3):
    for n in (1, 4, 9):
        c = Bernstein(rng.normal(size=(dim, n + 1)), 0.0, 2.0)
        o = Bernstein(rng.normal(size=(dim, n + 2)), 0.5, 3.0)
        c.split(1.0); c.segment(0.3, 1.7); c * o.reparam(0.0, 2.0)
        D.curve_point_distance(c, np.ones(dim)); D.temporal_distance(c, o)
        D.spatial_distance(c, o); D.collides(c, o, 0.3); D.collides(c, o, 0.3, spatial=True)
        D.collides(c, np.zeros(dim), 0.0); D.collides(c, D.Sphere(np.ones(dim), 0.2), 0.1)
        D.pairwise_temporal_distance([c, c + 1.0, 2.0 * c]); D.pairwise_collisions([c, -c], 0.5)
        E.min_norm(c); E.max_norm(c); E.max_speed(c); E.minimize(c[0]); E.maximize(c[0])
        if dim in (2, 3):
            box = D.Polytope(rng.normal(size=(5, dim)) + 3.0)
            D.curve_obstacle_distance(c, box); D.collides(c, box, 0.2)
            G.gjk_distance(c.cpts.T, o.cpts.T)
R.turn_rate_bounds(Bernstein([[0.0, 1.0, 3.0, 4.0], [0.0, 2.0, 2.0, 0.0]], 0.0, 2.0))
E.plain_threshold(1e-3)(np.array([0.0, 1.0]))
new = {n: sorted(map(str, set(d.signatures) - before[n])) for n, d in dispatchers.items()}
print({n: s for n, s in new.items() if s})
"""
    out = run_python(code, {**os.environ, "COOPMAV_KERNELS": "jit"}, REPO)  # not the AOT build
    assert out.stdout.strip() == "{}", out.stdout
