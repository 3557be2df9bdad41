"""How spread a trial's executions are, and which of them are outlying (a robust rule).

A trial's value is the mean of its executions, so one execution far from the others (a
poisoned report, a robot that lost track) can make a trial the campaign's best on its own.
:func:`execution_spread` measures the spread of one trial's per-execution values and flags
the outlying ones with the modified z-score of Iglewicz & Hoaglin (1993)::

    M_i = 0.6745 (x_i - median) / MAD,        outlying when |M_i| > 3.5

(MAD: median absolute deviation; 0.6745 makes M a z-score for normal data). The median and
the MAD ignore up to half the executions, so one wild value cannot hide itself by inflating
the scale as it would a standard deviation. When more than half the values are equal
(MAD = 0) the mean absolute deviation stands in (``M_i = (x_i - median) / (1.2533 MeanAD)``);
when every value is equal nothing is outlying. Fewer than three finite values cannot say
which of them is the odd one: then nothing is flagged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: |modified z| above which an execution is outlying (Iglewicz & Hoaglin's recommendation).
OUTLIER_Z = 3.5
#: Fewest finite values for which an outlier can be told from the rest.
MIN_VALUES = 3
_MAD_Z = 0.6745  # Φ⁻¹(0.75): MAD / 0.6745 estimates σ for normal data
_MEAN_AD_Z = 1.253314  # sqrt(π / 2): mean absolute deviation × this estimates σ


@dataclass(frozen=True)
class Spread:
    """Per-execution values of one trial (units of the metric), summarised.

    ``values[i]`` is execution ``i``'s value (None: undefined); ``z[i]`` its modified z-score
    (None where undefined or when fewer than :data:`MIN_VALUES` values are finite);
    ``outliers`` the indices with ``|z| > OUTLIER_Z``; ``mean_without`` the mean of the other
    finite values (None when nothing is outlying).
    """

    values: tuple[float | None, ...]
    median: float
    mad: float
    low: float
    high: float
    z: tuple[float | None, ...]
    outliers: tuple[int, ...]
    mean: float
    mean_without: float | None

    @property
    def relative_range(self) -> float | None:
        """(high - low) / |median| (None when the median is 0)."""
        return None if self.median == 0 else (self.high - self.low) / abs(self.median)


def execution_spread(values: Sequence[float | None]) -> Spread | None:
    """The spread of one trial's per-execution ``values`` (module docstring); None when no
    value is finite."""
    vals = tuple(None if v is None or not np.isfinite(v) else float(v) for v in values)
    finite = np.array([v for v in vals if v is not None], dtype=float)
    if finite.size == 0:
        return None
    median = float(np.median(finite))
    dev = np.abs(finite - median)
    mad = float(np.median(dev))
    scale = mad / _MAD_Z if mad > 0 else _MEAN_AD_Z * float(np.mean(dev))
    z: list[float | None] = []
    for v in vals:
        if v is None or finite.size < MIN_VALUES or scale == 0:
            z.append(None if v is None or finite.size < MIN_VALUES else 0.0)
        else:
            z.append((v - median) / scale)
    outliers = tuple(i for i, zi in enumerate(z) if zi is not None and abs(zi) > OUTLIER_Z)
    rest = [v for i, v in enumerate(vals) if v is not None and i not in outliers]
    return Spread(
        values=vals, median=median, mad=mad, low=float(finite.min()), high=float(finite.max()),
        z=tuple(z), outliers=outliers, mean=float(finite.mean()),
        mean_without=float(np.mean(rest)) if outliers and rest else None,
    )
