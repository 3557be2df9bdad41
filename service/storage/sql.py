"""The SQL implementation of :class:`~service.storage.base.Store` (SQLAlchemy: SQLite or
PostgreSQL); the atomicity rules are in ``service.storage.base``'s docstring."""

from __future__ import annotations

import logging
import math
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, replace
from datetime import datetime, timedelta
from functools import lru_cache
from typing import Any, Literal, TypeVar

import numpy as np
from sqlalchemy import (
    Connection,
    bindparam,
    case,
    func,
    insert,
    literal,
    select,
    union_all,
    update,
)
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from perception.metrics import (
    METRIC_NAMES,
    METRICS,
    ExecutionMetrics,
    aggregate,
    aggregate_optional,
)
from robot_agent.contract.messages import DEFAULT_FILTER, Capabilities
from service.storage.base import Store
from service.storage.credentials import CredentialStore
from service.storage.records import (
    ACTIVE_STATUSES,
    CAMPAIGN_STATUSES,
    FIXED_STRATEGY,
    TERMINAL_STATUSES,
    TUNING,
    VALIDATION,
    AgentRow,
    CampaignPage,
    CampaignRow,
    CampaignSummary,
    Conflict,
    ConflictRow,
    ExecutionRow,
    FailureRow,
    InvalidReport,
    Lease,
    NewCampaign,
    NotFound,
    RecordResult,
    TrialCounts,
    TrialHistory,
    TrialRow,
    UnknownJob,
    conflict_policy,
    failure_retries,
)
from service.storage.schema import create_schema
from service.storage.tables import (
    AgentModel,
    CampaignModel,
    ConflictModel,
    Database,
    ExecutionFailureModel,
    ExecutionModel,
    LeaseModel,
    TrialModel,
    utcnow,
)
from tuner import objectives

log = logging.getLogger(__name__)

T = TypeVar("T")


# -- the hot paths' statements ------------------------------------------------------------------
# Built once: constructing a statement costs more Python than SQLAlchemy's cached compile of
# it, and the lease and report paths run hundreds of times a second. Parameters are bound.

_TRIALS = TrialModel.__table__
_EXECUTIONS = ExecutionModel.__table__
_LEASES = LeaseModel.__table__
_CAMPAIGNS = CampaignModel.__table__

_RUNNING = select(
    CampaignModel.id, CampaignModel.system, CampaignModel.context, CampaignModel.objective,
    CampaignModel.options,
).where(CampaignModel.status == "running")

_N_RECORDED = (
    select(func.count()).select_from(_EXECUTIONS)
    .where(_EXECUTIONS.c.trial_id == TrialModel.id)
    .correlate(TrialModel)
    .scalar_subquery()
)
"""Executions recorded for the outer query's trial (0 for nearly every queued trial)."""


def _pick_statement(postgresql: bool) -> Any:
    pick = (
        select(TrialModel, CampaignModel, _N_RECORDED.label("n_recorded"))
        .join(CampaignModel, CampaignModel.id == TrialModel.campaign_id)
        .where(TrialModel.state == "queued", CampaignModel.status == "running",
               TrialModel.campaign_id.in_(bindparam("eligible", expanding=True)))
        .order_by(TrialModel.id)
        .limit(1)
    )
    if postgresql:
        # Concurrent callers skip rows another transaction holds instead of queueing behind
        # it; the WHERE is re-checked on the locked row, so a just-leased trial never comes
        # back. SQLite ignores FOR UPDATE: there the write lock serialises callers.
        pick = pick.with_for_update(of=TrialModel, skip_locked=True)
    return pick


_PICK = {False: _pick_statement(False), True: _pick_statement(True)}

_RECORDED_INDICES = select(_EXECUTIONS.c.exec_index).where(
    _EXECUTIONS.c.trial_id == bindparam("trial_id")
)

_FLIP_TO_LEASED = (
    update(_TRIALS)
    .where(_TRIALS.c.id == bindparam("b_trial_id"), _TRIALS.c.state == "queued")
    .values(state="leased", updated_at=bindparam("b_now"))
)

_CONFLICTS = ConflictModel.__table__

_N_CONFLICTS = (
    select(func.count()).select_from(_CONFLICTS)
    .where(_CONFLICTS.c.trial_id == TrialModel.id)
    .correlate(TrialModel)
    .scalar_subquery()
)
"""Conflicting results stored for the outer query's trial."""

_LOCK_FOR_REFILL = (
    select(_CAMPAIGNS.c.status, _CAMPAIGNS.c.budget, _CAMPAIGNS.c.parallel_trials,
           _CAMPAIGNS.c.options)
    .where(_CAMPAIGNS.c.id == bindparam("b_campaign"))
    .with_for_update()
)
"""add_trials: the campaign's row, locked (serialises refills with cancel_campaign and with
another server's refills), as the four columns a refill checks."""

_START_CAMPAIGN = (
    update(_CAMPAIGNS)
    .where(_CAMPAIGNS.c.id == bindparam("b_campaign"), _CAMPAIGNS.c.status == "pending")
    .values(status="running", updated_at=bindparam("b_now"))
)

_TRIAL_TALLY = select(
    func.coalesce(func.sum(case((TrialModel.state != "cancelled", 1), else_=0)), 0),
    func.coalesce(func.sum(case((TrialModel.state.in_(("queued", "leased")), 1), else_=0)), 0),
    func.coalesce(func.max(TrialModel.seq), 0),
).where(TrialModel.campaign_id == bindparam("b_campaign"))
"""add_trials' check of a campaign: trials used (not cancelled), in flight, and its last seq."""

_IN_FLIGHT_THETAS = select(TrialModel.theta).where(
    TrialModel.campaign_id == bindparam("b_campaign"),
    TrialModel.state.in_(("queued", "leased")),
)

_HELD_LEASES = (
    select(LeaseModel.id, LeaseModel.trial_id)
    .where(LeaseModel.active.is_(True), LeaseModel.agent == bindparam("b_agent"))
    .order_by(LeaseModel.created_at.desc(), LeaseModel.id)
)
"""take_lease: the active leases of the pulling agent, newest first."""

_TRIAL_HISTORY = (
    select(TrialModel.seq, TrialModel.state, TrialModel.theta, TrialModel.metrics,
           TrialModel.dropped, TrialModel.proposal_ei)
    .where(TrialModel.campaign_id == bindparam("b_campaign"))
    # list_trials' completion order: completed trials by completion, then the rest by id
    .order_by(TrialModel.completed_at.is_(None), TrialModel.completed_at, TrialModel.id)
)
"""``Store.trial_history``'s one read: the six columns a strategy rebuild uses."""

# trial_counts' three counts, built once (``ids``: the campaigns, an expanding IN list)
_COUNT_BY_STATE = (
    select(TrialModel.campaign_id, TrialModel.state, func.count(),
           func.sum(case((TrialModel.dropped.is_(True), 1), else_=0)),
           func.sum(case((TrialModel.failed.is_(True), 1), else_=0)))
    .where(TrialModel.campaign_id.in_(bindparam("ids", expanding=True)))
    .group_by(TrialModel.campaign_id, TrialModel.state)
)
_COUNT_EXECUTIONS = (
    select(TrialModel.campaign_id, func.count(ExecutionModel.id))
    .join(ExecutionModel, ExecutionModel.trial_id == TrialModel.id)
    .where(TrialModel.campaign_id.in_(bindparam("ids", expanding=True)))
    .group_by(TrialModel.campaign_id)
)
_COUNT_CONFLICTS = (
    select(TrialModel.campaign_id, func.count(_CONFLICTS.c.id))
    .join(_CONFLICTS, _CONFLICTS.c.trial_id == TrialModel.id)
    .where(TrialModel.campaign_id.in_(bindparam("ids", expanding=True)))
    .group_by(TrialModel.campaign_id)
)

_STORED_EXECUTION = select(_EXECUTIONS.c.metrics, _EXECUTIONS.c.agent).where(
    _EXECUTIONS.c.trial_id == bindparam("trial_id"), _EXECUTIONS.c.exec_index == bindparam("index")
)

_INSERT_LEASE = insert(_LEASES)
_INSERT_TRIALS = insert(_TRIALS).returning(*_TRIALS.c, sort_by_parameter_order=True)
_INSERT_EXECUTION = insert(_EXECUTIONS)

