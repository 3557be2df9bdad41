"""The service's tables (SQLAlchemy 2.x declarative) and database connections.

Tables
------
``campaigns``   one row per campaign (spec, status, error). ``kind`` is ``tuning`` for a campaign
                the tuner drives, or ``validation`` for the fresh, ground-truth executions of
                a finished campaign's best θ: then ``parent_id`` names that campaign and its
                single trial holds the fixed θ (``service.storage.SqlStore.create_validation``).
``trials``      one row per θ a campaign asked for: seq (1, 2, ... per campaign), θ, physical
                params, state (queued -> leased -> completed, or cancelled), trial means.
``executions``  one row per reported execution; UNIQUE(trial_id, exec_index) is what makes a
                repeated or late report idempotent.
``execution_failures``  one row per failed attempt of an execution (code, one-line reason,
                the program's output tail); UNIQUE(job_id, exec_index) makes a repeated
                failure report idempotent. Never metrics: a failed attempt has none.
``execution_conflicts``  one row per second, *different* result for an execution already in
                ``executions`` (the agent, its metrics, when; what the campaign's conflict policy
                did). Its own table, so the executions table and its uniqueness stay as they are.
``agents``      robot agents seen by the server, with their capabilities; ``online`` and
                ``presence_at`` come from their Zenoh liveliness tokens only.
``agent_credentials``  credentials issued per agent name (``service.identity``): the SHA-256
                of each secret, never the secret; revoked ones keep their row.
``leases``      one row per job handed to an agent: which execution indices it covers, until when.

Connections
-----------
:class:`Database` wraps an :class:`sqlalchemy.Engine` and hands out sessions through ``read()``
and ``write()``. Every write runs in one transaction, and:

- **SQLite**: WAL journal (readers never block the writer), ``foreign_keys=ON``,
  ``busy_timeout``; writes are serialised by one :class:`WriteLock` per database file (a
  lock for this process's threads, and an ``flock`` on ``<file>-writer`` for other processes:
  the server's engine process, a second server), and each write transaction starts with
  ``BEGIN IMMEDIATE``. The lock means writers never race for SQLite's single writer slot (so
  never see "database is locked", and never sleep in SQLite's busy handler); IMMEDIATE takes
  the slot up front, so a transaction that reads then writes cannot be refused halfway by a
  process that does not take the lock (an old server, the ``sqlite3`` shell): it waits up to
  ``busy_timeout`` at BEGIN instead.
- **PostgreSQL** (``postgresql+psycopg://``): no process lock; the store relies on row locks
  (``SELECT ... FOR UPDATE [SKIP LOCKED]``) at READ COMMITTED.

Durability (chosen settings)
----------------------------
An agent gets its acknowledgement only after the transaction that stored its report has
committed, so a ``kill -9`` of the server loses no acknowledged result (tests/e2e kill it in
the middle of a burst of concurrent reports).

- **SQLite**: ``synchronous=NORMAL`` in WAL mode: a commit appends to the WAL without an fsync
  (the WAL is fsynced at checkpoints). A commit is in the operating system's hands when it
  returns, so the server's own crash loses nothing; only a power loss or kernel crash can drop
  the last commits (then those executions are missing again and are re-leased and re-run with
  the same seeds). ``FULL`` would cost an fsync per report. There is no per-commit fsync to
  share, but group commit (``Database.batch``) still saves a BEGIN IMMEDIATE, a COMMIT and a
  pass of the process lock per request; one batch at a time, SQLite's one writer.
- **PostgreSQL**: the server's defaults, ``synchronous_commit=on`` (a commit returns once its
  WAL record is flushed: ~7 ms on this machine's disk, 0.1 ms with ``off``, which would lose
  acknowledged commits if PostgreSQL itself crashed, so we do not use it). Group commit: the
  dispatcher runs the pulls and reports that wait at the same moment in one transaction
  (``Database.batch``; ``service.group_commit``), a few such batches at
  once (PostgreSQL also flushes concurrent commits together); every acknowledgement still
  waits for the commit that stored it.

All timestamps are timezone-aware UTC in Python. SQLite stores them as naive UTC text, so SQL
comparisons of timestamps (lease expiry) stay correct there too.
"""

