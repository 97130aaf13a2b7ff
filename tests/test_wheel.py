"""The package installs from its wheel and runs outside the checkout.

Builds the wheel (pip, PEP 517; the build backend is what ``[build-system]`` asks for),
installs it with no dependencies into a fresh venv in a temp dir whose dependencies come
from the running environment's site-packages through a ``.pth`` (nothing is downloaded;
only directories are added, so an editable coopmav there stays inactive), and runs the
installed ``coopmav`` script from another directory: ``plan`` on a bundled scenario (read
from package data) and ``demo --help``. The build output must carry no warning.
"""

from __future__ import annotations

import os
import re
import shutil
import site
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from planner.plan import Plan

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _clean_env() -> dict[str, str]:
    """The environment without what would make the checkout importable or hide warnings."""
    return {k: v for k, v in os.environ.items()
            if k not in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE", "PYTHONHOME", "VIRTUAL_ENV")}


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """bin/ of a fresh venv with the coopmav wheel installed."""
    tmp = tmp_path_factory.mktemp("wheel")
    # Build from a copy: setuptools writes build/ and *.egg-info next to the sources, and
    # another run of the suite may be building at the same time.
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "out", "build", "*.egg-info", "__pycache__", ".pytest_cache",
        ".hypothesis", ".mypy_cache", ".ruff_cache"))
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--verbose", "-w", str(tmp), "."],
        cwd=src, env=_clean_env(), capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    warnings = [line for line in (build.stdout + build.stderr).splitlines()
                if re.search(r"warn", line, re.IGNORECASE)]
    assert not warnings, "packaging warnings:\n" + "\n".join(warnings)
    (wheel,) = tmp.glob("coopmav-*.whl")

    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = Path(subprocess.run([str(py), "-c", "import sysconfig; "
                                   "print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    deps = [p for p in {*site.getsitepackages(), sysconfig.get_paths()["purelib"]}
            if Path(p).is_dir()]
    (purelib / "_coopmav_test_deps.pth").write_text("\n".join(deps) + "\n")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
         str(wheel)], env=_clean_env(), capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stdout[-3000:] + install.stderr[-3000:]
    return env_dir / "bin"


def test_installed_package_is_the_wheel_not_the_checkout(installed, tmp_path):
    where = subprocess.run(
        [str(installed / "python"), "-c",
         "import groundstation, scenarios; print(groundstation.__file__); "
         "print(scenarios.path('square_swap_8'))"],
        cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, check=True, timeout=120)
    for line in where.stdout.split():
        assert Path(line).is_relative_to(installed.parent), line
        assert not Path(line).is_relative_to(ROOT), line


def test_coopmav_plan_bundled_scenario_outside_the_checkout(installed, tmp_path):
    run = subprocess.run(
        [str(installed / "coopmav"), "plan", "square_swap_8", "-o", "plan.json", "-q"],
        cwd=tmp_path, env=_clean_env(), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    plan = Plan.load(tmp_path / "plan.json")
    assert len(plan.ids) == 8 and plan.certified


def test_coopmav_demo_help_outside_the_checkout(installed, tmp_path):
    run = subprocess.run([str(installed / "coopmav"), "demo", "--help"], cwd=tmp_path,
                         env=_clean_env(), capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.startswith("usage: coopmav demo")


def test_ahead_of_time_build_of_an_installed_wheel_plans_without_numba(installed, tmp_path):
    """`python -m planner.jit` after installing (what `make` does for a checkout) builds
    the kernels' extension next to the installed package, saying so; `coopmav plan` then
    loads it and never imports numba."""
    build = subprocess.run([str(installed / "python"), "-m", "planner.jit"], cwd=tmp_path,
                           env=_clean_env(), capture_output=True, text=True, timeout=900)
    assert build.returncode == 0, build.stderr[-3000:]
    assert "building the planner kernels ahead of time" in build.stderr, build.stderr
    assert "(aot; cache:" in build.stderr, build.stderr
    probe = ("import sys; from groundstation.cli import main; from planner import kernels; "
             "main(['plan', 'ch4_single_integrator', '-o', 'plan.json', '-q']); "
             "print(kernels.backend(), 'numba' in sys.modules)")
    run = subprocess.run([str(installed / "python"), "-c", probe], cwd=tmp_path,
                         env=_clean_env(), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert run.stdout.split()[-2:] == ["aot", "False"], run.stdout[-3000:]
    assert Plan.load(tmp_path / "plan.json").certified