# The report's one read: its trial (locked: lock order campaign -> trial -> lease), the
# trial's campaign and the job's lease, whatever trial that lease is for (checked after).
# Plain columns, not ORM entities: building three entities was a tenth of a busy dispatcher's
# CPU, and the hot path only reads them (the rare conflict loads the entities it changes).
_REPORT_LOCK = (
    select(_TRIALS.c.state, _TRIALS.c.dropped, _TRIALS.c.executions_target,
           _TRIALS.c.campaign_id, _CAMPAIGNS.c.executions_per_trial, _CAMPAIGNS.c.objective,
           _CAMPAIGNS.c.options, _LEASES.c.id, _LEASES.c.trial_id, _LEASES.c.agent,
           _LEASES.c.executions, _LEASES.c.failed, _LEASES.c.active, _LEASES.c.expires_at)
    .join(_CAMPAIGNS, _CAMPAIGNS.c.id == _TRIALS.c.campaign_id)
    .outerjoin(_LEASES, _LEASES.c.id == bindparam("job_id"))
    .where(_TRIALS.c.id == bindparam("trial_id"))
    .with_for_update(of=_TRIALS)
)


@dataclass(frozen=True, slots=True)
class _LeaseView:
    """What a report reads of its job's lease (the attributes ``LeaseModel`` has too)."""

    id: str
    trial_id: int
    agent: str
    executions: tuple[int, ...]
    failed: tuple[int, ...]
    active: bool
    expires_at: datetime


@dataclass(frozen=True, slots=True)
class _ReportTarget:
    """The trial a report is for (locked), its campaign's fields a report needs, the lease."""

    trial_id: int
    state: str
    dropped: bool
    campaign_id: int
    objective: str
    options: Mapping[str, Any]
    n_exec: int  # executions the trial runs (_target)
    lease: _LeaseView

_END_LEASE_DONE = (
    update(_LEASES)
    .where(_LEASES.c.id == bindparam("b_job_id"))
    .values(active=False, ended_at=bindparam("b_now"), end_reason="done")
)

_SET_LEASE_FAILED = (
    update(_LEASES)
    .where(_LEASES.c.id == bindparam("b_job_id"))
    .values(failed=bindparam("b_failed"))
)

_EXTEND_LEASE = (
    update(_LEASES)
    .where(_LEASES.c.id == bindparam("b_job_id"))
    .values(expires_at=bindparam("b_expires_at"))
)

_TRIAL_EXECUTION_METRICS = (
    select(_EXECUTIONS.c.metrics)
    .where(_EXECUTIONS.c.trial_id == bindparam("trial_id"))
    .order_by(_EXECUTIONS.c.exec_index)
)

_COMPLETE_TRIAL = (
    update(_TRIALS)
    .where(_TRIALS.c.id == bindparam("b_trial_id"))
    .values(metrics=bindparam("b_metrics"), objective_value=bindparam("b_objective_value"),
            dropped=bindparam("b_dropped"), state="completed", completed_at=bindparam("b_now"),
            updated_at=bindparam("b_now"))
)

_FAILURES = ExecutionFailureModel.__table__
_INSERT_FAILURE = insert(_FAILURES)

_REQUEUE_LEASED = (
    update(_TRIALS)
    .where(_TRIALS.c.id == bindparam("b_trial_id"), _TRIALS.c.state == "leased")
    .values(state="queued", updated_at=bindparam("b_now"))
)

_END_TRIAL_LEASES = (
    update(_LEASES)
    .where(_LEASES.c.trial_id == bindparam("b_trial_id"), _LEASES.c.active.is_(True))
    .values(active=False, ended_at=bindparam("b_now"), end_reason="completed")
)


#: Which trials can be a campaign's best (``Store.best_trial``)...
_BEST_CANDIDATE = (TrialModel.state == "completed", TrialModel.dropped.is_(False),
                   TrialModel.objective_value.is_not(None))


def _best_order() -> tuple[Any, ...]:
    """... and their order, best first (the statement joins the trial's campaign). One order
    whatever the objective: the key flips sign for maximised ones; ties go to the trial
    completed first."""
    value = TrialModel.objective_value
    maximised = [o.value for o in objectives.Objective if o.maximise]
    key = case((CampaignModel.objective.in_(maximised), -value), else_=value)
    return key, TrialModel.completed_at, TrialModel.id


def _best_of_many() -> Any:
    """The best trial of each campaign in ``ids``: candidates ranked per campaign on narrow
    rows (id and rank), then only the winners read in full."""
    ranked = (
        select(TrialModel.id.label("trial_id"), CampaignModel.executions_per_trial,
               func.row_number().over(partition_by=TrialModel.campaign_id,
                                      order_by=_best_order()).label("rank"))
        .join(CampaignModel, CampaignModel.id == TrialModel.campaign_id)
        .where(TrialModel.campaign_id.in_(bindparam("ids", expanding=True)), *_BEST_CANDIDATE)
        .subquery()
    )
    return (select(_TRIALS, ranked.c.executions_per_trial)
            .join(ranked, ranked.c.trial_id == _TRIALS.c.id).where(ranked.c.rank == 1))


_BEST_OF_MANY = _best_of_many()


@lru_cache(maxsize=64)
def _newest_statement(n: int) -> Any:
    """``n`` lookups of the newest campaign id of a kind, system, context and objective, each
    an index seek (``ix_campaigns_kind_target``), in one statement: a GROUP BY would read every
    campaign of the page's systems. Row ``(k, id)`` answers lookup ``k`` (id NULL: none)."""
    c = CampaignModel.__table__.c
    return union_all(*(
        select(literal(k).label("k"), func.max(c.id).label("id"))
        .where(c.kind == bindparam("kind"), c.system == bindparam(f"s{k}"),
               c.context == bindparam(f"c{k}"), c.objective == bindparam(f"o{k}"))
        for k in range(n)
    ))


# -- SQL implementation ---------------------------------------------------------------------


def _finite_or_none(value: Any) -> float | None:
    """A metric as stored: finite float, or None for missing/NaN/inf (undefined)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _needs_ground_truth(objective: str) -> bool:
    return objectives.parse_objective(objective).needs_ground_truth


def _is_duplicate_execution(exc: IntegrityError) -> bool:
    msg = str(exc.orig)
    # PostgreSQL names the constraint; SQLite names the columns.
    return "uq_execution_trial_index" in msg or "executions.trial_id, executions.exec_index" in msg


def _campaign_row(m: CampaignModel) -> CampaignRow:
    return CampaignRow(
        id=m.id, name=m.name, system=m.system, context=m.context, objective=m.objective,
        strategy=m.strategy, strategy_options=dict(m.strategy_options or {}), budget=m.budget,
        executions_per_trial=m.executions_per_trial, parallel_trials=m.parallel_trials,
        seed=int(m.seed), status=m.status, error=m.error, created_at=m.created_at,
        updated_at=m.updated_at, finished_at=m.finished_at, kind=m.kind or TUNING,
        parent_id=m.parent_id, options=dict(m.options or {}), stop_reason=m.stop_reason,
    )


def _core(s: Session) -> Connection:
    """The connection of session ``s``'s transaction, for the hot paths' Core statements.

    ``Connection.execute`` skips the ORM's handling of a statement that loads no entities:
    about 50 µs a statement here (136 -> 82 µs), and a report runs five, a pull six. Pending
    ORM changes are flushed first, as ``Session.execute`` would before it runs anything.
    """
    s.flush()
    return s.connection()


def _trial_row(m: TrialModel | Any, executions_recorded: int, conflicts: int = 0) -> TrialRow:
    """From an ORM object or a Core row of the trials table (same attribute names)."""
    return TrialRow(
        id=m.id, campaign_id=m.campaign_id, seq=m.seq, theta=[float(x) for x in m.theta],
        params=dict(m.params), state=m.state, objective_value=m.objective_value,
        metrics=_trial_metrics(m.metrics),
        dropped=bool(m.dropped), executions_recorded=int(executions_recorded),
        created_at=m.created_at, updated_at=m.updated_at, completed_at=m.completed_at,
        executions_target=m.executions_target, racing=bool(m.racing),
        proposal_ei=m.proposal_ei, failed=bool(m.failed), conflicts=int(conflicts or 0),
    )


#: Conflicting results stored per execution: more say nothing new, and an agent that keeps
#: sending different results must not grow the table without bound (later ones are only acked).
MAX_CONFLICTS_PER_EXECUTION = 8

#: Relative tolerance under which two reports of one execution are the same result (a retry,
#: or a deterministic re-run of the same seed): JSON carries doubles exactly, this only
#: absorbs another encoder's last-digit rounding.
SAME_RESULT_RTOL = 1e-9


def same_result(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether two stored metric maps (``_values``) report the same execution result: every
    metric either undefined in both or equal within ``SAME_RESULT_RTOL``."""
    for name in set(a) | set(b):
        x, y = a.get(name), b.get(name)
        if x is None or y is None:
            if x is not y:
                return False
        elif not math.isclose(float(x), float(y), rel_tol=SAME_RESULT_RTOL, abs_tol=0.0):
            return False
    return True


