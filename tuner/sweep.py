"""Radial sweep θ = r·e1 through the simulated models: does the estimator improve with its sensor?

In the simulated models θ acts only through ‖θ‖², so a sweep along one axis shows every metric
as a function of distance from the optimum θ* = 0. A healthy estimator has SSE and APE both
increasing with r; an AKF whose gain collapses near θ = 0 shows SSE *worst* there (see
perception.akf, "Q floor"). θ beyond the unit box (r > 1) is allowed here on purpose.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tuner.systems import Progress, SimSystem

RADII: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0)


def radial_sweep(
    system: SimSystem,
    radii: Sequence[float] = RADII,
    executions: int = 100,
    seed: int = 0,
    progress: Progress | None = None,
) -> dict[str, list[float]]:
    """Mean SSE, APE, SOL, AOL and observation count at each radius (``executions`` each)."""
    if executions < 1:
        raise ValueError("executions must be at least 1")
    thetas = np.zeros((len(radii), system.space.dim))
    thetas[:, 0] = radii
    m = system.run(thetas, executions, np.random.default_rng(seed), progress)
    out: dict[str, list[float]] = {"r": [float(r) for r in radii]}
    for f in ("sse", "ape", "sol", "aol", "n_obs"):
        out[f] = [float(v) for v in np.nanmean(getattr(m, f), axis=1)]
    return out
