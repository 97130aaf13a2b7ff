"""The kernels' two builds (`planner.kernels`): the ahead-of-time extension (`planner.aot`)
gives exactly the numba JIT's results on every entry point; with it, `coopmav plan` never
imports numba (issue 16: its import and CPU-target set-up dominated the plan's start-up)
and plans bit for bit what the JIT plans; a build of other sources is never loaded; its
argument conversion turns what numba's dispatch would accept into the declared types."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planner import aot, jit, kernels

ROOT = Path(__file__).resolve().parents[1]
CH4 = ROOT / "scenarios" / "ch4_single_integrator.yaml"
#: Modules only numba's JIT brings in.
JIT_ONLY = ("numba", "llvmlite")


@pytest.fixture(scope="module")
def builds():
    """(jit, aot) entry points; builds the extension if `python -m planner.jit` has not
    (~30 s, announced on stderr)."""
    assert aot.build() is not None, "the ahead-of-time build failed (see stderr)"
    aot_entries = kernels.aot_entry_points()
    assert aot_entries is not None
    return kernels.jit_entry_points(), aot_entries


def _battery() -> None:
    """Public calls reaching every entry point: curves of dimensions 1-3 and several
    degrees, obstacles (points, spheres, polytopes), batches, GJK, rational bounds."""
    from planner import distance as D
    from planner import extrema as E
    from planner import gjk as G
    from planner import rational as R
    from planner.bernstein import Bernstein

    jit.warm_up()
    rng = np.random.default_rng(16)
    for dim in (1, 2, 3):
        for n in (1, 4, 9):
            c = Bernstein(rng.normal(size=(dim, n + 1)), 0.0, 2.0)
            o = Bernstein(rng.normal(size=(dim, n + 2)), 0.5, 3.0)
            c.split(1.3)
            D.curve_point_distance(c, np.ones(dim))
            D.temporal_distance(c, o)
            D.spatial_distance(c, o)
            D.collides(c, o, 0.3, spatial=True)
            D.collides(c, D.Sphere(np.ones(dim), 0.2), 0.1)
            D.pairwise_temporal_distance([c, c + 1.0, 2.0 * c])
            E.min_norm(c)
            E.max_norm(c)
            E.max_speed(c)
            E.minimize(c[0])
            E.maximize(c[0])
            if dim in (2, 3):
                box = D.Polytope(rng.normal(size=(5, dim)) + 3.0)
                D.curve_obstacle_distance(c, box)
                G.gjk_distance(c.cpts.T, o.cpts.T)
    R.turn_rate_bounds(Bernstein([[0.0, 1.0, 3.0, 4.0], [0.0, 2.0, 2.0, 0.0]], 0.0, 2.0))


def _recorded_calls(monkeypatch, entries) -> list[tuple[str, tuple]]:
    """Every kernel call `_battery` makes (on the JIT), with copies of its arguments."""
    calls: list[tuple[str, tuple]] = []

    def recorder(name, fn):
        def call(*args):
            calls.append((name, tuple(a.copy() if isinstance(a, np.ndarray) else a
                                      for a in args)))
            return fn(*args)
        return call

    for name, fn in entries.items():
        monkeypatch.setattr(kernels, name, recorder(name, fn), raising=False)
    _battery()
    monkeypatch.undo()
    return calls


def _flat(result) -> list:
    return [x for r in result for x in _flat(r)] if isinstance(result, tuple) else [result]


def test_aot_build_gives_the_jit_results_bit_for_bit(builds, monkeypatch):
    jit_entries, aot_entries = builds
    calls = _recorded_calls(monkeypatch, jit_entries)
    assert {name for name, _ in calls} == set(kernels.SIGNATURES)  # every entry point ran
    for name, args in calls:
        want, got = _flat(jit_entries[name](*args)), _flat(aot_entries[name](*args))
        assert len(want) == len(got), name
        for w, g in zip(want, got, strict=True):
            w, g = np.asarray(w), np.asarray(g)
            assert w.dtype == g.dtype and w.shape == g.shape, (name, w, g)
            assert np.array_equal(w, g, equal_nan=True) and np.array_equal(
                np.signbit(w), np.signbit(g)), (name, args, w, g)


def test_aot_entry_points_convert_arguments_to_the_declared_types(builds):
    jit_entries, aot_entries = builds
    cpts = np.asfortranarray(np.arange(12, dtype=np.int64).reshape(3, 4))  # int, F-order
    want = jit_entries["split"](np.ascontiguousarray(cpts, dtype=float), 0.25)
    got = aot_entries["split"](cpts, 0.25)
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(w, g)
    with pytest.raises(TypeError, match="2-d array"):
        aot_entries["split"](np.ones(4), 0.5)
    with pytest.raises(TypeError):
        aot_entries["threshold_value"](0.5, np.zeros(3), 1.0)  # a float where an int goes
    with pytest.raises(TypeError, match="argument"):
        aot_entries["split"](np.ones((1, 2)))


_PLAN = """
import json, sys
from groundstation.cli import main
from planner import kernels
main(["plan", sys.argv[1], "-o", sys.argv[2], "-q"])
print(json.dumps({"backend": kernels.backend(), "modules": sorted(sys.modules)}))
"""


def _plan(tmp_path: Path, backend: str) -> tuple[dict, dict]:
    out = tmp_path / f"{backend}.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COOPMAV_KERNELS": backend}
    proc = subprocess.run([sys.executable, "-c", _PLAN, str(CH4), str(out)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600, check=True)
    return json.loads(proc.stdout.splitlines()[-1]), json.loads(out.read_text())


def _untimed(plan: dict) -> dict:
    """The plan without its wall-clock figures."""
    text = json.dumps(plan, sort_keys=True)
    return json.loads(text, object_hook=lambda d: {k: v for k, v in d.items()
                                                   if not k.endswith("time_s")})


@pytest.mark.slow
def test_plan_with_the_aot_build_imports_no_numba_and_plans_what_the_jit_plans(
        builds, tmp_path):
    aot_run, aot_plan = _plan(tmp_path, "aot")
    jit_run, jit_plan = _plan(tmp_path, "jit")
    assert aot_run["backend"] == "aot" and jit_run["backend"] == "jit"
    loaded = {name.partition(".")[0] for name in aot_run["modules"]}
    assert not loaded & set(JIT_ONLY), f"coopmav plan imported {sorted(loaded & set(JIT_ONLY))}"
    assert "numba" in {name.partition(".")[0] for name in jit_run["modules"]}
    assert aot_plan["certificates"]["certified"]
    assert _untimed(aot_plan) == _untimed(jit_plan)


def test_a_build_of_other_sources_is_never_loaded(builds, tmp_path):
    """A copy of the package with the current build beside it loads it, also with
    `planner.kernels`' docstring edited; once a constant there or the kernels' source
    changes (a comment), the key changes and the build is ignored."""
    site = tmp_path / "site"
    shutil.copytree(ROOT / "planner", site / "planner",
                    ignore=shutil.ignore_patterns("__pycache__"))
    (site / "planner" / "__pycache__").mkdir()
    found = aot.find()
    assert found is not None
    shutil.copy(found, site / "planner" / "__pycache__" / found.name)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(tmp_path / "xdg"), TMPDIR=str(tmp_path))
    code = "from planner import aot; print(aot.find() is not None)"

    def loads() -> str:
        return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=120, check=True).stdout

    assert loads().strip() == "True"
    table = site / "planner" / "kernels.py"
    original = table.read_text()
    table.write_text(original.replace('"""The planner', '"""Edited: the planner', 1))
    assert loads().strip() == "True"  # a docstring is not what the build depends on
    assert "MAX_BOXES = 4096\n" in original
    table.write_text(original.replace("MAX_BOXES = 4096\n", "MAX_BOXES = 4097\n"))
    assert loads().strip() == "False"  # a constant compiled into the kernels
    table.write_text(original)
    source = site / "planner" / "_search_kernels.py"
    source.write_text(source.read_text() + "# changed\n")
    assert loads().strip() == "False"
