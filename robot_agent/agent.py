"""The robot agent daemon: pull jobs over Zenoh, run executions, report each until acknowledged.

One :class:`Agent` serves one :class:`~robot_agent.backends.RobotBackend`:

1. open a Zenoh session (client mode by default) connected to the server's endpoint, retrying
   with backoff while the server is not up (``connect_timeout`` bounds that), multicast and
   gossip scouting off;
2. declare the liveliness token ``<prefix>/v1/agents/<name>``: the server sees the agent join,
   and sees it leave within milliseconds when the process dies (the token's transport closes);
3. loop: query ``jobs/pull`` with a JobRequest (name + capabilities); with a job, run each of
   its executions in order and report each one with a query on ``results/report``, retried with
   exponential backoff until the server acknowledges it (a ResultAck ``recorded`` or
   ``duplicate``), so no result is lost while the server restarts; without a job, wait
   ``max(server hint, exponential backoff)`` (with jitter, capped) before pulling again.

Stopping (:meth:`Agent.stop`, wired to SIGINT/SIGTERM by :func:`run_agent`): no new job and no
new execution is started; the execution in progress finishes and its report is retried for up
to ``stop_grace`` seconds; then the token is withdrawn and the session closed. Executions of
the job that were not run are re-leased by the server when the agent's token disappears or the
lease expires. A second signal aborts at once (the session is still closed).

While an execution runs, a thread renews the job's lease (``lease_renew`` on ``jobs/renew``,
every third of the lease), so an execution of minutes keeps a lease of seconds; when the server
answers that the lease ended (trial failed, cancelled, re-leased), the agent reports the
execution in progress and runs no further execution of that job.

A backend that raises does not stop the agent: :class:`~robot_agent.backends.ExecutionFailed`
is reported as a failed execution with its code, reason and output tail, any other exception
with code ``internal`` and its one-line message (a ``metrics`` failure when the metrics are
outside the contract's domains); the server re-runs or drops it by the campaign's rule. A
non-retryable error reply to a report (e.g. ``unknown_job``: its campaign was deleted) drops
that result and the job.
"""

from __future__ import annotations

import contextlib
import logging
import random
import signal
import threading
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType

import zenoh

from robot_agent.backends import ExecutionFailed, RobotBackend
from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config, zenoh_error

log = logging.getLogger("apetune.agent")

#: Bounds of the period (s) at which a running execution's lease is renewed.
RENEW_MIN_SECONDS = 0.5
RENEW_MAX_SECONDS = 60.0


class AgentError(RuntimeError):
    """The agent cannot go on (cannot connect within connect_timeout, job pulls refused)."""


@dataclass
class AgentOptions:
    """How an agent connects and paces itself (all durations in seconds).

    ``connect``: Zenoh endpoints of the server (or of a zenohd router in front of it).
    ``mode``: ``client`` (connects only) or ``peer``. ``zenoh_config_file``: Zenoh's JSON5
    config merged first (user/password, TLS); see ``service.dispatch.zenoh_config``.
    ``connect_timeout``: give up opening the session after this long (None: keep trying).
    ``pull_timeout`` / ``report_timeout``: Zenoh query timeouts. ``backoff_min`` /
    ``backoff_max``: bounds of the exponential backoff between empty pulls and between report
    retries. ``stop_grace``: how long a stopping agent keeps retrying its last report.
    ``credential``: the token the server's admin issued for ``name`` (sent in every request,
    never logged or shown in a repr); None: send none.
    """

    name: str
    connect: list[str]
    mode: str = "client"
    zenoh_config_file: Path | None = None
    key_prefix: str = wire.DEFAULT_KEY_PREFIX
    connect_timeout: float | None = None
    pull_timeout: float = 5.0
    report_timeout: float = 5.0
    backoff_min: float = 0.2
    backoff_max: float = 5.0
    stop_grace: float = 10.0
    credential: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        wire.KeyExprs(self.key_prefix).agent(self.name)  # raises ProtocolError on a bad name
        if self.mode not in ("client", "peer"):
            raise ValueError(f"mode must be client or peer, not {self.mode!r}")
        if not self.connect and self.zenoh_config_file is None:
            raise ValueError("give at least one endpoint to connect to (e.g. tcp/127.0.0.1:7447)")
        if not 0 < self.backoff_min <= self.backoff_max:
            raise ValueError("need 0 < backoff_min <= backoff_max")
        if self.pull_timeout <= 0 or self.report_timeout <= 0:
            raise ValueError("timeouts must be positive")
        if self.credential is not None and not (
            self.credential.strip() and self.credential.isascii() and self.credential.isprintable()
        ):
            raise ValueError("the credential must be printable ASCII text, not empty")


