"""Certification: brackets contain the truth (dense sampling), violations are caught and
sized, the early-arrival hold is measured."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.bernstein import Bernstein
from planner.certify import Certificate, certify_curves, temporal_distance
from planner.mission import mission_from_dict

TOL = 1e-6


def mission(**over):
    data = {
        "name": "c",
        "dynamics": {"model": "unicycle"},
        "limits": {"v_min": 0.5, "v_max": 40.0, "omega_max": 2.0},
        "separation": {"kind": "temporal", "distance": 1.0},
        "obstacles": [{"center": [5.0, 0.5], "radius": 1.0}],
        "obstacle_clearance": 0.25,
        "order": 5,
        "vehicles": [{"id": 1, "start": [0.0, 0.0], "goal": [10.0, 0.0]},
                     {"id": 2, "start": [0.0, 3.0], "goal": [10.0, 3.0]}],
    }
    data.update(over)
    return mission_from_dict(data)


def random_curves(rng, n=2, N=5, tf=10.0):
    out = []
    for k in range(n):
        base = np.stack([np.linspace(0.0, 10.0, N + 1), np.full(N + 1, 3.0 * k)])
        out.append(Bernstein(base + rng.normal(0.0, 1.0, base.shape), 0.0, tf))
    return tuple(out)


def sampled(kind: str, m, curves, t):
    """Dense-sampled extreme value of a certificate kind (first vehicle / pair)."""
    c = curves[0]
    v, a = c.diff()(t), c.diff(2)(t)
    speed = np.linalg.norm(v, axis=0)
    if kind == "speed_max":
        return speed.max()
    if kind == "speed_min":
        return speed.min()
    if kind == "turn_rate":
        return np.abs((v[0] * a[1] - a[0] * v[1]) / speed**2).max()
    if kind == "obstacle":
        return np.linalg.norm(c(t) - np.asarray(m.obstacles[0].center)[:, None], axis=0).min()
    if kind == "temporal":
        return np.linalg.norm(curves[0](t) - curves[1](t), axis=0).min()
    raise AssertionError(kind)


@pytest.mark.parametrize("seed", range(6))
def test_brackets_contain_the_dense_sampled_extremes(seed):
    rng = np.random.default_rng(seed)
    m = mission()
    curves = random_curves(rng)
    t = np.linspace(0.0, 10.0, 200001)
    certs = {c.kind: c for c in certify_curves(m, curves, tol=TOL) if c.ids[0] == 1}
    for kind in ("speed_max", "speed_min", "turn_rate", "obstacle", "temporal"):
        c = certs[kind]
        s = sampled(kind, m, curves, t)
        assert c.upper - c.lower <= TOL * 1.01
        if c.sense == "max":  # the true max is >= any sample and <= upper
            assert c.upper >= s - 1e-12 and c.lower <= s + 1e-4
        else:
            assert c.lower <= s + 1e-12 and c.upper >= s - 1e-4


def test_a_line_through_an_obstacle_fails_by_the_right_amount():
    m = mission(separation={"kind": "none"})
    line = Bernstein(np.stack([np.linspace(0.0, 10.0, 6), np.zeros(6)]), 0.0, 10.0)
    far = Bernstein(np.stack([np.linspace(0.0, 10.0, 6), np.full(6, 3.0)]), 0.0, 10.0)
    certs = certify_curves(m, (line, far), tol=TOL)
    (bad,) = [c for c in certs if not c.ok]
    assert bad.kind == "obstacle" and bad.ids == (1,)
    # closest approach of y = 0 to (5, 0.5) is 0.5, needed radius + clearance = 1.25
    assert bad.margin == pytest.approx(0.5 - 1.25, abs=2 * TOL)
    assert bad.t[0] == pytest.approx(5.0, abs=1e-3)
    assert "VIOLATED by 0.75" in bad.describe()


def test_polytope_clearance_is_the_distance_from_the_hull():
    # box [4, 6] x [1, 2], clearance 0.25: y = 0 passes 1 m below it, y = 1.5 goes through
    box = {"box": {"min": [4.0, 1.0], "max": [6.0, 2.0]}}
    m = mission(separation={"kind": "none"}, obstacles=[box])
    line = Bernstein(np.stack([np.linspace(0.0, 10.0, 6), np.zeros(6)]), 0.0, 10.0)
    through = Bernstein(np.stack([np.linspace(0.0, 10.0, 6), np.full(6, 1.5)]), 0.0, 10.0)
    certs = certify_curves(m, (line, through), tol=TOL)
    (ok,) = [c for c in certs if c.kind == "obstacle" and c.ids == (1,)]
    (bad,) = [c for c in certs if c.kind == "obstacle" and c.ids == (2,)]
    assert ok.subject == "vehicle 1 / polytope 0" and ok.ok
    assert ok.margin == pytest.approx(1.0 - 0.25, abs=2 * TOL)
    assert not bad.ok and bad.margin == pytest.approx(-0.25, abs=2 * TOL)


def test_temporal_distance_measures_the_hold_after_an_early_arrival():
    """a reaches (10, 0) at t = 5 and waits there; b passes 0.3 m from it at t = 8."""
    a = Bernstein(np.array([[0.0, 10.0], [0.0, 0.0]]), 0.0, 5.0)
    b = Bernstein(np.array([[10.3, 10.3], [-8.0, 2.0]]), 0.0, 10.0)
    res = temporal_distance(a, b, TOL)
    assert res.lower == pytest.approx(0.3, abs=2 * TOL)
    assert res.t == pytest.approx(8.0, abs=1e-3)
    t = np.linspace(0.0, 10.0, 100001)
    held = np.where(t <= 5.0, 0.0, 1.0)[None] * np.array([[10.0], [0.0]])
    pa = np.where(t <= 5.0, a(np.minimum(t, 5.0)), held)
    assert np.linalg.norm(pa - b(t), axis=0).min() == pytest.approx(res.upper, abs=1e-4)


def test_spatial_certificates_report_both_times():
    m = mission(separation={"kind": "spatial", "distance": 1.0}, obstacles=[])
    up = Bernstein(np.array([[0.0, 5.0, 10.0], [0.0, 0.0, 0.0]]), 0.0, 10.0)
    # the second path passes 0.8 m from the first one's start, but much later in time
    down = Bernstein(np.array([[0.0, 0.0, 0.0], [10.0, 5.0, 0.8]]), 0.0, 10.0)
    certs = [c for c in certify_curves(m, (up, down), tol=TOL) if c.kind == "spatial"]
    (c,) = certs
    assert not c.ok and c.lower == pytest.approx(0.8, abs=2 * TOL)
    assert c.t == pytest.approx((0.0, 10.0), abs=1e-3)


def test_certificate_dict_round_trip_and_errors():
    c = Certificate("temporal", "vehicles 1-2", "min", 0.9, 0.9000001, 1.0, (3.0,), (1, 2))
    back = Certificate.from_dict(c.to_dict())
    assert back == c and not back.ok and math.isclose(back.margin, -0.1)
    with pytest.raises(ValueError, match="certificates"):
        Certificate.from_dict({"kind": "x"})
