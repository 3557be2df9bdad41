from __future__ import annotations

import numpy as np

from perception.akf import run_akf
from perception.metrics import compute_metrics
from perception.odometry import observations_on_clock


def test_a_pipeline_without_any_observation_scores_as_n_obs_zero() -> None:
    """LO/VO parameters under which the pipeline never tracks give no observation: the
    execution has n_obs = 0 (its trial is dropped) instead of failing the agent."""
    clock = np.arange(100) * 0.005
    for times, values in ((np.zeros(0), np.zeros((0, 3))), (np.zeros(0), np.zeros(0)),
                          ([], [])):
        obs, mask = observations_on_clock(times, values, clock)
        assert obs.shape == (100, 3) and not mask.any()
        m = compute_metrics(clock, run_akf(obs[None], mask[None], innovations=True),
                            diagnostics=True)
        assert m.n_obs[0] == 0 and np.isnan(m.aol[0]) and m.extras["n_innovations"][0] == 0