@dataclass
class AgentStats:
    """What the agent did; ``dropped`` counts results given up (non-retryable or on stop),
    ``failures`` executions reported as failed, ``renewals`` lease renewals acknowledged."""

    jobs: int = 0
    executions: int = 0
    recorded: int = 0
    duplicates: int = 0
    #: duplicates whose result differed from the stored one (the server kept it as a conflict)
    conflicts: int = 0
    report_retries: int = 0
    dropped: int = 0
    empty_pulls: int = 0
    failures: int = 0
    renewals: int = 0
    errors: dict[str, int] = field(default_factory=dict)


def _now() -> datetime:
    return datetime.now(UTC)


def _jitter(delay: float) -> float:
    # ±20 % so that a fleet started together does not pull in lock-step.
    return delay * random.uniform(0.8, 1.2)


class Agent:
    """A robot agent; :meth:`run` blocks until :meth:`stop` (from any thread or a signal)."""

    def __init__(self, backend: RobotBackend, options: AgentOptions) -> None:
        self.backend = backend
        self.options = options
        self.keys = wire.KeyExprs(options.key_prefix)
        self.capabilities = backend.capabilities()
        self.stats = AgentStats()
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._request = wire.encode(
            wire.JobRequest(agent=options.name, capabilities=self.capabilities,
                            credential=options.credential)
        )

    # -- control ----------------------------------------------------------------------------

    def stop(self) -> None:
        """Ask the agent to finish (thread- and signal-safe)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self) -> AgentStats:
        """Serve until stopped. Raises AgentError when it cannot connect or pulls are refused.

        The session is closed and the backend released on every exit path.
        """
        conf = zenoh_config(
            mode=self.options.mode,
            connect=self.options.connect,
            config_file=self.options.zenoh_config_file,
        )
        session = self._open(conf)
        if session is None:  # stopped before it could connect
            self.backend.close()
            return self.stats
        self._session = session
        try:
            token = session.liveliness().declare_token(self.keys.agent(self.options.name))
            log.info(
                "agent %s connected to %s; capabilities %s",
                self.options.name,
                self.options.connect,
                self.capabilities.model_dump(),
            )
            try:
                self._loop()
            finally:
                with contextlib.suppress(zenoh.ZError):  # closing the session withdraws it too
                    token.undeclare()
        finally:
            self._session = None
            session.close()
            self.backend.close()
            log.info("agent %s stopped: %s", self.options.name, self.stats)
        return self.stats

    # -- session ----------------------------------------------------------------------------

    def _open(self, conf: zenoh.Config) -> zenoh.Session | None:
        started = time.monotonic()
        delay = self.options.backoff_min
        attempts = 0
        while not self.stopping:
            try:
                return zenoh.open(conf)
            except zenoh.ZError as exc:
                attempts += 1
                waited = time.monotonic() - started
                limit = self.options.connect_timeout
                if limit is not None and waited >= limit:
                    raise AgentError(
                        f"cannot connect to {self.options.connect} after {waited:.1f} s: "
                        f"{zenoh_error(exc)} "
                        "(is the server running? are the Zenoh user/password right?)"
                    ) from None
                # Log the first failure and then every tenth, not a line per retry.
                if attempts == 1 or attempts % 10 == 0:
                    log.warning(
                        "cannot connect to %s yet (%s); retrying", self.options.connect, exc
                    )
                self._stop.wait(_jitter(delay))
                delay = min(self.options.backoff_max, delay * 2)
        return None

    def _query(self, key: str, payload: bytes, timeout: float) -> tuple[str, object]:
        """One query; returns ('ok', bytes), ('error', ErrorReply) or ('none', reason)."""
        assert self._session is not None
        try:
            replies = list(self._session.get(key, payload=payload, timeout=timeout))
        except zenoh.ZError as exc:
            return "none", f"query failed: {zenoh_error(exc)}"
        if not replies:
            return "none", "no server is serving this key"
        # One server per key prefix is the deployment rule; if two answer, the first wins.
        for reply in replies:
            if reply.ok is not None:
                return "ok", bytes(reply.ok.payload)
        err = bytes(replies[0].err.payload)
        try:
            return "error", wire.decode_error_reply(err)
        except wire.ProtocolError:  # Zenoh's own errors ("Timeout") are plain text
            return "none", err.decode("utf-8", "replace") or "error reply"

    # -- main loop ----------------------------------------------------------------------------

    def _loop(self) -> None:
        empty = 0
        unavailable_since: float | None = None
        while not self.stopping:
            kind, body = self._query(self.keys.jobs_pull, self._request, self.options.pull_timeout)
            job: wire.Job | None = None
            hint = 0.0
            if kind == "ok":
                if unavailable_since is not None:
                    log.info("server reachable again")
                    unavailable_since = None
                try:
                    reply = wire.decode_job_reply(body)  # type: ignore[arg-type]
                except wire.ProtocolError as exc:
                    log.error("bad job reply from server: %s", exc)
                    self._count_error(exc.code)
                else:
                    job, hint = reply.job, reply.retry_after
            elif kind == "error":
                error: wire.ErrorReply = body  # type: ignore[assignment]
                self._count_error(error.code)
                log.error("job pull refused: %s: %s", error.code, error.message)
                if not error.retryable:
                    # Our own request is wrong (version, name): retrying cannot help.
                    raise AgentError(f"server refused job pulls: {error.code}: {error.message}")
            else:
                if unavailable_since is None:
                    unavailable_since = time.monotonic()
                    log.warning("server unavailable (%s); will keep trying", body)
            if job is not None:
                empty = 0
                self._run_job(job)
                continue
            self.stats.empty_pulls += 1
            delay = min(self.options.backoff_max, self.options.backoff_min * 2.0**empty)
            empty = min(empty + 1, 30)
            self._stop.wait(min(self.options.backoff_max, max(_jitter(delay), hint)))

    def _run_job(self, job: wire.Job) -> None:
        self.stats.jobs += 1
        if not self.capabilities.can_run(job.system, job.context, akf=job.akf):
            # The server should never do this; let the lease expire rather than fake results.
            log.error(
                "job %s is %s/%s (filter %s), which this robot cannot run", job.job_id,
                job.system, job.context, job.akf,
            )
            return
        log.info(
            "job %s: trial %s, executions %s, lease until %s",
            job.job_id,
            job.trial_id,
            job.executions,
            job.lease_expires_at.isoformat(),
        )
        renewer = _Renewer(self, job)
        try:
            for index, seed in zip(job.executions, job.seeds, strict=True):
                if self.stopping:
                    log.info(
                        "stopping: executions after %s of job %s left to others", index,
                        job.job_id,
                    )
                    return
                if renewer.lost:
                    log.warning("job %s: the server ended its lease; executions from %s on are "
                                "left to it", job.job_id, index)
                    return
                started = _now()
                with renewer.running():
                    metrics, failure = self._execute(job, index, seed)
                finished = _now()
                self.stats.executions += 1
                result = wire.ExecutionResult(
                    job_id=job.job_id,
                    trial_id=job.trial_id,
                    index=index,
                    metrics=metrics,
                    failure=failure,
                    agent=self.options.name,
                    started_at=started,
                    finished_at=finished,
                    credential=self.options.credential,
                )
                if not self._report(result):
                    return  # the job is gone (or we are stopping): do not run the rest
        finally:
            renewer.close()

    def _execute(
        self, job: wire.Job, index: int, seed: int
    ) -> tuple[wire.Metrics | None, wire.Failure | None]:
        """Run one execution: its metrics, or the failure that replaces them. Never raises
        for the backend's sake: a failure is reported and the agent goes on serving."""
        # the preset only when the job names one: backends written before presets take no
        # ``akf`` keyword (and never advertise a preset, so get no such job)
        preset = {} if job.akf == wire.DEFAULT_FILTER else {"akf": job.akf}
        try:
            values = self.backend.run_execution(
                job.params, job.theta, seed, system=job.system, context=job.context, **preset
            )
        except ExecutionFailed as exc:
            self.stats.failures += 1
            log.warning("execution %s of trial %s failed (%s): %s", index, job.trial_id,
                        exc.code, exc.reason)
            return None, wire.Failure(code=exc.code, reason=exc.reason,  # type: ignore[arg-type]
                                      output_tail=exc.output_tail)
        except Exception as exc:  # a bug or a broken robot: reported, never a crash loop
            self.stats.failures += 1
            log.exception("execution %s of trial %s raised", index, job.trial_id)
            return None, wire.Failure(
                code="internal", reason=wire.one_line(f"{type(exc).__name__}: {exc}"),
                output_tail=wire.clip_tail(traceback.format_exc()),
            )
        try:
            return wire.Metrics.from_values(values), None
        except (TypeError, ValueError) as exc:  # metrics the contract cannot carry
            self.stats.failures += 1
            log.error("execution %s of trial %s: metrics out of domain: %s", index,
                      job.trial_id, exc)
            return None, wire.Failure(
                code="metrics", reason=wire.one_line(f"metrics the contract cannot carry: {exc}"),
                output_tail=wire.clip_tail(repr(values)),
            )

    def _report(self, result: wire.ExecutionResult) -> bool:
        """Report until acknowledged. False when given up (non-retryable error, stop grace) or
        when the server says the job's lease ended after a failure report."""
        payload = wire.encode(result)
        delay = self.options.backoff_min
        give_up_at: float | None = None
        attempt = 0
        while True:
            attempt += 1
            kind, body = self._query(self.keys.results_report, payload, self.options.report_timeout)
            if kind == "ok":
                try:
                    ack = wire.decode_result_ack(body)  # type: ignore[arg-type]
                    if attempt > 1:
                        log.info(
                            "report %s/%s acknowledged after %d attempts",
                            result.trial_id,
                            result.index,
                            attempt,
                        )
                except wire.ProtocolError as exc:
                    log.error("bad ack from server: %s", exc)
                    self._count_error(exc.code)
                else:
                    if ack.status == "duplicate":
                        self.stats.duplicates += 1
                    if ack.conflict:
                        # Two runs of one execution (same seed) disagree: worth a look at the
                        # robot; the server stored ours apart and decides what to do.
                        self.stats.conflicts += 1
                        log.warning("result %s/%s differs from the one the server recorded "
                                    "first (kept as a conflict)", result.trial_id, result.index)
                    else:
                        self.stats.recorded += 1
                    if ack.lease_active is False and result.failure is not None:
                        # The failure dropped the trial (or the lease ended): the rest of the
                        # job would be run for nothing.
                        log.info("job %s: lease ended after the failure of execution %s; "
                                 "not running the rest", result.job_id, result.index)
                        return False
                    return True
            elif kind == "error":
                error: wire.ErrorReply = body  # type: ignore[assignment]
                self._count_error(error.code)
                if not error.retryable:
                    log.error(
                        "server refused result %s/%s: %s: %s; dropping it",
                        result.trial_id,
                        result.index,
                        error.code,
                        error.message,
                    )
                    self.stats.dropped += 1
                    return False
                log.warning(
                    "report %s/%s: %s, retrying", result.trial_id, result.index, error.message
                )
            elif attempt == 1 or attempt % 10 == 0:  # an outage is one line, not one per retry
                log.warning(
                    "report %s/%s not acknowledged (%s); retrying (attempt %d)",
                    result.trial_id,
                    result.index,
                    body,
                    attempt,
                )
            if self.stopping:
                give_up_at = give_up_at or time.monotonic() + self.options.stop_grace
                if time.monotonic() >= give_up_at:
                    log.warning(
                        "stopping: gave up reporting %s/%s; the server will re-run it",
                        result.trial_id,
                        result.index,
                    )
                    self.stats.dropped += 1
                    return False
            self.stats.report_retries += 1
            # Not self._stop.wait: a stopping agent still retries (until its grace runs out).
            time.sleep(_jitter(delay))
            delay = min(self.options.backoff_max, delay * 2)

    def _count_error(self, code: str) -> None:
        self.stats.errors[code] = self.stats.errors.get(code, 0) + 1


