"""What an agent runs: the robot side of one execution, behind one small interface.

A :class:`RobotBackend` says what it can run (:meth:`~RobotBackend.capabilities`) and runs one
execution of a trial: given the parameters (physical ``params`` and the same point as normalized
``theta``) and the execution's ``seed``, it drives the robot once, filters its odometry with the
adaptive Kalman filter and returns that execution's metrics::

    {"sse": float (NaN without ground truth), "ape": float, "sol": float,
     "aol": float (NaN when n_obs == 0), "n_obs": int,
     optional: the consistency diagnostics of the same filter run ("nis_ratio", "rho1",
     "ljung_box_p", "gap_ape_share", ...: perception.metrics.OPTIONAL_METRIC_NAMES)}

A job may ask for a named AKF preset (``akf``, one of ``Capabilities.filters``); a backend that
offers more than the default filter takes it as the keyword ``akf`` of ``run_execution`` (the
agent passes it only when it is not ``"default"``, so older backends keep working).

The agent (``robot_agent.agent``) does everything else: pulling jobs, leases, reporting with
retries, liveliness. Backends are called from the agent's main thread, one execution at a time.

Plugging in a real robot
------------------------
Subclass :class:`RobotBackend`. A ROS 2 robot whose middleware is ``rmw_zenoh`` can be driven
from the same process (the ROS 2 graph and the tuner then share one Zenoh network, although the
tuner's keys never collide with ROS's). A typical ``run_execution``:

1. apply ``params`` to the perception node (``rclpy`` parameter service, e.g.
   ``/vo_node/set_parameters`` with ``grid_dim``, ``lk_window``, ...) and wait until it is active;
2. start the motion profile (a ``geometry_msgs/Twist`` sequence on ``/cmd_vel``, or a behaviour
   tree), seeding any randomised part of it with ``seed``;
3. record the body-velocity observations the pipeline publishes (``nav_msgs/Odometry`` on
   ``/odom``: ``twist.twist.linear.x/y`` and ``twist.twist.angular.z`` with the header stamps)
   and, when motion capture is available, its poses (``geometry_msgs/PoseStamped`` from
   ``/mocap/<robot>/pose``);
4. put the observations on the filter clock (``perception.odometry.observations_on_clock``), run
   ``perception.akf.run_akf`` and score with ``perception.metrics.compute_metrics`` (truth from
   ``perception.mocap.reference_velocity``, or None without motion capture: SSE is NaN);
5. return ``metrics.row(0)`` and drive the robot back to its start pose.

A backend must be safe to call again with the same ``seed`` after a crash (the server re-leases
unreported executions). When an execution yields no usable metrics it raises
:class:`ExecutionFailed` (a code of ``contract.messages.FAILURE_CODES``, a one-line reason and
the tail of its program's output): the agent reports that failure, which the server stores and
re-runs or drops by the campaign's rule, and goes on serving. Any other exception is reported
the same way with code ``internal`` and the exception's one-line message; never a made-up
metric.
"""

from __future__ import annotations

import hashlib
import math
import struct
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from robot_agent.contract.messages import (
    DEFAULT_FILTER,
    FAILURE_CODES,
    TAIL_BYTES,
    Capabilities,
    clip_tail,
    one_line,
)

#: The metric keys every backend returns (same as perception.metrics.METRIC_NAMES).
METRIC_KEYS: tuple[str, ...] = ("sse", "ape", "sol", "aol", "n_obs")