def _conflict_row(r: Any) -> ConflictRow:
    return ConflictRow(
        id=r.id, trial_id=r.trial_id, index=r.exec_index, metrics=dict(r.metrics or {}),
        agent=r.agent, job_id=r.job_id, started_at=r.started_at, finished_at=r.finished_at,
        recorded_at=r.recorded_at, action=r.action, rerun_trial_id=r.rerun_trial_id,
    )


def _target(trial: TrialModel, campaign: CampaignModel) -> int:
    """Executions ``trial`` runs: its own target, else the campaign's."""
    return _target_of(trial.executions_target, campaign.executions_per_trial)


def _target_of(trial_target: int | None, campaign_target: int) -> int:
    """``_target`` on the two columns."""
    return int(trial_target or campaign_target)


def _execution_row(m: ExecutionModel) -> ExecutionRow:
    return ExecutionRow(
        id=m.id, trial_id=m.trial_id, index=m.index, metrics=dict(m.metrics or {}),
        agent=m.agent, job_id=m.job_id, started_at=m.started_at,
        finished_at=m.finished_at, recorded_at=m.recorded_at,
    )


def _failure_rows(rows: Iterable[Any]) -> list[FailureRow]:
    """Failure rows (Core rows ordered by trial, index, id), numbered per (trial, index)."""
    out: list[FailureRow] = []
    seen: dict[tuple[int, int], int] = {}
    for r in rows:
        key = (r.trial_id, r.exec_index)
        seen[key] = seen.get(key, 0) + 1
        out.append(FailureRow(
            id=r.id, trial_id=r.trial_id, index=r.exec_index, attempt=seen[key], code=r.code,
            reason=r.reason, output_tail=r.output_tail or "", agent=r.agent, job_id=r.job_id,
            started_at=r.started_at, finished_at=r.finished_at, recorded_at=r.recorded_at))
    return out


def _agent_row(m: AgentModel) -> AgentRow:
    data = dict(m.capabilities or {})
    caps = Capabilities.model_construct(
        systems=list(data.get("systems", [])), contexts=dict(data.get("contexts", {})),
        has_ground_truth=bool(m.has_ground_truth), max_leases=int(data.get("max_leases", 1)),
        filters=list(data.get("filters", [DEFAULT_FILTER])),
    )
    return AgentRow(name=m.name, capabilities=caps, online=bool(m.online),
                    first_seen=m.first_seen, last_seen=m.last_seen, presence_at=m.presence_at)


def _trial_metrics(stored: Mapping[str, Any] | None) -> dict[str, float | None]:
    """A trial's metrics as rows carry them: every core metric's key (None until completed),
    plus any other metric that was aggregated."""
    out: dict[str, float | None] = {name: None for name in METRIC_NAMES}
    out.update(stored or {})
    return out


def _values(metrics: Mapping[str, Any]) -> dict[str, float | None]:
    """The registered metrics of a report as stored: finite floats or None, ``n_obs`` an int.

    Core metrics are always present (None where undefined); optional ones only when sent.
    Names the registry does not know are not stored.
    """
    values = {name: _finite_or_none(metrics.get(name))
              for name, spec in METRICS.items() if spec.core or name in metrics}
    n_obs = values["n_obs"]
    if n_obs is None or n_obs < 0 or n_obs != int(n_obs):
        raise InvalidReport(f"n_obs must be a non-negative integer, got {metrics.get('n_obs')!r}")
    values["n_obs"] = int(n_obs)
    return values


@dataclass(frozen=True)
class _Metrics:
    """An execution as ``trial_means`` reads it: its metrics only."""

    metrics: Mapping[str, Any] | None


def trial_means(
    executions: Sequence[ExecutionRow | ExecutionModel | _Metrics],
) -> tuple[dict[str, float | None], bool]:
    """Trial means and ``dropped`` of a complete set of executions.

    Uses ``perception.metrics.aggregate`` so the service scores a trial exactly as a study
    does: plain means (an undefined metric in any execution makes its mean undefined), AOL
    undefined and the trial dropped when any execution had no observation. The registered
    optional metrics (consistency diagnostics) are pooled by
    ``perception.metrics.aggregate_optional``, as a study pools them.
    """
    reported = [dict(e.metrics or {}) for e in executions]
    arrays = {
        name: np.array([[np.nan if (v := r.get(name)) is None else float(v) for r in reported]])
        for name in METRIC_NAMES
    }
    agg = aggregate(ExecutionMetrics(**arrays))
    means = {name: _finite_or_none(getattr(agg, name)[0]) for name in METRIC_NAMES}
    means.update(aggregate_optional(reported))
    return means, bool(agg.dropped[0])


#: How a lease can end without its work being done (``leases.end_reason``), as counted by
#: ``lease_endings``: its agent went quiet, its token went, or it pulled again.
LEASE_LOSSES = ("expired", "released", "superseded")


