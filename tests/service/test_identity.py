"""Agent identity over real Zenoh sessions on loopback, on SQLite and PostgreSQL: credentials
(required, protected names, revoked, stolen, hostile), leases bound to names (``max_leases``),
``online`` from liveliness only, lease endings visible, unknown systems refused at pull.

Requests are raw JSON as any agent could send; the database behind the server is checked after
each refusal.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import pytest
import zenoh
from sqlalchemy import select, text

from robot_agent.contract import messages as wire
from service import engine as engine_module
from service.api import create_app
from service.dispatch import Dispatcher
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from service.storage.tables import AgentCredentialModel
from tests.service.test_dispatch import ask, client_session, free_port
from tests.support import wait_for

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

CAPS: dict[str, Any] = {"systems": ["sim"], "contexts": {"sim": ["DN"]}, "has_ground_truth": True}
ADMIN = "admin-secret"


def pull_obj(name: str, credential: Any = None, caps: dict[str, Any] | None = None,
             omit: bool = False) -> bytes:
    obj: dict[str, Any] = {"version": 1, "kind": "job_request", "agent": name,
                           "capabilities": caps or CAPS}
    if not omit:
        obj["credential"] = credential
    return json.dumps(obj).encode()


def report_obj(job: wire.Job, name: str, credential: Any = None, index: int | None = None
               ) -> bytes:
    now = datetime.now(UTC).isoformat()
    obj: dict[str, Any] = {
        "version": 1, "kind": "execution_result", "job_id": job.job_id,
        "trial_id": job.trial_id, "index": job.executions[0] if index is None else index,
        "metrics": {"sse": 0.03, "ape": 0.029, "sol": 120.0, "n_obs": 100},
        "agent": name, "started_at": now, "finished_at": now,
    }
    if credential is not None:
        obj["credential"] = credential
    return json.dumps(obj).encode()


def pull(session: zenoh.Session, name: str, credential: Any = None, **kw: Any):
    return ask(session, wire.JOBS_PULL, pull_obj(name, credential, **kw))


def report(session: zenoh.Session, job: wire.Job, name: str, credential: Any = None, **kw: Any):
    return ask(session, wire.RESULTS_REPORT, report_obj(job, name, credential, **kw))


def refused(answer: tuple[str, Any], code: str = "unauthorized") -> wire.ErrorReply:
    kind, err = answer
    assert kind == "error", answer
    assert err.code == code and not err.retryable, err
    return err


class Server:
    """A real dispatcher on a free loopback port, its engine and store, and a client."""

    def __init__(self, engine: Engine, settings: Settings, **overrides: Any) -> None:
        self.port = free_port()
        s = settings.model_copy(update={"zenoh_listen": [f"tcp/127.0.0.1:{self.port}"],
                                        **overrides})
        self.engine = Engine(engine.store, s, clock=engine._clock)
        self.store: SqlStore = engine.store  # type: ignore[assignment]
        self.dispatcher = Dispatcher(self.engine, s)

    def __enter__(self) -> Server:
        self.dispatcher.start()
        self.client = client_session(self.port)
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.close()
        self.dispatcher.close()

    def session(self) -> zenoh.Session:
        return client_session(self.port)

    def queue(self, n: int = 1, executions: int = 2, parallel: int = 2) -> int:
        from tests.service.conftest import new_campaign

        c = self.store.create_campaign(new_campaign(budget=n, executions_per_trial=executions,
                                                    parallel_trials=parallel))
        self.store.add_trials(c.id, [([0.1 * k] * 6, {f"theta_{i}": 0.1 * k for i in range(1, 7)})
                                     for k in range(n)])
        return c.id

    def nothing_stored(self, campaign_id: int) -> None:
        trials = self.store.list_trials(campaign_id)
        assert all(t.state == "queued" and t.executions_recorded == 0 for t in trials)

    def agents(self) -> dict[str, Any]:
        return {a.name: a for a in self.engine.list_agents()}


@pytest.fixture
def server(engine: Engine, settings: Settings) -> Iterator[Server]:
    with Server(engine, settings) as s:
        yield s


@pytest.fixture
def strict(engine: Engine, settings: Settings) -> Iterator[Server]:
    """A server that requires credentials."""
    with Server(engine, settings, require_agent_credentials=True, api_token=ADMIN) as s:
        yield s


# -- credentials ------------------------------------------------------------------------------


def test_without_a_credential_when_required_nothing_is_leased_or_stored(strict: Server) -> None:
    cid = strict.queue()
    err = refused(pull(strict.client, "sim-1", omit=True))
    assert "requires a credential" in err.message
    refused(pull(strict.client, "sim-1", None))  # null is the same as omitted
    assert strict.store.list_agents() == []
    strict.nothing_stored(cid)
    # With its credential the same agent works, and its report needs the credential too.
    _, token = strict.engine.identity.issue("sim-1")
    kind, reply = pull(strict.client, "sim-1", token)
    assert kind == "ok" and reply.job is not None
    refused(report(strict.client, reply.job, "sim-1"))
    assert strict.store.list_executions(int(reply.job.trial_id)) == []
    kind, ack = report(strict.client, reply.job, "sim-1", token)
    assert kind == "ok" and ack.status == "recorded"
    assert [a.name for a in strict.store.list_agents()] == ["sim-1"]


def test_a_lease_renewal_needs_the_credential_too(strict: Server) -> None:
    """A heartbeat (PROTOCOL §3.6) acts on a lease like a report: refused without the name's
    credential, so nobody can keep another agent's lease alive."""
    strict.queue()
    _, token = strict.engine.identity.issue("sim-1")
    kind, reply = pull(strict.client, "sim-1", token)
    assert kind == "ok" and reply.job is not None
    before = strict.store.get_lease(reply.job.job_id).expires_at

    def renew(credential: Any) -> tuple[str, Any]:
        obj: dict[str, Any] = {"version": 1, "kind": "lease_renew", "job_id": reply.job.job_id,
                               "agent": "sim-1"}
        if credential is not None:
            obj["credential"] = credential
        return ask(strict.client, wire.JOBS_RENEW, json.dumps(obj).encode())

    refused(renew(None))
    refused(renew("x" + token))
    assert strict.store.get_lease(reply.job.job_id).expires_at == before
    kind, state = renew(token)
    assert kind == "ok" and state.active


