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


class CountingBackend:
    """A pipeline that records how often it ran: observations are a function of the
    recording's duration and the parameters, as a real pipeline's are of its inputs."""

    kind, context = "count", "here"
    space = None

    def __init__(self) -> None:
        self.calls = 0

    def record(self, rng, profile):
        raise NotImplementedError

    def observe(self, recording, params):
        self.calls += 1
        t = np.arange(5) * 0.1
        return t, np.full((5, 3), recording.duration * params["gain"])


def test_memo_backend_runs_the_pipeline_once_per_recording_and_parameters() -> None:
    from types import SimpleNamespace

    from perception.odometry import MemoBackend

    inner = CountingBackend()
    memo = MemoBackend(inner)
    a, b = SimpleNamespace(duration=1.0), SimpleNamespace(duration=2.0)
    first = memo.observe(a, {"gain": 3})
    assert memo.observe(a, {"gain": 3.0}) is first and inner.calls == 1  # 3 and 3.0: one value
    assert memo.observe(a, {"gain": 4})[1][0, 0] == 4.0 and inner.calls == 2
    assert memo.observe(b, {"gain": 3})[1][0, 0] == 6.0 and inner.calls == 3
    # wrapping a memo again does not nest two caches over the same pipeline
    assert MemoBackend(memo).inner is inner
    assert (memo.kind, memo.context) == ("count", "here")
