"""The storage's records: what every :class:`~service.storage.base.Store` returns and takes.

Campaigns, trials, executions, agents and leases as frozen dataclasses (plain values: no
database session behind them), their states, and the errors the store raises on purpose.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Literal

from robot_agent.contract.messages import Capabilities

CampaignStatus = Literal["pending", "running", "completed", "cancelled", "failed"]
TrialState = Literal["queued", "leased", "completed", "cancelled"]
RecordResult = Literal["recorded", "duplicate", "conflict"]
ConflictPolicy = Literal["rerun", "drop", "keep_first"]

CAMPAIGN_STATUSES: tuple[str, ...] = ("pending", "running", "completed", "cancelled", "failed")
ACTIVE_STATUSES: tuple[str, ...] = ("pending", "running")
TERMINAL_STATUSES: tuple[str, ...] = ("completed", "cancelled", "failed")
TRIAL_STATES: tuple[str, ...] = ("queued", "leased", "completed", "cancelled")
TUNING, VALIDATION = "tuning", "validation"
CAMPAIGN_KINDS: tuple[str, ...] = (TUNING, VALIDATION)
FIXED_STRATEGY = "fixed"
"""Strategy name of a validation campaign: its one θ is given, no tuner is ever asked."""

DEFAULT_FAILURE_RETRIES = 1
"""How often a failed execution index is re-run before its trial is dropped as failed, unless
the campaign's ``failures: {retries: N}`` option says otherwise."""
MAX_FAILURE_RETRIES = 10

CONFLICT_POLICIES: tuple[str, ...] = ("rerun", "drop", "keep_first")
DEFAULT_CONFLICT_POLICY = "rerun"
"""What a tuning campaign does with a trial one of whose executions got a second, different
result (``campaigns.options["conflicts"]``; ``Store.record_execution``):

- ``rerun`` (default): the trial is cancelled and its θ queued again as a new trial (fresh
  seeds); the server cannot tell which of two runs of one seed is wrong, and a re-run measures
  the θ again at the cost of one trial. A re-run that conflicts again, or a conflict after the
  campaign finished, drops the trial instead.
- ``drop``: the trial is dropped (kept and shown, never the best, told to the tuner as dropped).
- ``keep_first``: the first result stands; the conflict is only stored and shown."""


def conflict_policy(options: Mapping[str, Any] | None) -> str:
    """A campaign's conflict policy from its options (the default when none is stored: a
    campaign created before conflicts were kept)."""
    policy = (options or {}).get("conflicts", DEFAULT_CONFLICT_POLICY)
    return policy if policy in CONFLICT_POLICIES else DEFAULT_CONFLICT_POLICY


WILDCARD = "*"
"""A context list containing ``"*"`` means every context of that system."""


# -- errors ---------------------------------------------------------------------------------


class StoreError(Exception):
    """Base of the errors the store raises on purpose."""


class NotFound(StoreError, LookupError):
    """No campaign / trial / agent with that id."""


class UnknownJob(NotFound):
    """A report names a job id the server never handed out."""


class InvalidReport(StoreError, ValueError):
    """A report that cannot belong to its job: wrong trial, wrong agent, index out of range."""


class Conflict(StoreError):
    """The operation does not apply in the current state (e.g. cancelling a completed campaign)."""


# -- value objects --------------------------------------------------------------------------


