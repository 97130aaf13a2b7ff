"""coopmav.scenarios — the bundled mission files (package data) and generated scenarios.

The YAML files beside this module (the thesis's scenarios and more) ship inside the wheel
and are read with `importlib.resources`, so `coopmav demo` and `coopmav plan square_swap_8`
work outside a checkout. `scenarios.generate` builds missions in code (the n-vehicle circle
swap, the abreast line).
"""

from __future__ import annotations

from pathlib import Path


def _files():
    """The package's resources (`importlib.resources`, imported only when a bundled
    scenario is looked up: a mission given as a file path never needs it)."""
    from importlib.resources import files  # noqa: PLC0415

    return files(__name__)


def names() -> list[str]:
    """Names of the bundled mission files, without '.yaml', sorted."""
    return sorted(p.name[:-5] for p in _files().iterdir() if p.name.endswith(".yaml"))


def path(name: str) -> Path:
    """Filesystem path of the bundled mission `name` ('square_swap_8' or 'square_swap_8.yaml');
    ValueError listing the bundled names if there is none."""
    stem = name[:-5] if name.endswith(".yaml") else name
    resource = _files() / f"{stem}.yaml"
    if not resource.is_file():
        raise ValueError(f"mission: {name}: no such file, nor a bundled scenario "
                         f"({', '.join(names())})")
    return Path(str(resource))  # a regular (unzipped) install: the package dir is on disk


def resolve(mission: str | Path) -> Path:
    """A mission argument as the user typed it: an existing file, else a bundled scenario."""
    p = Path(mission)
    return p if p.exists() else path(str(mission))