class _Renewer:
    """Renews a job's lease while one of its executions runs (``lease_renew`` on
    ``jobs/renew``), every third of the lease as the job states it (at least every
    ``RENEW_MIN_SECONDS``, at most every ``RENEW_MAX_SECONDS``), so an execution longer than the
    server's lease keeps it. ``lost`` turns True when the server answers that the lease ended;
    a server without the queryable (an older release) is simply not renewed."""

    def __init__(self, agent: Agent, job: wire.Job) -> None:
        self._agent = agent
        self._payload = wire.encode(wire.LeaseRenew(job_id=job.job_id, agent=agent.options.name,
                                                    credential=agent.options.credential))
        left = (job.lease_expires_at - _now()).total_seconds()
        # A clock skewed against the server's only makes renewals more frequent.
        self.interval = min(RENEW_MAX_SECONDS, max(RENEW_MIN_SECONDS, left / 3.0))
        self.job_id = job.job_id
        self.lost = False
        self._busy = threading.Event()
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    @contextmanager
    def running(self) -> Iterator[None]:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, daemon=True,
                                            name=f"apetune-renew-{self.job_id[:8]}")
            self._thread.start()
        self._busy.set()
        try:
            yield
        finally:
            self._busy.clear()

    def close(self) -> None:
        self._closed.set()
        self._busy.set()  # wake the loop so that it sees closed
        if self._thread is not None:
            self._thread.join(self._agent.options.pull_timeout + 1.0)

    def _loop(self) -> None:
        while not self._closed.is_set():
            self._busy.wait()
            if self._closed.wait(self.interval) or self.lost:
                return
            if self._busy.is_set():
                self._renew()

    def _renew(self) -> None:
        kind, body = self._agent._query(self._agent.keys.jobs_renew, self._payload,
                                        self._agent.options.pull_timeout)
        if kind == "ok":
            try:
                state = wire.decode_lease_state(body)  # type: ignore[arg-type]
            except wire.ProtocolError as exc:
                log.error("bad lease state from server: %s", exc)
                return
            self._agent.stats.renewals += 1
            if not state.active:
                log.warning("job %s: lease ended on the server", self.job_id)
                self.lost = True
        elif kind == "error":
            error: wire.ErrorReply = body  # type: ignore[assignment]
            self._agent._count_error(error.code)
            if not error.retryable:
                log.warning("job %s: lease renewal refused: %s: %s", self.job_id, error.code,
                            error.message)
                self.lost = True
        else:
            log.debug("job %s: lease not renewed (%s)", self.job_id, body)


@contextmanager
def stop_on_signals(agent: Agent) -> Iterator[None]:
    """SIGINT/SIGTERM → ``agent.stop()``; a second one raises KeyboardInterrupt (abort now).

    Only usable from the main thread; the previous handlers are restored on exit.
    """
    count = 0

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal count
        count += 1
        if count == 1:
            log.info("received %s: finishing the current execution", signal.Signals(signum).name)
            agent.stop()
        else:
            raise KeyboardInterrupt

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_agent(backend: RobotBackend, options: AgentOptions) -> AgentStats:
    """Run an agent in the foreground until SIGINT/SIGTERM; the CLI's ``apetune agent``."""
    agent = Agent(backend, options)
    with stop_on_signals(agent):
        try:
            return agent.run()
        except KeyboardInterrupt:  # second signal: run() has closed the session already
            log.warning("aborted")
            return agent.stats
