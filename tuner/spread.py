"""How spread a trial's executions are, and which of them are outlying.

A trial's value is the mean of its executions, so one execution far from the others (a
poisoned report, a robot that lost track) can make a trial the campaign's best on its own.
:func:`execution_spread` summarises one trial's per-execution values (median, MAD, range) and
tests each execution against the *others* with the prediction interval of a new value from
their mean and standard deviation (the externally studentised residual)::

    t_i = (x_i - mean_{-i}) / (sd_{-i} sqrt(1 + 1/(n - 1)))  ~  Student t, n - 2 d.o.f.

under normal noise. An execution is outlying when ``|t_i|`` exceeds the ``1 - ALPHA / (2n)``
quantile (Bonferroni over the n executions), so an honest trial is flagged with probability at
most ``ALPHA`` whatever n. Because the others' scale leaves ``x_i`` out, one wild value cannot
hide itself by inflating the scale, as it would a plain z-score; the median and MAD of small
samples are too noisy for a test (with 5 honest normal executions, the modified z-score
``|M| > 3.5`` flags one trial in five). With fewer than three finite values nothing can be
told apart; when the others are all equal, any different value is outlying.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import stats

#: Probability that a trial with normal, honest executions has any flagged as outlying.
ALPHA = 0.01
#: Fewest finite values for which an outlier can be told from the rest.
MIN_VALUES = 3


@lru_cache(maxsize=64)
def threshold(n: int) -> float:
    """|t| above which one of ``n`` executions is outlying (module docstring)."""
    return float(stats.t.ppf(1 - ALPHA / (2 * n), df=n - 2))


@dataclass(frozen=True)
class Spread:
    """Per-execution values of one trial (units of the metric), summarised.

    ``values[i]`` is execution ``i``'s value (None: undefined); ``t[i]`` its studentised
    distance from the others (None where undefined or with fewer than :data:`MIN_VALUES`
    finite values; ±inf when the others are all equal and it is not); ``outliers`` the
    indices with ``|t| > limit``; ``mean_without`` the mean of the other finite values (None
    when nothing is outlying).
    """

    values: tuple[float | None, ...]
    median: float
    mad: float
    low: float
    high: float
    t: tuple[float | None, ...]
    limit: float | None
    outliers: tuple[int, ...]
    mean: float
    mean_without: float | None

    @property
    def relative_range(self) -> float | None:
        """(high - low) / |median| (None when the median is 0)."""
        return None if self.median == 0 else (self.high - self.low) / abs(self.median)


def _studentised(x: float, others: np.ndarray) -> float:
    m, sd = float(others.mean()), float(others.std(ddof=1))
    if sd == 0:
        return 0.0 if x == m else math.copysign(math.inf, x - m)
    return (x - m) / (sd * math.sqrt(1 + 1 / others.size))


def execution_spread(values: Sequence[float | None]) -> Spread | None:
    """The spread of one trial's per-execution ``values`` (module docstring); None when no
    value is finite."""
    vals = tuple(None if v is None or not math.isfinite(v) else float(v) for v in values)
    idx = [i for i, v in enumerate(vals) if v is not None]
    finite = np.array([vals[i] for i in idx], dtype=float)
    if finite.size == 0:
        return None
    median = float(np.median(finite))
    t: list[float | None] = [None] * len(vals)
    limit = None
    if finite.size >= MIN_VALUES:
        limit = threshold(finite.size)
        for k, i in enumerate(idx):
            t[i] = _studentised(finite[k], np.delete(finite, k))
    outliers = tuple(i for i, ti in enumerate(t)
                     if ti is not None and limit is not None and abs(ti) > limit)
    rest = [v for i, v in enumerate(vals) if v is not None and i not in outliers]
    return Spread(
        values=vals, median=median, mad=float(np.median(np.abs(finite - median))),
        low=float(finite.min()), high=float(finite.max()), t=tuple(t), limit=limit,
        outliers=outliers, mean=float(finite.mean()),
        mean_without=float(np.mean(rest)) if outliers and rest else None,
    )