def test_a_token_is_stored_only_as_its_hash_and_listed_without_secrets(strict: Server) -> None:
    row, token = strict.engine.identity.issue("sim-1")
    with strict.store.db.read() as s:
        stored = [tuple(r) for r in s.execute(select(AgentCredentialModel.__table__))]
    assert stored and all(token not in str(v) and token.split(".")[1] not in str(v)
                          for r in stored for v in r)
    assert [r.id for r in strict.engine.identity.list("sim-1")] == [row.id]


HOSTILE = {
    "empty": "",
    "blank": " ",
    "garbage": "not-a-token",
    "huge": "x" * 500_000,
    "non_ascii": "ключ-🔑",
    "nul": "abc\u0000def",
    "almost": None,  # the real token with its last character changed (set in the test)
    "id_only": None,  # the real token's public id alone
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_a_hostile_credential_is_refused_and_not_echoed(strict: Server, case: str) -> None:
    cid = strict.queue()
    _, token = strict.engine.identity.issue("sim-1")
    credential = {"almost": token[:-1] + ("A" if token[-1] != "A" else "B"),
                  "id_only": token.split(".")[0]}.get(case, HOSTILE[case])
    err = refused(pull(strict.client, "sim-1", credential))
    assert len(err.message) < 300 and (len(credential) < 4 or credential not in err.message)
    strict.nothing_stored(cid)
    assert strict.store.list_agents() == []
    job = pull(strict.client, "sim-1", token)[1].job  # the server still serves
    assert job is not None
    # The same credential on a report of a real job is refused just the same.
    refused(report(strict.client, job, "sim-1", credential))
    assert strict.store.list_executions(int(job.trial_id)) == []


def test_a_credential_of_the_wrong_type_is_malformed(strict: Server) -> None:
    for bad in (12345, True, ["tok"], {"token": "x"}):
        refused(pull(strict.client, "sim-1", bad), "malformed")
    assert strict.store.list_agents() == []


def test_without_the_setting_everything_works_as_before_but_a_wrong_credential_fails(
    server: Server,
) -> None:
    cid = server.queue(2)
    kind, reply = pull(server.client, "sim-1", omit=True)  # a v1 agent: no credential at all
    assert kind == "ok" and reply.job is not None
    assert report(server.client, reply.job, "sim-1")[1].status == "recorded"
    refused(pull(server.client, "sim-2", "made-up"))  # a credential sent is always checked
    assert "sim-2" not in server.agents()
    # Issuing a credential protects that name even without the setting; others stay open.
    _, token = server.engine.identity.issue("sim-1")
    refused(pull(server.client, "sim-1"))
    assert pull(server.client, "sim-1", token)[0] == "ok"
    assert pull(server.client, "sim-3")[0] == "ok"
    assert len(server.store.list_trials(cid)) == 2


def test_another_agents_credential_or_lease_is_refused(strict: Server) -> None:
    cid = strict.queue(2)
    _, alice = strict.engine.identity.issue("alice")
    _, mallory = strict.engine.identity.issue("mallory")
    job = pull(strict.client, "alice", alice)[1].job
    assert job is not None
    thief = strict.session()
    try:
        # Mallory's own token under Alice's name: the token proves another name.
        err = refused(pull(thief, "alice", mallory))
        assert "another agent name" in err.message
        refused(report(thief, job, "alice", mallory))
        # Mallory's name and token, Alice's job: the lease is bound to Alice.
        refused(report(thief, job, "mallory", mallory), "invalid")
        # Alice's name without Alice's token.
        refused(report(thief, job, "alice"))
    finally:
        thief.close()
    assert strict.store.list_executions(int(job.trial_id)) == []
    assert strict.store.get_lease(job.job_id).active  # still Alice's
    assert report(strict.client, job, "alice", alice)[1].status == "recorded"
    assert {e.agent for e in strict.store.list_executions(int(job.trial_id))} == {"alice"}
    assert cid


def test_a_revoked_credential_is_refused_through_rest(engine: Engine, settings: Settings
                                                     ) -> None:
    with Server(engine, settings, require_agent_credentials=True, api_token=ADMIN) as srv:
        auth = {"Authorization": f"Bearer {ADMIN}", "Content-Type": "application/json"}
        app = create_app(srv.engine.settings, engine=srv.engine, start_engine=False)
        with TestClient(app, raise_server_exceptions=False) as http:
            url = "/api/agents/robot-7/credentials"
            assert http.post(url, headers={"Content-Type": "application/json"}).status_code == 401
            r = http.post(url, headers=auth)
            assert r.status_code == 201, r.text
            issued = r.json()
            token = issued["token"]
            assert issued["agent"] == "robot-7" and issued["active"]
            srv.queue(2)
            assert pull(srv.client, "robot-7", token)[1].job is not None
            listed = http.get(url)
            assert listed.status_code == 200 and token not in listed.text
            assert token.split(".")[1] not in listed.text
            assert [c["id"] for c in listed.json()] == [issued["id"]]
            # Revoking needs the token, and only the agent's own credential ids.
            assert http.delete(f"{url}/{issued['id']}",
                               headers={"Content-Type": "application/json"}).status_code == 401
            assert http.delete(f"/api/agents/other/credentials/{issued['id']}",
                               headers=auth).status_code == 404
            r = http.delete(f"{url}/{issued['id']}", headers=auth)
            assert r.status_code == 200 and not r.json()["active"]
            assert http.delete(f"{url}/{issued['id']}", headers=auth).status_code == 200
            err = refused(pull(srv.client, "robot-7", token))
            assert "revoked" in err.message
            # Bad names and ids are 422, never a 500.
            for bad in ("/api/agents/a%2Fb/credentials", "/api/agents/%F0%9F%94%91/credentials",
                        "/api/agents/" + "x" * 70 + "/credentials"):
                assert http.post(bad, headers=auth).status_code in (404, 422), bad
            assert http.delete(f"{url}/zzzz", headers=auth).status_code == 422


def test_without_an_admin_token_credentials_cannot_be_issued(engine: Engine,
                                                             settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"api_token": None}), engine=engine,
                     start_engine=False)
    with TestClient(app, raise_server_exceptions=False) as http:
        r = http.post("/api/agents/robot-7/credentials",
                      headers={"Content-Type": "application/json"})
        assert r.status_code == 403 and "APETUNE_API_TOKEN" in r.json()["detail"]
    assert engine.identity.list() == []


