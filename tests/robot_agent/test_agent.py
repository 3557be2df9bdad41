"""The robot agent against real Zenoh sessions on loopback: a real server, and scripted ones.

Scripted servers (a router session whose queryables answer what the test says) pin down the
agent's retry and backoff behaviour; the real one (Dispatcher + Engine on a SQLite file) shows
the whole loop. The last tests run the agent as a process and stop it with signals.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import zenoh

from perception.metrics import OPTIONAL_METRIC_NAMES
from perception.params import SIM_SPACE
from robot_agent.agent import Agent, AgentError, AgentOptions
from robot_agent.backends import RobotBackend, SystemBackend, TrivialBackend
from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.dispatch import Dispatcher
from service.engine import Engine, job_seed
from service.settings import Settings
from service.storage import NewCampaign, SqlStore
from tests.support import free_port, wait_for

REPO = Path(__file__).resolve().parents[2]


def options(port: int, **over: object) -> AgentOptions:
    values: dict[str, object] = dict(
        name="robot-1",
        connect=[f"tcp/127.0.0.1:{port}"],
        backoff_min=0.02,
        backoff_max=0.2,
        pull_timeout=2.0,
        report_timeout=2.0,
        stop_grace=2.0,
    )
    values.update(over)
    return AgentOptions(**values)  # type: ignore[arg-type]


class Running:
    """An agent on a background thread; ``stop()`` joins it and re-raises its failure."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.agent.run()
        except BaseException as exc:  # handed to the test thread
            self.error = exc

    def stop(self, timeout: float = 10.0) -> None:
        self.agent.stop()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "agent did not stop"
        if self.error is not None:
            raise self.error


class ScriptedServer:
    """A router with the two queryables; ``on_pull`` / ``on_report`` return the reply.

    A handler returns ``("ok", message)``, ``("err", message)`` or ``None`` (drop the query
    without replying, as a server that died mid-query would).
    """

    def __init__(self, port: int, on_pull: Callable, on_report: Callable) -> None:
        self.pulls: list[wire.JobRequest] = []
        self.reports: list[wire.ExecutionResult] = []
        self.session = zenoh.open(zenoh_config(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))
        self._q = [
            self.session.declare_queryable(
                wire.JOBS_PULL, self._serve(on_pull, self.pulls, wire.JobRequest)
            ),
            self.session.declare_queryable(
                wire.RESULTS_REPORT, self._serve(on_report, self.reports, wire.ExecutionResult)
            ),
        ]

    @staticmethod
    def _serve(handler: Callable, log: list, model: type) -> Callable[[zenoh.Query], None]:
        def serve(query: zenoh.Query) -> None:
            msg = wire.decode(bytes(query.payload), model)
            log.append(msg)
            answer = handler(msg, len(log))
            if answer is not None:
                kind, body = answer
                if kind == "ok":
                    query.reply(query.key_expr, wire.encode(body))
                else:
                    query.reply_err(wire.encode(body))
            query.drop()

        return serve

    def close(self) -> None:
        self.session.close()


def a_job(executions: list[int], job_id: str = "job-1") -> wire.Job:
    return wire.Job(
        job_id=job_id,
        campaign_id="1",
        trial_id="5",
        system="sim",
        context="DN",
        theta=[0.3] * 6,
        params={f"theta_{i}": 0.3 for i in range(1, 7)},
        executions=executions,
        seeds=[100 + i for i in executions],
        objective="ape",
        lease_expires_at=datetime.now(UTC) + timedelta(seconds=30),
    )


def job_once(job: wire.Job) -> Callable:
    def on_pull(msg: wire.JobRequest, n: int):
        return "ok", wire.JobReply(job=job if n == 1 else None, retry_after=0.0)

    return on_pull


def ack(msg: wire.ExecutionResult, n: int = 0, status: str = "recorded"):
    """A report handler that acknowledges everything (``n`` is the attempt count)."""
    return "ok", wire.ResultAck(
        job_id=msg.job_id, trial_id=msg.trial_id, index=msg.index, status=status
    )  # type: ignore[arg-type]