class SqlStore(Store):
    """:class:`Store` on SQLAlchemy: ``sqlite:///file.db`` or ``postgresql+psycopg://...``.

    Creates the schema on construction (``create_all``; existing tables are left alone).
    """

    #: retries of a transaction that PostgreSQL aborted for a deadlock / serialisation failure
    MAX_RETRIES = 5

    def __init__(self, url: str, *, busy_timeout_ms: int = 30_000, echo: bool = False) -> None:
        self.db = Database(url, busy_timeout_ms=busy_timeout_ms, echo=echo)
        create_schema(self.db)
        #: the agent credentials (their own table and module)
        self.credentials = CredentialStore(self.db)
        self._pg = self.db.dialect == "postgresql"

    def __repr__(self) -> str:
        return f"SqlStore({self.db.url.render_as_string(hide_password=True)!r})"

    # -- plumbing ---------------------------------------------------------------------------

    def _retry(self, fn: Callable[[], T]) -> T:
        if self.db.in_batch:
            # A write of a group commit: a database error aborts the batch (Database.batch),
            # whose caller runs every write again on its own, with these retries.
            return fn()
        for attempt in range(self.MAX_RETRIES):
            try:
                return fn()
            except OperationalError as exc:
                if attempt + 1 == self.MAX_RETRIES or not self._retryable(exc):
                    raise
                log.info("retrying transaction after %s", type(exc.orig).__name__)
                time.sleep(0.01 * 2**attempt)
        raise AssertionError("unreachable")

    @staticmethod
    def _retryable(exc: OperationalError) -> bool:
        sqlstate = getattr(exc.orig, "sqlstate", None)
        # 40P01 deadlock_detected, 40001 serialization_failure; SQLite: another process held
        # the write slot longer than busy_timeout.
        return sqlstate in ("40P01", "40001") or "database is locked" in str(exc.orig)

    @staticmethod
    def _now(now: datetime | None) -> datetime:
        return utcnow() if now is None else now

    def _lock_campaign(self, s: Session, campaign_id: int) -> CampaignModel:
        m = s.scalar(
            select(CampaignModel).where(CampaignModel.id == campaign_id).with_for_update()
        )
        if m is None:
            raise NotFound(f"campaign {campaign_id} not found")
        return m

    def _lock_trial(self, s: Session, trial_id: int) -> TrialModel:
        m = s.scalar(select(TrialModel).where(TrialModel.id == trial_id).with_for_update())
        if m is None:
            raise NotFound(f"trial {trial_id} not found")
        return m

    @staticmethod
    def _recorded_indices(s: Session, trial_id: int) -> set[int]:
        return set(_core(s).scalars(_RECORDED_INDICES, {"trial_id": trial_id}))

    @staticmethod
    def _conflict_count(s: Session, trial_id: int) -> int:
        return int(s.scalar(select(func.count()).select_from(_CONFLICTS)
                            .where(_CONFLICTS.c.trial_id == trial_id)) or 0)

    @staticmethod
    def _execution_counts(
        s: Session, trial_ids: Sequence[int] | None, campaign_id: int | None
    ) -> dict[int, int]:
        q = select(ExecutionModel.trial_id, func.count()).group_by(ExecutionModel.trial_id)
        if campaign_id is not None:
            q = q.join(TrialModel, TrialModel.id == ExecutionModel.trial_id).where(
                TrialModel.campaign_id == campaign_id
            )
        if trial_ids is not None:
            q = q.where(ExecutionModel.trial_id.in_(trial_ids))
        return {tid: int(n) for tid, n in s.execute(q)}

    # -- campaigns --------------------------------------------------------------------------

    def create_campaign(self, new: NewCampaign, *, now: datetime | None = None) -> CampaignRow:
        now = self._now(now)

        def tx() -> CampaignRow:
            with self.db.write() as s:
                m = CampaignModel(
                    name=new.name, system=new.system, context=new.context,
                    objective=new.objective, strategy=new.strategy,
                    strategy_options=dict(new.strategy_options), budget=new.budget,
                    options=dict(new.options),
                    executions_per_trial=new.executions_per_trial,
                    parallel_trials=new.parallel_trials, seed=new.seed, status="pending",
                    created_at=now, updated_at=now,
                )
                s.add(m)
                s.flush()
                return _campaign_row(m)

        return self._retry(tx)

    def get_campaign(self, campaign_id: int) -> CampaignRow:
        with self.db.read() as s:
            m = s.get(CampaignModel, campaign_id)
            if m is None:
                raise NotFound(f"campaign {campaign_id} not found")
            return _campaign_row(m)

    def list_campaigns(
        self,
        statuses: Iterable[str] | None = None,
        *,
        kind: str | None = None,
        parent_id: int | None = None,
    ) -> list[CampaignRow]:
        q = select(CampaignModel).order_by(CampaignModel.id)
        if statuses is not None:
            q = q.where(CampaignModel.status.in_(list(statuses)))
        if kind is not None:
            q = q.where(CampaignModel.kind == kind)
        if parent_id is not None:
            q = q.where(CampaignModel.parent_id == parent_id)
        with self.db.read() as s:
            return [_campaign_row(m) for m in s.scalars(q)]

    def create_validation(
        self,
        parent_id: int,
        trial_id: int,
        executions: int,
        seed: int,
        *,
        now: datetime | None = None,
    ) -> tuple[CampaignRow, bool]:
        now = self._now(now)
        if isinstance(executions, bool) or not isinstance(executions, int) or executions < 1:
            raise ValueError(f"executions must be an integer >= 1, got {executions!r}")

        def tx() -> tuple[CampaignRow, bool]:
            with self.db.write() as s:
                # The parent's row lock serialises two concurrent requests, so the
                # idempotence check below cannot let both create one.
                parent = self._lock_campaign(s, parent_id)
                if parent.kind == VALIDATION:
                    raise Conflict(f"campaign {parent_id} is a validation; validate campaign "
                                   f"{parent.parent_id} instead")
                trial = s.get(TrialModel, trial_id)
                if trial is None or trial.campaign_id != parent_id:
                    raise NotFound(f"trial {trial_id} not found in campaign {parent_id}")
                if trial.state != "completed":
                    raise Conflict(f"trial {trial_id} is {trial.state}, not completed")
                for m in s.scalars(
                    select(CampaignModel)
                    .where(CampaignModel.parent_id == parent_id,
                           CampaignModel.status.not_in(("cancelled", "failed")))
                    .order_by(CampaignModel.id.desc())
                ):
                    same = (m.strategy_options or {}).get("trial_id") == trial_id
                    if same and m.executions_per_trial == executions:
                        return _campaign_row(m), False
                m = CampaignModel(
                    name=f"validation of campaign {parent_id}, trial {trial.seq}",
                    system=parent.system, context=parent.context,
                    objective=objectives.Objective.SSE.value, strategy=FIXED_STRATEGY,
                    strategy_options={"trial_id": trial_id, "trial_seq": trial.seq},
                    budget=1, executions_per_trial=executions, parallel_trials=1,
                    seed=int(seed), status="running", created_at=now, updated_at=now,
                    kind=VALIDATION, parent_id=parent_id,
                )
                s.add(m)
                s.flush()
                s.add(TrialModel(
                    campaign_id=m.id, seq=1, theta=[float(x) for x in trial.theta],
                    params=dict(trial.params), state="queued", dropped=False,
                    created_at=now, updated_at=now,
                ))
                s.flush()
                return _campaign_row(m), True

        return self._retry(tx)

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
        if status not in CAMPAIGN_STATUSES:
            raise ValueError(f"unknown campaign status {status!r}")
        now = self._now(now)
        expected = None if expect is None else list(expect)

        def tx() -> bool:
            with self.db.write() as s:
                m = self._lock_campaign(s, campaign_id)
                if expected is not None and m.status not in expected:
                    return False
                m.status = status
                m.error = error
                if stop_reason is not None:
                    m.stop_reason = stop_reason
                m.updated_at = now
                if status in TERMINAL_STATUSES:
                    m.finished_at = now
                return True

        return self._retry(tx)

    def cancel_campaign(self, campaign_id: int, *, now: datetime | None = None) -> CampaignRow:
        now = self._now(now)

        def tx() -> CampaignRow:
            with self.db.write() as s:
                m = self._lock_campaign(s, campaign_id)
                if m.status == "cancelled":
                    return _campaign_row(m)
                if m.status in TERMINAL_STATUSES:
                    raise Conflict(f"campaign {campaign_id} is already {m.status}")
                trial_ids = list(s.scalars(
                    select(TrialModel.id)
                    .where(TrialModel.campaign_id == campaign_id,
                           TrialModel.state.in_(("queued", "leased")))
                    .order_by(TrialModel.id)
                    .with_for_update()
                ))
                if trial_ids:
                    s.execute(
                        update(TrialModel).where(TrialModel.id.in_(trial_ids))
                        .values(state="cancelled", updated_at=now)
                    )
                    s.execute(
                        update(LeaseModel)
                        .where(LeaseModel.trial_id.in_(trial_ids), LeaseModel.active.is_(True))
                        .values(active=False, ended_at=now, end_reason="cancelled")
                    )
                m.status = "cancelled"
                m.updated_at = now
                m.finished_at = now
                return _campaign_row(m)

        return self._retry(tx)

    def trial_counts(self, campaign_ids: Iterable[int] | None = None, *,
                     executions: bool = True) -> dict[int, TrialCounts]:
        ids = None if campaign_ids is None else list(campaign_ids)
        acc: dict[int, dict[str, int]] = {}
        with self.db.read() as s:
            if ids is None:
                ids = list(s.scalars(select(CampaignModel.id)))
            for cid in ids:
                acc[cid] = {}
            if not ids:
                return {}
            for cid, state, n, dropped, failed in s.execute(_COUNT_BY_STATE, {"ids": ids}):
                d = acc.setdefault(cid, {})
                d[state] = int(n)
                if state == "completed":
                    d["dropped"] = int(dropped or 0)
                    d["failed"] = int(failed or 0)
            if executions:
                for cid, n in s.execute(_COUNT_EXECUTIONS, {"ids": ids}):
                    acc.setdefault(cid, {})["executions"] = int(n)
                for cid, n in s.execute(_COUNT_CONFLICTS, {"ids": ids}):
                    acc.setdefault(cid, {})["conflicts"] = int(n)
        return {cid: TrialCounts(**d) for cid, d in acc.items()}

    def campaign_page(
        self,
        limit: int,
        *,
        after: int | None = None,
        newest_first: bool = False,
        kind: str = TUNING,
        overview: bool = False,
    ) -> CampaignPage:
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise ValueError(f"limit must be an integer >= 1, got {limit!r}")
        campaigns = CampaignModel.__table__
        # The count rides along (an uncorrelated subquery: evaluated once, from the index).
        total_q = (select(func.count()).select_from(campaigns)
                   .where(campaigns.c.kind == kind).scalar_subquery())
        q = select(campaigns, total_q.label("total")).where(campaigns.c.kind == kind)
        if after is not None:
            q = q.where(campaigns.c.id < after if newest_first else campaigns.c.id > after)
        # One row beyond the page says whether another page follows.
        q = q.order_by(campaigns.c.id.desc() if newest_first else campaigns.c.id).limit(limit + 1)
        with self.db.read() as s:
            found = s.execute(q).all()
            total = int(found[0].total) if found else int(s.scalar(total_q.element) or 0)
            rows = [_campaign_row(r) for r in found[:limit]]
            more = len(found) > limit
            ids = [c.id for c in rows]
            best = self._best_trials(s, ids)
            validations: dict[int, CampaignRow] = {}
            v_trials: dict[int, list[TrialRow]] = {}
            v_execs: dict[int, list[ExecutionRow]] = {}
            newest: dict[tuple[str, str, str], int] = {}
            if overview:
                validations, v_trials, v_execs = self._latest_validations(s, ids)
                newest = self._newest_ids(s, kind, rows)
        counts = self.trial_counts(ids)  # its own session: an in-memory SQLite reads one at a time
        items = []
        for c in rows:
            v = validations.get(c.id)
            items.append(CampaignSummary(
                campaign=c, counts=counts.get(c.id, TrialCounts()), best=best.get(c.id),
                validation=v,
                validation_trials=tuple(v_trials.get(v.id, ())) if v else (),
                validation_executions=tuple(v_execs.get(v.id, ())) if v else (),
            ))
        return CampaignPage(items=items, total=total, more=more, newest=newest)

    @staticmethod
    def _best_trials(s: Session, ids: Sequence[int]) -> dict[int, TrialRow]:
        """``best_trial`` of many campaigns in one statement (a window over their trials)."""
        # As best_trial: a completed trial has all its executions.
        return {r.campaign_id: _trial_row(r, r.executions_per_trial)
                for r in s.execute(_BEST_OF_MANY, {"ids": list(ids)})}

    @staticmethod
    def _latest_validations(
        s: Session, ids: Sequence[int]
    ) -> tuple[dict[int, CampaignRow], dict[int, list[TrialRow]], dict[int, list[ExecutionRow]]]:
        """The newest validation of each of ``ids``, with its trials and executions: three
        statements for any number of campaigns."""
        campaigns = CampaignModel.__table__
        latest = (
            select(campaigns.c.parent_id, func.max(campaigns.c.id).label("vid"))
            .where(campaigns.c.kind == VALIDATION, campaigns.c.parent_id.in_(ids))
            .group_by(campaigns.c.parent_id)
            .subquery()
        )
        found = {r.parent_id: _campaign_row(r) for r in s.execute(
            select(campaigns).join(latest, latest.c.vid == campaigns.c.id))}
        vids = [v.id for v in found.values()]
        trials: dict[int, list[TrialRow]] = {}
        execs: dict[int, list[ExecutionRow]] = {}
        if not vids:
            return found, trials, execs
        n_done: dict[int, int] = {}
        for r in s.execute(
            select(ExecutionModel.__table__, TrialModel.campaign_id)
            .join(TrialModel, TrialModel.id == ExecutionModel.trial_id)
            .where(TrialModel.campaign_id.in_(vids))
            .order_by(ExecutionModel.trial_id, ExecutionModel.index)
        ):
            n_done[r.trial_id] = n_done.get(r.trial_id, 0) + 1
            execs.setdefault(r.campaign_id, []).append(ExecutionRow(
                id=r.id, trial_id=r.trial_id, index=r.exec_index, metrics=dict(r.metrics or {}),
                agent=r.agent, job_id=r.job_id, started_at=r.started_at,
                finished_at=r.finished_at, recorded_at=r.recorded_at,
            ))
        for r in s.execute(select(TrialModel.__table__).where(TrialModel.campaign_id.in_(vids))
                           .order_by(TrialModel.seq)):
            trials.setdefault(r.campaign_id, []).append(_trial_row(r, n_done.get(r.id, 0)))
        return found, trials, execs

    @staticmethod
    def _newest_ids(s: Session, kind: str, rows: Sequence[CampaignRow]
                    ) -> dict[tuple[str, str, str], int]:
        """Newest campaign id of ``kind`` per (system, context, objective) for the systems
        and contexts of ``rows``."""
        keys = sorted({(c.system, c.context, o.value)
                       for c in rows for o in objectives.Objective})
        if not keys:
            return {}
        params: dict[str, Any] = {"kind": kind}
        for k, (system, context, objective) in enumerate(keys):
            params.update({f"s{k}": system, f"c{k}": context, f"o{k}": objective})
        return {keys[k]: int(cid) for k, cid in s.execute(_newest_statement(len(keys)), params)
                if cid is not None}

    # -- trials -----------------------------------------------------------------------------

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
        now = self._now(now)
        eis = list(ei) if ei is not None else []
        eis += [None] * (len(proposals) - len(eis))

        def tx() -> list[TrialRow]:
            with self.db.write() as s:
                conn = _core(s)  # Core statements only, no ORM object to flush between them
                # The campaign row lock serialises this with cancel_campaign and with another
                # server process adding trials, so the checks below stay true at commit.
                c = conn.execute(_LOCK_FOR_REFILL, {"b_campaign": campaign_id}).first()
                if c is None:
                    raise NotFound(f"campaign {campaign_id} not found")
                if c.status not in ACTIVE_STATUSES:
                    return []
                used, in_flight, last_seq = conn.execute(
                    _TRIAL_TALLY, {"b_campaign": campaign_id}).one()
                if expect_last_seq is not None and int(last_seq) != expect_last_seq:
                    return []  # another proposer was first: propose again from its trials
                # A baseline trial (the robot's current parameters) runs on top of the budget.
                extra = 1 if (c.options or {}).get("baseline") is not None else 0
                room = max(0, min(c.budget + extra - int(used),
                                  c.parallel_trials - int(in_flight)))
                taken = {tuple(t) for t in conn.scalars(_IN_FLIGHT_THETAS,
                                                              {"b_campaign": campaign_id})}
                fresh: list[tuple[list[float], dict[str, Any], float | None]] = []
                for (theta, params), ei_k in zip(proposals, eis, strict=False):
                    key = tuple(float(x) for x in theta)
                    if key in taken:
                        continue  # the same θ twice at once would only double its cost
                    taken.add(key)
                    fresh.append((list(key), dict(params), ei_k))
                new = [
                    {"campaign_id": campaign_id, "seq": int(last_seq) + k + 1, "theta": theta,
                     "params": params, "state": "queued", "dropped": False, "created_at": now,
                     "updated_at": now, "executions_target": executions,
                     "racing": executions is not None, "proposal_ei": ei_k}
                    for k, (theta, params, ei_k) in enumerate(fresh[:room])
                ]
                if not new:
                    return []
                # One Core INSERT ... RETURNING for the lot: ORM units of work were a fifth
                # of the engine process's CPU under load.
                added = conn.execute(_INSERT_TRIALS, new).all()
                if c.status == "pending":
                    conn.execute(_START_CAMPAIGN, {"b_campaign": campaign_id, "b_now": now})
                # in seq order: RETURNING rows come in the parameters' order
                # (sort_by_parameter_order), and the parameters are in seq order
                return [_trial_row(m, 0) for m in added]

        return self._retry(tx)

    def extend_trial(self, trial_id: int, executions: int | None, *,
                     now: datetime | None = None) -> TrialRow:
        now = self._now(now)

        def tx() -> TrialRow:
            with self.db.write() as s:
                trial = self._lock_trial(s, trial_id)
                n = len(self._recorded_indices(s, trial_id))
                if trial.state != "completed" or not trial.racing:
                    return _trial_row(trial, n)
                if executions is None:
                    trial.racing = False
                elif isinstance(executions, bool) or not isinstance(executions, int) or (
                        executions <= n):
                    raise InvalidReport(f"trial {trial_id} has {n} executions; extend it to "
                                        f"more, not {executions!r}")
                else:
                    # Back to the queue, with no means until its new executions are in.
                    trial.executions_target = executions
                    trial.state, trial.completed_at = "queued", None
                    trial.metrics, trial.objective_value = None, None
                trial.updated_at = now
                s.flush()
                return _trial_row(trial, n)

        return self._retry(tx)

    def get_trial(self, trial_id: int) -> TrialRow:
        with self.db.read() as s:
            m = s.get(TrialModel, trial_id)
            if m is None:
                raise NotFound(f"trial {trial_id} not found")
            n = self._execution_counts(s, [trial_id], None).get(trial_id, 0)
            return _trial_row(m, n, self._conflict_count(s, trial_id))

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
        counts = (
            select(ExecutionModel.trial_id.label("trial_id"), func.count().label("n"))
            .join(TrialModel, TrialModel.id == ExecutionModel.trial_id)
            .where(TrialModel.campaign_id == campaign_id)
            .group_by(ExecutionModel.trial_id)
            .subquery()
        )
        # Plain rows rather than ORM objects: several times faster for a thousand trials, and
        # nothing here is modified. Trial columns keep their attribute names, so _trial_row
        # reads both kinds.
        q = (
            select(TrialModel.__table__, func.coalesce(counts.c.n, 0).label("n_done"),
                   _N_CONFLICTS.label("n_conflicts"))
            .outerjoin(counts, counts.c.trial_id == TrialModel.id)
            .where(TrialModel.campaign_id == campaign_id)
        )
        if states is not None:
            q = q.where(TrialModel.state.in_(list(states)))
        if after_seq is not None:
            q = q.where(TrialModel.seq > int(after_seq))
        if order == "completion":
            q = q.order_by(TrialModel.completed_at.is_(None), TrialModel.completed_at,
                           TrialModel.id)
        else:
            q = q.order_by(TrialModel.seq)
        q = q.offset(max(0, int(offset)))
        if limit is not None:
            q = q.limit(max(0, int(limit)))
        with self.db.read() as s:
            if s.get(CampaignModel, campaign_id) is None:
                raise NotFound(f"campaign {campaign_id} not found")
            return [_trial_row(r, r.n_done, r.n_conflicts) for r in s.execute(q)]

    def trial_history(self, campaign_id: int) -> TrialHistory:
        told: list[tuple[list[float], dict[str, float | None], bool]] = []
        pending: list[list[float]] = []
        eis: list[tuple[int, float]] = []
        last_seq = 0
        with self.db.read() as s:
            rows = _core(s).execute(_TRIAL_HISTORY, {"b_campaign": campaign_id}).all()
            if not rows and s.get(CampaignModel, campaign_id) is None:
                raise NotFound(f"campaign {campaign_id} not found")
        for seq, state, theta, metrics, dropped, ei in rows:
            last_seq = max(last_seq, seq)
            if state == "completed":
                told.append(([float(x) for x in theta], _trial_metrics(metrics), bool(dropped)))
            elif state in ("queued", "leased"):
                pending.append([float(x) for x in theta])
            else:
                continue  # cancelled: neither told nor evidence
            if ei is not None:
                eis.append((seq, ei))
        return TrialHistory(told, pending, [ei for _, ei in sorted(eis)], last_seq)

    def best_trial(self, campaign_id: int) -> TrialRow | None:
        q = (
            select(TrialModel.__table__, CampaignModel.executions_per_trial,
                   _N_CONFLICTS.label("n_conflicts"))
            .join(CampaignModel, CampaignModel.id == TrialModel.campaign_id)
            .where(TrialModel.campaign_id == campaign_id, *_BEST_CANDIDATE)
            .order_by(*_best_order())
            .limit(1)
        )
        with self.db.read() as s:
            row = s.execute(q).first()
            if row is None:
                if s.get(CampaignModel, campaign_id) is None:
                    raise NotFound(f"campaign {campaign_id} not found")
                return None
            # A completed trial has all its executions.
            return _trial_row(row, row.executions_target or row.executions_per_trial,
                              row.n_conflicts)

    def list_executions(self, trial_id: int) -> list[ExecutionRow]:
        with self.db.read() as s:
            if s.get(TrialModel, trial_id) is None:
                raise NotFound(f"trial {trial_id} not found")
            q = (select(ExecutionModel).where(ExecutionModel.trial_id == trial_id)
                 .order_by(ExecutionModel.index))
            return [_execution_row(m) for m in s.scalars(q)]

    def list_conflicts(self, trial_id: int) -> list[ConflictRow]:
        q = (select(_CONFLICTS).where(_CONFLICTS.c.trial_id == trial_id)
             .order_by(_CONFLICTS.c.exec_index, _CONFLICTS.c.id))
        with self.db.read() as s:
            if s.get(TrialModel, trial_id) is None:
                raise NotFound(f"trial {trial_id} not found")
            return [_conflict_row(r) for r in s.execute(q)]

    def list_campaign_executions(self, campaign_id: int) -> list[ExecutionRow]:
        q = (
            select(ExecutionModel.__table__)
            .join(TrialModel, TrialModel.id == ExecutionModel.trial_id)
            .where(TrialModel.campaign_id == campaign_id)
            .order_by(ExecutionModel.trial_id, ExecutionModel.index)
        )
        with self.db.read() as s:
            if s.get(CampaignModel, campaign_id) is None:
                raise NotFound(f"campaign {campaign_id} not found")
            # Core rows (thousands for a big campaign); the column is exec_index there.
            return [
                ExecutionRow(
                    id=r.id, trial_id=r.trial_id, index=r.exec_index,
                    metrics=dict(r.metrics or {}), agent=r.agent, job_id=r.job_id,
                    started_at=r.started_at, finished_at=r.finished_at,
                    recorded_at=r.recorded_at,
                )
                for r in s.execute(q)
            ]

    # -- agents -----------------------------------------------------------------------------

    def upsert_agent(
        self, name: str, capabilities: Capabilities, *, now: datetime | None = None,
        online: bool | None = True,
    ) -> AgentRow:
        now = self._now(now)

        def tx() -> AgentRow:
            with self.db.write() as s:
                m = s.get(AgentModel, name, with_for_update=True)
                if m is None:
                    m = AgentModel(name=name, first_seen=now, online=False)
                    s.add(m)
                m.capabilities = {"systems": list(capabilities.systems),
                                  "contexts": {k: list(v) for k, v in
                                               capabilities.contexts.items()},
                                  "max_leases": int(capabilities.max_leases),
                                  "filters": list(capabilities.filters)}
                m.has_ground_truth = bool(capabilities.has_ground_truth)
                if online is not None:  # None: a request, which says nothing of liveliness
                    m.online = online
                    m.presence_at = now if online else None
                m.last_seen = now
                s.flush()
                return _agent_row(m)

        try:
            return self._retry(tx)
        except IntegrityError:
            # Two first sightings of one agent raced on PostgreSQL; the row exists now.
            return self._retry(tx)

    def set_agent_offline(self, name: str, *, now: datetime | None = None) -> bool:
        now = self._now(now)

        def tx() -> bool:
            with self.db.write() as s:
                res = s.execute(
                    update(AgentModel).where(AgentModel.name == name)
                    .values(online=False, last_seen=now)
                )
                return bool(res.rowcount)

        return self._retry(tx)

    def list_agents(self) -> list[AgentRow]:
        with self.db.read() as s:
            return [_agent_row(m) for m in s.scalars(select(AgentModel).order_by(AgentModel.name))]

    def set_agents_present(self, names: Iterable[str], *, now: datetime | None = None) -> int:
        now = self._now(now)
        names = sorted(set(names))
        if not names:
            return 0

        def tx() -> int:
            with self.db.write() as s:
                res = s.execute(update(AgentModel).where(AgentModel.name.in_(names))
                                .values(online=True, presence_at=now))
                return int(res.rowcount or 0)

        return self._retry(tx)

    def set_agent_absent(self, name: str) -> bool:
        def tx() -> bool:
            with self.db.write() as s:
                res = s.execute(update(AgentModel).where(AgentModel.name == name)
                                .values(online=False, presence_at=None))
                return bool(res.rowcount)

        return self._retry(tx)

    # -- leases -----------------------------------------------------------------------------

    def take_lease(
        self,
        agent_name: str,
        capabilities: Capabilities,
        *,
        lease_seconds: float = 30.0,
        now: datetime | None = None,
    ) -> Lease | None:
        now = self._now(now)
        pick = _PICK[self._pg]

        def tx() -> Lease | None:
            with self.db.write() as s:
                # One lease per agent name: an agent pulls only when it is idle (PROTOCOL
                # §4.1), so a lease it still holds was abandoned (a restart, a dropped job) or
                # is a second process under its name. Its missing executions go back to the
                # queue now instead of at its expiry. An agent whose capabilities say it runs
                # ``max_leases`` jobs at once keeps its newest max_leases - 1.
                held = _core(s).execute(_HELD_LEASES, {"b_agent": agent_name}).all()
                for job_id, trial_id in held[max(1, capabilities.max_leases) - 1:]:
                    self._end_lease_in(s, job_id, trial_id, "superseded", now, False)
                # Which campaigns this agent may serve is the contract's one rule
                # (Capabilities.can_run), applied to the few running campaigns; the trial is
                # then picked in SQL among theirs.
                eligible = [
                    cid for cid, system, context, objective, options in _core(s).execute(_RUNNING)
                    if capabilities.can_run(system, context, _needs_ground_truth(objective),
                                            akf=(options or {}).get("akf", DEFAULT_FILTER))
                ]
                if not eligible:
                    return None
                # A queued trial normally misses at least one execution; if one does not (it
                # was completed by a late report in a way we did not foresee), complete it and
                # look again rather than hand out an empty job.
                for _ in range(8):
                    found = s.execute(pick, {"eligible": eligible}).first()
                    if found is None:
                        return None
                    trial, campaign, n_recorded = found
                    # The pick counted the trial's executions: only a re-leased (or extended)
                    # trial costs a look at which ones.
                    done = (self._recorded_indices(s, trial.id) if n_recorded else set())
                    missing = [i for i in range(_target(trial, campaign)) if i not in done]
                    if not missing:
                        self._complete_trial(s, trial.id, campaign.objective, now,
                                             bool(trial.dropped))
                        continue
                    flipped = _core(s).execute(
                        _FLIP_TO_LEASED, {"b_trial_id": trial.id, "b_now": now}).rowcount
                    if flipped != 1:
                        # Taken by a writer outside this process's lock: try the next one.
                        s.expire(trial)
                        continue
                    job_id = uuid.uuid4().hex
                    expires = now + timedelta(seconds=lease_seconds)
                    _core(s).execute(_INSERT_LEASE, {
                        "id": job_id, "trial_id": trial.id, "agent": agent_name,
                        "executions": missing, "expires_at": expires, "active": True,
                        "created_at": now, "ended_at": None, "end_reason": None,
                    })
                    # The UPDATE bypassed the ORM object; report the state as committed.
                    leased = replace(_trial_row(trial, len(done)), state="leased",
                                     updated_at=now)
                    return Lease(
                        job_id=job_id, trial_id=trial.id, agent=agent_name,
                        executions=missing, expires_at=expires, active=True, created_at=now,
                        trial=leased, campaign=_campaign_row(campaign),
                    )
                return None

        return self._retry(tx)

    @staticmethod
    def _lease(m: LeaseModel, trial: TrialModel, campaign: CampaignModel, n_done: int) -> Lease:
        return Lease(
            job_id=m.id, trial_id=m.trial_id, agent=m.agent,
            executions=[int(i) for i in m.executions], expires_at=m.expires_at,
            active=bool(m.active), created_at=m.created_at, trial=_trial_row(trial, n_done),
            campaign=_campaign_row(campaign),
        )

    def get_lease(self, job_id: str) -> Lease:
        with self.db.read() as s:
            m = s.get(LeaseModel, job_id)
            if m is None:
                raise UnknownJob(f"unknown job {job_id!r}")
            trial = s.get(TrialModel, m.trial_id)
            assert trial is not None
            campaign = s.get(CampaignModel, trial.campaign_id)
            assert campaign is not None
            n = self._execution_counts(s, [trial.id], None).get(trial.id, 0)
            return self._lease(m, trial, campaign, n)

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
        now = self._now(now)
        values = _values(metrics)

        def tx() -> RecordResult:
            with self.db.write() as s:
                target = self._report_target(s, job_id, trial_id, index, agent)
                done = self._recorded_indices(s, trial_id)
                if index in done:
                    first = _core(s).execute(_STORED_EXECUTION,
                                      {"trial_id": trial_id, "index": index}).one()
                    if same_result(first.metrics or {}, values):
                        return "duplicate"
                    # Rare: the entities the conflict policy changes (already locked).
                    trial = s.get(TrialModel, trial_id)
                    campaign = s.get(CampaignModel, target.campaign_id)
                    assert trial is not None and campaign is not None
                    self._record_conflict(s, trial, campaign, index, values, agent, job_id,
                                          started_at, finished_at, now, first.agent)
                    return "conflict"
                _core(s).execute(_INSERT_EXECUTION, {
                    "trial_id": trial_id, "exec_index": index, "metrics": values,
                    "agent": agent, "job_id": job_id, "started_at": started_at,
                    "finished_at": finished_at, "recorded_at": now,
                })
                done.add(index)
                if target.lease.active:
                    self._settle_lease(s, target.lease, done, now, extend_lease_seconds)
                if len(done) >= target.n_exec and target.state not in ("completed", "cancelled"):
                    self._complete_trial(s, trial_id, target.objective, now, target.dropped)
                return "recorded"

        try:
            return self._retry(tx)
        except IntegrityError as exc:
            # The unique constraint is the last word on idempotence: only a writer that skipped
            # the trial lock (another program on the database) can get here.
            if _is_duplicate_execution(exc):
                return "duplicate"
            raise

    @staticmethod
    def _report_target(s: Session, job_id: str, trial_id: int, index: int, agent: str
                       ) -> _ReportTarget:
        """The trial (locked), campaign and lease a report of (job, trial, index) from
        ``agent`` belongs to; UnknownJob / InvalidReport when it cannot belong to its job."""
        # One read: the trial (locked first: lock order campaign -> trial -> lease; every
        # change to a lease happens under its trial's lock, so the lease read with it is
        # current), its campaign and the job's lease.
        found = _core(s).execute(_REPORT_LOCK, {"job_id": job_id, "trial_id": trial_id}).first()
        if found is None or found.id is None:
            lease_m = s.get(LeaseModel, job_id)
            if lease_m is None:
                raise UnknownJob(f"unknown job {job_id!r}")
            leased_for = lease_m.trial_id
        else:
            leased_for = found.trial_id
        if found is None or leased_for != trial_id:
            raise InvalidReport(f"job {job_id} is for trial {leased_for}, not trial {trial_id}")
        if found.agent != agent:
            raise InvalidReport(
                f"job {job_id} was leased to agent {found.agent!r}, not {agent!r}"
            )
        n_exec = _target_of(found.executions_target, found.executions_per_trial)
        if not 0 <= index < n_exec:
            raise InvalidReport(
                f"execution index {index} is out of range for trial {trial_id} "
                f"(0..{n_exec - 1})"
            )
        executions = tuple(int(i) for i in found.executions)
        if index not in executions:
            raise InvalidReport(
                f"job {job_id} covers executions {sorted(executions)}, not {index}"
            )
        lease = _LeaseView(id=found.id, trial_id=trial_id, agent=found.agent,
                           executions=executions, failed=tuple(found.failed or ()),
                           active=bool(found.active), expires_at=found.expires_at)
        return _ReportTarget(trial_id=trial_id, state=found.state, dropped=bool(found.dropped),
                             campaign_id=found.campaign_id, objective=found.objective,
                             options=found.options or {}, n_exec=n_exec, lease=lease)

    @staticmethod
    def _settle_lease(s: Session, lease: _LeaseView, done: set[int], now: datetime,
                      extend_lease_seconds: float | None) -> None:
        """After a report under active ``lease``: end it when each of its indices is recorded
        or failed under it (a trial still missing executions then goes back to the queue: its
        failed indices are re-run under a new lease), else extend it (a report is a
        heartbeat)."""
        # The lease row carries its failed indices: no extra read on the report's hot path.
        todo = set(lease.executions) - done - set(lease.failed)
        if not todo:
            _core(s).execute(_END_LEASE_DONE, {"b_job_id": lease.id, "b_now": now})
            if not set(lease.executions) <= done:
                _core(s).execute(_REQUEUE_LEASED, {"b_trial_id": lease.trial_id, "b_now": now})
                log.info("lease %s of trial %s done with failed executions; they are queued "
                         "again", lease.id, lease.trial_id)
        elif extend_lease_seconds is not None:
            expires = now + timedelta(seconds=extend_lease_seconds)
            if expires > lease.expires_at:
                _core(s).execute(_EXTEND_LEASE, {"b_job_id": lease.id, "b_expires_at": expires})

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
        now = self._now(now)

        def tx() -> RecordResult:
            with self.db.write() as s:
                target = self._report_target(s, job_id, trial_id, index, agent)
                if index in self._recorded_indices(s, trial_id):
                    return "duplicate"  # that execution succeeded (here or elsewhere)
                attempts = list(s.scalars(
                    select(_FAILURES.c.job_id)
                    .where(_FAILURES.c.trial_id == trial_id, _FAILURES.c.exec_index == index)
                ))
                if job_id in attempts:
                    return "duplicate"  # a retry of this failure report
                s.execute(_INSERT_FAILURE, {
                    "trial_id": trial_id, "exec_index": index, "code": code, "reason": reason,
                    "output_tail": output_tail, "agent": agent, "job_id": job_id,
                    "started_at": started_at, "finished_at": finished_at, "recorded_at": now,
                })
                lease = replace(target.lease, failed=(*target.lease.failed, index))
                s.execute(_SET_LEASE_FAILED, {"b_job_id": job_id, "b_failed": list(lease.failed)})
                if target.state in ("completed", "cancelled"):
                    return "recorded"  # stored for the record; it changes nothing
                if len(attempts) + 1 > failure_retries(target.options):
                    self._fail_trial(s, trial_id, now)
                    log.info("trial %s failed: execution %s failed %d times (last: %s: %s)",
                             trial_id, index, len(attempts) + 1, code, reason)
                elif lease.active:
                    self._settle_lease(s, lease, self._recorded_indices(s, trial_id), now,
                                       extend_lease_seconds)
                return "recorded"

        try:
            return self._retry(tx)
        except IntegrityError as exc:
            if "uq_execution_failure_job_index" in str(exc.orig) or (
                    "execution_failures.job_id" in str(exc.orig)):
                return "duplicate"
            raise

    @staticmethod
    def _fail_trial(s: Session, trial_id: int, now: datetime) -> None:
        """Drop a trial by the failure rule: completed, dropped and failed, no metric defined
        (none is made up), its leases ended (the caller holds the trial's lock)."""
        s.execute(
            update(_TRIALS).where(_TRIALS.c.id == trial_id)
            .values(state="completed", dropped=True, failed=True, racing=False,
                    metrics=_trial_metrics(None), objective_value=None, completed_at=now,
                    updated_at=now),
            execution_options={"synchronize_session": False},
        )
        s.execute(
            update(_LEASES)
            .where(_LEASES.c.trial_id == trial_id, _LEASES.c.active.is_(True))
            .values(active=False, ended_at=now, end_reason="failed"),
            execution_options={"synchronize_session": False},
        )

    def renew_lease(self, job_id: str, agent: str, *, lease_seconds: float,
                    now: datetime | None = None) -> tuple[bool, datetime]:
        now = self._now(now)

        def tx() -> tuple[bool, datetime]:
            with self.db.write() as s:
                head = s.get(LeaseModel, job_id)
                if head is None:
                    raise UnknownJob(f"unknown job {job_id!r}")
                # Lock order trial -> lease, as every writer.
                self._lock_trial(s, head.trial_id)
                lease = s.scalar(
                    select(LeaseModel).where(LeaseModel.id == job_id).with_for_update())
                assert lease is not None
                if lease.agent != agent:
                    raise InvalidReport(
                        f"job {job_id} was leased to agent {lease.agent!r}, not {agent!r}")
                if lease.active:
                    expires = now + timedelta(seconds=lease_seconds)
                    if expires > lease.expires_at:
                        lease.expires_at = expires
                return bool(lease.active), lease.expires_at

        return self._retry(tx)

    def list_failures(self, trial_id: int) -> list[FailureRow]:
        with self.db.read() as s:
            if s.get(TrialModel, trial_id) is None:
                raise NotFound(f"trial {trial_id} not found")
            return _failure_rows(s.execute(
                select(_FAILURES).where(_FAILURES.c.trial_id == trial_id)
                .order_by(_FAILURES.c.exec_index, _FAILURES.c.id)))

    def list_campaign_failures(self, campaign_id: int) -> list[FailureRow]:
        q = (
            select(_FAILURES)
            .join(TrialModel, TrialModel.id == _FAILURES.c.trial_id)
            .where(TrialModel.campaign_id == campaign_id)
            .order_by(_FAILURES.c.trial_id, _FAILURES.c.exec_index, _FAILURES.c.id)
        )
        with self.db.read() as s:
            if s.get(CampaignModel, campaign_id) is None:
                raise NotFound(f"campaign {campaign_id} not found")
            return _failure_rows(s.execute(q))

    @staticmethod
    def _record_conflict(s: Session, trial: TrialModel, campaign: CampaignModel, index: int,
                         values: dict[str, Any], agent: str, job_id: str,
                         started_at: datetime | None, finished_at: datetime | None,
                         now: datetime, first_agent: str) -> str:
        """Store a second, different result of execution ``index`` and apply the campaign's
        conflict policy (``records.DEFAULT_CONFLICT_POLICY``), in the report's transaction
        (the caller holds the trial's lock). Returns the action taken."""
        stored = s.scalar(select(func.count()).select_from(_CONFLICTS).where(
            _CONFLICTS.c.trial_id == trial.id, _CONFLICTS.c.exec_index == index))
        if stored >= MAX_CONFLICTS_PER_EXECUTION:
            return "ignored"  # acknowledged as a conflict, not stored again (see the constant)
        policy = conflict_policy(campaign.options)
        action, rerun_id = "kept", None
        if campaign.kind == TUNING and policy != "keep_first" and trial.state != "cancelled":
            is_rerun = s.scalar(select(func.count()).select_from(_CONFLICTS)
                                .where(_CONFLICTS.c.rerun_trial_id == trial.id))
            if (policy == "rerun" and not is_rerun
                    and campaign.status in ACTIVE_STATUSES):
                # Same θ, next seq (so fresh seeds); it replaces the cancelled trial in the
                # budget, which counts no cancelled trial.
                last_seq = s.scalar(select(func.max(TrialModel.seq))
                                    .where(TrialModel.campaign_id == campaign.id))
                again = TrialModel(
                    campaign_id=campaign.id, seq=int(last_seq or 0) + 1,
                    theta=list(trial.theta), params=dict(trial.params), state="queued",
                    dropped=False, created_at=now, updated_at=now,
                    executions_target=trial.executions_target,
                    racing=trial.executions_target is not None, proposal_ei=None,
                )
                s.add(again)
                s.flush()
                trial.state, trial.updated_at = "cancelled", now
                s.execute(update(_LEASES)
                          .where(_LEASES.c.trial_id == trial.id, _LEASES.c.active.is_(True))
                          .values(active=False, ended_at=now, end_reason="conflict"))
                action, rerun_id = "rerun", again.id
            else:
                trial.dropped, trial.updated_at = True, now
                action = "dropped"
        s.execute(insert(_CONFLICTS), {
            "trial_id": trial.id, "exec_index": index, "metrics": values, "agent": agent,
            "job_id": job_id, "started_at": started_at, "finished_at": finished_at,
            "recorded_at": now, "action": action, "rerun_trial_id": rerun_id,
        })
        log.warning(
            "conflict: execution %s of trial %s (campaign %s) reported by %s differs from the "
            "result %s recorded; policy %s: %s", index, trial.id, campaign.id, agent,
            first_agent, policy,
            {"kept": "the first result stands", "dropped": "trial dropped",
             "rerun": f"trial cancelled, its θ queued again as trial {rerun_id}"}[action])
        return action

    @staticmethod
    def _complete_trial(s: Session, trial_id: int, objective: str, now: datetime,
                        dropped_before: bool = False) -> None:
        """Store a trial's means and end its leases (the caller holds the trial's lock).
        ``dropped_before``: the trial was dropped for a conflict (policy ``drop``) before it
        completed, and stays dropped."""
        rows = [_Metrics(m) for m in _core(s).scalars(_TRIAL_EXECUTION_METRICS,
                                                    {"trial_id": trial_id})]
        means, dropped = trial_means(rows)
        dropped = dropped or dropped_before
        raw = means.get(objective)
        conn = _core(s)
        conn.execute(_COMPLETE_TRIAL, {
            "b_trial_id": trial_id, "b_metrics": means, "b_dropped": dropped, "b_now": now,
            "b_objective_value": raw if objectives.is_valid_raw(objective, raw) else None,
        })
        conn.execute(_END_TRIAL_LEASES, {"b_trial_id": trial_id, "b_now": now})

    def _end_lease(self, job_id: str, trial_id: int, reason: str, now: datetime,
                   expired_only: bool) -> bool:
        def tx() -> bool:
            with self.db.write() as s:
                return self._end_lease_in(s, job_id, trial_id, reason, now, expired_only)

        return self._retry(tx)

    @staticmethod
    def _end_lease_in(s: Session, job_id: str, trial_id: int, reason: str, now: datetime,
                      expired_only: bool) -> bool:
        """End an active lease in transaction ``s`` (trial, then lease locked: the order every
        writer uses) and queue its trial's missing executions again; logged."""
        trial = s.scalar(select(TrialModel).where(TrialModel.id == trial_id).with_for_update())
        lease = s.scalar(select(LeaseModel).where(LeaseModel.id == job_id).with_for_update())
        if trial is None or lease is None or not lease.active:
            return False
        if expired_only and lease.expires_at > now:
            return False  # extended by a report since we looked
        lease.active, lease.ended_at, lease.end_reason = False, now, reason
        others = s.scalar(
            select(func.count()).select_from(LeaseModel)
            .where(LeaseModel.trial_id == trial_id, LeaseModel.active.is_(True),
                   LeaseModel.id != job_id)
        )
        requeued = trial.state == "leased" and not others
        if requeued:
            trial.state = "queued"
            trial.updated_at = now
        log.info("lease %s of trial %s (agent %s) %s%s", job_id, trial_id, lease.agent, reason,
                 "; its missing executions are queued again" if requeued else "")
        return True

    def expire_leases(self, now: datetime | None = None) -> int:
        now = self._now(now)
        with self.db.read() as s:
            due = list(s.execute(
                select(LeaseModel.id, LeaseModel.trial_id)
                .where(LeaseModel.active.is_(True), LeaseModel.expires_at <= now)
                .order_by(LeaseModel.expires_at)
            ))
        # One short transaction per lease: each locks one trial, so no cycle with a
        # cancel_campaign that locks many.
        return sum(self._end_lease(jid, tid, "expired", now, True) for jid, tid in due)

    def release_agent(self, name: str, *, now: datetime | None = None) -> int:
        now = self._now(now)
        with self.db.read() as s:
            held = list(s.execute(
                select(LeaseModel.id, LeaseModel.trial_id)
                .where(LeaseModel.active.is_(True), LeaseModel.agent == name)
            ))
        return sum(self._end_lease(jid, tid, "released", now, False) for jid, tid in held)

    def lease_endings(self, campaign_id: int) -> dict[int, dict[str, int]]:
        with self.db.read() as s:
            if s.get(CampaignModel, campaign_id) is None:
                raise NotFound(f"campaign {campaign_id} not found")
            rows = s.execute(
                select(LeaseModel.trial_id, LeaseModel.end_reason, func.count())
                .join(TrialModel, TrialModel.id == LeaseModel.trial_id)
                .where(TrialModel.campaign_id == campaign_id,
                       LeaseModel.end_reason.in_(LEASE_LOSSES))
                .group_by(LeaseModel.trial_id, LeaseModel.end_reason)
            ).all()
        out: dict[int, dict[str, int]] = {}
        for trial_id, reason, n in rows:
            out.setdefault(int(trial_id), dict.fromkeys(LEASE_LOSSES, 0))[reason] = int(n)
        return out
    # -- group commit -----------------------------------------------------------------------

    def batch(self) -> AbstractContextManager[None]:
        return self.db.batch()

    # -- housekeeping -----------------------------------------------------------------------

    def ping(self) -> None:
        self.db.ping()

    def close(self) -> None:
        self.db.dispose()
