"""Examples run as users run them (a subprocess each), so the README never lies."""

import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def test_bernstein_tour_writes_a_nontrivial_png(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "bernstein_tour.py"), "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    png = tmp_path / "bernstein_tour.png"
    assert png.is_file() and png.stat().st_size > 20_000
    image = mpimg.imread(png)
    assert image.shape[0] > 400 and image.shape[1] > 800
    # a drawing, not a blank canvas: many distinct colours and a non-white share of pixels
    rgb = image[..., :3].reshape(-1, 3)
    assert len(np.unique(np.round(rgb, 2), axis=0)) > 50
    assert (rgb.min(axis=1) < 0.9).mean() > 0.02


def test_readme_mission_plans_and_certifies(tmp_path):
    """The README's mission snippet is a valid mission that `coopmav plan` certifies."""
    import yaml

    from planner import solve
    from planner.mission import mission_from_dict

    text = (ROOT / "README.md").read_text()
    block = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    plan = solve.plan(mission_from_dict(yaml.safe_load(block)))
    assert plan.certified and len(plan.mission.polytopes) == 2