# -- leases bound to names ----------------------------------------------------------------------


def test_max_leases_lets_an_agent_hold_several_jobs(server: Server, clock) -> None:
    cid = server.queue(4, parallel=4)
    caps = {**CAPS, "max_leases": 2}
    jobs = []
    for _ in range(3):
        jobs.append(pull(server.client, "multi", caps=caps)[1].job)
        clock.advance(0.5)
    assert all(j is not None for j in jobs)
    active = [server.store.get_lease(j.job_id).active for j in jobs]
    assert active == [False, True, True]  # the third pull ended the oldest
    assert server.agents()["multi"].capabilities.max_leases == 2
    # The server's cap wins over the capability; 0 or 65 are refused.
    refused(pull(server.client, "multi", caps={**CAPS, "max_leases": 0}), "invalid")
    refused(pull(server.client, "multi", caps={**CAPS, "max_leases": 65}), "invalid")
    refused(pull(server.client, "multi", caps={**CAPS, "max_leases": "2"}), "malformed")
    assert cid


def test_the_servers_cap_limits_max_leases(engine: Engine, settings: Settings) -> None:
    with Server(engine, settings, agent_max_leases=1) as srv:
        srv.queue(3, parallel=3)
        caps = {**CAPS, "max_leases": 3}
        first = pull(srv.client, "multi", caps=caps)[1].job
        second = pull(srv.client, "multi", caps=caps)[1].job
        assert not srv.store.get_lease(first.job_id).active
        assert srv.store.get_lease(second.job_id).active