# -- against scripted servers -----------------------------------------------------------------


def test_reports_are_retried_until_acknowledged() -> None:
    port = free_port()

    def on_report(msg: wire.ExecutionResult, n: int):
        if n == 1:
            return "err", wire.error_reply("unavailable", "database restarting")
        if n == 2:
            return None  # no reply at all
        return ack(msg)

    server = ScriptedServer(port, job_once(a_job([0])), on_report)
    try:
        run = Running(Agent(TrivialBackend(), options(port)))
        assert wait_for(lambda: len(server.reports) >= 3)
        run.stop()
    finally:
        server.close()
    stats = run.agent.stats
    assert stats.executions == 1 and stats.recorded == 1 and stats.report_retries == 2
    assert stats.errors == {"unavailable": 1}
    # Every attempt carried the very same result: the server can deduplicate on (trial, index).
    assert len({r.model_dump_json() for r in server.reports[:3]}) == 1
    assert server.pulls[0].capabilities == TrivialBackend().capabilities()


def test_a_non_retryable_error_drops_the_rest_of_the_job() -> None:
    port = free_port()
    server = ScriptedServer(
        port,
        job_once(a_job([0, 1, 2])),
        lambda msg, n: ("err", wire.error_reply("unknown_job", "campaign deleted")),
    )
    try:
        run = Running(Agent(TrivialBackend(), options(port)))
        assert wait_for(lambda: len(server.pulls) >= 2)
        run.stop()
    finally:
        server.close()
    assert len(server.reports) == 1  # executions 1 and 2 were not run
    assert run.agent.stats.dropped == 1 and run.agent.stats.executions == 1


def test_duplicate_acks_count_as_done() -> None:
    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0, 1])), lambda m, n: ack(m, status="duplicate"))
    try:
        run = Running(Agent(TrivialBackend(), options(port)))
        assert wait_for(lambda: len(server.reports) == 2 and len(server.pulls) >= 2)
        run.stop()
    finally:
        server.close()
    assert run.agent.stats.duplicates == 2 and run.agent.stats.report_retries == 0


def test_idle_agent_backs_off_exponentially() -> None:
    port = free_port()
    server = ScriptedServer(port, lambda m, n: ("ok", wire.JobReply(retry_after=0.0)), ack)
    try:
        run = Running(Agent(TrivialBackend(), options(port, backoff_min=0.05, backoff_max=0.4)))
        time.sleep(2.0)
        run.stop()
    finally:
        server.close()
    # 0.05, 0.1, 0.2, then 0.4 s apart: about 7 pulls in 2 s (thousands without backoff).
    assert 4 <= len(server.pulls) <= 12


def test_the_server_hint_is_honoured() -> None:
    port = free_port()
    server = ScriptedServer(port, lambda m, n: ("ok", wire.JobReply(retry_after=0.5)), ack)
    try:
        run = Running(Agent(TrivialBackend(), options(port, backoff_min=0.01, backoff_max=5.0)))
        time.sleep(1.6)
        run.stop()
    finally:
        server.close()
    assert 2 <= len(server.pulls) <= 4


def test_refused_pulls_stop_the_agent() -> None:
    port = free_port()
    server = ScriptedServer(
        port, lambda m, n: ("err", wire.error_reply("unsupported_version", "v1 only")), ack
    )
    try:
        run = Running(Agent(TrivialBackend(), options(port)))
        run.thread.join(5)
        assert not run.thread.is_alive()
    finally:
        server.close()
    assert isinstance(run.error, AgentError) and "unsupported_version" in str(run.error)


class BlockingBackend(TrivialBackend):
    """Blocks each execution until released, so a test can stop the agent mid-execution."""

    def __init__(self) -> None:
        super().__init__()
        self.started = threading.Event()
        self.release = threading.Event()
        self.closed = False

    def run_execution(self, params, theta, seed, *, system, context):
        self.started.set()
        assert self.release.wait(10)
        return super().run_execution(params, theta, seed, system=system, context=context)

    def close(self) -> None:
        self.closed = True


