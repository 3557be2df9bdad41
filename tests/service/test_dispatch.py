"""The server's Zenoh side over real loopback sessions, on SQLite and PostgreSQL.

A real :class:`~service.dispatch.Dispatcher` (router session on a free 127.0.0.1 port, no
scouting) serves a real Engine; the tests talk to it with a plain Zenoh client session, as an
agent in any language would, and check the database behind it.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import zenoh

from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.dispatch import Dispatcher
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from tests.support import free_port, wait_for

CAPS = wire.Capabilities(systems=["sim"], contexts={"sim": ["DN"]}, has_ground_truth=True)
METRICS = wire.Metrics(sse=0.1, ape=0.01, sol=100.0, aol=1.0, n_obs=100)


def client_session(port: int, config_file: Path | None = None) -> zenoh.Session:
    conf = zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], config_file=config_file)
    return zenoh.open(conf)


def ask(session: zenoh.Session, key: str, payload: bytes | None, timeout: float = 5.0):
    """One query → ('ok', decoded message) | ('error', ErrorReply) | ('none', None)."""
    kwargs: dict[str, Any] = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    replies = list(session.get(key, **kwargs))
    if not replies:
        return "none", None
    assert len(replies) == 1, "the server answers each query exactly once"
    r = replies[0]
    if r.ok is not None:
        return "ok", wire.decode_any(bytes(r.ok.payload))
    return "error", wire.decode_error_reply(bytes(r.err.payload))


def pull(session: zenoh.Session, name: str = "sim-1") -> tuple[str, Any]:
    return ask(session, wire.JOBS_PULL, wire.encode(wire.JobRequest(agent=name, capabilities=CAPS)))


def result_for(job: wire.Job, index: int, agent: str = "sim-1") -> wire.ExecutionResult:
    now = datetime.now(UTC)
    return wire.ExecutionResult(
        job_id=job.job_id,
        trial_id=job.trial_id,
        index=index,
        metrics=METRICS,
        agent=agent,
        started_at=now,
        finished_at=now,
    )


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def dispatcher(engine: Engine, settings: Settings, port: int) -> Iterator[Dispatcher]:
    s = settings.model_copy(
        update={"zenoh_listen": [f"tcp/127.0.0.1:{port}"], "agent_backoff_min_seconds": 0.25}
    )
    d = Dispatcher(engine, s)
    d.start()
    yield d
    d.close()


@pytest.fixture
def client(dispatcher: Dispatcher, port: int) -> Iterator[zenoh.Session]:
    s = client_session(port)
    yield s
    s.close()


@pytest.fixture
def queued(store: SqlStore, make_campaign) -> Callable[[int], int]:
    """``queued(n)``: a running campaign with n queued trials (2 executions each); its id."""

    def make(n: int) -> int:
        c = store.create_campaign(make_campaign(budget=n))
        store.add_trials(
            c.id, [([0.1 * k] * 6, {f"theta_{i}": 0.1 * k for i in range(1, 7)}) for k in range(n)]
        )
        return c.id

    return make


def test_pull_without_work_gets_no_job_and_a_hint(client: zenoh.Session) -> None:
    kind, reply = pull(client)
    assert kind == "ok" and isinstance(reply, wire.JobReply)
    assert reply.job is None and reply.retry_after == 0.25


def test_pull_report_ack_duplicate(
    client: zenoh.Session, store: SqlStore, queued, dispatcher: Dispatcher
) -> None:
    cid = queued(1)
    kind, reply = pull(client)
    assert kind == "ok" and reply.job is not None
    job = reply.job
    assert job.system == "sim" and job.context == "DN" and job.campaign_id == str(cid)
    assert job.executions == [0, 1] and len(job.seeds) == 2 and len(job.theta) == 6
    # Nothing else to lease while the only trial is leased.
    assert pull(client, "sim-2")[1].job is None

    for index in job.executions:
        kind, ack = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(job, index)))
        assert kind == "ok" and isinstance(ack, wire.ResultAck)
        assert (ack.status, ack.index, ack.trial_id) == ("recorded", index, job.trial_id)
    # A retry of an acknowledged report (the ack was lost, the server restarted) is harmless.
    kind, ack = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(job, 1)))
    assert kind == "ok" and ack.status == "duplicate"

    (trial,) = store.list_trials(cid)
    assert trial.state == "completed" and trial.executions_recorded == 2
    assert [e.index for e in store.list_executions(trial.id)] == [0, 1]
    assert dispatcher.stats.jobs == 1 and dispatcher.stats.duplicates == 1


BAD_PAYLOADS = [
    (None, "malformed"),
    (b"", "malformed"),
    (b"\x00\xff garbage", "malformed"),
    (b"[]", "malformed"),
    (b'{"version": 1, "kind": "job_request"}', "malformed"),
    (b'{"version": 1, "kind": "result_ack", "job_id": "x"}', "malformed"),
    (b'{"version": 2, "kind": "job_request", "agent": "a"}', "unsupported_version"),
    (b'{"version": 99}', "unsupported_version"),
    (b'{"kind": "job_request", "agent": "a"}', "malformed"),
]


@pytest.mark.parametrize("key", [wire.JOBS_PULL, wire.RESULTS_REPORT])
def test_bad_payloads_get_error_replies_and_the_server_keeps_serving(
    client: zenoh.Session, queued, key: str, dispatcher: Dispatcher
) -> None:
    for payload, code in BAD_PAYLOADS:
        kind, err = ask(client, key, payload)
        assert kind == "error", payload
        assert err.code == code and err.retryable is False and err.message
    queued(1)
    kind, reply = pull(client)
    assert kind == "ok" and reply.job is not None
    assert sum(dispatcher.stats.errors.values()) == len(BAD_PAYLOADS)


def test_reports_that_do_not_belong(client: zenoh.Session, queued) -> None:
    queued(1)
    job = pull(client)[1].job
    unknown = job.model_copy(update={"job_id": "0" * 32})
    kind, err = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(unknown, 0)))
    assert kind == "error" and err.code == "unknown_job" and not err.retryable

    not_ours = job.model_copy(update={"trial_id": "trial-seven"})
    kind, err = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(not_ours, 0)))
    assert kind == "error" and err.code == "invalid"

    kind, err = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(job, 5)))
    assert kind == "error" and err.code == "invalid" and "5" in err.message

    kind, err = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(job, 0, agent="thief")))
    assert kind == "error" and err.code == "invalid"

    kind, ack = ask(client, wire.RESULTS_REPORT, wire.encode(result_for(job, 0)))
    assert kind == "ok" and ack.status == "recorded"


def test_engine_failures_are_retryable_errors(
    client: zenoh.Session, engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}
    real = engine.pull_job

    def flaky(agent):
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("disk on fire")
        return real(agent)

    monkeypatch.setattr(engine, "pull_job", flaky)
    kind, err = pull(client)
    assert kind == "error" and err.code == "internal" and err.retryable
    assert "disk on fire" in err.message
    assert pull(client)[0] == "ok"


def test_liveliness_registers_and_releases_agents(
    client: zenoh.Session, store: SqlStore, queued, port: int
) -> None:
    queued(1)
    robot = client_session(port)
    try:
        token = robot.liveliness().declare_token(wire.KEYS.agent("sim-9"))
        job = pull(robot, "sim-9")[1].job
        assert job is not None
        assert wait_for(lambda: any(a.name == "sim-9" and a.online for a in store.list_agents()))
        # One execution reported, then the robot dies: its token goes, its lease is released
        # and the trial goes back to the queue with only the missing execution.
        assert ask(robot, wire.RESULTS_REPORT, wire.encode(result_for(job, 0, "sim-9")))[0] == "ok"
        token.undeclare()
        assert wait_for(
            lambda: not next(a for a in store.list_agents() if a.name == "sim-9").online
        )
    finally:
        robot.close()
    kind, reply = pull(client, "sim-1")
    assert kind == "ok" and reply.job is not None
    assert reply.job.trial_id == job.trial_id and reply.job.executions == [1]
    assert reply.job.seeds == job.seeds[1:]


def test_a_token_alone_does_not_overwrite_capabilities(
    client: zenoh.Session, store: SqlStore, dispatcher: Dispatcher, port: int
) -> None:
    assert pull(client, "sim-1")[0] == "ok"  # registers sim-1 with its capabilities
    stranger = client_session(port)
    try:
        stranger.liveliness().declare_token(wire.KEYS.agent("sim-1"))
        stranger.liveliness().declare_token(wire.KEYS.agent("never-pulled"))
        time.sleep(0.3)
    finally:
        stranger.close()
    agents = {a.name: a for a in store.list_agents()}
    assert agents["sim-1"].capabilities.systems == ["sim"]
    assert "never-pulled" not in agents


def test_concurrent_queries_are_served_in_parallel(
    client: zenoh.Session, engine: Engine, dispatcher: Dispatcher,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = engine.pull_job

    def slow(agent):
        time.sleep(0.3)  # a slow database: four workers overlap four of these
        return real(agent)

    monkeypatch.setattr(engine, "pull_job", slow)
    results: list[str] = []
    threads = [threading.Thread(target=lambda: results.append(pull(client)[0])) for _ in range(4)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == ["ok"] * 4
    if engine.store.db.is_sqlite:
        # One writer at a time: the pulls that queued behind the first one's transaction were
        # committed together in the next (group commit), not in three more transactions.
        assert dispatcher.group_stats.largest >= 2
    else:  # overlapping group commits
        assert time.monotonic() - t0 < 1.0


def test_close_is_idempotent_and_stops_answering(dispatcher: Dispatcher, port: int) -> None:
    s = client_session(port)
    try:
        assert pull(s)[0] == "ok"
        dispatcher.close()
        dispatcher.close()
        t0 = time.monotonic()
        kind, _ = pull(s)
        assert kind == "none" and time.monotonic() - t0 < 2.0
    finally:
        s.close()


def test_port_in_use_is_a_clear_error(engine: Engine, settings: Settings, port: int) -> None:
    s = settings.model_copy(update={"zenoh_listen": [f"tcp/127.0.0.1:{port}"]})
    first = Dispatcher(engine, s)
    first.start()
    try:
        with pytest.raises(ValueError, match="cannot open the Zenoh session"):
            Dispatcher(engine, s).start()
    finally:
        first.close()


def test_user_password_auth(engine: Engine, settings: Settings, port: int, tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot:s3cret\n")
    server_conf = tmp_path / "server.json5"
    server_conf.write_text(
        json.dumps(
            {
                "transport": {
                    "auth": {
                        "usrpwd": {"user": "server", "password": "x", "dictionary_file": str(users)}
                    }
                }
            }
        )
    )
    s = settings.model_copy(
        update={"zenoh_listen": [f"tcp/127.0.0.1:{port}"], "zenoh_config_file": server_conf}
    )

    def agent_conf(password: str) -> Path:
        p = tmp_path / f"agent-{password}.json5"
        p.write_text(
            "// JSON5: comments and unquoted keys are fine\n"
            "{ transport: { auth: { usrpwd: "
            f'{{ user: "robot", password: "{password}" }} }} }} }}'
        )
        return p

    with Dispatcher(engine, s):
        good = client_session(port, agent_conf("s3cret"))
        try:
            assert pull(good)[0] == "ok"
        finally:
            good.close()
        with pytest.raises(zenoh.ZError):
            client_session(port, agent_conf("wrong")).close()
        with pytest.raises(zenoh.ZError):
            client_session(port).close()  # no credentials at all


def test_zenoh_config_turns_scouting_off_unless_the_file_has_it(tmp_path: Path) -> None:
    conf = zenoh_config(mode="router", listen=["tcp/127.0.0.1:7447"])
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "router"
    client = zenoh_config(mode="client", connect=["tcp/10.0.0.1:7447"])
    assert json.loads(client.get_json("listen/endpoints")) == []
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]

    mine = tmp_path / "zenoh.json5"
    mine.write_text(
        "{ scouting: { multicast: { enabled: true } },\n"
        '  listen: { endpoints: ["tcp/127.0.0.1:9999"] } }'
    )
    conf = zenoh_config(mode="peer", listen=None, config_file=mine)
    assert conf.get_json("scouting/multicast/enabled") == "true"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:9999"]

    with pytest.raises(ValueError, match="cannot read"):
        zenoh_config(mode="peer", config_file=tmp_path / "missing.json5")
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError, match="invalid Zenoh configuration"):
        zenoh_config(mode="peer", config_file=broken)
    with pytest.raises(ValueError, match="invalid Zenoh configuration"):
        zenoh_config(mode="peer", listen=["nonsense"])


def test_overload_is_refused_at_once_not_queued(
    engine: Engine, settings: Settings, port: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = engine.pull_job

    def slow(agent):
        time.sleep(0.4)
        return real(agent)

    monkeypatch.setattr(engine, "pull_job", slow)
    s = settings.model_copy(update={"zenoh_listen": [f"tcp/127.0.0.1:{port}"]})
    with Dispatcher(engine, s, workers=1, max_pending=2):
        session = client_session(port)
        try:
            results: list[tuple[str, Any]] = []
            threads = [
                threading.Thread(target=lambda: results.append(pull(session))) for _ in range(6)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            busy = [r for kind, r in results if kind == "error"]
            assert len([k for k, _ in results if k == "ok"]) == 2
            assert len(busy) == 4
            assert all(e.code == "unavailable" and e.retryable for e in busy)
            assert pull(session)[0] == "ok"  # and it recovers
        finally:
            session.close()


@pytest.mark.parametrize(("value", "message"), [
    ("many", "valid integer"), ("0", "greater than or equal to 1"),
    ("257", "less than or equal to 256"), ("", "valid integer"),
])
def test_a_bad_dispatch_worker_count_is_refused_naming_the_setting(
    monkeypatch: pytest.MonkeyPatch, value: str, message: str
) -> None:
    from service.server import build_settings

    monkeypatch.setenv("APETUNE_DISPATCH_WORKERS", value)
    with pytest.raises(ValueError, match=f"dispatch_workers: .*{message}"):
        build_settings()


def test_dispatch_workers_default_and_setting(engine: Engine, settings: Settings) -> None:
    """64 workers unless set: each waiting request holds one, so they bound a group commit."""
    from service.dispatch import DISPATCH_WORKERS

    assert settings.dispatch_workers is None
    assert Dispatcher(engine, settings)._workers == DISPATCH_WORKERS == 64
    set_to = settings.model_copy(update={"dispatch_workers": 5})
    assert Dispatcher(engine, set_to)._workers == 5