def test_an_unknown_system_is_refused_at_pull_and_not_stored(server: Server) -> None:
    cid = server.queue()
    caps = {"systems": ["sim", "warp-drive"], "contexts": {"sim": ["DN"], "warp-drive": ["*"]}}
    err = refused(pull(server.client, "sim-1", caps=caps), "invalid")
    assert "warp-drive" in err.message and "sim" in err.message
    assert server.store.list_agents() == []
    server.nothing_stored(cid)
    # A token of that name afterwards does not register it with that system either.
    robot = server.session()
    try:
        token = robot.liveliness().declare_token(wire.KEYS.agent("sim-1"))
        refused(ask(robot, wire.JOBS_PULL, pull_obj("sim-1", caps=caps)), "invalid")
        assert server.store.list_agents() == []
        token.undeclare()  # (a token object dropped is undeclared)
    finally:
        robot.close()


# -- online from liveliness only ------------------------------------------------------------------


def test_a_name_that_pulls_without_a_token_is_not_online(server: Server, clock) -> None:
    assert pull(server.client, "tokenless")[0] == "ok"
    agent = server.agents()["tokenless"]
    assert not agent.online and agent.last_seen == clock()
    robot = server.session()
    try:
        token = robot.liveliness().declare_token(wire.KEYS.agent("tokenless"))
        assert wait_for(lambda: server.agents()["tokenless"].online)
        token.undeclare()
        assert wait_for(lambda: not server.agents()["tokenless"].online)
        assert server.agents()["tokenless"].last_seen == agent.last_seen  # requests only
    finally:
        robot.close()


def test_a_token_before_the_first_pull_is_online_after_it(server: Server) -> None:
    robot = server.session()
    try:
        token = robot.liveliness().declare_token(wire.KEYS.agent("early"))
        assert wait_for(lambda: server.dispatcher._live == {"early"})
        assert server.store.list_agents() == []  # a token alone stores nothing
        assert pull(robot, "early")[0] == "ok"
        assert wait_for(lambda: server.agents()["early"].online)
        token.undeclare()
    finally:
        robot.close()


def test_a_second_session_under_the_same_name_does_not_release_the_lease(server: Server
                                                                         ) -> None:
    server.queue()
    first, second = server.session(), server.session()
    try:
        kept = first.liveliness().declare_token(wire.KEYS.agent("twin"))
        job = pull(first, "twin")[1].job
        assert job is not None and wait_for(lambda: server.agents()["twin"].online)
        token = second.liveliness().declare_token(wire.KEYS.agent("twin"))
        token.undeclare()
        second.close()
        # Give a DELETE, if any came, the time to be handled (it arrives within ms).
        assert not wait_for(lambda: not server.store.get_lease(job.job_id).active, timeout=1.5)
        assert server.agents()["twin"].online
        assert report(first, job, "twin")[1].status == "recorded"
        del kept
    finally:
        first.close()
    assert wait_for(lambda: not server.agents()["twin"].online)
    assert not server.store.get_lease(job.job_id).active  # the last token went: released


AGENT_PROCESS = textwrap.dedent("""
    import json, sys, time, zenoh
    from robot_agent.contract import messages as wire
    from robot_agent.contract.zenoh_config import zenoh_config
    s = zenoh.open(zenoh_config(mode="client", connect=[sys.argv[1]]))
    token = s.liveliness().declare_token(wire.KEYS.agent("doomed"))
    req = {"version": 1, "kind": "job_request", "agent": "doomed",
           "capabilities": json.loads(sys.argv[2])}
    replies = list(s.get(wire.JOBS_PULL, payload=json.dumps(req).encode(), timeout=10))
    job = wire.decode_job_reply(bytes(replies[0].ok.payload)).job
    print(job.job_id, flush=True)
    time.sleep(600)
""")