@dataclass(frozen=True)
class NewCampaign:
    """What ``create_campaign`` needs; values are assumed validated (``service.engine``)."""

    name: str
    system: str
    context: str
    objective: str
    strategy: str
    budget: int
    executions_per_trial: int
    parallel_trials: int
    seed: int
    strategy_options: Mapping[str, Any] = field(default_factory=dict)
    #: ``baseline`` θ, ``warm_start`` θ list, ``warm_from`` campaign ids (``tuner.campaign``)
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CampaignRow:
    id: int
    name: str
    system: str
    context: str
    objective: str
    strategy: str
    strategy_options: dict[str, Any]
    budget: int
    executions_per_trial: int
    parallel_trials: int
    seed: int
    status: str
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None
    #: ``tuning`` or ``validation`` (module docstring)
    kind: str = "tuning"
    #: for a validation, the campaign whose best θ it re-runs
    parent_id: int | None = None
    #: baseline and warm start (``NewCampaign.options``)
    options: dict[str, Any] = field(default_factory=dict)
    #: why it completed before its budget (the stop rule), else None
    stop_reason: str | None = None

    @property
    def baseline(self) -> list[float] | None:
        """θ of the baseline trial (the robot's current parameters), if the campaign has one."""
        return self.options.get("baseline")

    @property
    def conflict_policy(self) -> str:
        """``rerun``, ``drop`` or ``keep_first`` (``DEFAULT_CONFLICT_POLICY``)."""
        return conflict_policy(self.options)

    @property
    def is_validation(self) -> bool:
        return self.kind == VALIDATION

    @property
    def failure_retries(self) -> int:
        """Re-runs of a failed execution index before the trial fails (the failure rule)."""
        return failure_retries(self.options)


def failure_retries(options: Mapping[str, Any] | None) -> int:
    """The failure rule of a campaign's ``options``: ``failures.retries``, else the default."""
    rule = (options or {}).get("failures") or {}
    return int(rule.get("retries", DEFAULT_FAILURE_RETRIES))


@dataclass(frozen=True)
class TrialCounts:
    """Trials of one campaign by state, and how many executions were recorded."""

    queued: int = 0
    leased: int = 0
    completed: int = 0
    cancelled: int = 0
    dropped: int = 0
    executions: int = 0
    #: completed trials dropped because an execution kept failing (counted in ``dropped`` too)
    failed: int = 0
    #: conflicting second results stored for the campaign's executions
    conflicts: int = 0

    @property
    def in_flight(self) -> int:
        """Trials asked for but not finished: queued + leased."""
        return self.queued + self.leased


@dataclass(frozen=True)
class TrialHistory:
    """What a fixed-executions campaign's strategy is told before an ask
    (``Store.trial_history``): the columns of its trials that a rebuild reads, nothing else.

    The engine reads this before every refill; the whole :class:`TrialRow` list (parameters,
    timestamps, execution and conflict counts) cost it four times as much per refill, and
    under load that read was over a third of the engine process's CPU.
    """

    #: completed trials in completion order: (θ in [-1, 1]^dim, trial means as
    #: ``TrialRow.metrics``, dropped)
    told: list[tuple[list[float], dict[str, float | None], bool]]
    #: θ of the trials queued or leased, in seq order
    pending: list[list[float]]
    #: ``proposal_ei`` of the completed, queued and leased trials that have one, in seq order
    #: (the stop rule's evidence)
    ei_trace: list[float]
    #: the campaign's highest trial seq (cancelled trials included), 0 before its first
    last_seq: int


@dataclass(frozen=True)
class TrialRow:
    id: int
    campaign_id: int
    seq: int
    theta: list[float]
    params: dict[str, Any]
    state: str
    objective_value: float | None
    #: trial means ``sse, ape, sol, aol, n_obs`` (None while unfinished or undefined)
    metrics: dict[str, float | None]
    dropped: bool
    executions_recorded: int
    created_at: datetime
    updated_at: datetime
    completed_at: datetime | None
    #: executions this trial runs (None: the campaign's ``executions_per_trial``)
    executions_target: int | None = None
    #: completed, awaiting the engine's decision on more executions (adaptive campaigns)
    racing: bool = False
    #: EI / |best| when this θ was proposed (campaigns with a stop rule), else None
    proposal_ei: float | None = None
    #: dropped because an execution index failed more often than the campaign's failure
    #: rule allows (then ``state`` is completed, ``dropped`` True and no metric is defined)
    failed: bool = False
    #: conflicting second results stored for this trial's executions (``ConflictRow``)
    conflicts: int = 0


