"""Visual and laser odometry as study/campaign systems: recordings -> pipeline -> AKF -> metrics.

:class:`OdometrySystem` evaluates parameter sets on a pool of recordings through a pipeline
backend (``perception.odometry.OdometryBackend``) and the product's one scoring path
(``perception.odometry.evaluate_recordings``).

Executions are replayed from a pool of recordings: either given, or recorded once on first use
(``executions`` of them) and reused for every θ, as a user replays logged robot data. The
sensor data of an open-loop execution does not depend on θ, so this is the paper's protocol
with the renderer's cost paid once.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.akf import AKFConfig
from perception.metrics import ExecutionMetrics
from perception.odometry import OdometryBackend, evaluate_recordings
from perception.recording import Recording
from perception.trajectory import MotionProfile
from tuner.systems import Progress, System, score_start


@dataclass
class OdometrySystem(System):
    """A VO or LO pipeline on a pool of recordings (recorded on first use when not given)."""

    backend: OdometryBackend
    akf: AKFConfig = field(default_factory=AKFConfig)
    recordings: list[Recording] | None = None
    profile: MotionProfile = field(default_factory=MotionProfile)
    #: score from this time (s). 0: the whole execution as recorded (Sec. IV-D: recording
    #: starts before the standing second); None: from the end of the standing second
    score_from: float | None = 0.0
    #: False: replay the given recordings only (logged robot data), never simulate new ones
    record: bool = True
    #: the recordings' context (default: the backend's simulated one); a logged context
    #: (``warehouse``) has no simulator, so it can only be replayed
    context: str | None = None  # type: ignore[assignment]
    #: also compute the consistency diagnostics (``perception.diagnostics``) of every run
    diagnostics: bool = False

    def __post_init__(self) -> None:
        self.name = self.backend.kind
        self.context = self.context or self.backend.context
        self.space = self.backend.space
        if self.record and self.context != self.backend.context:
            raise ValueError(f"{self.name} context {self.context!r} has no simulator; replay "
                             "recordings of it (--recordings DIR)")
        if self.recordings:
            self.has_ground_truth = all(r.has_ground_truth for r in self.recordings)
            wrong = {(r.kind, r.context) for r in self.recordings} - {(self.name, self.context)}
            if wrong:
                raise ValueError(f"recordings of {sorted(wrong)} cannot be replayed through "
                                 f"{self.name}/{self.context}")
        elif not self.record:
            raise ValueError("replaying needs at least one recording")

    def ensure_recordings(self, count: int, rng: np.random.Generator) -> list[Recording]:
        """The first ``count`` recordings of the pool, recording missing ones with ``rng``."""
        pool = self.recordings if self.recordings is not None else []
        if not self.record and len(pool) < count:
            raise ValueError(f"{count} executions per trial need {count} recordings; "
                             f"{len(pool)} were given")
        while len(pool) < count:
            pool.append(self.backend.record(rng, self.profile))
        self.recordings = pool
        return pool[:count]

    def run(
        self,
        values: np.ndarray,
        executions: int,
        rng: np.random.Generator,
        progress: Progress | None = None,
    ) -> ExecutionMetrics:
        rows = np.atleast_2d(np.asarray(values, dtype=float))
        if executions < 1:
            raise ValueError("executions must be at least 1")
        recs = self.ensure_recordings(executions, rng)
        parts = []
        start = score_start(self.score_from, self.profile)
        for k, row in enumerate(rows):
            params = self.space.from_values(row)
            parts.append(evaluate_recordings(self.backend, recs, params, self.akf, start=start,
                                             diagnostics=self.diagnostics))
            if progress is not None:
                progress((k + 1) * executions, len(rows) * executions)
        return ExecutionMetrics.stack(parts).reshape(len(rows), executions)


def vo_system(context: str, **options: object) -> OdometrySystem:
    """The registry's evaluator of ``vo``: downward-camera VO over a simulated floor
    (carpet, concrete), or replaying recordings of any other floor."""
    from perception.vo.backend import VOBackend  # OpenCV: imported only when VO runs
    from perception.vo.textures import CONTEXTS

    # The backend's floor only matters for recording; a logged floor is replayed.
    floor = context if context in CONTEXTS else CONTEXTS[0]
    return OdometrySystem(backend=VOBackend(floor), context=context, **options)  # type: ignore[arg-type]


def lo_system(context: str, **options: object) -> OdometrySystem:
    """The registry's evaluator of ``lo``: two-lidar LO in a simulated room (clear, clutter),
    or replaying recordings of any other room."""
    from perception.lo.backend import LOBackend  # Open3D: imported only when LO runs
    from perception.lo.rooms import CONTEXTS

    room = context if context in CONTEXTS else CONTEXTS[0]
    return OdometrySystem(backend=LOBackend(room), context=context, **options)  # type: ignore[arg-type]


def load_recordings(path: str | Path) -> list[Recording]:
    """Every recording (``*.npz``, ``perception.recording``) in folder ``path``, by file name;
    ValueError naming the folder or the file when there is none or one is not a recording."""
    folder = Path(path)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder of recordings")
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise ValueError(f"{folder}: no recordings (*.npz) in it; make them with "
                         "'apetune record import'")
    return [Recording.load(f) for f in files]


def replay_system(recordings: list[Recording], **options: object) -> OdometrySystem:
    """An :class:`OdometrySystem` that replays ``recordings`` (one kind and context) and never
    simulates: the built-in VO/LO pipeline tuned on a user's logs."""
    from tuner.registry import SYSTEMS

    kinds = {(r.kind, r.context) for r in recordings}
    if len(kinds) != 1:
        raise ValueError(f"recordings of several systems/contexts {sorted(kinds)}; give one "
                         "folder per context")
    ((kind, context),) = kinds
    return SYSTEMS.get(kind).make(context, recordings=list(recordings), record=False,
                                  **options)  # type: ignore[return-value]
