"""The service's brain: campaigns in, jobs out, reports in, tuner fed.

:class:`Engine` sits between the transports (REST in ``service.api``, Zenoh in the Zenoh layer)
and the :class:`~service.storage.Store`. It holds no campaign state of its own: every decision is
taken from what the store says, so a new Engine on the same database resumes every campaign.

Threads
-------
Transports call ``pull_job``, ``report_execution``, ``agent_seen``, ``agent_lost``,
``create_campaign`` and ``cancel_campaign`` from any thread (Zenoh callbacks, the HTTP thread
pool). These only do short store transactions. The expensive part, the strategy's ``ask``
(scikit-optimize, 0.2 s at 50 trials to seconds at 1,000), runs **only** on the engine's own
threads (``start()``), never on the caller's thread: a Zenoh callback or the asyncio loop must
not stall for a GP fit.

Worker
------
Every ``settings.engine_tick_seconds`` (and within ``STEP_COALESCE_SECONDS`` when a report is
recorded or a campaign is created) the worker:

1. expires leases whose agents went quiet (their trials go back to the queue, with only the
   missing executions to run again);
2. for each pending/running campaign: marks it completed when ``budget`` trials are complete;
   otherwise, when it has room (fewer than ``parallel_trials`` trials in flight), hands the
   campaign to a **proposal thread** (``settings.engine_proposal_workers`` of them), unless
   that campaign already has a proposal in flight.

A proposal thread tops one campaign up to ``parallel_trials`` trials in flight by rebuilding
``tuner.campaign.Campaign.from_rows`` from the store (completed trials in completion order as
rows, queued/leased trials as pending), asking it for θ and queueing those trials in one
``Store.add_trials`` transaction; then it wakes the worker, which hands the campaign out again
if reports made more room meanwhile. So proposals are per campaign: at most one in flight for
each (two would see the same rows and propose the same θ), and a campaign whose GP fit takes
seconds holds one thread while the others keep their queues full. The proposal is a function
of the stored rows only, so the strategies' determinism (and a restart's exact resume) is as
before. The threads orchestrate; the computing happens on them for every strategy but
gp-bo (``PROCESS_STRATEGIES``), whose fits hold the GIL for 0.2-0.4 s each and are therefore
sent, as one plain ``tuner.campaign.AskRequest``, to spawned worker processes
(``settings.engine_proposal_processes``, ``service.proposal_processes``): ten campaigns'
fits then use every core instead of sharing one with the pulls and reports. Strategies
registered at run time (tests) stay on the threads, where they are visible; a worker that dies
restarts the pool and the campaign is asked again at the next tick (``TransientProposalError``).
If the tuner raises, the campaign is marked ``failed`` with the error; store errors (database
briefly unreachable) are logged and retried at the next tick.

Queues are kept full ahead of demand: a report that completes a trial wakes the worker at
once, so the refill is being computed while the agent that finished it pulls again, and the
other ``parallel_trials - 1`` trials of the campaign stay queued or leased meanwhile.

``step()`` called from any other thread (tests, tools) proposes inline, so one ``step()``
leaves every campaign topped up.

``apetune server`` runs this worker in a process of its own (``worker=EngineProcess``,
``service.engine_process``, ``settings.engine_process``): the server's engine then serves the
transports only, and its ``wake()`` wakes the other process's worker. Everything above holds
there unchanged, since the worker's decisions are taken from the store alone.

Campaign options (``CampaignSpec``; stored in ``campaigns.options`` at creation)
------------------------------------------------------------------------------
- ``baseline``: θ of the robot's current parameters, asked first and run on top of the budget;
  the detail view states it and the improvement over it (``Campaign.improvement``).
- ``warm_start``: campaign ids of the same system; their 5 best θ, fixed at creation, open the
  initial design (``tuner.campaign.warm_thetas``).
- ``executions: {policy: adaptive, min, max}``: trials are queued with ``min`` executions and
  are *racing* once completed; before topping up, the worker decides each racing trial with
  ``Campaign.more_executions`` (``tuner.executions``) and either raises its target, which
  queues it again for the missing indices only (``Store.extend_trial``; seeds follow
  ``job_seed`` as always, a replayed report is a duplicate), or makes it final.
- ``failures: {retries: N}`` (default 1): a failed execution (``Failure`` in a report) is
  stored as such and re-run with the same seed under a later lease up to N times; one more
  failure drops its trial as ``failed`` (completed, dropped, no metric), which counts against
  the budget and is told to the strategy as a dropped trial (``Store.record_failure``).
- ``akf``: the AKF preset (``paper``; absent: ``default``), sent with every job
  (``Job.akf``) and leased only to agents that list it (``Capabilities.filters``).
- ``drop_untrusted``: a trial whose trust verdict (``tuner.trust``) says APE may mislead is
  rebuilt as dropped (``Campaign.drop_untrusted``).
- ``stop`` (gp-bo only): the EI of each proposal is stored with its trial and handed back to
  the rebuilt campaign, so the rule sees the same evidence as in-process; when it fires the
  campaign completes once its trials in flight are in, with ``stop_reason`` saying why.

Validations
-----------
``validate_campaign(id, M)`` re-runs the best θ of a finished campaign ``M`` times on agents
with ground truth (``Store.create_validation``: a linked campaign with that fixed θ, so each
of its executions is an ordinary job). The worker only marks it completed; it never asks a
tuner for it. ``get_validation`` gives its per-execution SSE with mean and 95% t-interval
(``tuner.tuning.validation_from``). Its seed is derived from the parent's seed and the trial's
seq, so a validation's executions are fresh (never the tuning executions of that θ) and the
same request on the same database replays the same seeds.

Jobs and seeds
--------------
A job is a lease: one trial, the execution indices it still misses, and one seed per index,
``job_seed(campaign seed, trial seq, index)``: the same execution always gets the same seed,
whichever agent runs it and however often it is re-leased.
"""

from __future__ import annotations

import logging
import math
import threading
import unicodedata
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Annotated, Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from perception.metrics import OPTIONAL_METRIC_NAMES, ExecutionMetrics
from robot_agent.contract import messages as wire
from robot_agent.contract.messages import Capabilities, ExecutionResult, JobRequest, ResultAck
from service.group_commit import GroupCommit
from service.identity import AgentIdentity
from service.proposal_processes import proposal_pool
from service.settings import Settings, get_settings
from service.storage import (
    ACTIVE_STATUSES,
    DEFAULT_CONFLICT_POLICY,
    DEFAULT_FAILURE_RETRIES,
    MAX_FAILURE_RETRIES,
    TUNING,
    VALIDATION,
    WILDCARD,
    AgentRow,
    CampaignRow,
    Conflict,
    ConflictRow,
    ExecutionRow,
    FailureRow,
    InvalidReport,
    Lease,
    NewCampaign,
    NotFound,
    Store,
    TrialCounts,
    TrialHistory,
    TrialRow,
    UnknownJob,
)
from service.storage.tables import utcnow
from tuner import objectives
from tuner.campaign import (
    AskRequest,
    Campaign,
    StopRule,
    TrialRecord,
    ask_from_rows,
    warm_thetas,
)
from tuner.executions import ExecutionPolicy
from tuner.registry import BUILTIN, SYSTEMS
from tuner.strategies import STRATEGY_NAMES
from tuner.strategies.base import child_seed
from tuner.tuning import baseline_theta, trial_record, validation_from

__all__ = [
    "BestTrial",
    "CampaignSpec",
    "CampaignView",
    "Conflict",
    "Engine",
    "InvalidReport",
    "NotFound",
    "Progress",
    "SpecError",
    "UnknownJob",
    "UnknownSystem",
    "ValidationView",
    "Worker",
    "job_seed",
]

log = logging.getLogger(__name__)