def test_stop_finishes_the_current_execution_only() -> None:
    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0, 1, 2])), ack)
    backend = BlockingBackend()
    try:
        run = Running(Agent(backend, options(port)))
        assert backend.started.wait(5)
        run.agent.stop()
        backend.release.set()
        run.stop()
    finally:
        server.close()
    assert [r.index for r in server.reports] == [0]
    assert run.agent.stats.executions == 1 and backend.closed


def test_a_raising_backend_is_reported_as_internal_and_the_agent_keeps_serving() -> None:
    class Broken(TrivialBackend):
        def run_execution(self, *args, **kwargs):
            raise RuntimeError("e-stop pressed\nsecond line")

    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0, 1])), ack)
    try:
        run = Running(Agent(Broken(), options(port)))
        assert wait_for(lambda: len(server.reports) >= 2 and len(server.pulls) >= 3)
        run.stop()  # it is still alive: it pulled again after both failures
    finally:
        server.close()
    assert [r.index for r in server.reports] == [0, 1]
    for r in server.reports:
        assert r.metrics is None and r.failure is not None
        assert r.failure.code == "internal"
        assert r.failure.reason == "RuntimeError: e-stop pressed second line"
        assert "Traceback" in r.failure.output_tail and "e-stop" in r.failure.output_tail
    assert run.agent.stats.failures == 2 and run.agent.stats.recorded == 2


def test_an_execution_failure_travels_with_its_code_reason_and_tail() -> None:
    from robot_agent.backends import ExecutionFailed

    class Failing(TrivialBackend):
        def run_execution(self, params, theta, seed, *, system, context):
            if seed == 101:  # execution 1 only
                raise ExecutionFailed("the command exited with status 3",
                                      "x" * 5000 + "\x00last words\n", code="exit")
            return super().run_execution(params, theta, seed, system=system, context=context)

    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0, 1, 2])), ack)
    try:
        run = Running(Agent(Failing(), options(port)))
        assert wait_for(lambda: len(server.reports) >= 3)
        run.stop()
    finally:
        server.close()
    ok0, failed, ok2 = server.reports
    assert ok0.metrics is not None and ok2.metrics is not None and ok0.failure is None
    assert failed.metrics is None and failed.failure.code == "exit"
    assert failed.failure.reason == "the command exited with status 3"
    tail = failed.failure.output_tail
    assert tail.endswith("\ufffdlast words\n") and len(tail.encode()) <= wire.TAIL_BYTES


def test_a_failure_that_ends_the_lease_stops_the_job() -> None:
    from robot_agent.backends import ExecutionFailed

    class Failing(TrivialBackend):
        def run_execution(self, *args, **kwargs):
            raise ExecutionFailed("exited with status 1", code="exit")

    def on_report(msg: wire.ExecutionResult, n: int):
        return "ok", wire.ResultAck(job_id=msg.job_id, trial_id=msg.trial_id, index=msg.index,
                                    status="recorded", lease_active=False)

    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0, 1, 2])), on_report)
    try:
        run = Running(Agent(Failing(), options(port)))
        assert wait_for(lambda: len(server.reports) >= 1 and len(server.pulls) >= 2)
        run.stop()
    finally:
        server.close()
    assert [r.index for r in server.reports] == [0]  # 1 and 2 were not run for nothing
    assert run.agent.stats.executions == 1


def test_metrics_outside_the_contract_are_a_metrics_failure_not_a_crash() -> None:
    class Negative(TrivialBackend):
        def run_execution(self, *args, **kwargs):
            return {"sse": 0.1, "ape": -1.0, "sol": 1.0, "aol": 0.01, "n_obs": 100}

    port = free_port()
    server = ScriptedServer(port, job_once(a_job([0])), ack)
    try:
        run = Running(Agent(Negative(), options(port)))
        assert wait_for(lambda: len(server.reports) >= 1 and len(server.pulls) >= 2)
        run.stop()
    finally:
        server.close()
    (r,) = server.reports
    assert r.failure is not None and r.failure.code == "metrics" and "ape" in r.failure.reason


