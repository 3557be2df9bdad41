"""Perception systems a study or campaign can evaluate: θ in, per-execution metrics out.

A :class:`System` runs N executions for each of K parameter sets and returns
:class:`~perception.metrics.ExecutionMetrics` shaped (K, N). Parameter sets arrive in physical
units, as ``values`` (K, dim) in the order of ``space.names`` (``ParamSpace.to_values``
converts θ once; ``ParamSpace.from_values`` labels a row): a system never maps θ itself. For
the simulator the physical values *are* θ (Eq. 13), which is why a sweep may pass θ beyond
the unit box. Implementations must be deterministic given the ``rng`` they are handed.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from perception.akf import AKFConfig, run_akf
from perception.metrics import ExecutionMetrics, compute_metrics
from perception.params import SIM_SPACE, ParamSpace
from perception.sim import SensorData, SensorModel, SimRobot
from perception.trajectory import MotionProfile

#: ``progress(executions_done, executions_total)``
Progress = Callable[[int, int], None]


class System(ABC):
    """A perception pipeline plus the robot (or simulator) that feeds it.

    ``name`` is the system kind ('sim', 'vo', 'lo'); ``context`` the sensor model or environment;
    ``space`` maps θ to physical parameters; ``has_ground_truth`` says whether SSE is measured.
    """

    name: str
    context: str
    space: ParamSpace
    has_ground_truth: bool = True

    @abstractmethod
    def run(
        self,
        values: np.ndarray,
        executions: int,
        rng: np.random.Generator,
        progress: Progress | None = None,
    ) -> ExecutionMetrics:
        """Run ``executions`` executions of each parameter set ``values`` (K, dim), physical
        units in ``space.names`` order -> metrics (K, N)."""

    @property
    def label(self) -> str:
        return f"{self.name}/{self.context}"


def score_start(score_from: float | None, profile: MotionProfile) -> float:
    """Time (s) from which an execution is scored: ``score_from``, or with None the end of the
    profile's standing-still second."""
    return profile.stationary_s if score_from is None else score_from


@dataclass
class SimSystem(System):
    """The simulated robot of Sec. IV-A, vectorised across all executions of a batch."""

    model: SensorModel = SensorModel.DN
    akf: AKFConfig = field(default_factory=AKFConfig)
    robot: SimRobot | None = None
    #: executions filtered together; bounds memory at about 100 MB per chunk
    chunk: int = 1400
    #: score from this time (s). 0: the whole execution as recorded (Sec. IV-D: recording
    #: starts before the standing second); None: from the end of the standing second
    score_from: float | None = 0.0
    #: also compute the consistency diagnostics (``perception.diagnostics``) of every run
    diagnostics: bool = False

    name = "sim"
    space = SIM_SPACE
    has_ground_truth = True

    def __post_init__(self) -> None:
        self.model = SensorModel.parse(str(self.model))
        self.robot = self.robot or SimRobot(model=self.model, dt=self.akf.dt)
        self.context = str(self.model)

    @classmethod
    def from_context(cls, context: str, **options: object) -> SimSystem:
        """The registry's evaluator factory: ``context`` is the sensor model (DN, DNR, DNRC)."""
        return cls(model=SensorModel.parse(context), **options)  # type: ignore[arg-type]

    def run(
        self,
        values: np.ndarray,
        executions: int,
        rng: np.random.Generator | Sequence[np.random.Generator],
        progress: Progress | None = None,
    ) -> ExecutionMetrics:
        """As :meth:`System.run`; ``rng`` may also be one generator per row of ``values``
        (which are θ itself: the simulator's parameters are dimensionless, Eq. 13).

        Per-row generators give *common random numbers*: the simulator's draws do not depend
        on θ, so two rows whose generators start in the same state get the same true motions
        and the same standardised sensor noise, and differ only by what θ does with them.
        A benchmark that compares objectives uses this to compare them on equal executions.
        """
        thetas = np.atleast_2d(np.asarray(values, dtype=float))
        if executions < 1:
            raise ValueError("executions must be at least 1")
        flat = np.repeat(thetas, executions, axis=0)
        if isinstance(rng, np.random.Generator):
            step = self.chunk

            def simulate(lo: int, hi: int) -> SensorData:
                return self.robot.simulate(flat[lo:hi], rng)
        else:
            rngs = list(rng)
            if len(rngs) != len(thetas):
                raise ValueError(f"got {len(rngs)} generators for {len(thetas)} parameter sets")
            step = max(executions, self.chunk // executions * executions)  # whole rows

            def simulate(lo: int, hi: int) -> SensorData:
                rows = range(lo // executions, hi // executions)
                return SensorData.stack(
                    [self.robot.simulate(thetas[[r] * executions], rngs[r]) for r in rows])

        parts = []
        start_s = score_start(self.score_from, self.robot.profile)
        for start in range(0, len(flat), step):
            data = simulate(start, min(start + step, len(flat)))
            trace = run_akf(data.obs, data.mask, self.akf, innovations=self.diagnostics)
            parts.append(compute_metrics(data.t, trace, data.truth, start=start_s,
                                         diagnostics=self.diagnostics))
            if progress is not None:
                progress(min(start + step, len(flat)), len(flat))
        return ExecutionMetrics.stack(parts).reshape(len(thetas), executions)