from __future__ import annotations

import fcntl
import logging
import os
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    URL,
    BigInteger,
    Boolean,
    DateTime,
    Dialect,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    false,
    make_url,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column
from sqlalchemy.pool import StaticPool
from sqlalchemy.types import TypeDecorator

log = logging.getLogger("apetune.storage")

WRITE_OPTION = "apetune_write"
"""Execution option marking a connection used for a write transaction (SQLite: BEGIN IMMEDIATE)."""


class BatchAborted(Exception):
    """A ``Database.batch()`` was rolled back because one of its statements failed."""


def utcnow() -> datetime:
    """The current time, timezone-aware UTC (the only kind of datetime the service stores)."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp that is always timezone-aware UTC in Python, whatever the backend stores."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}; the service only stores aware UTC times")
        value = value.astimezone(UTC)
        # SQLite has no time zones: store naive UTC so that text comparisons order correctly.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base of all service tables."""


class CampaignModel(Base):
    __tablename__ = "campaigns"
    __table_args__ = (
        # The campaign list counts campaigns of a kind and finds the newest one per system,
        # context and objective (its suggested comparisons) from this index alone.
        Index("ix_campaigns_kind_target", "kind", "system", "context", "objective", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    system: Mapped[str] = mapped_column(String(32))
    #: sensor model for ``sim`` (DN, DNR, DNRC), environment for ``vo``/``lo``
    context: Mapped[str] = mapped_column(String(32))
    objective: Mapped[str] = mapped_column(String(8))
    strategy: Mapped[str] = mapped_column(String(16))
    strategy_options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    #: campaign options beyond the budget (``tuner.campaign``): ``baseline`` θ, ``warm_start``
    #: θ list and the campaigns they came from (``warm_from``)
    options: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=dict)
    #: why the campaign completed before its budget (its stop rule), else None
    stop_reason: Mapped[str | None] = mapped_column(Text, default=None)
    budget: Mapped[int] = mapped_column(Integer)
    executions_per_trial: Mapped[int] = mapped_column(Integer)
    parallel_trials: Mapped[int] = mapped_column(Integer)
    # Seeds go up to 2**32 - 1, beyond a signed 32-bit INTEGER on PostgreSQL.
    seed: Mapped[int] = mapped_column(BigInteger)
    #: pending | running | completed | cancelled | failed
    status: Mapped[str] = mapped_column(String(16), index=True)
    error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    #: tuning | validation (see the module docstring)
    kind: Mapped[str] = mapped_column(String(16), default="tuning", server_default="tuning")
    #: for a validation: the campaign whose best θ it re-runs
    parent_id: Mapped[int | None] = mapped_column(
        ForeignKey("campaigns.id", ondelete="CASCADE"), default=None, index=True
    )


class TrialModel(Base):
    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("campaign_id", "seq", name="uq_trial_campaign_seq"),
        # take_lease scans queued trials in id order.
        Index("ix_trials_state_id", "state", "id"),
        Index("ix_trials_campaign_state", "campaign_id", "state"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id", ondelete="CASCADE"))
    #: 1, 2, ... in the order the campaign asked for them
    seq: Mapped[int] = mapped_column(Integer)
    #: normalised θ in [-1, 1]^dim (model space of the strategy)
    theta: Mapped[list[float]] = mapped_column(JSON)
    #: physical parameters ``space_for(system).to_physical(theta)``
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: queued | leased | completed | cancelled
    state: Mapped[str] = mapped_column(String(16))
    #: trial mean of the campaign's objective (raw units); None until completed or if invalid
    objective_value: Mapped[float | None] = mapped_column(Float, default=None)
    #: trial means over executions, metric name -> value (None while running, or where a
    #: metric is undefined); a new metric needs no new column
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=None)
    #: an execution received no observation (Sec. IV-D); excluded from "best"
    dropped: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime)
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    #: executions this trial runs (None: the campaign's ``executions_per_trial``); adaptive
    #: campaigns start low and raise it (``Store.extend_trial``)
    executions_target: Mapped[int | None] = mapped_column(Integer, default=None)
    #: completed, but the engine has still to decide whether it gets more executions
    racing: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    #: expected improvement / |best| when the strategy proposed this θ (the stop rule's
    #: evidence; None: not a model proposal, or the campaign has no stop rule)
    proposal_ei: Mapped[float | None] = mapped_column(Float, default=None)
    #: dropped because an execution index kept failing (the campaign's failure rule)
    failed: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class ExecutionModel(Base):
    __tablename__ = "executions"
    __table_args__ = (UniqueConstraint("trial_id", "exec_index", name="uq_execution_trial_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    # "index" is an SQL keyword; the column gets a plain name, the attribute keeps the domain one.
    index: Mapped[int] = mapped_column("exec_index", Integer)
    #: metric name -> value as reported (``perception.metrics.METRICS``; None = undefined)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    agent: Mapped[str] = mapped_column(String(200))
    job_id: Mapped[str | None] = mapped_column(String(64), default=None)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime)


class ExecutionFailureModel(Base):
    __tablename__ = "execution_failures"
    __table_args__ = (
        UniqueConstraint("job_id", "exec_index", name="uq_execution_failure_job_index"),
        Index("ix_execution_failures_trial", "trial_id", "exec_index"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column("exec_index", Integer)
    #: robot_agent.contract.messages.FAILURE_CODES
    code: Mapped[str] = mapped_column(String(32))
    #: one line, at most MAX_REASON_CHARS characters
    reason: Mapped[str] = mapped_column(Text)
    #: the end of the program's stdout/stderr, at most TAIL_BYTES bytes of UTF-8
    output_tail: Mapped[str] = mapped_column(Text, default="")
    agent: Mapped[str] = mapped_column(String(200))
    job_id: Mapped[str] = mapped_column(String(64))
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime)


class ConflictModel(Base):
    __tablename__ = "execution_conflicts"
    __table_args__ = (Index("ix_execution_conflicts_trial", "trial_id", "exec_index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column("exec_index", Integer)
    #: metric name -> value as the second report gave it (as ``executions.metrics``)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    agent: Mapped[str] = mapped_column(String(200))
    job_id: Mapped[str | None] = mapped_column(String(64), default=None)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime)
    #: kept | dropped | rerun (``service.storage.records.CONFLICT_POLICIES``)
    action: Mapped[str] = mapped_column(String(16))
    #: the trial queued with the same θ when the action was ``rerun``
    rerun_trial_id: Mapped[int | None] = mapped_column(
        ForeignKey("trials.id", ondelete="SET NULL"), default=None)


class AgentModel(Base):
    __tablename__ = "agents"

    name: Mapped[str] = mapped_column(String(200), primary_key=True)
    #: ``{"systems": [...], "contexts": {system: [...]}}``
    capabilities: Mapped[dict[str, Any]] = mapped_column(JSON)
    has_ground_truth: Mapped[bool] = mapped_column(Boolean, default=False)
    #: a liveliness token of this name was declared when a server last looked (written by
    #: liveliness events only, never by requests)
    online: Mapped[bool] = mapped_column(Boolean, default=True)
    first_seen: Mapped[datetime] = mapped_column(UTCDateTime)
    #: its last job pull, at most a refresh period stale (liveliness does not change it)
    last_seen: Mapped[datetime] = mapped_column(UTCDateTime)
    #: when a server last confirmed its token (every ``PRESENCE_REFRESH_SECONDS``); an
    #: ``online`` older than a few periods belongs to a server that died (None: never)
    presence_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)


class AgentCredentialModel(Base):
    __tablename__ = "agent_credentials"

    #: the credential's public id (shown, revoked by it); also the token's first part
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    #: the agent name it authenticates (need not be a registered agent yet)
    agent: Mapped[str] = mapped_column(String(200), index=True)
    #: SHA-256 (hex) of the whole token: a random 256-bit secret needs no slow hash
    secret_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)


class LeaseModel(Base):
    __tablename__ = "leases"
    __table_args__ = (
        Index("ix_leases_active_expires", "active", "expires_at"),
        Index("ix_leases_trial", "trial_id"),
        Index("ix_leases_agent_active", "agent", "active"),
    )

    #: the job id handed to the agent (uuid4 hex)
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", ondelete="CASCADE"))
    agent: Mapped[str] = mapped_column(String(200))
    #: execution indices this job covers (those missing when it was leased)
    executions: Mapped[list[int]] = mapped_column(JSON)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime)
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime, default=None)
    #: done | completed | expired | released | cancelled | superseded | failed
    end_reason: Mapped[str | None] = mapped_column(String(16), default=None)
    #: indices that failed under this job (settled for it: re-run under another lease); kept
    #: on the lease so that a report settles it without reading the failures
    failed: Mapped[list[int] | None] = mapped_column(JSON, default=None)