_Proposals = tuple[list[tuple[list[float], dict[str, Any]]], list[float | None], str | None]
"""An ask's answer: (θ, physical parameters) of each proposal, the EI of each, and why the
campaign stopped (None: it did not)."""

_JOB_SEED_KEY = 0x4A4F42  # "JOB": keeps job seeds apart from the strategies' own streams
_VALIDATION_SEED_KEY = 0x56414C  # "VAL": a validation's seed, apart from the tuning jobs'
MIN_VALIDATION_EXECUTIONS = 2  # an interval needs two
MAX_VALIDATION_EXECUTIONS = 1000
MAX_SEED = 2**32 - 1
AGENT_REFRESH_SECONDS = 5.0
"""How stale an agent's stored ``last_seen`` may get while it keeps pulling."""
PRESENCE_REFRESH_SECONDS = 10.0
"""How often a server confirms the liveliness tokens it sees (``Engine.agents_present``)."""
PRESENCE_STALE_SECONDS = 3 * PRESENCE_REFRESH_SECONDS
"""An ``online`` not confirmed for this long is a dead server's: shown offline."""
MAX_NAME = 200
PROCESS_STRATEGIES = frozenset({"gp-bo"})
"""Strategies asked in a worker process when the engine has some: a gp-bo proposal holds the
GIL for 0.2-0.4 s (the GP fit and the acquisition search are Python-driven), so on threads ten
campaigns' proposals share one core with every pull and report."""
STEP_COALESCE_SECONDS = 0.05
"""How long a woken worker gathers further wake-ups before it steps (s)."""
WARM_START_SIZE = 5
"""θ a warm start takes from the campaigns it names."""


def job_seed(campaign_seed: int, trial_seq: int, index: int) -> int:
    """The 32-bit seed of execution ``index`` of trial ``trial_seq`` of a campaign."""
    return child_seed(int(campaign_seed), _JOB_SEED_KEY, int(trial_seq), int(index))


def _check_text(value: str, what: str) -> str:
    # PostgreSQL refuses NUL in text, and control characters in names only cause trouble in
    # logs and key expressions: reject them up front instead of failing in the database.
    if any(unicodedata.category(ch) in ("Cc", "Cs") for ch in value):
        raise ValueError(f"{what} must not contain control characters")
    return value


# -- campaign specs and views ---------------------------------------------------------------


class UnknownSystem(ValueError):
    """An agent advertises a system this server does not know (refused at its pull)."""