class ExecutionFailed(RuntimeError):
    """An execution produced no usable metrics: ``reason`` (one line) and ``output_tail`` (the
    last :data:`~robot_agent.contract.messages.TAIL_BYTES` of the program's stdout+stderr).

    ``code`` classifies the failure (``contract.messages.FAILURE_CODES``): ``spawn`` (the
    program could not start), ``exit`` (non-zero status or killed by a signal), ``timeout``,
    ``output`` (missing, empty, ambiguous or garbled output: the reader's ``<file>:<line>:
    <what>``, including times that do not increase and non-finite values), ``time`` (a span
    shorter than a filter step or longer than an hour), ``no_observation`` (a TUM of the start
    pose only: the pipeline never tracked; the paper drops such trials), ``ground_truth`` (any
    problem with the ground truth), ``metrics`` and ``internal`` (set by the agent).
    """

    def __init__(self, reason: str, output_tail: str = "", *, code: str = "output") -> None:
        if code not in FAILURE_CODES:
            raise ValueError(f"unknown failure code {code!r}; one of {', '.join(FAILURE_CODES)}")
        # one line of bounded length and a tail that fits the wire, whatever was passed in
        self.reason = one_line(reason)
        self.output_tail = clip_tail(output_tail, TAIL_BYTES)
        self.code = code
        super().__init__(self.reason)


class RobotBackend(ABC):
    """The interface a robot (real or simulated) implements to serve a tuning campaign."""

    @abstractmethod
    def capabilities(self) -> Capabilities:
        """Systems, contexts and ground truth this robot offers; constant for its lifetime."""

    @abstractmethod
    def run_execution(
        self,
        params: Mapping[str, float | int],
        theta: Sequence[float],
        seed: int,
        *,
        system: str,
        context: str,
        akf: str = "default",
    ) -> dict[str, float]:
        """Run one execution with these parameters and return its metrics (see module doc).

        ``system``/``context`` are one of the pairs in :meth:`capabilities`, ``akf`` one of
        its ``filters``. Deterministic in ``seed`` for a simulated robot; a real robot is as
        repeatable as the world allows. Raises :class:`ExecutionFailed` when the
        execution yields no usable metrics.
        """

    def close(self) -> None:  # noqa: B027 - an optional hook, not part of the contract
        """Release the robot (called once when the agent stops); does nothing by default."""


