"""The server's Zenoh side: job pulls, result reports and agent liveliness, for one Engine.

:class:`Dispatcher` opens one Zenoh session (``zenoh_config``) and declares

* a queryable on ``<prefix>/v1/jobs/pull``: JobRequest → JobReply (``Engine.pull_job``);
* a queryable on ``<prefix>/v1/results/report``: ExecutionResult (metrics or a failure) →
  ResultAck (``Engine.report_execution``, idempotent on (trial, index), a failure on (job,
  index));
* a queryable on ``<prefix>/v1/jobs/renew``: LeaseRenew → LeaseState (``Engine.renew_lease``,
  an agent's heartbeat while an execution runs);
* only queries on exactly these keys are served; a wildcard query that matches them (such as
  ``apetune/**``) gets an ``invalid`` error reply;
* a liveliness subscriber (with history) on ``<prefix>/v1/agents/*``: PUT → the agent is
  online (``Engine.agents_present``), DELETE → ``agent_lost`` (offline, leases released) once a
  liveliness query confirms that no token of that name is left; every
  ``PRESENCE_REFRESH_SECONDS`` the names with a token are confirmed again, so that ``online``
  goes stale when this server dies.

Before the engine sees a request, its ``credential`` is checked (``Engine.identity``,
``service.identity``): a refused one gets an ``unauthorized`` error reply and nothing is leased
or stored.

Threading contract: Zenoh invokes the callbacks on its own threads, which must not block, so
each callback only hands the query to a worker pool; a worker decodes, calls the engine (which
only touches the database; the tuner runs in the engine's own worker), replies exactly once and
then drops the query, so the requester never waits for its timeout. Liveliness events go to a
single-thread executor so that an agent's PUT and DELETE reach the engine in order.

Every failure becomes an ErrorReply (an err reply) and the dispatcher keeps serving: malformed
payloads and wrong versions (``robot_agent.contract.messages.ProtocolError``), unknown job ids
(``Engine.UnknownJob``), engine ValueErrors (``invalid``) and anything else (``internal``,
logged with its traceback).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import zenoh

from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config, zenoh_error
from service.group_commit import GroupCommit, GroupStats

if TYPE_CHECKING:
    from service.engine import Engine
    from service.settings import Settings

log = logging.getLogger("apetune.dispatch")

GROUP_BATCHES_POSTGRESQL = 4
"""Group commits in flight at once on PostgreSQL (row locks let them overlap; SQLite: one)."""
DISPATCH_WORKERS = 64
"""Threads serving pulls and reports by default. Each request holds one while it waits for
its group commit, so the workers bound a batch: with 16, 50 busy agents got batches of ~8
calls, and SQLite's fixed cost per transaction (the write slot, BEGIN, COMMIT: ~4 ms of ~17)
was paid for every 8; with 64, batches of ~24 and ×1.2-1.4 the executions/s
(``benchmarks/bench_load.py``, docs/BENCHMARKS.md). Idle workers cost nothing but a stack."""

def server_config(settings: Settings) -> zenoh.Config:
    """The server's Zenoh config from settings (``zenoh_mode``, ``zenoh_listen``, ...)."""
    mode = settings.zenoh_mode
    return zenoh_config(
        mode=mode,
        # A client cannot listen; it reaches agents through the router it connects to.
        listen=None if mode == "client" else settings.zenoh_listen,
        connect=settings.zenoh_connect,
        config_file=settings.zenoh_config_file,
    )


@dataclass
class DispatchStats:
    """Counters for logs and tests (read without a lock: approximate while serving)."""

    pulls: int = 0
    jobs: int = 0
    reports: int = 0
    failures: int = 0
    renewals: int = 0
    duplicates: int = 0
    #: duplicates whose metrics differed (stored as conflicts)
    conflicts: int = 0
    errors: dict[str, int] = field(default_factory=dict)

    def error(self, code: str) -> None:
        self.errors[code] = self.errors.get(code, 0) + 1


