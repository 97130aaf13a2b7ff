"""Brute-force reference answers the certified algorithms are tested against."""

import numpy as np
from scipy.optimize import minimize_scalar


def refined_min(f, t0: float, tf: float, k: int = 4001) -> float:
    """Global min of a smooth f on [t0, tf] (f maps times (k,) to values (k,)): fine
    grid, then bounded Brent refinement around every grid local minimum."""
    ts = np.linspace(t0, tf, k)
    vals = f(ts)
    best = float(vals.min())
    padded = np.concatenate([[np.inf], vals, [np.inf]])  # end points count too
    for i in np.flatnonzero((padded[1:-1] < padded[:-2]) & (padded[1:-1] <= padded[2:])):
        bounds = (ts[max(i - 1, 0)], ts[min(i + 1, k - 1)])
        res = minimize_scalar(lambda t: float(f(np.array([t]))[0]), bounds=bounds,
                              method="bounded", options={"xatol": 1e-13})
        best = min(best, float(res.fun))
    return best