@dataclass(frozen=True)
class ExecutionRow:
    """One reported execution. ``metrics`` maps every registered metric the agent reported
    (``perception.metrics.METRICS``) to its value, None where undefined (no ground truth)."""

    id: int
    trial_id: int
    index: int
    metrics: dict[str, float | None]
    agent: str
    job_id: str | None
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime

    # The core metrics by name, for readers that want one.
    @property
    def sse(self) -> float | None:
        return self.metrics.get("sse")

    @property
    def ape(self) -> float | None:
        return self.metrics.get("ape")

    @property
    def sol(self) -> float | None:
        return self.metrics.get("sol")

    @property
    def aol(self) -> float | None:
        return self.metrics.get("aol")

    @property
    def n_obs(self) -> int:
        return int(self.metrics.get("n_obs") or 0)


@dataclass(frozen=True)
class FailureRow:
    """One failed attempt of execution ``index`` of a trial, as its agent reported it:
    ``code`` (``robot_agent.contract.messages.FAILURE_CODES``), a one-line ``reason`` and the
    end of the program's output (``output_tail``). ``attempt`` counts this index's failures
    (1, 2, ...); ``job_id`` is the lease it was run under (one failure per job and index)."""

    id: int
    trial_id: int
    index: int
    attempt: int
    code: str
    reason: str
    output_tail: str
    agent: str
    job_id: str
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime


@dataclass(frozen=True)
class ConflictRow:
    """A second, different result for an execution already recorded: kept as data, never
    used in the trial's means. ``action`` is what the campaign's conflict policy did:
    ``kept`` (the first result stands), ``dropped`` (the trial was dropped) or ``rerun`` (the
    trial was cancelled and ``rerun_trial_id`` queued with its θ)."""

    id: int
    trial_id: int
    index: int
    metrics: dict[str, float | None]
    agent: str
    job_id: str | None
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime
    action: str
    rerun_trial_id: int | None = None


@dataclass(frozen=True)
class AgentRow:
    """A robot agent as stored. ``online``: its liveliness token was declared when a server
    last looked, ``presence_at`` when that was (None: never); ``last_seen``: its last pull.
    ``Engine.list_agents`` turns a stale ``online`` (a server that died) into False."""

    name: str
    capabilities: Capabilities
    online: bool
    first_seen: datetime
    last_seen: datetime
    presence_at: datetime | None = None

    @property
    def has_ground_truth(self) -> bool:
        return self.capabilities.has_ground_truth


@dataclass(frozen=True)
class Lease:
    """A job: ``executions`` of ``trial`` handed to ``agent`` until ``expires_at``."""

    job_id: str
    trial_id: int
    agent: str
    executions: list[int]
    expires_at: datetime
    active: bool
    created_at: datetime
    trial: TrialRow
    campaign: CampaignRow




@dataclass(frozen=True)
class CampaignSummary:
    """A campaign as a list shows it (``Store.campaign_page``): its row, trial counts and best
    trial; with ``overview=True`` also its latest validation, that validation's trials (one)
    and its executions by index."""

    campaign: CampaignRow
    counts: TrialCounts
    best: TrialRow | None
    validation: CampaignRow | None = None
    validation_trials: tuple[TrialRow, ...] = ()
    validation_executions: tuple[ExecutionRow, ...] = ()


@dataclass(frozen=True)
class CampaignPage:
    """One page of campaigns in id order (``Store.campaign_page``).

    ``more`` says whether campaigns follow the last item (ask again with ``after`` = its id);
    ``total`` counts every campaign of the kind asked for. ``newest`` (``overview=True``): the
    id of the newest campaign of that kind per ``(system, context, objective)``, for every
    system and context on the page (the overview's suggested comparisons).
    """

    items: list[CampaignSummary]
    total: int
    more: bool
    newest: dict[tuple[str, str, str], int] = field(default_factory=dict)