class WriteLock:
    """The write lock of one SQLite database file: a reentrant lock for this process's
    threads, and for a file on disk also an exclusive ``flock`` on ``<file>-writer`` held
    while the outermost holder holds it, for other processes (the server's engine process,
    ``service.engine_process``; a second server on the file).

    Why the file lock, when ``BEGIN IMMEDIATE`` already excludes other processes: SQLite's
    busy handler waits for the write slot by sleeping 1, 2, 5, 10, ... ms and trying again, so
    against a process that commits back to back (a dispatcher under load) a writer of another
    process waited 100s of ms, or until ``busy_timeout``. ``flock`` waits in the kernel and
    wakes when the slot is released."""

    def __init__(self, path: Path | None) -> None:
        self._threads = threading.RLock()
        self._path = path
        self._fd: int | None = None
        self._depth = 0

    def __enter__(self) -> WriteLock:
        self._threads.acquire()
        if self._depth == 0 and self._path is not None:
            try:
                if self._fd is None:
                    self._fd = self._open()
                if self._fd is not None:
                    fcntl.flock(self._fd, fcntl.LOCK_EX)
            except BaseException:
                self._threads.release()
                raise
        self._depth += 1
        return self

    def _open(self) -> int | None:
        """The lock file's descriptor; None where it cannot be created (a read-only directory):
        then only ``BEGIN IMMEDIATE`` and ``busy_timeout`` order the processes, as before."""
        assert self._path is not None
        try:
            # O_CLOEXEC: a program the server starts must not inherit (and so hold) the lock
            return os.open(self._path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            log.warning("cannot open the SQLite write lock %s (%s); relying on busy_timeout",
                        self._path, exc.strerror)
            self._path = None
            return None

    def __exit__(self, *exc: object) -> None:
        self._depth -= 1
        try:
            if self._depth == 0 and self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._threads.release()


# One lock per SQLite database *file*: two Database objects on one file (an old and a new
# engine during a restart, a benchmark next to a server) must still take turns.
_SQLITE_LOCKS: dict[str, WriteLock] = {}
_SQLITE_LOCKS_GUARD = threading.Lock()


def is_memory_sqlite(url: str | URL) -> bool:
    """Whether ``url`` names an in-memory SQLite database, in any of its spellings:
    ``sqlite://``, ``sqlite:///:memory:``, ``sqlite:///file::memory:?uri=true`` and
    ``sqlite:///file:name?mode=memory&uri=true``. Such a database lives on one connection of
    one process: the store keeps one connection, and the server runs its engine on a thread."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return False
    database = parsed.database or ""
    return (database in ("", ":memory:") or database.startswith("file::memory:")
            or parsed.query.get("mode") == "memory")


def _sqlite_lock(key: str, path: Path | None) -> WriteLock:
    with _SQLITE_LOCKS_GUARD:
        return _SQLITE_LOCKS.setdefault(key, WriteLock(path))


class Database:
    """Connections to one database, with the session discipline described in the module doc.

    ``read()`` yields a session inside a transaction that is rolled back at the end (reads only).
    ``write()`` yields a session inside a transaction that commits when the block exits normally
    and rolls back on an exception. Objects stay usable after commit (``expire_on_commit=False``)
    but callers should copy what they need before the block ends.
    """

    def __init__(self, url: str, *, busy_timeout_ms: int = 30_000, echo: bool = False) -> None:
        self.url = make_url(url)
        self.dialect = self.url.get_backend_name()
        if self.dialect not in ("sqlite", "postgresql"):
            raise ValueError(
                f"unsupported database URL {url!r}; use sqlite:///path.db or "
                "postgresql+psycopg://user@host:port/dbname"
            )
        if self.dialect == "postgresql" and self.url.get_driver_name() != "psycopg":
            raise ValueError(
                f"PostgreSQL needs the psycopg 3 driver (postgresql+psycopg://), got {url!r}"
            )
        self.is_sqlite = self.dialect == "sqlite"
        database = self.url.database or ""
        self.is_memory = is_memory_sqlite(self.url)
        kwargs: dict[str, Any] = {"echo": echo}
        if self.is_sqlite:
            # The pool hands a connection to one thread at a time, so sharing across threads is
            # safe; an in-memory database only exists on one connection, hence StaticPool.
            kwargs["connect_args"] = {"check_same_thread": False}
            if self.is_memory:
                kwargs["poolclass"] = StaticPool
            else:
                Path(database).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)
        else:
            kwargs.update(pool_pre_ping=True, pool_size=10, max_overflow=20)
        self.engine: Engine = create_engine(self.url, **kwargs)
        if self.is_sqlite:
            _configure_sqlite(self.engine, busy_timeout_ms, wal=not self.is_memory)
            if self.is_memory:
                self._lock: AbstractContextManager[Any] = _sqlite_lock(
                    ":memory:" + str(id(self)), None)
            else:
                path = Path(database).expanduser().resolve()
                self._lock = _sqlite_lock(str(path), path.with_name(path.name + "-writer"))
        else:
            self._lock = nullcontext()
        self._write_engine = self.engine.execution_options(**{WRITE_OPTION: True})
        self._batch = threading.local()  # .session, .failed: this thread's batch()

        @event.listens_for(self.engine, "handle_error")
        def _failed_in_batch(_context: Any) -> None:
            if getattr(self._batch, "session", None) is not None:
                self._batch.failed = True

        @event.listens_for(self.engine, "before_cursor_execute")
        def _count_changes(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
            # What a write of a batch changed, for write(): any statement but a read (or the
            # BEGIN that the batch's first statement brings, whichever write it is in).
            if getattr(self._batch, "session", None) is not None and not statement.lstrip(
            )[:6].upper().startswith(("SELECT", "BEGIN")):
                self._batch.changes += 1

    @property
    def lock(self) -> AbstractContextManager[Any]:
        """The process-wide write lock of a SQLite file (a no-op context on PostgreSQL)."""
        return self._lock

    @contextmanager
    def read(self) -> Iterator[Session]:
        outer: Session | None = getattr(self._batch, "session", None)
        if outer is not None:
            # Inside this thread's batch, read what the batch wrote: another connection would
            # see the state before it (e.g. a lease that a failure report of the batch ended).
            yield outer
            return
        # One in-memory SQLite connection cannot serve two threads at once: serialise reads too.
        guard = self._lock if self.is_memory else nullcontext()
        # The session begins a transaction at its first query; closing it rolls that back.
        with guard, Session(self.engine, expire_on_commit=False) as session:
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A write transaction; inside this thread's ``batch()``, a part of the batch's
        transaction instead (committed with the batch: the caller acknowledges nothing before
        ``batch()`` has returned; see ``batch()`` for what aborts it)."""
        outer: Session | None = getattr(self._batch, "session", None)
        if outer is not None:
            # No savepoint (a SAVEPOINT and a RELEASE per request were a tenth of a busy
            # dispatcher's CPU): a write that raises after it changed something aborts the
            # whole batch instead, which its caller then runs again write by write. One that
            # raises having only read (an unknown job, a report from the wrong agent: the
            # hostile cases) leaves the batch as it was, so it cannot make others run twice.
            changes = self._batch.changes
            try:
                yield outer
            except BaseException:
                if self._batch.changes != changes or outer.new or outer.dirty or outer.deleted:
                    self._batch.failed = True
                raise
            # Core UPDATEs bypass the ORM's identity map: the next write of the batch must
            # read rows as they are now, as a fresh transaction would. Flushed first: expiring
            # an object discards its unflushed changes (add_trials' "pending" -> "running").
            outer.flush()
            outer.expire_all()
            return
        with (
            self._lock,
            Session(self._write_engine, expire_on_commit=False) as session,
            session.begin(),
        ):
            yield session

    @property
    def in_batch(self) -> bool:
        """Whether this thread is inside ``batch()`` (its writes commit together)."""
        return getattr(self._batch, "session", None) is not None

    @contextmanager
    def batch(self) -> Iterator[None]:
        """Group commit: every ``write()`` of this thread inside the block is part of one
        transaction, committed (one COMMIT, on PostgreSQL one WAL flush) when the block exits
        normally and rolled back as a whole on an exception. Nested batches are refused.

        The batch is aborted with :class:`BatchAborted` at its end, rolled back, when a
        database error happened inside it (even one a write caught, such as a
        unique-constraint violation: on PostgreSQL the transaction may be unusable after it)
        or when a ``write()`` raised after it had changed something (there are no savepoints
        to undo that change alone). The caller must not acknowledge what it did not see
        committed: it runs the writes again one by one.
        """
        if self.in_batch:
            raise RuntimeError("batch() does not nest")
        if self.is_memory:
            # One connection, which reads share: a read's rollback would end the batch. Each
            # write commits on its own, as without a batch.
            yield
            return
        with (
            self._lock,
            Session(self._write_engine, expire_on_commit=False) as session,
            session.begin(),
        ):
            self._batch.session, self._batch.failed, self._batch.changes = session, False, 0
            try:
                yield
                if self._batch.failed:
                    raise BatchAborted("a statement of the batch failed")
            finally:
                self._batch.session = None

    def ping(self) -> None:
        """Raise if the database cannot answer ``SELECT 1``."""
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        """Close pooled connections."""
        self.engine.dispose()


def _configure_sqlite(engine: Engine, busy_timeout_ms: int, *, wal: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # Turn off pysqlite's own implicit (always DEFERRED) BEGIN; the "begin" hook below
        # issues BEGIN itself so that write transactions can be IMMEDIATE.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            cur.execute("PRAGMA foreign_keys = ON")
            if wal:
                cur.execute("PRAGMA journal_mode = WAL")
                # Saves an fsync per commit (one per reported execution). With WAL this stays
                # consistent; only a power loss can drop the last commits, and a lost execution
                # is simply missing again, so its trial is re-leased and re-run.
                cur.execute("PRAGMA synchronous = NORMAL")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        mode = "IMMEDIATE" if conn.get_execution_options().get(WRITE_OPTION) else "DEFERRED"
        conn.exec_driver_sql(f"BEGIN {mode}")
