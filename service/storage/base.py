"""Storage API of the service: campaigns, trials, executions, agents and leases.

Like Optuna's ``BaseStorage`` or Vizier's datastore, :class:`Store` is a small abstract contract
and :class:`SqlStore` its SQLAlchemy implementation (SQLite or PostgreSQL). Everything the
service knows lives here, so a new process on the same database resumes where the last stopped.

Life of a trial
---------------
::

    add_trials            take_lease                 record_execution (last missing index)
    ---------> queued ------------------> leased -----------------------------------> completed
                 ^                           |
                 +---------------------------+  expire_leases / release_agent
                      (only missing executions are leased again)

    cancel_campaign: queued/leased -> cancelled

Validations
-----------
A *validation* re-runs the best θ of a finished campaign ``M`` more times, on agents with
ground truth, to measure its SSE afresh. It is a campaign of its own (``kind = "validation"``,
``parent_id`` = the tuned campaign, objective ``sse``, strategy ``fixed``, budget 1,
``executions_per_trial = M``) created *with* its single trial in one transaction
(``create_validation``). Everything else is the ordinary machinery: the trial is leased only to
agents with ground truth (``take_lease``'s rule for ``sse`` campaigns), its reports are
idempotent, and it completes like any trial; it counts against no budget and never enters the
tuned campaign's history, because it belongs to another campaign.

A *lease* is one job handed to one agent: one trial and the execution indices that were missing
when it was taken, valid until ``expires_at``. A trial has at most one active lease. Reports
are idempotent on (trial, index): the first report of an index is ``"recorded"``, any later one
(a retry, or a late agent whose lease expired and whose index was re-run elsewhere) is
``"duplicate"`` and changes nothing, as long as it carries the same metrics; a *different*
second result is a ``"conflict"``: stored apart (``list_conflicts``), counted on the trial,
logged, and handled by the campaign's conflict policy (re-run the trial, drop it, or keep the
first result; ``records.DEFAULT_CONFLICT_POLICY``). A late report whose index is *still*
missing is accepted, whether or not its lease expired, so finished work is never thrown
away. When the last missing execution of a trial is recorded, the trial completes with its
trial means, in the same transaction; it is dropped when any execution had ``n_obs == 0``.

Atomicity
---------
- SQLite: every write transaction holds the process-wide lock of its database file and starts
  with ``BEGIN IMMEDIATE`` (``service.storage.tables``). ``take_lease`` additionally flips the
  trial with a conditional ``UPDATE ... WHERE state = 'queued'`` and checks the row count, so
  even a writer in another process cannot make two leases of one trial.
- PostgreSQL: ``take_lease`` picks the trial with ``SELECT ... FOR UPDATE OF trials SKIP LOCKED``
  so concurrent callers take different trials without waiting for each other. Other writers lock
  rows in a fixed order (campaign, then trial, then lease) to avoid deadlocks; a deadlock or
  serialisation failure that still happens is retried.

Failed executions
-----------------
An agent may report that an execution *failed* (its program exited non-zero, timed out, wrote
nothing usable, ...) instead of its metrics (``record_failure``). A failure is stored with its
code, reason and output tail in a table of its own, never as metrics. The campaign's rule
(``CampaignRow.failure_retries``, ``failures: {retries: N}``, default 1): the failed index is
re-run, with the same seed, under a later lease up to N times; when it fails once more, the
trial *fails*: it completes as a dropped trial with ``failed`` set and no metric, counts
against the budget like any finished trial, is never the best, and the tuner is told it as a
dropped trial (penalised, ``tuner.objectives.penalised_values``) so it proposes elsewhere.
Failure reports are idempotent on (job, index); one for an index already recorded with
metrics is a duplicate.

All ``now`` arguments are aware UTC datetimes and default to the current time; they exist so
tests can move the clock.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal

from robot_agent.contract.messages import Capabilities
from service.storage.records import (
    AgentRow,
    CampaignPage,
    CampaignRow,
    ConflictRow,
    ExecutionRow,
    FailureRow,
    Lease,
    NewCampaign,
    RecordResult,
    TrialCounts,
    TrialHistory,
    TrialRow,
)

if TYPE_CHECKING:
    from service.storage.credentials import CredentialStore

# -- the contract ---------------------------------------------------------------------------


class Store(ABC):
    """Persistent state of the service. Implementations must be safe to call from many threads.

    Lookups by id raise :class:`NotFound` for unknown ids. Timestamps are aware UTC datetimes.
    """

    #: the agents' credentials (``service.storage.credentials``; the SQL stores share one)
    credentials: CredentialStore

    # campaigns -----------------------------------------------------------------------------

    @abstractmethod
    def create_campaign(self, new: NewCampaign, *, now: datetime | None = None) -> CampaignRow:
        """Insert a campaign with status ``pending`` and no trials; returns it with its id."""

    @abstractmethod
    def get_campaign(self, campaign_id: int) -> CampaignRow:
        """The campaign, or NotFound."""

    @abstractmethod
    def list_campaigns(
        self,
        statuses: Iterable[str] | None = None,
        *,
        kind: str | None = None,
        parent_id: int | None = None,
    ) -> list[CampaignRow]:
        """Campaigns, oldest first; optionally only those with one of ``statuses``, of one
        ``kind`` (``tuning`` / ``validation``), or validations of ``parent_id``."""

    @abstractmethod
    def create_validation(
        self,
        parent_id: int,
        trial_id: int,
        executions: int,
        seed: int,
        *,
        now: datetime | None = None,
    ) -> tuple[CampaignRow, bool]:
        """A validation of trial ``trial_id`` of campaign ``parent_id``: ``executions`` fresh
        executions of its θ (module docstring). Returns ``(campaign, created)``.

        Idempotent: if a validation of the same trial with the same number of executions
        exists and was neither cancelled nor failed, it is returned with ``created=False``.
        NotFound for an unknown campaign or a trial of another campaign; Conflict when the
        parent is itself a validation or the trial is not completed.
        """

    @abstractmethod
    def set_campaign_status(
        self,
        campaign_id: int,
        status: str,
        *,
        error: str | None = None,
        expect: Iterable[str] | None = None,
        now: datetime | None = None,
        stop_reason: str | None = None,
    ) -> bool:
        """Set ``status`` (and ``error``) if the current status is in ``expect`` (any if None).
        ``stop_reason``: why a campaign completes before its budget (kept once set).

        Returns whether it changed. Terminal statuses also set ``finished_at``.
        """

    @abstractmethod
    def cancel_campaign(self, campaign_id: int, *, now: datetime | None = None) -> CampaignRow:
        """Cancel: status ``cancelled``, queued/leased trials ``cancelled``, leases ended.

        Idempotent on a cancelled campaign; Conflict on a completed or failed one.
        Executions reported later for its trials are still stored, but complete nothing.
        """

    @abstractmethod
    def campaign_page(
        self,
        limit: int,
        *,
        after: int | None = None,
        newest_first: bool = False,
        kind: str = "tuning",
        overview: bool = False,
    ) -> CampaignPage:
        """Up to ``limit`` campaigns of ``kind`` with their trial counts and best trial (as
        ``trial_counts`` and ``best_trial`` give them), by id: ascending, or descending with
        ``newest_first``; ``after`` is the last id of the previous page (keyset paging: a
        campaign created meanwhile never shifts a page). ``overview=True`` adds each one's
        latest validation with its trial and executions, and ``CampaignPage.newest``.

        The number of statements is fixed: it grows neither with the page nor with the
        campaigns stored (the index page polls this).
        """

    @abstractmethod
    def trial_counts(self, campaign_ids: Iterable[int] | None = None, *,
                     executions: bool = True) -> dict[int, TrialCounts]:
        """Trial counts per campaign (every requested id present, zeros if it has none).

        ``executions=False`` counts the trials' states only, leaving ``executions`` and
        ``conflicts`` at 0: the engine's step reads nothing else, and counting every
        recorded execution of the active campaigns on every step grew with the campaigns."""

    # trials --------------------------------------------------------------------------------

    @abstractmethod
    def add_trials(
        self,
        campaign_id: int,
        proposals: Sequence[tuple[Sequence[float], Mapping[str, Any]]],
        *,
        now: datetime | None = None,
        expect_last_seq: int | None = None,
        executions: int | None = None,
        ei: Sequence[float | None] | None = None,
    ) -> list[TrialRow]:
        """Queue one trial per ``(theta, params)``, with the next seq numbers.

        Atomically with the campaign's state, under its row lock (so several server processes
        on one database agree): nothing is added unless it is pending or running; never more
        than ``budget`` non-cancelled trials nor more than ``parallel_trials`` queued or leased
        ones exist (extra proposals are dropped); a proposal whose θ equals a queued or leased
        trial's, or an earlier proposal's, is dropped. With ``expect_last_seq`` (the highest
        seq the proposer saw), nothing is added if another proposer added trials since: its
        proposals were made without knowing them. A pending campaign becomes running. Returns
        the trials added.

        ``executions`` (adaptive campaigns): each trial's first executions; the trial is then
        *racing* once completed, until ``extend_trial`` gives it more or declares it final.
        ``ei``: each proposal's expected improvement (the stop rule's evidence), stored with it.
        """

    @abstractmethod
    def extend_trial(self, trial_id: int, executions: int | None, *,
                     now: datetime | None = None) -> TrialRow:
        """Decide a racing trial: ``executions`` above its recorded count re-queues it for the
        missing indices (same seeds: ``job_seed``); None makes it final. A trial that is not
        racing (or not completed) is returned unchanged, so a repeated decision is harmless.
        InvalidReport for an ``executions`` not above the recorded count."""

    @abstractmethod
    def get_trial(self, trial_id: int) -> TrialRow:
        """The trial, or NotFound."""

    @abstractmethod
    def list_trials(
        self,
        campaign_id: int,
        *,
        states: Iterable[str] | None = None,
        order: Literal["seq", "completion"] = "seq",
        offset: int = 0,
        limit: int | None = None,
        after_seq: int | None = None,
    ) -> list[TrialRow]:
        """Trials of a campaign (NotFound if it does not exist), by seq or completion order;
        ``after_seq``: only those with a higher seq (keyset paging, with ``order="seq"``)."""

    @abstractmethod
    def trial_history(self, campaign_id: int) -> TrialHistory:
        """What a rebuild of the campaign's strategy reads, in one read (NotFound if the
        campaign does not exist): the same trials, order and values as ``list_trials(
        campaign_id, order="completion")``, without the columns a rebuild never reads."""

    @abstractmethod
    def best_trial(self, campaign_id: int) -> TrialRow | None:
        """Best completed, non-dropped trial with a valid objective value, or None.

        Best means lowest (ape, sse) or highest (sol, aol) ``objective_value``; ties go to the
        one completed first, as ``tuner.campaign.Campaign.best`` does.
        """

    @abstractmethod
    def list_executions(self, trial_id: int) -> list[ExecutionRow]:
        """Executions of a trial by index (NotFound if the trial does not exist)."""

    @abstractmethod
    def list_conflicts(self, trial_id: int) -> list[ConflictRow]:
        """Conflicting second results of a trial's executions, by index then arrival
        (NotFound if the trial does not exist)."""

    @abstractmethod
    def list_campaign_executions(self, campaign_id: int) -> list[ExecutionRow]:
        """Every execution of every trial of a campaign, by trial id then index, in one go
        (NotFound if the campaign does not exist)."""

    # agents --------------------------------------------------------------------------------

    @abstractmethod
    def upsert_agent(
        self, name: str, capabilities: Capabilities, *, now: datetime | None = None,
        online: bool | None = True,
    ) -> AgentRow:
        """Create or update an agent: capabilities, ``last_seen=now`` and, unless ``online`` is
        None (a request, which proves no liveliness), ``online`` with ``presence_at=now``.
        A new row without ``online`` is offline."""

    @abstractmethod
    def set_agents_present(self, names: Iterable[str], *, now: datetime | None = None) -> int:
        """Liveliness confirmed: these (stored) agents are online, ``presence_at=now``;
        ``last_seen`` unchanged. Returns rows updated."""

    @abstractmethod
    def set_agent_absent(self, name: str) -> bool:
        """Its liveliness token went: offline, ``presence_at`` None, ``last_seen`` unchanged."""

    @abstractmethod
    def set_agent_offline(self, name: str, *, now: datetime | None = None) -> bool:
        """Mark an agent offline; False if unknown."""

    @abstractmethod
    def list_agents(self) -> list[AgentRow]:
        """All agents ever seen, by name."""

    # leases and reports --------------------------------------------------------------------

    @abstractmethod
    def take_lease(
        self,
        agent_name: str,
        capabilities: Capabilities,
        *,
        lease_seconds: float = 30.0,
        now: datetime | None = None,
    ) -> Lease | None:
        """Atomically lease the oldest queued trial of a running campaign the agent can run.

        Matching: the campaign's system is in ``capabilities.systems``, its context in
        ``capabilities.contexts[system]`` (or that list holds ``"*"``), and an ``sse`` campaign
        needs ``has_ground_truth``. The lease covers the trial's executions still missing and
        the trial becomes ``leased``. No two concurrent callers (threads or processes) ever get
        the same trial. Returns None when nothing matches.
        """

    @abstractmethod
    def get_lease(self, job_id: str) -> Lease:
        """The lease of a job id (active or not), or UnknownJob."""

    @abstractmethod
    def record_execution(
        self,
        job_id: str,
        trial_id: int,
        index: int,
        metrics: Mapping[str, float | None],
        agent: str,
        started_at: datetime | None = None,
        finished_at: datetime | None = None,
        *,
        now: datetime | None = None,
        extend_lease_seconds: float | None = None,
    ) -> RecordResult:
        """Store one execution's metrics; idempotent on (trial, index).

        ``metrics`` has ``ape, sol, aol, n_obs`` and optionally ``sse``; NaN/inf/None are stored
        as None (undefined). Raises UnknownJob for an unknown ``job_id``, InvalidReport when the
        job is not for ``trial_id``, was leased to another agent, or does not cover ``index``.
        Returns ``"duplicate"`` (nothing changes) if the index is already recorded with the
        same metrics (``sql.same_result``), ``"conflict"`` if it is recorded with different
        ones (the second result is stored as a :class:`ConflictRow`, never in the means, and
        the campaign's conflict policy applied: ``records.DEFAULT_CONFLICT_POLICY``), else
        ``"recorded"``. A report is accepted after its lease expired if the index is still
        missing. Recording the last missing index completes the trial (means, dropped,
        objective value) and ends its leases; an active lease whose indices are all in
        (recorded, or failed under it) ends too, and its trial, if still missing executions, is
        queued again. With ``extend_lease_seconds``, a still-active lease is extended to at
        least ``now + extend_lease_seconds`` (a report is a heartbeat).
        """

    @abstractmethod
    def record_failure(
        self,
        job_id: str,
        trial_id: int,
        index: int,
        code: str,
        reason: str,
        output_tail: str,
        agent: str,
        started_at: datetime | None = None,
        finished_at: datetime | None = None,
        *,
        now: datetime | None = None,
        extend_lease_seconds: float | None = None,
    ) -> RecordResult:
        """Store one failed attempt of execution ``index`` (module docstring, "Failed
        executions"); the same checks and errors as :meth:`record_execution`.

        ``"duplicate"`` (nothing changes) when the index is already recorded with metrics, or
        this job already reported its failure; else ``"recorded"``. The index's attempts so far
        (this one included) above the campaign's ``failure_retries`` fail the trial (completed,
        dropped, ``failed``, no metric defined, leases ended); otherwise the failed index stays
        missing and is re-run under a later lease: the lease ends once each of its indices is
        recorded or failed under it, and its trial is queued again.
        """

    @abstractmethod
    def renew_lease(self, job_id: str, agent: str, *, lease_seconds: float,
                    now: datetime | None = None) -> tuple[bool, datetime]:
        """The agent still runs job ``job_id``: extend its lease, if still active, to at least
        ``now + lease_seconds``. Returns ``(active, expires_at)``. UnknownJob for an unknown
        job, InvalidReport when it was leased to another agent."""

    @abstractmethod
    def list_failures(self, trial_id: int) -> list[FailureRow]:
        """Failed attempts of a trial's executions by index, then in the order they came
        (NotFound if the trial does not exist)."""

    @abstractmethod
    def list_campaign_failures(self, campaign_id: int) -> list[FailureRow]:
        """Every failed attempt of a campaign, by trial id, index, order (NotFound if the
        campaign does not exist)."""

    @abstractmethod
    def expire_leases(self, now: datetime | None = None) -> int:
        """End active leases with ``expires_at <= now``; their trials go back to ``queued``
        (unless completed or cancelled meanwhile). Returns how many leases ended."""

    @abstractmethod
    def release_agent(self, name: str, *, now: datetime | None = None) -> int:
        """End the agent's active leases as ``expire_leases`` would (the agent is gone)."""

    @abstractmethod
    def lease_endings(self, campaign_id: int) -> dict[int, dict[str, int]]:
        """Per trial id of the campaign, how many of its leases ended other than by being
        done: ``{"expired": n, "released": n, "superseded": n}`` (only trials with any);
        NotFound for an unknown campaign."""
    # group commit --------------------------------------------------------------------------

    def batch(self) -> AbstractContextManager[None]:
        """Group commit: the writes this thread makes inside the block commit together when it
        exits normally, each as if it had been its own transaction (a write that raises
        leaves the others intact), and none of them if it raises. Nothing they did may be
        acknowledged before the block has exited. This default commits each write on its
        own; implementations may raise a subclass of Exception at exit when the batch had
        to be rolled back, and the caller then runs the writes again one by one."""
        return nullcontext()

    # housekeeping --------------------------------------------------------------------------

    @abstractmethod
    def ping(self) -> None:
        """Raise if the storage backend is unreachable."""

    @abstractmethod
    def close(self) -> None:
        """Release connections."""


