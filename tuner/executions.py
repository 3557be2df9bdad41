"""How many executions a trial gets: a fixed number, or adaptively by racing.

A campaign's ``executions`` option is ``{"policy": "fixed", "n": 10}`` (every trial gets ``n``;
the default) or ``{"policy": "adaptive", "min": 2, "max": 10, "z": 1.0, "race": "worse"}``.

Adaptive rule (racing on the objective's confidence bound, in model space, lower is better):
a trial starts with ``min`` executions. After each stage let ``m`` be its model value (the
model value of its mean objective) and ``se`` the standard error of ``m`` (delta method,
``tuner.objectives.model_variance`` of the per-execution variance over the count; the
per-execution variance is floored at the campaign's median per-execution model variance, so
two lucky executions that happen to agree cannot make a trial look certain). The incumbent is
the campaign's best finished trial (model value ``m_b``, standard error ``se_b``). The trial
gets more executions, doubling its count up to ``max`` (2 → 4 → 8 → 10), while

    m - z·se  <  m_b + z·se_b        (its optimistic bound beats the incumbent's pessimistic one)

i.e. while it could still be the best. With ``race: "worse"`` (the default) it stops early
only when it is worse than the incumbent beyond both intervals; a trial that looks better
than the incumbent always runs to ``max``, so a campaign's choice rests on ``max``
executions. With ``race: "decided"`` it also stops once it is better beyond both intervals
(``m + z·se < m_b - z·se_b``): its rank against the incumbent is settled, so further
executions would not change the choice, only sharpen its estimate; a campaign then spends
its executions on more trials (``benchmarks/bench_adaptive.py``). ``min`` may be 1: a trial
of one execution has no sample variance, and the campaign's median per-execution variance
stands in for it. With no incumbent yet (the first
trial) a trial runs to ``max``. A dropped trial (an execution without observations) stops at
once: more executions cannot undo the drop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

POLICIES: tuple[str, ...] = ("fixed", "adaptive")
#: when a raced trial stops before ``max``: ``worse`` only when it is worse than the incumbent
#: beyond both intervals; ``decided`` also when it is better beyond both (its rank against the
#: incumbent is settled either way, so more executions would not change the choice)
RACES: tuple[str, ...] = ("worse", "decided")


@dataclass(frozen=True)
class ExecutionPolicy:
    """``fixed``: ``max`` executions per trial; ``adaptive``: ``min``..``max`` by racing."""

    policy: str = "fixed"
    min: int = 2
    max: int = 10
    #: width of the racing bounds, in standard errors
    z: float = 1.0
    #: when a trial stops early (``RACES``)
    race: str = "worse"

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"unknown executions policy {self.policy!r}; choose one of "
                             f"{', '.join(POLICIES)}")
        for label, v in (("min", self.min), ("max", self.max)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"executions {label} must be an integer >= 1, got {v!r}")
        if self.policy == "adaptive" and not 1 <= self.min <= self.max:
            raise ValueError(f"adaptive executions need 1 <= min <= max, got min {self.min}, "
                             f"max {self.max}")
        if self.race not in RACES:
            raise ValueError(f"unknown executions race {self.race!r}; choose one of "
                             f"{', '.join(RACES)}")
        if isinstance(self.z, bool) or not isinstance(self.z, int | float) or not (
                math.isfinite(self.z) and self.z >= 0):
            raise ValueError(f"executions z must be a finite number >= 0, got {self.z!r}")

    @property
    def adaptive(self) -> bool:
        return self.policy == "adaptive"

    @property
    def first(self) -> int:
        """Executions of a trial's first stage."""
        return self.min if self.adaptive else self.max

    def as_dict(self) -> dict[str, Any]:
        if not self.adaptive:
            return {"policy": "fixed", "n": self.max}
        out: dict[str, Any] = {"policy": "adaptive", "min": self.min, "max": self.max,
                               "z": self.z}
        if self.race != "worse":
            out["race"] = self.race
        return out

    @staticmethod
    def parse(spec: ExecutionPolicy | Mapping[str, Any] | int | None,
              default_n: int = 10) -> ExecutionPolicy:
        """From a policy, an int (fixed), a mapping as in the module docstring, or None."""
        if spec is None:
            return ExecutionPolicy("fixed", max=default_n, min=min(2, default_n))
        if isinstance(spec, ExecutionPolicy):
            return spec
        if isinstance(spec, int) and not isinstance(spec, bool):
            return ExecutionPolicy("fixed", min=min(2, max(spec, 1)), max=spec)
        if not isinstance(spec, Mapping):
            raise ValueError(f"executions must be a mapping such as {{'policy': 'adaptive', "
                             f"'min': 2, 'max': 10}}, got {spec!r}")
        unknown = sorted(set(spec) - {"policy", "n", "min", "max", "z", "race"})
        if unknown:
            raise ValueError(f"unknown executions option(s): {', '.join(map(str, unknown))}")
        policy = spec.get("policy", "fixed")
        if policy == "fixed":
            if "min" in spec or "z" in spec or "race" in spec:
                raise ValueError("a fixed executions policy takes only 'n'")
            n = spec.get("n", spec.get("max", default_n))
            return ExecutionPolicy("fixed", min=min(2, n) if isinstance(n, int) else n, max=n)
        if "n" in spec:
            raise ValueError("an adaptive executions policy takes 'min' and 'max', not 'n'")
        return ExecutionPolicy(policy, min=spec.get("min", 2), max=spec.get("max", 10),
                               z=spec.get("z", 1.0), race=spec.get("race", "worse"))

    def more(self, n: int, m: float, se: float, incumbent: tuple[float, float] | None,
             dropped: bool = False) -> int:
        """Executions to add to a trial that has ``n`` with model value ``m`` and standard
        error ``se``, against ``incumbent`` = (m_b, se_b) or None (module docstring)."""
        if not self.adaptive or dropped or n >= self.max:
            return 0
        if incumbent is not None:
            m_b, se_b = incumbent
            if m - self.z * se >= m_b + self.z * se_b:
                return 0
            if self.race == "decided" and m + self.z * se < m_b - self.z * se_b:
                return 0
        return min(self.max, 2 * n) - n