def test_connect_timeout() -> None:
    agent = Agent(TrivialBackend(), options(free_port(), connect_timeout=0.5))
    t0 = time.monotonic()
    with pytest.raises(AgentError, match="cannot connect"):
        agent.run()
    assert time.monotonic() - t0 < 3


def test_bad_options() -> None:
    with pytest.raises(ValueError, match="agent name"):
        options(1, name="no/slashes")
    with pytest.raises(ValueError, match="endpoint"):
        options(1, connect=[])
    with pytest.raises(ValueError, match="backoff"):
        options(1, backoff_min=2.0, backoff_max=1.0)
    with pytest.raises(ValueError, match="mode"):
        options(1, mode="router")


# -- against the real server ------------------------------------------------------------------


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[int, Engine, SqlStore]]:
    port = free_port()
    settings = Settings(
        database_url=f"sqlite:///{tmp_path / 'agent.db'}",
        zenoh_listen=[f"tcp/127.0.0.1:{port}"],
        agent_backoff_min_seconds=0.05,
        lease_seconds=30.0,
    )
    store = SqlStore(settings.database_url)
    engine = Engine(store, settings)
    with Dispatcher(engine, settings):
        yield port, engine, store
    store.close()


def queue_trials(store: SqlStore, n: int, executions: int = 2) -> int:
    c = store.create_campaign(
        NewCampaign(
            name="agent-test",
            system="sim",
            context="DN",
            objective="ape",
            strategy="random",
            budget=n,
            executions_per_trial=executions,
            parallel_trials=n,
            seed=3,
        )
    )
    store.add_trials(
        c.id, [([0.05 * k] * 6, {f"theta_{i}": 0.05 * k for i in range(1, 7)}) for k in range(n)]
    )
    return c.id


def test_agent_serves_a_real_server(server: tuple[int, Engine, SqlStore]) -> None:
    port, _, store = server
    cid = queue_trials(store, 3)
    run = Running(Agent(TrivialBackend(), options(port)))
    try:
        assert wait_for(lambda: all(t.state == "completed" for t in store.list_trials(cid)))
    finally:
        run.stop()
    assert run.agent.stats.recorded == 6 and run.agent.stats.jobs == 3
    agents = {a.name: a for a in store.list_agents()}
    assert wait_for(lambda: not {a.name: a for a in store.list_agents()}["robot-1"].online)
    assert agents["robot-1"].capabilities.systems == ["sim"]


def test_sim_agents_give_the_same_metrics_for_the_same_seed(
    server: tuple[int, Engine, SqlStore],
) -> None:
    port, _, store = server
    cid = queue_trials(store, 1, executions=2)
    backend = SystemBackend("sim", "DN")
    run = Running(Agent(backend, options(port)))
    try:
        assert wait_for(lambda: store.list_trials(cid)[0].state == "completed", timeout=20)
    finally:
        run.stop()
    (trial,) = store.list_trials(cid)
    executions = store.list_executions(trial.id)
    assert [e.index for e in executions] == [0, 1]
    for e in executions:  # any other agent, given the job's seed, measures the same
        again = SystemBackend("sim", "DN").run_execution(
            trial.params,
            trial.theta,
            job_seed(3, trial.seq, e.index),
            system="sim",
            context="DN",
        )
        assert e.ape == pytest.approx(again["ape"], rel=1e-12)
        assert e.n_obs == again["n_obs"]