class SpecError(ValueError):
    """A campaign spec that is well-formed but not acceptable; ``field`` names the culprit."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


Count = Annotated[int, Field(strict=True, ge=1)]


class CampaignSpec(BaseModel):
    """A request for a campaign (the body of ``POST /api/campaigns``).

    Shape and ranges are checked here; what depends on the server (limits from the settings,
    contexts per system, ground-truth agents) is checked by :meth:`Engine.create_campaign`.
    """

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=True)

    name: str = Field(min_length=1, max_length=MAX_NAME, description="a label for people")
    system: str = Field(
        min_length=1, max_length=32,
        description="perception system to tune: a registered system (sim, vo, lo, or a "
        "declared one; GET /api/systems)",
    )
    model: str | None = Field(
        default=None, max_length=32,
        description="for systems whose contexts are models (sim: DN, DNR or DNRC)",
    )
    context: str | None = Field(
        default=None, max_length=32,
        description="the environment (vo: carpet, concrete; lo: clear, clutter; a declared "
        "system's own contexts)",
    )
    objective: Literal["ape", "sse", "sol", "aol"] = Field(
        description="ape, sol, aol are ground-truth free; sse needs an agent with ground truth"
    )
    strategy: str = Field(default="gp-bo", max_length=32,
                          description=f"one of {', '.join(STRATEGY_NAMES)}")
    budget: Count = Field(default=30, description="trials to complete")
    executions_per_trial: Count = Field(default=5, description="executions averaged per trial")
    parallel_trials: Count = Field(default=1, description="trials in flight at once")
    seed: int = Field(default=0, strict=True, ge=0, le=MAX_SEED)
    baseline: Literal["current"] | dict[str, float] | None = Field(
        default=None,
        description="the robot's current parameters, run first as the reference trial (not "
        "counted in the budget): 'current' (the system's declared values) or {name: value} "
        "in physical units (unnamed ones: current)",
    )
    warm_start: list[Annotated[int, Field(strict=True, ge=1)]] = Field(
        default_factory=list, max_length=20,
        description="ids of earlier campaigns of the same system (e.g. another context): their "
        "best θ open this campaign's initial design",
    )
    executions: dict[str, Any] | None = Field(
        default=None,
        description="executions policy: {'policy': 'fixed'} (executions_per_trial each) or "
        "{'policy': 'adaptive', 'min': 2, 'max': executions_per_trial}: a trial gets more "
        "executions only while it could still be the best (tuner.executions); 'min' may be 1, "
        "and 'race': 'decided' also stops a trial once it is better than the best beyond both "
        "intervals",
    )
    failures: dict[str, Any] | None = Field(
        default=None,
        description="the failure rule: {'retries': N} re-runs a failed execution (same seed) up "
        f"to N times (0..{MAX_FAILURE_RETRIES}, default {DEFAULT_FAILURE_RETRIES}); when it "
        "fails once more its trial is dropped as failed (no metric, counted in the budget, "
        "told to the strategy as a dropped trial) and the campaign goes on",
    )
    conflicts: Literal["rerun", "drop", "keep_first"] = Field(
        default=DEFAULT_CONFLICT_POLICY,
        description="a trial one of whose executions got a second, different result: 'rerun' "
        "(default: cancel it and queue its θ again, fresh seeds), 'drop' it (never the best), "
        "or 'keep_first' (the first result stands); conflicts are stored and shown either way",
    )
    stop: dict[str, Any] | None = Field(
        default=None,
        description="stop before the budget once gp-bo's expected improvement stayed below "
        "ei_fraction of the best value for patience proposals: {'ei_fraction': 0.01, "
        "'patience': 5}",
    )
    akf: Literal["default", "paper"] = Field(
        default="default",
        description="AKF preset the agents filter with (perception.akf.AKF_PRESETS): 'default' "
        "(this product's) or 'paper' (Eq. 12 as printed, no Q band); the system's filter "
        "settings (rate, bounds, windows) come from its declaration; only agents that list "
        "the preset in Capabilities.filters get the jobs",
    )
    drop_untrusted: bool = Field(
        default=False, strict=True,
        description="treat a trial whose trust verdict is 'APE may mislead here' "
        "(tuner.trust, from its consistency diagnostics) as dropped: the strategy is told "
        "the dropped-trial penalty and it cannot be the best",
    )

    @field_validator("objective", "strategy", mode="before")
    @classmethod
    def _lower(cls, value: Any) -> Any:
        return value.strip().lower() if isinstance(value, str) else value

    @field_validator("system", mode="before")
    @classmethod
    def _system_name(cls, value: Any) -> Any:
        # Built-in names are lower case ('SIM' has always meant 'sim'); declared ones are
        # taken as written.
        if isinstance(value, str) and value.strip().lower() in BUILTIN:
            return value.strip().lower()
        return value

    @field_validator("name", "model", "context")
    @classmethod
    def _printable(cls, value: str | None, info: ValidationInfo) -> str | None:
        return None if value is None else _check_text(value, str(info.field_name))


@dataclass(frozen=True)
class Progress:
    trials_completed: int
    trials_dropped: int
    trials_queued: int
    trials_leased: int
    budget: int
    executions_recorded: int
    executions_total: int
    #: completed trials dropped by the failure rule (also counted in ``trials_dropped``)
    trials_failed: int = 0
    #: conflicting second results stored for the campaign's executions
    conflicts: int = 0

    @property
    def fraction(self) -> float:
        return min(1.0, self.trials_completed / self.budget) if self.budget else 1.0


@dataclass(frozen=True)
class BestTrial:
    trial_id: int
    seq: int
    theta: list[float]
    params: dict[str, Any]
    objective: str
    value: float
    metrics: dict[str, float | None]


@dataclass(frozen=True)
class CampaignView:
    """A campaign with its progress and its best trial so far."""

    campaign: CampaignRow
    progress: Progress
    best: BestTrial | None = None
    #: the baseline trial, once run (detail views of campaigns that name one)
    baseline: BestTrial | None = None
    #: ``tuner.campaign.Campaign.improvement``: baseline / best per metric (SOL/AOL: best -
    #: baseline, nats)
    improvement: dict[str, float] | None = None


@dataclass(frozen=True)
class ValidationView:
    """The latest validation of a campaign: per-execution SSE and its summary so far.

    ``sse[i]`` is execution ``i``'s SSE (None while not reported, or undefined); ``sse_mean``,
    ``sse_std`` (sample, ddof 1) and ``sse_ci95`` (Student t, 95%) use the finite values
    reported so far and are None below two of them; ``complete`` says whether all ``executions``
    are in.
    """

    campaign_id: int
    validation: CampaignRow
    trial_id: int
    trial_seq: int
    theta: list[float]
    params: dict[str, Any]
    executions: int
    executions_recorded: int
    sse: list[float | None]
    agents: list[str]
    sse_mean: float | None
    sse_std: float | None
    sse_ci95: tuple[float, float] | None

    @property
    def status(self) -> str:
        return self.validation.status

    @property
    def complete(self) -> bool:
        return self.validation.status == "completed"

    @property
    def n(self) -> int:
        """How many finite SSE values the summary uses."""
        return sum(v is not None for v in self.sse)


@dataclass(frozen=True)
class CampaignViewPage:
    """One page of campaigns as lists show them (``Engine.campaign_page``): ``views`` in page
    order, ``validations`` by campaign id (overview pages only), ``more`` when a next page
    follows the last view, ``total`` campaigns in all, and ``newest`` as
    ``service.storage.records.CampaignPage`` has it."""

    views: list[CampaignView]
    total: int
    more: bool
    validations: dict[int, ValidationView] = field(default_factory=dict)
    newest: dict[tuple[str, str, str], int] = field(default_factory=dict)


# -- the engine -----------------------------------------------------------------------------


class TransientProposalError(RuntimeError):
    """A proposal could not be computed for a reason that is not the tuner's (its worker
    process died): the campaign is asked again at the next tick instead of failing."""


class Worker(Protocol):
    """The engine's worker run elsewhere than on a thread of this process
    (``service.engine_process.EngineProcess``)."""

    @property
    def running(self) -> bool: ...

    def start(self) -> None: ...

    def stop(self, timeout: float = 10.0) -> None: ...

    def wake(self) -> None: ...


class Engine:
    """Campaign orchestration over a :class:`Store` (module docstring).

    ``clock`` returns aware UTC datetimes; tests pass a fake one to move time.
    """

    def __init__(
        self,
        store: Store,
        settings: Settings | None = None,
        *,
        clock: Callable[[], datetime] = utcnow,
        worker: Worker | None = None,
        warm_proposals: bool = False,
    ) -> None:
        self.store = store
        # the worker in a process of its own (service.engine_process), or None: a thread here
        self._worker_process = worker
        # Start the proposal workers with the worker, gp-bo imported (proposal_pool's warm):
        # `apetune server` pays 2-3 CPU s per worker once, before its first refills are due;
        # the embedded servers of the demo and of tests start workers on their first ask.
        self._warm_proposals = warm_proposals
        self.settings = settings or get_settings()
        self._clock = clock
        #: the agents' credential check (``service.identity``), for the transports and REST
        self.identity = AgentIdentity(store.credentials, self.settings)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proposers: ThreadPoolExecutor | None = None
        # worker processes for the GIL-bound fits (settings.engine_proposal_processes)
        self._processes: ProcessPoolExecutor | None = None
        # campaigns with a proposal handed to a proposal thread and not finished yet
        self._proposing: set[int] = set()
        self._proposing_lock = threading.Lock()
        # marks the worker thread itself (stop() clears self._thread before the worker ends)
        self._local = threading.local()
        # The proposal threads' inserts, committed together when several are ready at once
        # (service.group_commit): each insert is a short write transaction whose fixed cost
        # (the SQLite write slot, BEGIN, COMMIT; a WAL flush on PostgreSQL) is most of it, and
        # under load the engine's one-per-refill transactions held SQLite's one write slot for
        # about a third of the time, while the dispatcher's pulls and reports waited for it.
        self._refills = GroupCommit(store.batch)
        # agent name -> (capabilities, when last written to the store), see _touch_agent
        self._seen: dict[str, tuple[Capabilities, datetime]] = {}
        self._seen_lock = threading.Lock()

    # -- worker lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start the background worker (idempotent)."""
        if self._worker_process is not None:
            self._worker_process.start()
            return
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._proposers = ThreadPoolExecutor(
            self.settings.engine_proposal_workers, thread_name_prefix="apetune-engine-propose"
        )
        self._processes = self._new_processes()
        self._thread = threading.Thread(target=self._run, name="apetune-engine", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the worker (waiting up to ``timeout`` s for it) and its proposal threads (an ask
        in progress finishes)."""
        if self._worker_process is not None:
            self._worker_process.stop(timeout)
            return
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                log.warning("engine worker did not stop within %.1f s", timeout)
        proposers, self._proposers = self._proposers, None
        if proposers is not None:
            # Proposals not started are dropped (the next start recomputes them from the
            # store); an ask in progress finishes and stores its trials.
            proposers.shutdown(wait=True, cancel_futures=True)
        processes, self._processes = self._processes, None
        if processes is not None:
            processes.shutdown(wait=True, cancel_futures=True)
        with self._proposing_lock:
            self._proposing.clear()

    def _new_processes(self) -> ProcessPoolExecutor | None:
        n = self.settings.proposal_processes()
        if not n:
            return None
        return proposal_pool(n, warm=PROCESS_STRATEGIES if self._warm_proposals else ())

    def _restart_processes(self, broken: ProcessPoolExecutor) -> None:
        with self._proposing_lock:
            if self._processes is not broken or self._proposers is None:
                return  # another thread restarted it already, or the engine is stopping
            self._processes = self._new_processes()
        broken.shutdown(wait=False, cancel_futures=True)

    @property
    def running(self) -> bool:
        if self._worker_process is not None:
            return self._worker_process.running
        return self._thread is not None and self._thread.is_alive()

    def wake(self) -> None:
        """Make the worker run its next step now instead of at the next tick."""
        if self._worker_process is not None:
            self._worker_process.wake()
        else:
            self._wake.set()

    def _run(self) -> None:
        self._local.worker = True
        while not self._stop.is_set():
            try:
                self.step()
            except Exception:
                # The database may be briefly unreachable; the next tick tries again.
                log.exception("engine step failed")
            if self._wake.wait(self.settings.engine_tick_seconds):
                # Every recorded report wakes the worker; at hundreds of reports a second,
                # stepping on each (three queries, 5-15 ms of Python here) would take a core. One
                # step per burst: refills start at most STEP_COALESCE_SECONDS late.
                self._stop.wait(STEP_COALESCE_SECONDS)
            self._wake.clear()

    def step(self) -> None:
        """One worker iteration: expire leases, complete or top up every active campaign.

        On the worker, top-ups go to the proposal threads; from any other thread they run
        inline, so call it from a thread that may block for a while (tests, tools), never
        from a Zenoh callback or the event loop.
        """
        self.store.expire_leases(self._clock())
        campaigns = self.store.list_campaigns(ACTIVE_STATUSES)
        if not campaigns:
            return
        # the states only: a step reads nothing else (Store.trial_counts)
        counts = self.store.trial_counts([c.id for c in campaigns], executions=False)
        on_worker = getattr(self._local, "worker", False)
        for campaign in campaigns:
            if on_worker and self._stop.is_set():
                break  # stopping: the other campaigns wait for the next start
            try:
                self._advance(campaign, counts.get(campaign.id, TrialCounts()), on_worker)
            except Exception:
                log.exception("could not advance campaign %s", campaign.id)

    def _advance(self, c: CampaignRow, n: TrialCounts, on_worker: bool) -> None:
        if c.kind == VALIDATION:
            # Its one trial was queued with it; there is nothing to ask, only to finish.
            if n.failed and self.store.set_campaign_status(
                c.id, "failed", expect=ACTIVE_STATUSES, now=self._clock(),
                error="its trial failed: an execution kept failing (see the trial's failures)",
            ):
                log.info("validation %s of campaign %s failed", c.id, c.parent_id)
                return
            if n.completed >= c.budget and self.store.set_campaign_status(
                c.id, "completed", expect=ACTIVE_STATUSES, now=self._clock()
            ):
                log.info("validation %s of campaign %s completed", c.id, c.parent_id)
            return
        if _policy(c).adaptive and c.system in SYSTEMS and self._race(c):
            n = self.store.trial_counts([c.id], executions=False).get(c.id, TrialCounts())
        # The baseline trial is run on top of the budget.
        total = c.budget + (1 if c.baseline is not None else 0)
        if n.completed >= total:
            if self.store.set_campaign_status(
                c.id, "completed", expect=ACTIVE_STATUSES, now=self._clock()
            ):
                log.info("campaign %s completed (%d trials)", c.id, n.completed)
            return
        room = min(c.parallel_trials - n.in_flight, total - n.completed - n.in_flight)
        if room <= 0:
            return
        if c.system not in SYSTEMS:
            # A declared system whose file this server was not started with: the campaign
            # waits (nothing is lost) until a server that knows the system serves it.
            log.warning("campaign %s: system %r is not registered here (start the server "
                        "with --systems FILE); not proposing trials", c.id, c.system)
            return
        if not on_worker:
            self._propose(c)
            return
        proposers = self._proposers
        if proposers is None:
            return  # stopping
        with self._proposing_lock:
            if c.id in self._proposing:
                return  # its proposal is being computed; it sees the rows as they are then
            self._proposing.add(c.id)
        try:
            proposers.submit(self._propose_on_thread, c)
        except RuntimeError:  # shutting down
            with self._proposing_lock:
                self._proposing.discard(c.id)

    def _propose_on_thread(self, c: CampaignRow) -> None:
        try:
            self._propose(c)
        except Exception:
            # The database may be briefly unreachable; the next tick hands it out again.
            log.exception("could not top up campaign %s", c.id)
        finally:
            with self._proposing_lock:
                self._proposing.discard(c.id)
            self.wake()  # reports may have made more room while the strategy was asked

    def _propose(self, c: CampaignRow) -> None:
        """Top campaign ``c`` up to ``parallel_trials`` in flight, from the rows as stored now."""
        # One read for the whole decision: with two reads, a trial completing between them
        # was in neither, and a deterministic strategy proposed its θ again. A fixed-executions
        # campaign reads only what its rebuild uses (Store.trial_history); an adaptive one
        # needs the whole rows (its records carry every execution).
        policy = _policy(c)
        if policy.adaptive:
            trials = self.store.list_trials(c.id, order="completion")
            done = [t for t in trials if t.state == "completed"]
            in_flight = [t for t in trials if t.state in ("queued", "leased")]
            last_seq = max((t.seq for t in trials), default=0)
            n_done, n_in_flight = len(done), len(in_flight)
            history: TrialHistory | None = None
        else:
            history = self.store.trial_history(c.id)
            n_done, n_in_flight, last_seq = len(history.told), len(history.pending), \
                history.last_seq
        # The baseline trial is run on top of the budget.
        total = c.budget + (1 if c.baseline is not None else 0)
        room = min(c.parallel_trials - n_in_flight, total - n_done - n_in_flight)
        if room <= 0:
            return
        try:
            if history is None:
                proposals, eis, stopped = self._ask_adaptive(c, done, in_flight, room)
            else:
                proposals, eis, stopped = self._ask(c, history, room)
        except TransientProposalError:
            return  # the next tick asks again
        except Exception as exc:
            # A tuner error is not transient: rebuilding from the same rows fails the same way.
            log.exception("tuner failed for campaign %s", c.id)
            self.store.set_campaign_status(
                c.id, "failed", error=f"{type(exc).__name__}: {exc}", expect=ACTIVE_STATUSES,
                now=self._clock(),
            )
            return
        if stopped is not None and not proposals:
            # The stop rule fired: finish once the trials in flight are in.
            if not n_in_flight and self.store.set_campaign_status(
                c.id, "completed", expect=ACTIVE_STATUSES, now=self._clock(),
                stop_reason=stopped,
            ):
                log.info("campaign %s stopped early: %s", c.id, stopped)
            return
        # expect_last_seq: when another server added trials since our read, ours are
        # dropped (they did not know of its θ); the next tick proposes from the new state.
        added = self._refills.run(lambda: self.store.add_trials(
            c.id, proposals, now=self._clock(), expect_last_seq=last_seq,
            executions=policy.min if policy.adaptive else None, ei=eis))
        log.debug("campaign %s: queued trials %s", c.id, [t.seq for t in added])

    def _race(self, c: CampaignRow) -> bool:
        """Decide every racing trial of adaptive campaign ``c`` (``tuner.executions``): more
        executions (the trial is queued again for the missing indices) or final. True if any
        was decided. Racing trials are decided in completion order, each against the final
        trials before it."""
        done = self.store.list_trials(c.id, states=("completed",), order="completion")
        racing = [t for t in done if t.racing]
        if not racing:
            return False
        final = [t for t in done if not t.racing]
        for t in racing:
            tuner = self._tuner(c, final, [])
            (partial,) = self._records(c, [t])
            more = tuner.more_executions(partial)
            decided = self.store.extend_trial(
                t.id, t.executions_recorded + more if more else None, now=self._clock())
            if not decided.racing:
                final.append(decided)
            log.debug("campaign %s: trial %s %s", c.id, t.seq,
                      f"gets {more} more executions" if more else "is final")
        return True

    def _records(self, c: CampaignRow, trials: list[TrialRow]) -> list[TrialRecord]:
        """Trial records with their execution count and per-execution variance (from the
        stored executions), for adaptive campaigns' racing and noise."""
        by_trial: dict[int, list[ExecutionRow]] = {}
        if trials:
            for e in self.store.list_campaign_executions(c.id):
                by_trial.setdefault(e.trial_id, []).append(e)
        out = []
        for t in trials:
            rows = sorted(by_trial.get(t.id, []), key=lambda e: e.index)
            if not rows or t.failed:  # a failed trial is dropped whatever its other executions
                out.append(TrialRecord(np.asarray(t.theta), dict(t.metrics), t.dropped))
                continue
            m = ExecutionMetrics(*(np.array([[_nan(getattr(e, f)) for e in rows]])
                                   for f in ("sse", "ape", "sol", "aol", "n_obs")),
                                 extras={k: np.array([[_nan(e.metrics.get(k)) for e in rows]])
                                         for k in OPTIONAL_METRIC_NAMES
                                         if all(k in e.metrics for e in rows)})
            out.append(trial_record(np.asarray(t.theta), m))
        return out

    def _tuner(self, c: CampaignRow, done: list[TrialRow], in_flight: list[TrialRow]
               ) -> Campaign:
        tuner = self._plain_tuner(c, done, in_flight)
        if c.options.get("stop"):
            tuner.stop = StopRule.parse(c.options["stop"])
            tuner.ei_trace = _ei_trace(done + in_flight)
        return tuner

    def _plain_tuner(self, c: CampaignRow, done: list[TrialRow], in_flight: list[TrialRow]
                     ) -> Campaign:
        """An adaptive campaign's tuner (its records carry every execution); fixed campaigns
        are asked through :meth:`_ask_request` instead."""
        space = SYSTEMS.get(c.system).space
        policy = _policy(c)
        return Campaign(
            c.objective, c.strategy, c.seed, c.budget, space.dim,
            records=self._records(c, done), pending=[np.asarray(t.theta) for t in in_flight],
            strategy_options=dict(c.strategy_options), executions=policy,
            baseline=c.baseline, warm_start=c.options.get("warm_start", ()),
            drop_untrusted=bool(c.options.get("drop_untrusted", False)),
        )

    def _ask(self, c: CampaignRow, history: TrialHistory, n: int) -> _Proposals:
        """A fixed-executions campaign's ``n`` proposals from its told history: up to ``n``
        proposals, the EI of each (stop rule), and why the campaign stopped."""
        thetas, eis, stopped = self._ask_rows(c, self._ask_request(c, history, n))
        return self._physical(c, thetas), eis, stopped

    def _ask_adaptive(self, c: CampaignRow, done: list[TrialRow], in_flight: list[TrialRow],
                      n: int) -> _Proposals:
        """:meth:`_ask` for an adaptive-executions campaign (records with every execution)."""
        tuner = self._tuner(c, done, in_flight)
        return self._physical(c, tuner.ask(n)), list(tuner.last_ei), tuner.stopped

    @staticmethod
    def _physical(c: CampaignRow, thetas: Iterable[Sequence[float]]
                  ) -> list[tuple[list[float], dict[str, Any]]]:
        # The one place a trial's θ becomes physical parameters: stored with the trial, sent
        # with every job, run by the agent as they are.
        space = SYSTEMS.get(c.system).space
        return [([float(x) for x in theta], space.to_physical(np.asarray(theta)))
                for theta in thetas]

    def _ask_request(self, c: CampaignRow, history: TrialHistory, n: int) -> AskRequest:
        """A fixed-executions campaign's ask, as plain values (``tuner.campaign.AskRequest``)."""
        stop = c.options.get("stop")
        return AskRequest(
            c.objective, c.strategy, c.seed, c.budget, SYSTEMS.get(c.system).space.dim,
            rows=history.told, pending=history.pending, n=n,
            baseline=None if c.baseline is None else list(c.baseline),
            warm_start=[list(w) for w in c.options.get("warm_start", ())],
            drop_untrusted=bool(c.options.get("drop_untrusted", False)),
            strategy_options=dict(c.strategy_options), stop=dict(stop) if stop else None,
            ei_trace=history.ei_trace,
        )

    def _ask_rows(self, c: CampaignRow, req: AskRequest
                  ) -> tuple[list[list[float]], list[float | None], str | None]:
        """``ask_from_rows(req)``: in a worker process for the strategies whose fits hold the
        GIL for a tenth of a second and more (``PROCESS_STRATEGIES``; the proposal threads
        then only wait), else on this thread."""
        pool = self._processes
        if pool is None or c.strategy not in PROCESS_STRATEGIES:
            return ask_from_rows(req)
        try:
            return pool.submit(ask_from_rows, req).result()
        except BrokenProcessPool:
            # A worker died (killed, out of memory): not the tuner's fault. A new pool serves
            # the next tick; this campaign is asked again then, from the same rows.
            log.warning("campaign %s: a proposal process died; restarting the pool", c.id)
            self._restart_processes(pool)
            raise TransientProposalError("a proposal process died") from None

    # -- agents and jobs (any thread) -------------------------------------------------------

    def capabilities(self, name: str, capabilities: Capabilities) -> Capabilities:
        """Canonical capabilities of agent ``name`` (ValueError if the name is unusable).

        Systems as the registry spells them, contexts canonical (``dn`` -> ``DN``); a context
        this server does not know (a newer agent's) is kept verbatim: no campaign can ask for
        it, so it is harmless.
        """
        if not isinstance(name, str) or not name or len(name) > MAX_NAME:
            raise ValueError(f"agent name must be 1..{MAX_NAME} characters, got {name!r}")
        _check_text(name, "agent name")
        systems = list(dict.fromkeys(str(s).strip().lower() if str(s).strip().lower() in BUILTIN
                                     else str(s).strip() for s in capabilities.systems))
        contexts: dict[str, list[str]] = {}
        for system, raw in zip(capabilities.systems, systems, strict=True):
            given = [str(c) for c in capabilities.contexts.get(system, ())]
            if not given or WILDCARD in given:
                contexts[raw] = [WILDCARD]
                continue
            canon = []
            for ctx in given:
                try:
                    canon.append(SYSTEMS.get(raw).normalise_context(ctx))
                except ValueError:
                    canon.append(ctx)
            contexts[raw] = list(dict.fromkeys(canon))
        return Capabilities(systems=systems, contexts=contexts,
                            has_ground_truth=capabilities.has_ground_truth,
                            max_leases=min(capabilities.max_leases,
                                           self.settings.agent_max_leases),
                            filters=list(capabilities.filters))

    def agent_seen(self, name: str, capabilities: Capabilities) -> AgentRow:
        """Its liveliness token appeared: register or refresh it, online now."""
        caps = self.capabilities(name, capabilities)
        now = self._clock()
        row = self.store.upsert_agent(name, caps, now=now)
        with self._seen_lock:
            self._seen[name] = (caps, now)
        return row

    def _touch_agent(self, name: str, caps: Capabilities, now: datetime) -> None:
        # Idle agents poll every few seconds; writing last_seen on every poll would cost a
        # commit (an fsync on PostgreSQL) each time. Write when the capabilities change, when
        # the agent was marked lost, or when the stored last_seen is AGENT_REFRESH_SECONDS old.
        with self._seen_lock:
            known = self._seen.get(name)
        if (
            known is not None
            and known[0] == caps
            and (now - known[1]).total_seconds() < AGENT_REFRESH_SECONDS
        ):
            return
        self.store.upsert_agent(name, caps, now=now, online=None)  # a request, not liveliness
        with self._seen_lock:
            self._seen[name] = (caps, now)

    def agents_present(self, names: list[str]) -> int:
        """A server's Zenoh layer confirms the liveliness tokens it sees (every
        PRESENCE_REFRESH_SECONDS): those stored agents are online now."""
        return self.store.set_agents_present(names, now=self._clock())

    def agent_lost(self, name: str) -> int:
        """The agent is gone: mark it offline and re-queue its jobs. Returns leases released.

        Work it already reported stays; reports it still sends later are accepted if their
        executions are still missing.
        """
        now = self._clock()
        with self._seen_lock:
            self._seen.pop(name, None)  # its next pull writes its record again
        released = self.store.release_agent(name, now=now)
        self.store.set_agent_absent(name)
        if released:
            log.info("agent %s lost; %d job(s) re-queued", name, released)
        return released

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Group commit of the pulls and reports this thread makes inside the block
        (``Store.batch``; ``service.group_commit``): their results may be sent only after it
        has exited normally."""
        local = self._local
        local.in_batch, local.wake_after_batch = True, False
        try:
            with self.store.batch():
                yield
        except BaseException:
            # Agents' records written in the batch were rolled back with it: the next pull of
            # each writes its record again instead of trusting the cache.
            with self._seen_lock:
                self._seen.clear()
            raise
        finally:
            local.in_batch = False
        # Committed: now a worker woken by a report of the batch sees it (an engine process
        # reads the database on another connection; woken before the commit, its step could
        # miss the completion and refill only at the next tick).
        if local.wake_after_batch:
            self.wake()

    def _wake_when_committed(self) -> None:
        """``wake``, or inside this thread's ``batch()`` once it has committed."""
        if getattr(self._local, "in_batch", False):
            self._local.wake_after_batch = True
        else:
            self.wake()

    def pull_job(self, request: JobRequest) -> wire.Job | None:
        """Lease the next job the requesting agent can run, or None.

        Also registers the agent, or refreshes its record (capabilities; ``last_seen`` at most
        AGENT_REFRESH_SECONDS stale; never ``online``, which only liveliness sets). Raises
        UnknownSystem, before storing anything, when it advertises a system this server does
        not know. Only store transactions: safe to call from a Zenoh callback.
        """
        caps = self.capabilities(request.agent, request.capabilities)
        unknown = [s for s in caps.systems if s not in SYSTEMS]
        if unknown:
            # Refused before anything is stored: the agents table lists only systems that exist.
            raise UnknownSystem(
                f"unknown system {', '.join(repr(s) for s in unknown)[:200]}; this server "
                f"tunes {', '.join(SYSTEMS.names())} (declare others with --systems FILE)")
        now = self._clock()
        self._touch_agent(request.agent, caps, now)
        lease = self.store.take_lease(
            request.agent, caps, lease_seconds=self.settings.lease_seconds, now=now
        )
        return None if lease is None else self._job(lease)

    @staticmethod
    def _job(lease: Lease) -> wire.Job:
        """The storage -> wire edge of a job: a lease as the contract's Job."""
        c, t = lease.campaign, lease.trial
        return wire.Job(
            job_id=lease.job_id, campaign_id=str(c.id), trial_id=str(t.id), system=c.system,
            context=c.context, theta=list(t.theta), params=dict(t.params),
            executions=list(lease.executions),
            seeds=[job_seed(c.seed, t.seq, i) for i in lease.executions],
            objective=c.objective, lease_expires_at=lease.expires_at,
            akf=c.options.get("akf", wire.DEFAULT_FILTER),
        )

    def get_job(self, job_id: str) -> wire.Job:
        """The job of ``job_id`` as it was handed out (UnknownJob if never)."""
        return self._job(self.store.get_lease(job_id))

    def report_execution(self, result: ExecutionResult) -> ResultAck:
        """Record one execution; idempotent (see ``Store.record_execution``).

        Raises UnknownJob for a job id never handed out, InvalidReport for a report that does
        not belong to its job (or names a trial id this server never issued). A report after
        the lease expired is accepted while its execution is still missing, else acknowledged
        as ``duplicate`` (with ``conflict`` true when its metrics differ from the stored ones:
        the store keeps it as a conflict and applies the campaign's conflict policy).
        """
        trial_id = result.trial_id
        # This server's trial ids are decimal integers, sent in canonical form; on the wire
        # every id is a string, and "0075" or "+75" (which int() takes) is none of ours.
        if (
            not (trial_id.isascii() and trial_id.isdigit())
            or len(trial_id) > 10
            or str(int(trial_id)) != trial_id
        ):
            raise InvalidReport(f"trial_id {trial_id!r} is not one of this server's")
        if result.failure is not None:
            f = result.failure
            status = self.store.record_failure(
                result.job_id, int(trial_id), result.index, f.code, f.reason, f.output_tail,
                result.agent, result.started_at, result.finished_at,
                now=self._clock(), extend_lease_seconds=self.settings.lease_seconds,
            )
        else:
            assert result.metrics is not None  # the contract gives exactly one of the two
            status = self.store.record_execution(
                result.job_id, int(trial_id), result.index, result.metrics.as_floats(),
                result.agent, result.started_at, result.finished_at,
                now=self._clock(), extend_lease_seconds=self.settings.lease_seconds,
            )
        if status != "duplicate":
            # recorded: the trial may have completed; conflict: it may have been re-run or
            # dropped. Either way let the worker refill now (once this is committed).
            self._wake_when_committed()
        # After a failure (rare: one extra read), the agent learns whether its job goes on.
        active = None if result.failure is None else self.store.get_lease(result.job_id).active
        return ResultAck(job_id=result.job_id, trial_id=result.trial_id, index=result.index,
                         status="recorded" if status == "recorded" else "duplicate",
                         lease_active=active, conflict=status == "conflict")

    def renew_lease(self, request: wire.LeaseRenew) -> wire.LeaseState:
        """An agent's heartbeat while it runs an execution of ``request.job_id``: the lease is
        extended to at least now + ``lease_seconds`` while active. UnknownJob / InvalidReport
        as for a report."""
        active, expires = self.store.renew_lease(
            request.job_id, request.agent, lease_seconds=self.settings.lease_seconds,
            now=self._clock())
        return wire.LeaseState(job_id=request.job_id, active=active, expires_at=expires)

    # -- campaigns (any thread) -------------------------------------------------------------

    def validate_spec(self, spec: CampaignSpec) -> NewCampaign:
        """The store record for ``spec``, or SpecError naming the offending field."""
        s = self.settings
        try:
            system = SYSTEMS.get(spec.system)
        except ValueError as exc:
            raise SpecError("system", str(exc)) from None
        # A system names its contexts "context" or, like the simulator's sensor models,
        # "model"; the spec may use either field, but not both for different things.
        where, other = system.context_label, "model" if system.context_label == "context" else (
            "context")
        raw, stray = getattr(spec, where), getattr(spec, other)
        if stray is not None and raw is not None and stray != raw:
            raise SpecError(other, f"{spec.system} takes its {where} in '{where}'; omit '{other}'")
        if stray is not None and other == "model":
            raise SpecError("model", f"'model' applies to systems whose contexts are models; "
                            f"{spec.system} takes 'context'")
        raw = raw if raw is not None else stray
        if raw is None:
            raise SpecError(where, f"{spec.system} campaigns need a {where}: "
                            f"{', '.join(system.contexts)}")
        try:
            context = system.normalise_context(raw)
        except ValueError as exc:
            raise SpecError(where, str(exc)) from None
        if context not in system.contexts and not self._context_served(system.name, context):
            # A logged context (recordings of a user's floor) exists only where an agent
            # replays it; anything else is most likely a typo, refused rather than queued.
            raise SpecError(where, f"unknown {system.name} {where} {raw!r}; choose one of "
                            f"{', '.join(system.contexts)}, or a logged context that a "
                            "registered replay agent serves")
        for name, value, limit in (
            ("budget", spec.budget, s.max_budget),
            ("executions_per_trial", spec.executions_per_trial, s.max_executions_per_trial),
            ("parallel_trials", spec.parallel_trials, s.max_parallel_trials),
        ):
            if value > limit:
                raise SpecError(name, f"must be at most {limit} on this server, got {value}")
        if spec.strategy not in STRATEGY_NAMES:
            raise SpecError("strategy", f"unknown strategy {spec.strategy!r}; choose one of "
                            f"{', '.join(STRATEGY_NAMES)}")
        objective = objectives.parse_objective(spec.objective)
        if objective.needs_ground_truth and not self._ground_truth_available(spec.system):
            free = ", ".join(o.value for o in objectives.Objective if not o.needs_ground_truth)
            raise SpecError(
                "objective",
                f"{objective.value!r} needs ground truth, but no registered {spec.system} agent "
                f"has it; register one with ground truth, or choose one of {free}",
            )
        return NewCampaign(
            name=spec.name, system=spec.system, context=context, objective=objective.value,
            strategy=spec.strategy, budget=spec.budget,
            executions_per_trial=spec.executions_per_trial,
            parallel_trials=spec.parallel_trials, seed=spec.seed,
            options=self._campaign_options(spec, system),
        )

    def _context_served(self, system: str, context: str) -> bool:
        return any(
            system in a.capabilities.systems and context in a.capabilities.contexts.get(system, [])
            for a in self.store.list_agents()
        )

    def _campaign_options(self, spec: CampaignSpec, system: Any) -> dict[str, Any]:
        """Baseline θ and warm-start θ, fixed when the campaign is created (so that a rebuild
        never depends on another campaign's later state)."""
        if spec.executions is not None:
            try:
                policy = ExecutionPolicy.parse(spec.executions, spec.executions_per_trial)
            except ValueError as exc:
                raise SpecError("executions", str(exc)) from None
            if policy.max != spec.executions_per_trial:
                raise SpecError("executions", f"the policy's {'max' if policy.adaptive else 'n'}"
                                " must equal executions_per_trial (the most a trial runs)")
        options: dict[str, Any] = {"conflicts": spec.conflicts}
        if spec.failures is not None:
            options["failures"] = {"retries": _failure_retries(spec.failures)}
        if spec.akf != wire.DEFAULT_FILTER:
            options["akf"] = spec.akf
        if spec.drop_untrusted:
            options["drop_untrusted"] = True
        if spec.stop is not None:
            try:
                rule = StopRule.parse(spec.stop)
            except (TypeError, ValueError) as exc:
                raise SpecError("stop", str(exc)) from None
            if spec.strategy != "gp-bo":
                raise SpecError("stop", "the stopping rule reads gp-bo's expected improvement; "
                                f"strategy {spec.strategy!r} has none")
            options["stop"] = {"ei_fraction": rule.ei_fraction, "patience": rule.patience}
        if spec.executions is not None and policy.adaptive:
            options["executions"] = policy.as_dict()
        if spec.baseline is not None:
            given = None if spec.baseline == "current" else spec.baseline
            try:
                theta = baseline_theta(system.space, given, system.current)
            except ValueError as exc:
                raise SpecError("baseline", str(exc)) from None
            options["baseline"] = [float(x) for x in theta]
        if spec.warm_start:
            earlier = []
            for cid in dict.fromkeys(spec.warm_start):
                try:
                    row = self.store.get_campaign(cid)
                except NotFound:
                    raise SpecError("warm_start", f"no campaign {cid}") from None
                if row.is_validation or row.system != spec.system:
                    raise SpecError("warm_start", f"campaign {cid} is not a {spec.system} "
                                    f"tuning campaign")
                rows = self.store.list_trials(cid, states=("completed",), order="completion")
                earlier.append(Campaign.from_rows(
                    row.objective, "random", row.seed, max(1, len(rows)),
                    [(t.theta, t.metrics, t.dropped) for t in rows], dim=system.space.dim))
            warm = warm_thetas(earlier, WARM_START_SIZE)
            if not warm:
                raise SpecError("warm_start", "the named campaigns have no completed trial")
            options["warm_start"] = [[float(x) for x in t] for t in warm]
            options["warm_from"] = list(dict.fromkeys(spec.warm_start))
        return options

    def _ground_truth_available(self, system: str) -> bool:
        return any(
            a.has_ground_truth and system in a.capabilities.systems
            for a in self.store.list_agents()
        )

    def create_campaign(self, spec: CampaignSpec) -> CampaignView:
        """Validate and store a campaign (status ``pending``); the worker queues its trials.

        Does not run the tuner, so it returns at once.
        """
        row = self.store.create_campaign(self.validate_spec(spec), now=self._clock())
        self.wake()
        return self.get_campaign(row.id)

    def cancel_campaign(self, campaign_id: int) -> CampaignView:
        """Cancel (idempotent); Conflict if already completed or failed, NotFound if unknown."""
        self.store.cancel_campaign(campaign_id, now=self._clock())
        return self.get_campaign(campaign_id)

    def get_campaign(self, campaign_id: int) -> CampaignView:
        """Campaign, progress and best trial so far (NotFound if unknown)."""
        c = self.store.get_campaign(campaign_id)
        counts = self.store.trial_counts([c.id]).get(c.id, TrialCounts())
        best = self._best_trial(c)
        view = CampaignView(c, _progress(c, counts), None if best is None else _best(c, best))
        if c.baseline is None:
            return view
        done = self.store.list_trials(c.id, states=("completed",), order="completion")
        base = next((t for t in done if np.allclose(t.theta, c.baseline, rtol=0, atol=1e-9)),
                    None)
        if base is None:
            return view
        tuner = Campaign.from_rows(
            c.objective, "random", c.seed, c.budget, [(t.theta, t.metrics, t.dropped)
                                                      for t in done],
            dim=len(c.baseline), baseline=c.baseline)
        return replace(view, baseline=_best(c, base), improvement=tuner.improvement())

    def _best_trial(self, c: CampaignRow) -> TrialRow | None:
        """The campaign's best completed trial: the store's query, or with
        ``drop_untrusted`` the rebuilt campaign's best (a trial whose APE may mislead is
        dropped, so it cannot be best)."""
        if not c.options.get("drop_untrusted"):
            return self.store.best_trial(c.id)
        done = self.store.list_trials(c.id, states=("completed",), order="completion")
        tuner = Campaign.from_rows(
            c.objective, "random", c.seed, c.budget,
            [(t.theta, t.metrics, t.dropped) for t in done],
            dim=SYSTEMS.get(c.system).space.dim, drop_untrusted=True)
        i = tuner.best_index()
        return None if i is None else done[i]

    def list_campaigns(self) -> list[CampaignView]:
        """All tuning campaigns with progress and best trial so far (as ``get_campaign``:
        a list that said "no best" for a campaign whose page shows one would mislead).

        Validations are not listed; they are reached through their campaign
        (``get_validation``).
        """
        campaigns = self.store.list_campaigns(kind=TUNING)
        counts = self.store.trial_counts([c.id for c in campaigns])
        views = []
        for c in campaigns:
            best = self._best_trial(c)  # one indexed query per campaign (without drop rule)
            views.append(CampaignView(c, _progress(c, counts.get(c.id, TrialCounts())),
                                      None if best is None else _best(c, best)))
        return views

    def campaign_page(
        self, limit: int, *, after: int | None = None, newest_first: bool = False,
        overview: bool = False,
    ) -> CampaignViewPage:
        """A page of tuning campaigns, as ``list_campaigns`` shows them, in a fixed number of
        queries (``Store.campaign_page``); ``overview`` adds each one's latest validation."""
        page = self.store.campaign_page(limit, after=after, newest_first=newest_first,
                                        kind=TUNING, overview=overview)
        views, validations = [], {}
        for item in page.items:
            c, best = item.campaign, item.best
            views.append(CampaignView(c, _progress(c, item.counts),
                                      None if best is None else _best(c, best)))
            if item.validation is not None:
                validations[c.id] = _validation_view_of(
                    c.id, item.validation, item.validation_trials, item.validation_executions)
        return CampaignViewPage(views=views, total=page.total, more=page.more,
                                validations=validations, newest=page.newest)

    # -- validations (any thread) -----------------------------------------------------------

    def validate_campaign(self, campaign_id: int, executions: int) -> tuple[ValidationView, bool]:
        """Start (or find) the validation of a finished campaign's best θ; ``(view, created)``.

        ``executions`` fresh executions, each an ordinary job for an agent with ground truth.
        Idempotent while the best trial and ``executions`` are the same (``created`` False).
        NotFound for an unknown campaign; SpecError for a bad ``executions``; Conflict when
        the campaign is a validation, still running, has no valid best trial, or no
        registered agent of its system has ground truth.
        """
        if (
            isinstance(executions, bool)
            or not isinstance(executions, int)
            or not MIN_VALIDATION_EXECUTIONS <= executions <= MAX_VALIDATION_EXECUTIONS
        ):
            raise SpecError(
                "executions",
                f"must be an integer in {MIN_VALIDATION_EXECUTIONS}..{MAX_VALIDATION_EXECUTIONS}"
                f", got {executions!r}",
            )
        c = self.store.get_campaign(campaign_id)
        if c.kind == VALIDATION:
            raise Conflict(f"campaign {campaign_id} is a validation; validate campaign "
                           f"{c.parent_id} instead")
        if c.status in ACTIVE_STATUSES:
            # Its best θ may still change; a validation is of the final answer.
            raise Conflict(f"campaign {campaign_id} is still {c.status}; validate it when it "
                           "has finished (or cancel it first)")
        best = self._best_trial(c)
        if best is None or _best(c, best) is None:
            raise Conflict(f"campaign {campaign_id} has no completed trial with a valid "
                           f"{c.objective} to validate")
        if not self._ground_truth_available(c.system):
            raise Conflict(f"validation needs ground truth, but no registered {c.system} agent "
                           "has it; start an agent with ground truth (apetune agent "
                           "--ground-truth)")
        seed = child_seed(c.seed, _VALIDATION_SEED_KEY, best.seq)
        row, created = self.store.create_validation(
            campaign_id, best.id, executions, seed, now=self._clock()
        )
        if created:
            log.info("campaign %s: validation %s of trial %s, %d executions",
                     campaign_id, row.id, best.seq, executions)
            self.wake()
        return self._validation_view(campaign_id, row), created

    def get_validation(self, campaign_id: int) -> ValidationView | None:
        """The latest validation of a campaign, or None (NotFound for an unknown campaign)."""
        c = self.store.get_campaign(campaign_id)
        if c.kind == VALIDATION:
            return self._validation_view(int(c.parent_id or 0), c)
        rows = self.store.list_campaigns(kind=VALIDATION, parent_id=campaign_id)
        return self._validation_view(campaign_id, rows[-1]) if rows else None

    def _validation_view(self, campaign_id: int, v: CampaignRow) -> ValidationView:
        return _validation_view_of(campaign_id, v, self.store.list_trials(v.id),
                                   self.store.list_campaign_executions(v.id))

    def list_trials(
        self, campaign_id: int, *, offset: int = 0, limit: int | None = None,
        after_seq: int | None = None,
    ) -> list[TrialRow]:
        return self.store.list_trials(campaign_id, offset=offset, limit=limit,
                                      after_seq=after_seq)

    def count_trials(self, campaign_id: int) -> int:
        """How many trials a campaign has, in any state (a trial list's length)."""
        n = self.store.trial_counts([campaign_id]).get(campaign_id, TrialCounts())
        return n.queued + n.leased + n.completed + n.cancelled

    def list_executions(self, campaign_id: int, trial_id: int) -> list[ExecutionRow]:
        """Executions of a trial of that campaign (NotFound if either is unknown or unrelated)."""
        self.trial_of(campaign_id, trial_id)
        return self.store.list_executions(trial_id)

    def list_conflicts(self, campaign_id: int, trial_id: int) -> list[ConflictRow]:
        """Conflicting results of a trial of that campaign (NotFound as ``list_executions``)."""
        self.trial_of(campaign_id, trial_id)
        return self.store.list_conflicts(trial_id)

    def trial_of(self, campaign_id: int, trial_id: int) -> TrialRow:
        """Trial ``trial_id`` of campaign ``campaign_id`` (NotFound if either is unknown or
        unrelated)."""
        self.store.get_campaign(campaign_id)
        trial = self.store.get_trial(trial_id)
        if trial.campaign_id != campaign_id:
            raise NotFound(f"trial {trial_id} not found in campaign {campaign_id}")
        return trial

    def list_failures(self, campaign_id: int, trial_id: int) -> list[FailureRow]:
        """Failed attempts of a trial's executions (NotFound as ``list_executions``)."""
        self.store.get_campaign(campaign_id)
        trial = self.store.get_trial(trial_id)
        if trial.campaign_id != campaign_id:
            raise NotFound(f"trial {trial_id} not found in campaign {campaign_id}")
        return self.store.list_failures(trial_id)

    def list_agents(self) -> list[AgentRow]:
        """Agents by name; ``online`` only while a server confirms its liveliness token (one
        not confirmed for PRESENCE_STALE_SECONDS was a server's that died)."""
        now = self._clock()
        return [
            a if not a.online or (a.presence_at is not None and (
                now - a.presence_at).total_seconds() <= PRESENCE_STALE_SECONDS)
            else replace(a, online=False)
            for a in self.store.list_agents()
        ]

    def lease_endings(self, campaign_id: int) -> dict[int, dict[str, int]]:
        """Per trial, its leases that ended undone (expired, released, superseded)."""
        return self.store.lease_endings(campaign_id)

    def health(self) -> dict[str, str]:
        """``{"database": "ok" | "error: ...", "worker": "running" | "stopped"}``."""
        try:
            self.store.ping()
            database = "ok"
        except Exception as exc:
            database = f"error: {type(exc).__name__}"
        return {"database": database, "worker": "running" if self.running else "stopped"}


def _failure_retries(rule: dict[str, Any]) -> int:
    """``failures: {retries: N}`` checked: N an integer in 0..MAX_FAILURE_RETRIES."""
    unknown = sorted(set(rule) - {"retries"})
    if unknown:
        raise SpecError("failures", f"unknown key(s) {', '.join(map(repr, unknown))}; "
                        "the rule takes 'retries'")
    n = rule.get("retries", DEFAULT_FAILURE_RETRIES)
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_FAILURE_RETRIES:
        raise SpecError("failures", f"retries must be an integer in 0..{MAX_FAILURE_RETRIES}, "
                        f"got {n!r}")
    return n
def _validation_view_of(campaign_id: int, v: CampaignRow, trials: Sequence[TrialRow],
                        executions: Sequence[ExecutionRow]) -> ValidationView:
    """The view of validation ``v`` of ``campaign_id`` from its trials and executions."""
    trial = trials[0] if trials else None
    sse: list[float | None] = [None] * v.executions_per_trial
    agents: list[str] = []
    for e in executions:
        if 0 <= e.index < len(sse):
            sse[e.index] = e.sse
        if e.agent not in agents:
            agents.append(e.agent)
    finite = [x for x in sse if x is not None and math.isfinite(x)]
    mean = std = ci = None
    if len(finite) >= 2:
        summary = validation_from(np.asarray(finite))
        mean, ci = summary.sse_mean, summary.sse_ci95
        std = float(np.std(finite, ddof=1))
    elif finite:
        mean = float(finite[0])
    opts = v.strategy_options
    return ValidationView(
        campaign_id=campaign_id, validation=v,
        trial_id=int(opts.get("trial_id", 0)), trial_seq=int(opts.get("trial_seq", 0)),
        theta=list(trial.theta) if trial else [], params=dict(trial.params) if trial else {},
        executions=v.executions_per_trial, sse=sse, agents=agents,
        sse_mean=mean, sse_std=std, sse_ci95=ci, executions_recorded=len(executions),
    )


def _ei_trace(trials: list[TrialRow]) -> list[float]:
    """The stop rule's evidence: the EI stored with every trial, in the order it was asked."""
    return [t.proposal_ei for t in sorted(trials, key=lambda t: t.seq)
            if t.proposal_ei is not None]


def _policy(c: CampaignRow) -> ExecutionPolicy:
    """The campaign's executions policy (fixed at ``executions_per_trial`` unless stored)."""
    return ExecutionPolicy.parse(c.options.get("executions"), c.executions_per_trial)


def _nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


def _progress(c: CampaignRow, n: TrialCounts) -> Progress:
    return Progress(
        trials_completed=n.completed, trials_dropped=n.dropped, trials_queued=n.queued,
        trials_leased=n.leased, budget=c.budget, executions_recorded=n.executions,
        executions_total=(c.budget + (c.baseline is not None)) * c.executions_per_trial,
        trials_failed=n.failed,
        conflicts=n.conflicts,
    )


def _best(c: CampaignRow, t: TrialRow) -> BestTrial | None:
    if t.objective_value is None or not math.isfinite(t.objective_value):
        return None
    return BestTrial(
        trial_id=t.id, seq=t.seq, theta=list(t.theta), params=dict(t.params),
        objective=c.objective, value=float(t.objective_value), metrics=dict(t.metrics),
    )