class SystemBackend(RobotBackend):
    """Any system of the registry that this process can evaluate (``tuner.registry``) as a robot.

    Each execution runs the job's ``params`` (physical units, as the server converted them
    once from θ); ``theta`` is not used.

    ``ground_truth=False`` hides the SSE (reported as NaN) to act as a robot without motion
    capture. Systems are built once and reused. Systems that replay a pool of recordings
    (``tuner.odometry.OdometrySystem``) get, for each execution, the recording drawn from that
    execution's seed, so two agents given the same seed replay the same drive; the last
    ``recording_cache`` recordings are kept because campaigns reuse seeds across trials.

    Every execution also reports its consistency diagnostics (``perception.diagnostics``,
    from the same filter run) where the system supports them (``diagnostics`` field: the
    built-in sim, VO and LO). ``filters`` are the AKF presets offered (default: every one of
    ``perception.akf.AKF_PRESETS``; one given filter ``akf=`` in ``options``: the default
    only); a preset applies its adaptation rules to the system's declared filter settings
    (``tuner.registry.FilterSettings``: rate, bounds, windows).
    """

    def __init__(
        self,
        system: str,
        contexts: str | Sequence[str],
        *,
        ground_truth: bool = True,
        recording_cache: int = 32,
        filters: Sequence[str] | None = None,
        **options: object,
    ) -> None:
        from tuner.registry import SYSTEMS

        names = [contexts] if isinstance(contexts, str) else list(contexts)
        if not names:
            raise ValueError("SystemBackend needs at least one context")
        self.spec = SYSTEMS.get(system)
        self._options = dict(options)
        self.filters = self._offered_filters(filters, "akf" not in options)
        # Built eagerly so a bad system/context fails at agent start-up, not at the first job;
        # keyed by the canonical context ('dnrc' -> 'DNRC'), which is what is advertised.
        self._by_context = {
            (canon := self.spec.normalise_context(c)): self._build(canon, DEFAULT_FILTER)
            for c in names
        }
        self._variants: dict[tuple[str, str], Any] = {}
        self.system = system
        self.ground_truth = bool(ground_truth) and all(
            s.has_ground_truth for s in self._by_context.values()
        )
        self._recordings: OrderedDict[tuple[str, int], object] = OrderedDict()
        self._recording_cache = max(1, int(recording_cache))

    @staticmethod
    def _offered_filters(filters: Sequence[str] | None, presets: bool) -> list[str]:
        from perception.akf import AKF_PRESETS

        offered = list(AKF_PRESETS) if filters is None else list(dict.fromkeys(filters))
        unknown = [f for f in offered if f not in AKF_PRESETS]
        if unknown or not offered:
            raise ValueError(f"unknown AKF preset {', '.join(unknown) or '(none)'}; choose "
                             f"from {', '.join(AKF_PRESETS)}")
        if not presets and offered != [DEFAULT_FILTER]:
            raise ValueError("a backend given its own filter (akf=...) offers no preset")
        return offered

    def _build(self, context: str, preset: str) -> Any:
        """The system of ``context`` filtering with ``preset`` (diagnostics on)."""
        from perception.akf import AKF_PRESETS

        options = dict(self._options)
        if preset != DEFAULT_FILTER:
            options["akf"] = self.spec.filter.akf_config(**AKF_PRESETS[preset])
        target = self.spec.make(context, **options)
        if hasattr(target, "diagnostics"):
            target.diagnostics = True
        return target

    def _target(self, context: str, preset: str) -> Any:
        """The built system of (context, preset), built once; None when not offered."""
        if context not in self._by_context or preset not in self.filters:
            return None
        if preset == DEFAULT_FILTER:
            return self._by_context[context]
        key = (context, preset)
        if key not in self._variants:
            self._variants[key] = self._build(context, preset)
        return self._variants[key]

    def capabilities(self) -> Capabilities:
        return Capabilities(
            systems=[self.system],
            contexts={self.system: sorted(self._by_context)},
            has_ground_truth=self.ground_truth,
            filters=list(self.filters),
        )

    def run_execution(
        self,
        params: Mapping[str, float | int],
        theta: Sequence[float],
        seed: int,
        *,
        system: str,
        context: str,
        akf: str = DEFAULT_FILTER,
    ) -> dict[str, float]:
        target = self._target(context, akf) if system == self.system else None
        if target is None:
            raise ValueError(
                f"this backend runs {self.system}/{sorted(self._by_context)} with filters "
                f"{self.filters}, not {system}/{context} with {akf}"
            )
        if getattr(target, "record", False):
            self._use_recording_of_seed(target, context, int(seed))
        return self._run_one(target, params, seed)

    def _run_one(self, target: Any, params: Mapping[str, float | int], seed: int) -> dict:
        """One execution of the job's ``params`` on ``target``, seeded, SSE hidden without
        ground truth; the diagnostics come from the same filter run as the metrics."""
        target.space.to_theta(params)  # refuses missing, unknown or out-of-range parameters
        values = target.space.values(params)[None, :]
        row = target.run(values, 1, np.random.default_rng(int(seed))).reshape(1).row(0)
        if not self.ground_truth:
            row["sse"] = math.nan
        return row

    def _use_recording_of_seed(self, target: object, context: str, seed: int) -> None:
        key = (context, seed)
        rec = self._recordings.get(key)
        if rec is None:
            target.recordings = None  # type: ignore[attr-defined]
            rec = target.ensure_recordings(1, np.random.default_rng(seed))[0]  # type: ignore[attr-defined]
            self._recordings[key] = rec
            while len(self._recordings) > self._recording_cache:
                self._recordings.popitem(last=False)
        else:
            self._recordings.move_to_end(key)
        target.recordings = [rec]  # type: ignore[attr-defined]