def test_a_crashed_session_goes_offline_and_its_lease_is_released(server: Server) -> None:
    server.queue()
    proc = subprocess.Popen(
        [sys.executable, "-c", AGENT_PROCESS, f"tcp/127.0.0.1:{server.port}", json.dumps(CAPS)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        assert proc.stdout is not None
        job_id = proc.stdout.readline().strip()
        assert job_id and server.store.get_lease(job_id).active
        assert wait_for(lambda: server.agents()["doomed"].online)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert wait_for(lambda: not server.agents()["doomed"].online)
        assert wait_for(lambda: not server.store.get_lease(job_id).active)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_online_goes_stale_without_confirmation_and_the_server_confirms_it(
    server: Server, clock, monkeypatch: pytest.MonkeyPatch
) -> None:
    robot = server.session()
    try:
        token = robot.liveliness().declare_token(wire.KEYS.agent("steady"))
        assert pull(robot, "steady")[0] == "ok"
        assert wait_for(lambda: server.agents()["steady"].online)
        # A server that died leaves online=True behind: unconfirmed, it reads as offline ...
        clock.advance(engine_module.PRESENCE_STALE_SECONDS + 1)
        assert not server.agents()["steady"].online
        assert server.store.list_agents()[0].online  # (the stored flag is still set)
        # ... and a live server confirms its tokens every PRESENCE_REFRESH_SECONDS.
        server.dispatcher._confirm_presence()
        assert server.agents()["steady"].online
        token.undeclare()
    finally:
        robot.close()


# -- lease endings ---------------------------------------------------------------------------------


def test_an_expiry_is_logged_and_visible_in_the_api(
    server: Server, clock, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level("INFO", logger="service.storage.sql")
    cid = server.queue(1)
    job = pull(server.client, "slow")[1].job
    assert job is not None
    clock.advance(31)
    server.engine.step()
    assert (f"lease {job.job_id} of trial {job.trial_id} (agent slow) expired; "
            "its missing executions are queued again") in caplog.text
    again = pull(server.client, "slow")[1].job  # re-leased, then superseded by a re-pull
    assert again is not None and again.trial_id == job.trial_id
    assert pull(server.client, "slow")[1].job.trial_id == job.trial_id
    assert server.engine.lease_endings(cid) == {
        int(job.trial_id): {"expired": 1, "released": 0, "superseded": 1}}
    app = create_app(server.engine.settings, engine=server.engine, start_engine=False)
    with TestClient(app, raise_server_exceptions=False) as http:
        r = http.get(f"/api/campaigns/{cid}/lease-endings")
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["total"] == {"expired": 1, "released": 0, "superseded": 1}
        assert body["trials"] == {job.trial_id: {"expired": 1, "released": 0, "superseded": 1}}
        assert http.get("/api/campaigns/999999/lease-endings").status_code == 404
        agents = http.get("/api/agents").json()
        assert [(a["name"], a["online"], a["max_leases"]) for a in agents] == [
            ("slow", False, 1)]


def test_the_database_never_sees_a_refused_agent(strict: Server) -> None:
    """After every refusal above, no row of any table names the refused agent."""
    for credential in (None, "", "x" * 2000, "wrong"):
        refused(pull(strict.client, "ghost", credential))
    with strict.store.db.read() as s:
        for table in ("agents", "leases", "executions"):
            assert s.execute(text(f"SELECT count(*) FROM {table}")).scalar() == 0


def test_the_agents_page_shows_liveliness_and_last_pull_apart(server: Server) -> None:
    _, token = server.engine.identity.issue("live-1")
    hostile = {"systems": ["sim"], "contexts": {"sim": ["<script>alert(1)</script>"]}}
    robot = server.session()
    try:
        kept = robot.liveliness().declare_token(wire.KEYS.agent("live-1"))
        assert pull(robot, "live-1", token)[0] == "ok"
        assert pull(server.client, "quiet-1", caps=hostile)[0] == "ok"  # no token
        assert wait_for(lambda: server.agents()["live-1"].online)
        app = create_app(server.engine.settings, engine=server.engine, start_engine=False)
        with TestClient(app, raise_server_exceptions=False) as http:
            page = http.get("/agents")
        del kept
    finally:
        robot.close()
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    html = page.text
    assert '<tr data-agent="live-1">' in html and '<tr data-agent="quiet-1">' in html
    live = html.split('data-agent="live-1"')[1].split("</tr>")[0]
    quiet = html.split('data-agent="quiet-1"')[1].split("</tr>")[0]
    assert 'data-online="yes"' in live and "1 active" in live
    assert 'data-online="no"' in quiet and "none" in quiet
    assert "<script>alert(1)</script>" not in html and "&lt;script&gt;" in html
    assert token not in html and token.split(".")[1] not in html
    assert "Last pull" in html and "Online" in html