class Dispatcher:
    """Serve an Engine to Zenoh agents. ``start()`` opens the session, ``close()`` ends it.

    ``workers`` bounds concurrent engine calls (default ``settings.dispatch_workers``, else
    ``DISPATCH_WORKERS``). Pulls and reports go through one
    :class:`~service.group_commit.GroupCommit`: while one transaction commits, the requests
    that arrive wait and are committed together in the next (at most
    ``settings.dispatch_group_commit``), and each is answered after that commit;
    ``settings.dispatch_group_batches`` at a time (default one on SQLite,
    ``GROUP_BATCHES_POSTGRESQL`` on PostgreSQL). Beyond ``max_pending`` queries waiting or in
    progress, new ones are answered ``unavailable`` (retryable) at once. ``retry_after`` is the
    hint sent with an empty JobReply (default ``settings.agent_backoff_min_seconds``).
    """

    def __init__(
        self,
        engine: Engine,
        settings: Settings,
        *,
        workers: int | None = None,
        max_pending: int = 256,
        retry_after: float | None = None,
        config: zenoh.Config | None = None,
    ) -> None:
        # Imported here, not at module level: the agent imports zenoh_config from this module
        # and must not need the server's database stack to do so.
        from sqlalchemy.exc import DBAPIError

        from service import engine as engine_module
        from service.identity import Unauthorized

        self._unauthorized = Unauthorized
        self._db_errors: tuple[type[BaseException], ...] = (DBAPIError,)
        self._engine = engine
        self._settings = settings
        self._types = engine_module
        self.keys = wire.KeyExprs(settings.zenoh_key_prefix)
        self._config = config
        if workers is None:
            workers = settings.dispatch_workers or DISPATCH_WORKERS
        self._workers = max(1, int(workers))
        # SQLite has one writer at a time: a second batch would only wait for the first.
        batches = settings.dispatch_group_batches or (
            1 if settings.is_sqlite else GROUP_BATCHES_POSTGRESQL)
        self._group = GroupCommit(engine.batch, max_batch=settings.dispatch_group_commit,
                                  batches=batches)
        self._max_pending = max(1, int(max_pending))
        self._pending = 0
        self._retry_after = float(
            settings.agent_backoff_min_seconds if retry_after is None else retry_after
        )
        self.stats = DispatchStats()
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._pool: ThreadPoolExecutor | None = None
        self._events: ThreadPoolExecutor | None = None
        # Liveliness, touched on the events thread only: names with a token, and those of them
        # whose stored row says so (a token may come before the agent's first pull).
        self._live: set[str] = set()
        self._marked: set[str] = set()
        self._presence_stop = threading.Event()
        self._presence_thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closing = False

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("dispatcher is not started")
        return self._session

    @property
    def group_stats(self) -> GroupStats:
        """Batches and calls of the group commit so far (``service.group_commit``)."""
        return self._group.stats

    def start(self) -> None:
        """Open the session and declare the queryables and the liveliness subscriber.

        Raises ValueError when the session cannot be opened (port taken, bad config).
        """
        if self._session is not None:
            return
        conf = self._config if self._config is not None else server_config(self._settings)
        self._pool = ThreadPoolExecutor(self._workers, thread_name_prefix="apetune-dispatch")
        self._events = ThreadPoolExecutor(1, thread_name_prefix="apetune-liveliness")
        try:
            self._session = zenoh.open(conf)
        except zenoh.ZError as exc:
            self._shutdown_pools()
            raise ValueError(f"cannot open the Zenoh session: {zenoh_error(exc)}") from None
        self._closing = False
        s = self._session
        self._declared = [
            s.declare_queryable(self.keys.jobs_pull, self._on_pull),
            s.declare_queryable(self.keys.results_report, self._on_report),
            s.declare_queryable(self.keys.jobs_renew, self._on_renew),
            s.liveliness().declare_subscriber(
                self.keys.agents_all, self._on_liveliness, history=True
            ),
        ]
        self._presence_stop.clear()
        self._presence_thread = threading.Thread(
            target=self._refresh_presence, name="apetune-presence", daemon=True)
        self._presence_thread.start()
        log.info(
            "zenoh %s session %s listening on %s, connecting to %s",
            self._settings.zenoh_mode,
            s.zid(),
            self._settings.zenoh_listen,
            self._settings.zenoh_connect or "nothing",
        )

    def close(self) -> None:
        """Stop serving: refuse new queries, finish the ones in flight, close the session.

        Idempotent. Without it the process hangs at exit (Zenoh holds callback threads).
        """
        with self._lock:
            if self._session is None:
                return
            self._closing = True
            session, self._session = self._session, None
        self._presence_stop.set()
        if self._presence_thread is not None:
            self._presence_thread.join()
            self._presence_thread = None
        for entity in self._declared:
            with contextlib.suppress(zenoh.ZError):  # already gone with a closing session
                entity.undeclare()
        self._declared = []
        # Queries already handed over still get their reply: the session closes afterwards.
        self._shutdown_pools()
        session.close()
        log.info("zenoh session closed")

    def _shutdown_pools(self) -> None:
        for pool in (self._pool, self._events):
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=False)
        self._pool = self._events = None

    def __enter__(self) -> Dispatcher:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- Zenoh callbacks (Zenoh threads: hand over, never block) ---------------------------

    def _on_pull(self, query: zenoh.Query) -> None:
        self._hand_over(query, self._serve_pull)

    def _on_report(self, query: zenoh.Query) -> None:
        self._hand_over(query, self._serve_report)

    def _on_renew(self, query: zenoh.Query) -> None:
        self._hand_over(query, self._serve_renew)

    def _hand_over(self, query: zenoh.Query, serve: Callable[[bytes | None], tuple[bool, bytes]]):
        pool = self._pool
        key = str(query.key_expr)
        if key not in (self.keys.jobs_pull, self.keys.results_report, self.keys.jobs_renew):
            # A wildcard query (``apetune/**``) also reaches this queryable; answering it would
            # lease work to whoever sprayed the key space, and the reply would carry the
            # wildcard. Only the exact key expressions are served.
            self.stats.error("invalid")
            message = f"query the exact key expression, not {key[:100]!r}"
            self._reply(query, False, wire.encode(wire.error_reply("invalid", message)))
            return
        if self._closing or pool is None:
            self._reply(query, False, wire.encode(wire.error_reply("unavailable", "shutting down")))
            return
        with self._lock:
            busy = self._pending >= self._max_pending
            if not busy:
                self._pending += 1
        if busy:
            # Backpressure: a query queued behind hundreds of others would reach the engine after
            # its requester timed out (and a pull would then lease a trial to nobody).
            self.stats.error("unavailable")
            self._reply(query, False, wire.encode(wire.error_reply("unavailable", "server busy")))
            return
        try:
            pool.submit(self._answer, query, serve)
        except RuntimeError:  # the pool shut down between the check and the submit
            self._done()
            self._reply(query, False, wire.encode(wire.error_reply("unavailable", "shutting down")))

    def _done(self) -> None:
        with self._lock:
            self._pending -= 1

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        name = self.keys.agent_name(str(sample.key_expr))
        events = self._events
        if name is None or events is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        # RuntimeError: shutting down; the engine's leases then expire on their own.
        with contextlib.suppress(RuntimeError):
            events.submit(self._agent_event, name, alive)

    # -- workers ----------------------------------------------------------------------------

    def _answer(self, query: zenoh.Query, serve: Callable[[bytes | None], tuple[bool, bytes]]):
        """Decode, serve, reply exactly once, drop the query (whatever happens)."""
        try:
            payload = query.payload
            data = bytes(payload) if payload is not None else None
            ok, body = serve(data)
        except Exception:  # a bug in serve itself; the agent must still get an answer
            log.exception("unexpected failure serving %s", query.key_expr)
            ok, body = False, wire.encode(wire.error_reply("internal", "unexpected server error"))
        finally:
            self._done()
        self._reply(query, ok, body)

    @staticmethod
    def _reply(query: zenoh.Query, ok: bool, body: bytes) -> None:
        try:
            if ok:
                query.reply(query.key_expr, body)
            else:
                query.reply_err(body)
        except zenoh.ZError as exc:  # requester gone or session closing: nothing to answer
            log.debug("could not reply to %s: %s", query.key_expr, exc)
        finally:
            # Dropping finalises the query; a live Query keeps the requester waiting.
            query.drop()

    def _fail(self, code: str, message: str) -> tuple[bool, bytes]:
        self.stats.error(code)
        log.warning("error reply %s: %s", code, message)
        return False, wire.encode(wire.error_reply(code, message))

    def _decoded(self, decode: Callable[[bytes | None], Any], data: bytes | None
                 ) -> tuple[Any, tuple[bool, bytes] | None]:
        """``(message, None)``, or ``(None, error reply)`` for a payload the contract refuses."""
        try:
            return decode(data), None
        except wire.ProtocolError as exc:
            return None, self._fail(exc.code, exc.message)

    def _guarded(self, op: str, who: object, call: Callable[[], Any], job_id: object = None
                 ) -> tuple[Any, tuple[bool, bytes] | None]:
        """``(call(), None)``, or ``(None, error reply)``: the one mapping of the engine's
        exceptions to the wire's error codes (PROTOCOL.md §3.5), for pulls, reports and renewals.
        Only ``unavailable`` and ``internal`` are retryable; a bug is logged with its traceback."""
        try:
            return call(), None
        except self._unauthorized as exc:
            return None, self._fail("unauthorized", str(exc))
        except self._types.UnknownJob as exc:
            return None, self._fail("unknown_job", str(exc) or f"unknown job {job_id}")
        except ValueError as exc:  # InvalidReport: another trial's or agent's job, a bad index
            return None, self._fail("invalid", str(exc))
        except self._db_errors as exc:
            log.warning("database error in %s: %s", op, exc)
            return None, self._fail("unavailable", f"database unavailable: {type(exc).__name__}")
        except Exception as exc:
            log.exception("%s failed for %s", op, who)
            return None, self._fail("internal", f"{op} failed: {type(exc).__name__}: {exc}")

    def _serve_pull(self, data: bytes | None) -> tuple[bool, bytes]:
        self.stats.pulls += 1
        request, refused = self._decoded(wire.decode_job_request, data)
        if refused:
            return refused

        def pull() -> Any:
            self._engine.identity.check(request.agent, request.credential)
            return self._group.run(lambda: self._engine.pull_job(request))

        job, refused = self._guarded("pull_job", request.agent, pull)
        if refused:
            return refused
        events = self._events
        if events is not None:  # its first pull may come after its token: mark it online
            with contextlib.suppress(RuntimeError):
                events.submit(self._mark_present, request.agent)
        if job is None:
            reply = wire.JobReply(job=None, retry_after=self._retry_after)
        else:
            reply = wire.JobReply(job=job, retry_after=0.0)
            self.stats.jobs += 1
        return True, wire.encode(reply)

    def _serve_report(self, data: bytes | None) -> tuple[bool, bytes]:
        self.stats.reports += 1
        result, refused = self._decoded(wire.decode_execution_result, data)
        if refused:
            return refused

        def report() -> Any:
            self._engine.identity.check(result.agent, result.credential)
            return self._group.run(lambda: self._engine.report_execution(result))

        ack, refused = self._guarded("report_execution", f"{result.trial_id}/{result.index}",
                                     report, result.job_id)
        if refused:
            return refused
        if ack.status == "duplicate":
            self.stats.duplicates += 1
        elif result.failure is not None:
            self.stats.failures += 1
        if ack.conflict:
            self.stats.conflicts += 1
        return True, wire.encode(ack)

    def _serve_renew(self, data: bytes | None) -> tuple[bool, bytes]:
        self.stats.renewals += 1
        request, refused = self._decoded(wire.decode_lease_renew, data)
        if refused:
            return refused

        def renew() -> Any:
            self._engine.identity.check(request.agent, request.credential)
            return self._engine.renew_lease(request)

        state, refused = self._guarded("renew_lease", request.job_id, renew, request.job_id)
        if refused:
            return refused
        return True, wire.encode(state)

    def _agent_event(self, name: str, alive: bool) -> None:
        """On the events thread: a token of ``name`` appeared (PUT) or went (DELETE)."""
        try:
            if alive:
                self._live.add(name)
                self._marked.discard(name)
                self._mark_present(name)
                log.info("agent %s joined", name)
                return
            if self._token_left(name):
                # Zenoh sends DELETE when the last token of a key goes; a second session under
                # the same name withdrawing its own must not release the first one's lease.
                log.warning("agent %s: a token went but another of that name remains", name)
                return
            self._live.discard(name)
            self._marked.discard(name)
            released = self._engine.agent_lost(name)
            log.info("agent %s left; %d lease(s) released", name, released)
        except Exception:
            log.exception("liveliness event for %s failed", name)

    def _token_left(self, name: str) -> bool:
        """Whether a liveliness token of ``name`` is still declared somewhere."""
        session = self._session
        if session is None:
            return False
        try:
            replies = session.liveliness().get(self.keys.agent(name), timeout=2.0)
            return any(r.ok is not None for r in replies)
        except zenoh.ZError:
            return False

    def _mark_present(self, name: str) -> None:
        """On the events thread: store ``name`` online if it has a token and is not marked."""
        if name not in self._live or name in self._marked:
            return
        try:
            if self._engine.agents_present([name]):
                self._marked.add(name)
        except Exception:
            log.exception("could not mark agent %s online", name)

    def _refresh_presence(self) -> None:
        """Every PRESENCE_REFRESH_SECONDS, confirm the names with a token (on the events
        thread, in order with their PUT and DELETE)."""
        period = self._types.PRESENCE_REFRESH_SECONDS
        while not self._presence_stop.wait(period):
            events = self._events
            if events is None:
                return
            with contextlib.suppress(RuntimeError):
                events.submit(self._confirm_presence)

    def _confirm_presence(self) -> None:
        try:
            if self._live:
                self._engine.agents_present(sorted(self._live))
                self._marked |= self._live
        except Exception:
            log.exception("could not confirm the agents' liveliness")