class ReplayBackend(SystemBackend):
    """The built-in VO/LO pipeline on logged recordings (``apetune agent --robot replay``).

    ``recordings`` (``perception.recording``, e.g. from ``apetune record import``) are grouped
    by system and context; execution ``i`` of a job replays recording ``seed mod n`` of its
    context, so the same seed always replays the same drive on any agent. Ground truth is
    advertised when every recording has motion capture.
    """

    def __init__(self, recordings: Sequence[object], *, ground_truth: bool = True,
                 filters: Sequence[str] | None = None) -> None:
        groups: dict[tuple[str, str], list[object]] = {}
        for rec in recordings:
            groups.setdefault((rec.kind, rec.context), []).append(rec)  # type: ignore[attr-defined]
        if not groups:
            raise ValueError("replay needs at least one recording")
        systems = {k for k, _ in groups}
        if len(systems) != 1:
            raise ValueError(f"recordings of several systems {sorted(systems)}; one agent "
                             "replays one system")
        self.system = next(iter(systems))
        from tuner.registry import SYSTEMS

        self.spec = SYSTEMS.get(self.system)
        self._options = {}
        self.filters = self._offered_filters(filters, True)
        self._pools = {ctx: list(recs) for (_, ctx), recs in groups.items()}
        self._by_context = {ctx: self._build(ctx, DEFAULT_FILTER) for ctx in self._pools}
        self._variants = {}
        self.ground_truth = bool(ground_truth) and all(
            s.has_ground_truth for s in self._by_context.values())

    def _build(self, context: str, preset: str) -> Any:
        from perception.akf import AKF_PRESETS
        from tuner.odometry import replay_system

        options = ({} if preset == DEFAULT_FILTER
                   else {"akf": self.spec.filter.akf_config(**AKF_PRESETS[preset])})
        return replay_system(self._pools[context], diagnostics=True, **options)

    def run_execution(
        self,
        params: Mapping[str, float | int],
        theta: Sequence[float],
        seed: int,
        *,
        system: str,
        context: str,
        akf: str = DEFAULT_FILTER,
    ) -> dict[str, float]:
        target = self._target(context, akf) if system == self.system else None
        if target is None:
            raise ValueError(f"this backend replays {self.system}/{sorted(self._by_context)} "
                             f"with filters {self.filters}, not {system}/{context} with {akf}")
        pool = self._pools[context]
        target.recordings = [pool[int(seed) % len(pool)]]  # type: ignore[attr-defined]
        return self._run_one(target, params, seed)


class TrivialBackend(RobotBackend):
    """FOR THE THROUGHPUT BENCHMARK ONLY: instant, fake but deterministic metrics.

    The metrics are a smooth bowl around θ = 0.3 plus seed-dependent noise; they mean nothing
    about perception and exist to measure the protocol, the server and the database alone.
    """

    def __init__(
        self,
        systems: Mapping[str, Sequence[str]] | None = None,
        *,
        ground_truth: bool = True,
    ) -> None:
        self._contexts = {
            k: list(v) for k, v in (systems or {"sim": ["DN", "DNR", "DNRC"]}).items()
        }
        self.ground_truth = bool(ground_truth)

    def capabilities(self) -> Capabilities:
        return Capabilities(
            systems=list(self._contexts),
            contexts=self._contexts,
            has_ground_truth=self.ground_truth,
        )

    def run_execution(
        self,
        params: Mapping[str, float | int],
        theta: Sequence[float],
        seed: int,
        *,
        system: str,
        context: str,
        akf: str = DEFAULT_FILTER,
    ) -> dict[str, float]:
        digest = hashlib.blake2b(struct.pack("<q", int(seed) & (2**63 - 1)), digest_size=8)
        noise = int.from_bytes(digest.digest(), "little") / 2.0**64  # uniform [0, 1)
        bowl = float(sum((float(u) - 0.3) ** 2 for u in theta))
        ape = 0.01 + bowl + 0.01 * noise
        n_obs = 100
        sol = -50.0 * ape
        return {
            "sse": 1.5 * ape if self.ground_truth else math.nan,
            "ape": ape,
            "sol": sol,
            "aol": sol / n_obs,
            "n_obs": n_obs,
        }