def test_agent_started_before_the_server_connects_later(tmp_path: Path) -> None:
    port = free_port()
    run = Running(Agent(TrivialBackend(), options(port, backoff_max=0.2)))
    time.sleep(0.8)
    assert run.thread.is_alive() and run.error is None
    settings = Settings(
        database_url=f"sqlite:///{tmp_path / 'late.db'}",
        zenoh_listen=[f"tcp/127.0.0.1:{port}"],
        agent_backoff_min_seconds=0.05,
    )
    store = SqlStore(settings.database_url)
    cid = queue_trials(store, 1)
    try:
        with Dispatcher(Engine(store, settings), settings):
            assert wait_for(lambda: store.list_trials(cid)[0].state == "completed")
    finally:
        run.stop()
        store.close()


# -- backends ---------------------------------------------------------------------------------


def test_system_backend_is_deterministic_and_can_hide_ground_truth() -> None:
    backend = SystemBackend("sim", "dn")
    caps = backend.capabilities()
    assert caps.contexts == {"sim": ["DN"]} and caps.has_ground_truth
    theta = [0.2, -0.1, 0.0, 0.4, -0.3, 0.1]
    params = SIM_SPACE.to_physical(theta)
    a = backend.run_execution(params, theta, 7, system="sim", context="DN")
    b = backend.run_execution(params, theta, 7, system="sim", context="DN")
    c = backend.run_execution(params, theta, 8, system="sim", context="DN")
    assert a == b and a != c
    # The job's physical params are what runs; θ is informational and never mapped again.
    assert backend.run_execution(params, [0.0] * 6, 7, system="sim", context="DN") == a
    # the core metrics and the consistency diagnostics of the same filter run
    assert set(a) == {"sse", "ape", "sol", "aol", "n_obs", *OPTIONAL_METRIC_NAMES}
    assert a["n_obs"] > 0
    blind = SystemBackend("sim", "DN", ground_truth=False)
    assert not blind.capabilities().has_ground_truth
    d = blind.run_execution(params, theta, 7, system="sim", context="DN")
    assert math.isnan(d["sse"]) and d["ape"] == a["ape"]
    with pytest.raises(ValueError, match="not sim/DNR"):
        backend.run_execution(params, theta, 7, system="sim", context="DNR")
    with pytest.raises(ValueError, match="outside"):
        backend.run_execution({**params, "theta_1": 2.0}, theta, 7, system="sim", context="DN")
    with pytest.raises(ValueError, match="missing"):
        backend.run_execution({}, theta, 7, system="sim", context="DN")


def test_trivial_backend_is_fake_but_deterministic() -> None:
    backend: RobotBackend = TrivialBackend({"sim": ["*"]}, ground_truth=False)
    assert backend.capabilities().can_run("sim", "anything")
    a = backend.run_execution({}, [0.3] * 6, 1, system="sim", context="DN")
    assert a == backend.run_execution({}, [0.3] * 6, 1, system="sim", context="DN")
    assert a != backend.run_execution({}, [0.3] * 6, 2, system="sim", context="DN")
    assert (
        math.isnan(a["sse"])
        and a["ape"] < backend.run_execution({}, [-1.0] * 6, 1, system="sim", context="DN")["ape"]
    )
    wire.Metrics.model_validate(a)


# -- as a process -----------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_agent_process_stops_cleanly_on_signals(
    server: tuple[int, Engine, SqlStore], sig: signal.Signals, tmp_path: Path
) -> None:
    port, _, store = server
    log = (tmp_path / "agent.log").open("w")
    env = {**os.environ, "PYTHONPATH": str(REPO), "APETUNE_AGENT_BACKOFF_MIN_SECONDS": "0.05"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "service.cli",
            "agent",
            "--robot",
            "trivial",
            "--name",
            "proc-1",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--max-backoff",
            "0.2",
        ],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        assert wait_for(
            lambda: any(a.name == "proc-1" and a.online for a in store.list_agents()), timeout=30
        ), (tmp_path / "agent.log").read_text()
        proc.send_signal(sig)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    text = (tmp_path / "agent.log").read_text()
    assert f"received {sig.name}" in text and "agent proc-1 stopped" in text
    assert "Traceback" not in text
    assert wait_for(lambda: not {a.name: a for a in store.list_agents()}["proc-1"].online)
