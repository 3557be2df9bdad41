"""End to end: a real server process, real agent processes, Zenoh over loopback, a real database.

Every test starts ``python -m service.cli server`` on free 127.0.0.1 ports (HTTP and Zenoh,
scouting off) and agents with ``python -m service.cli agent``, drives a campaign through the
REST API and checks the database directly: exactly ``budget × executions_per_trial``
executions, one per (trial, index). Crashes are real ``kill -9``. Leases are 3 s and engine
ticks 0.1 s (environment), so a test takes seconds, not minutes.

PostgreSQL runs use a fresh schema on ``APETUNE_TEST_POSTGRES_URL`` (default
``postgresql+psycopg://postgres@127.0.0.1:5432/test``), dropped afterwards; they skip when the
server is unreachable.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh
from sqlalchemy import create_engine, text

from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.loadtest import free_port, wait_for
from service.storage.testing import temporary_schema

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
POSTGRES_URL = os.environ.get(
    "APETUNE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


class Fleet:
    """One server and its agents, all subprocesses; ``close()`` stops them with SIGTERM."""

    def __init__(self, tmp_path: Path, db_url: str) -> None:
        self.tmp = tmp_path
        self.db_url = db_url
        self.http_port = free_port()
        self.zenoh_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self.base = f"http://127.0.0.1:{self.http_port}"
        self.env = {
            **os.environ,
            "PYTHONPATH": str(REPO),
            "APETUNE_DATABASE_URL": db_url,
            "APETUNE_LEASE_SECONDS": "3",
            "APETUNE_ENGINE_TICK_SECONDS": "0.1",
            "APETUNE_AGENT_BACKOFF_MIN_SECONDS": "0.1",
            "APETUNE_AGENT_BACKOFF_MAX_SECONDS": "0.5",
        }
        self.env.pop("APETUNE_API_TOKEN", None)
        self.server: Proc | None = None
        self.agents: dict[str, Proc] = {}
        self.finished: list[Proc] = []  # stopped or killed, kept for their logs
        self._db = create_engine(db_url)
        self._count = 0

    # -- processes ---------------------------------------------------------------------------

    def _spawn(self, name: str, args: list[str]) -> Proc:
        self._count += 1
        log = self.tmp / f"{self._count:02d}-{name}.log"
        with log.open("w") as out:
            popen = subprocess.Popen(
                [sys.executable, "-m", "service.cli", *args],
                cwd=REPO,
                env=self.env,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        return Proc(name, popen, log)

    def start_server(self, *extra: str) -> Proc:
        assert self.server is None
        self.server = self._spawn(
            "server",
            [
                "server",
                "--http",
                f"127.0.0.1:{self.http_port}",
                "--zenoh",
                self.endpoint,
                *extra,
            ],
        )

        def healthy() -> bool:
            if self.server.popen.poll() is not None:
                raise AssertionError(f"server exited:\n{self.server.text()}")
            try:
                return httpx.get(f"{self.base}/api/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(healthy, 30, "the server to answer /api/health")
        return self.server

    def kill_server(self) -> None:
        assert self.server is not None
        self.server.popen.send_signal(signal.SIGKILL)
        self.server.popen.wait(10)
        self.finished.append(self.server)
        self.server = None

    def start_agent(self, name: str, *args: str) -> Proc:
        args = args or ("--robot", "sim", "--model", "DN")
        proc = self._spawn(
            name,
            ["agent", "--name", name, "--connect", self.endpoint, "--max-backoff", "0.5", *args],
        )
        self.agents[name] = proc
        return proc

    def kill_agent(self, name: str) -> None:
        proc = self.agents.pop(name)
        proc.popen.send_signal(signal.SIGKILL)
        proc.popen.wait(10)
        self.finished.append(proc)

    def wait_online(self, *names: str, timeout: float = 40) -> None:
        def online() -> bool:
            for p in self.agents.values():
                if p.popen.poll() is not None:
                    raise AssertionError(f"agent {p.name} exited:\n{p.text()}")
            agents = {a["name"]: a for a in self.get("/api/agents")}
            return all(n in agents and agents[n]["online"] for n in names)

        wait_for(online, timeout, f"agents {names} to be online", poll=0.1)

    def close(self) -> dict[str, int]:
        """SIGTERM everything still running; returns exit codes by process name."""
        codes: dict[str, int] = {}
        procs = list(self.agents.values()) + ([self.server] if self.server else [])
        for p in procs:
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                codes[p.name] = p.popen.wait(20)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                codes[p.name] = -9
            self.finished.append(p)
        self.agents.clear()
        self.server = None
        self._db.dispose()
        return codes

    def finish(self) -> None:
        """Stop everything with SIGTERM and check it went cleanly: exit 0, the server closed its
        Zenoh session, and no log mentions a locked database or a traceback."""
        codes = self.close()
        logs = self.logs()
        assert all(code == 0 for code in codes.values()), (codes, logs[-4000:])
        assert "database is locked" not in logs
        assert "Traceback" not in logs, logs[-4000:]
        servers = [p for p in self.finished if p.name == "server"]
        assert "zenoh session closed" in servers[-1].text()

    def logs(self) -> str:
        return "\n".join(f"===== {p.log.name}\n{p.text()}" for p in self.finished)

    # -- REST ----------------------------------------------------------------------------------

    def get(self, path: str) -> Any:
        r = httpx.get(self.base + path, timeout=10)
        r.raise_for_status()
        return r.json()

    def create_campaign(self, **spec: Any) -> int:
        body = {
            "name": "e2e",
            "system": "sim",
            "model": "DN",
            "objective": "ape",
            "strategy": "random",
            "seed": 1,
            **spec,
        }
        r = httpx.post(f"{self.base}/api/campaigns", json=body, timeout=10)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def wait_completed(self, cid: int, timeout: float = 45) -> dict[str, Any]:
        def done() -> dict[str, Any] | None:
            c = self.get(f"/api/campaigns/{cid}")
            assert c["status"] not in ("failed", "cancelled"), c
            return c if c["status"] == "completed" else None

        return wait_for(done, timeout, f"campaign {cid} to complete", poll=0.2)

    # -- database ----------------------------------------------------------------------------

    def sql(self, query: str, **params: Any) -> list[tuple]:
        with self._db.connect() as conn:
            return [tuple(r) for r in conn.execute(text(query), params)]

    def executions(self, cid: int) -> list[tuple[int, int, str]]:
        """(trial_id, index, agent) of every stored execution of the campaign."""
        return self.sql(
            "SELECT e.trial_id, e.exec_index, e.agent FROM executions e "
            "JOIN trials t ON t.id = e.trial_id WHERE t.campaign_id = :cid",
            cid=cid,
        )

    def assert_exact(self, cid: int, budget: int, per_trial: int) -> list[tuple[int, int, str]]:
        """Exactly budget × per_trial executions, each trial complete with indexes 0..N-1."""
        rows = self.executions(cid)
        assert len(rows) == budget * per_trial
        assert len({(t, i) for t, i, _ in rows}) == len(rows), "duplicate executions"
        by_trial: dict[int, list[int]] = {}
        for t, i, _ in rows:
            by_trial.setdefault(t, []).append(i)
        assert len(by_trial) == budget
        assert all(sorted(v) == list(range(per_trial)) for v in by_trial.values())
        states = self.sql(
            "SELECT state, count(*) FROM trials WHERE campaign_id = :c GROUP BY state", c=cid
        )
        assert dict(states) == {"completed": budget}
        return rows


def _postgres_schema_url() -> Iterator[str]:
    try:
        admin = create_engine(
            POSTGRES_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3}
        )
        with admin.connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as exc:
        pytest.skip(f"PostgreSQL unreachable at {POSTGRES_URL}: {type(exc).__name__}")
    admin.dispose()
    with temporary_schema(POSTGRES_URL, "apetune_e2e") as url:
        yield url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def any_db(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fleet.db'}"
    else:
        yield from _postgres_schema_url()


@pytest.fixture
def sqlite_db(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'fleet.db'}"


def _fleet(tmp_path: Path, db_url: str) -> Iterator[Fleet]:
    fleet = Fleet(tmp_path, db_url)
    try:
        yield fleet
    finally:
        fleet.close()
        (tmp_path / "all.log").write_text(fleet.logs())


@pytest.fixture
def fleet(tmp_path: Path, sqlite_db: str) -> Iterator[Fleet]:
    yield from _fleet(tmp_path, sqlite_db)


@pytest.fixture
def fleet_any(tmp_path: Path, any_db: str) -> Iterator[Fleet]:
    yield from _fleet(tmp_path, any_db)


# -- the tests --------------------------------------------------------------------------------


def test_two_agents_finish_a_campaign(fleet_any: Fleet) -> None:
    fleet = fleet_any
    fleet.start_server()
    fleet.start_agent("sim-a")
    fleet.start_agent("sim-b")
    fleet.wait_online("sim-a", "sim-b")
    cid = fleet.create_campaign(
        strategy="gp-bo", budget=4, executions_per_trial=2, parallel_trials=2
    )
    campaign = fleet.wait_completed(cid)
    assert campaign["progress"]["executions_recorded"] == 8
    assert campaign["best"] is not None and campaign["best"]["objective"] == "ape"
    rows = fleet.assert_exact(cid, budget=4, per_trial=2)
    assert {a for _, _, a in rows} == {"sim-a", "sim-b"}  # both did work
    # One lease per trial: nothing expired, nothing was handed out twice.
    assert all(
        n == 1 for _, n in fleet.sql("SELECT trial_id, count(*) FROM leases GROUP BY trial_id")
    )
    fleet.finish()


def test_agent_killed_mid_trial(fleet: Fleet) -> None:
    fleet.start_server()
    fleet.start_agent("victim")
    fleet.wait_online("victim")
    cid = fleet.create_campaign(budget=3, executions_per_trial=3, parallel_trials=1)

    def victim_mid_trial() -> int | None:
        per_trial = Counter(t for t, _, a in fleet.executions(cid) if a == "victim")
        done = {t for (t,) in fleet.sql("SELECT id FROM trials WHERE state = 'completed'")}
        return next((t for t, n in per_trial.items() if n == 1 and t not in done), None)

    trial = wait_for(victim_mid_trial, 40, "the victim to report 1 of 3 executions", poll=0.01)
    fleet.kill_agent("victim")
    fleet.start_agent("rescuer")
    campaign = fleet.wait_completed(cid)
    assert campaign["progress"]["executions_recorded"] == 9
    rows = fleet.assert_exact(cid, budget=3, per_trial=3)
    agents_of_trial = Counter(a for t, _, a in rows if t == trial)
    # The victim's execution was kept; only the missing ones were re-run, by the rescuer.
    assert agents_of_trial["rescuer"] >= 1 and 1 <= agents_of_trial["victim"] <= 2
    ended = dict(
        fleet.sql(
            "SELECT end_reason, count(*) FROM leases WHERE trial_id = :t GROUP BY end_reason",
            t=trial,
        )
    )
    assert ended.get("released", 0) + ended.get("expired", 0) == 1
    fleet.finish()


def test_server_killed_mid_campaign_resumes(fleet: Fleet) -> None:
    fleet.start_server()
    fleet.start_agent("sim-a")
    fleet.start_agent("sim-b")
    fleet.wait_online("sim-a", "sim-b")
    cid = fleet.create_campaign(budget=6, executions_per_trial=2, parallel_trials=2)
    wait_for(lambda: 3 <= len(fleet.executions(cid)) < 10, 40, "a campaign under way", poll=0.02)
    fleet.kill_server()
    before = len(fleet.executions(cid))
    time.sleep(1.5)  # agents keep running executions and retry their reports meanwhile
    fleet.start_server()
    campaign = fleet.wait_completed(cid)
    assert campaign["progress"]["executions_recorded"] == 12
    fleet.assert_exact(cid, budget=6, per_trial=2)
    assert before < 12
    agent_logs = "".join(p.text() for p in fleet.agents.values())
    assert "not acknowledged" in agent_logs or "server unavailable" in agent_logs
    fleet.finish()


def test_server_killed_in_a_burst_of_reports_keeps_every_acknowledged_one(
    fleet_any: Fleet,
) -> None:
    """kill -9 while 8 reporters send at once (the database's commits overlapping): every
    execution acknowledged ``recorded`` is stored, and the restarted server finishes the
    campaign with each execution exactly once."""
    fleet = fleet_any
    fleet.start_server()
    per_trial, trials = 10, 8
    cid = fleet.create_campaign(budget=trials, executions_per_trial=per_trial,
                                parallel_trials=trials)
    wait_for(lambda: fleet.get(f"/api/campaigns/{cid}")["progress"]["trials_queued"] == trials,
             20, "the trials to be queued")
    session = zenoh.open(zenoh_config(mode="client", connect=[fleet.endpoint]))
    caps = wire.Capabilities(systems=["sim"], contexts={"sim": ["DN"]})
    # One robot per job: a robot holds one lease at a time (a second pull supersedes it).
    names = [f"burst-{k}" for k in range(trials)]
    acked: list[tuple[int, int]] = []
    lock = threading.Lock()
    metrics = wire.Metrics(sse=0.1, ape=0.01, sol=100.0, aol=1.0, n_obs=100)

    def report_all(job: wire.Job) -> None:
        for index in job.executions:
            now = datetime.now(UTC)
            result = wire.encode(wire.ExecutionResult(
                job_id=job.job_id, trial_id=job.trial_id, index=index, metrics=metrics,
                agent=names[jobs.index(job)], started_at=now, finished_at=now,
            ))
            try:
                replies = list(session.get(wire.RESULTS_REPORT, payload=result, timeout=3))
            except zenoh.ZError:
                return
            if not replies or replies[0].ok is None:
                return  # the server is gone: this one was never acknowledged
            ack = wire.decode_any(bytes(replies[0].ok.payload))
            if ack.status == "recorded":
                with lock:
                    acked.append((int(job.trial_id), index))

    try:
        jobs: list[wire.Job] = []
        for name in names:
            request = wire.encode(wire.JobRequest(agent=name, capabilities=caps))
            (reply,) = list(session.get(wire.JOBS_PULL, payload=request, timeout=5))
            job = wire.decode_job_reply(bytes(reply.ok.payload)).job
            assert job is not None
            jobs.append(job)
        threads = [threading.Thread(target=report_all, args=(job,)) for job in jobs]
        for t in threads:
            t.start()
        wait_for(lambda: len(acked) >= 20, 30, "a burst under way", poll=0.001)
        fleet.kill_server()
        for t in threads:
            t.join(30)
    finally:
        session.close()
    stored = {(t, i) for t, i, _ in fleet.executions(cid)}
    assert 20 <= len(acked) < trials * per_trial  # the kill came in the middle of the burst
    assert len(set(acked)) == len(acked)
    assert set(acked) <= stored, "an acknowledged execution was lost"
    # What was committed but not acknowledged (the reply died with the server) is kept too;
    # the rest is re-run by an agent after the restart, and nothing is stored twice.
    fleet.start_server()
    fleet.start_agent("fast", "--robot", "trivial")  # instant executions: the server's test
    fleet.wait_completed(cid, timeout=90)
    fleet.assert_exact(cid, budget=trials, per_trial=per_trial)
    fleet.finish()


@pytest.fixture
def postgres_db() -> Iterator[str]:
    yield from _postgres_schema_url()


@pytest.fixture
def fleet_pg(tmp_path: Path, postgres_db: str) -> Iterator[Fleet]:
    yield from _fleet(tmp_path, postgres_db)


@pytest.mark.postgres
def test_server_killed_in_the_middle_of_a_group_commit_loses_nothing_acknowledged(
    fleet_pg: Fleet,
) -> None:
    """kill -9 while a group commit of three reports has written two of them and waits for a
    row lock on the third's trial (another connection holds it): none of the three was
    acknowledged and none is stored; the report committed in the batch before is both; after
    a restart the campaign completes with each execution exactly once.

    PostgreSQL only: there another connection can hold one trial's row lock and stop a batch
    halfway deterministically (on SQLite a batch holds the database's one write slot)."""
    fleet = fleet_pg
    fleet.env.update({"APETUNE_DISPATCH_GROUP_BATCHES": "1", "APETUNE_LEASE_SECONDS": "120"})
    fleet.start_server()
    trials = 4
    cid = fleet.create_campaign(budget=trials, executions_per_trial=2, parallel_trials=trials)
    wait_for(lambda: fleet.get(f"/api/campaigns/{cid}")["progress"]["trials_queued"] == trials,
             20, "the trials to be queued")
    session = zenoh.open(zenoh_config(mode="client", connect=[fleet.endpoint]))
    caps = wire.Capabilities(systems=["sim"], contexts={"sim": ["DN"]})
    metrics = wire.Metrics(sse=0.1, ape=0.01, sol=100.0, aol=1.0, n_obs=100)
    acks: dict[tuple[int, int], str] = {}
    locker = create_engine(fleet.db_url)
    held = [locker.connect(), locker.connect()]  # each holds one trial's row lock

    def report(job: wire.Job, agent: str) -> None:
        now = datetime.now(UTC)
        result = wire.encode(wire.ExecutionResult(
            job_id=job.job_id, trial_id=job.trial_id, index=0, metrics=metrics, agent=agent,
            started_at=now, finished_at=now,
        ))
        try:
            replies = list(session.get(wire.RESULTS_REPORT, payload=result, timeout=60))
        except zenoh.ZError:
            return
        if replies and replies[0].ok is not None:
            acks[(int(job.trial_id), 0)] = wire.decode_any(bytes(replies[0].ok.payload)).status

    def blocked_by(conn: Any, wrote: bool = False) -> int:
        """Transactions waiting for a row lock ``conn`` holds (that have inserted executions)."""
        pid = conn.execute(text("SELECT pg_backend_pid()")).scalar()
        query = "SELECT count(*) FROM pg_stat_activity a WHERE :pid = ANY(pg_blocking_pids(a.pid))"
        if wrote:
            query += (" AND EXISTS (SELECT 1 FROM pg_locks l WHERE l.pid = a.pid AND l.granted"
                      " AND l.relation = 'executions'::regclass"
                      " AND l.mode = 'RowExclusiveLock')")
        return fleet.sql(query, pid=pid)[0][0]

    threads: list[threading.Thread] = []

    def send(job: wire.Job, agent: str) -> None:
        threads.append(threading.Thread(target=report, args=(job, agent)))
        threads[-1].start()

    try:
        names = [f"robot-{k}" for k in range(trials)]
        jobs = []
        for name in names:
            request = wire.encode(wire.JobRequest(agent=name, capabilities=caps))
            (reply,) = list(session.get(wire.JOBS_PULL, payload=request, timeout=10))
            jobs.append(wire.decode_job_reply(bytes(reply.ok.payload)).job)
        first, mid_a, mid_b, last = jobs
        for conn, job in zip(held, (first, last), strict=True):
            conn.execute(text("SELECT id FROM trials WHERE id = :t FOR UPDATE"),
                         {"t": int(job.trial_id)})
        send(first, names[0])  # batch 1: waits for the first lock
        wait_for(lambda: blocked_by(held[0]) == 1, 90, "the first batch to wait for its row lock")
        send(mid_a, names[1])
        send(mid_b, names[2])
        # Both queued behind batch 1 (one batch at a time here). The server cannot be asked
        # whether a report has reached its queue, so these are waits; 3 s each was once too
        # short with three other CPU-bound processes on the 2 cores (the third report then
        # made a batch of its own, which waits for its lock before writing anything).
        time.sleep(6.0)
        send(last, names[3])
        time.sleep(6.0)
        held[0].rollback()  # batch 1 commits; batch 2 writes two reports, waits on the third
        wait_for(lambda: blocked_by(held[1], wrote=True) == 1, 90,
                 "the second batch to stop halfway, after writing")
        assert acks == {(int(first.trial_id), 0): "recorded"}
        fleet.kill_server()
        held[1].rollback()
        for t in threads:
            t.join(70)
    finally:
        for conn in held:
            conn.close()
        locker.dispose()
        session.close()
    stored = {(t, i) for t, i, _ in fleet.executions(cid)}
    assert acks == {(int(first.trial_id), 0): "recorded"}, "answered from an uncommitted batch"
    assert stored == {(int(first.trial_id), 0)}, "a batch was committed in part"
    fleet.start_server()
    fleet.start_agent("fast", "--robot", "trivial")
    # robot-0..3 are gone and never declared a liveliness token, so nothing tells the restarted
    # server they left: their 120 s leases end by expiry, then "fast" runs every trial.
    fleet.wait_completed(cid, timeout=240)
    fleet.assert_exact(cid, budget=trials, per_trial=2)
    fleet.finish()


def test_eight_agents_never_share_a_trial(fleet_any: Fleet) -> None:
    fleet = fleet_any
    fleet.start_server()
    names = [f"bench-{i}" for i in range(8)]
    for name in names:
        # Instant fake executions: the server and its database are the bottleneck here.
        fleet.start_agent(name, "--robot", "trivial")
    fleet.wait_online(*names)
    cid = fleet.create_campaign(budget=40, executions_per_trial=3, parallel_trials=16)
    fleet.wait_completed(cid)
    rows = fleet.assert_exact(cid, budget=40, per_trial=3)
    leases = fleet.sql("SELECT trial_id, count(*) FROM leases GROUP BY trial_id")
    assert len(leases) == 40 and all(n == 1 for _, n in leases), "a trial was leased twice"
    # Every trial was run by exactly one agent, and the work was spread over the fleet.
    by_trial: dict[int, set[str]] = {}
    for t, _, a in rows:
        by_trial.setdefault(t, set()).add(a)
    assert all(len(a) == 1 for a in by_trial.values())
    assert len({a for _, _, a in rows}) >= 4
    fleet.finish()


def test_bad_payloads_get_errors_while_the_fleet_works(fleet: Fleet) -> None:
    fleet.start_server()
    fleet.start_agent("sim-a")
    fleet.wait_online("sim-a")
    cid = fleet.create_campaign(budget=2, executions_per_trial=2, parallel_trials=1)
    session = zenoh.open(zenoh_config(mode="client", connect=[fleet.endpoint]))
    try:
        bad = [
            (wire.JOBS_PULL, b"\x00\x01 not json", "malformed"),
            (wire.JOBS_PULL, b'{"version": 7, "kind": "job_request"}', "unsupported_version"),
            (wire.RESULTS_REPORT, b"{}", "malformed"),
            (
                wire.RESULTS_REPORT,
                json.dumps(
                    {
                        "version": 1,
                        "kind": "execution_result",
                        "job_id": "nope",
                        "trial_id": "1",
                        "index": 0,
                        "agent": "x",
                        "metrics": {"ape": 1, "sol": 1, "n_obs": 1},
                        "started_at": "2026-01-01T00:00:00Z",
                        "finished_at": "2026-01-01T00:00:01Z",
                    }
                ).encode(),
                "unknown_job",
            ),
            (wire.RESULTS_REPORT, b'{"version": 2}', "unsupported_version"),
        ]
        for _ in range(3):
            for key, payload, code in bad:
                replies = list(session.get(key, payload=payload, timeout=5))
                assert len(replies) == 1 and replies[0].err is not None, (key, payload)
                assert wire.decode_error_reply(bytes(replies[0].err.payload)).code == code
        fleet.wait_completed(cid)
    finally:
        session.close()
    fleet.assert_exact(cid, budget=2, per_trial=2)
    assert fleet.get("/api/health")["status"] == "ok"
    fleet.finish()


def test_zenoh_user_password(fleet: Fleet, tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot:right-password\n")
    server_conf = tmp_path / "server.json5"
    server_conf.write_text(
        json.dumps(
            {
                "transport": {
                    "auth": {
                        "usrpwd": {
                            "user": "server",
                            "password": "server-secret",
                            "dictionary_file": str(users),
                        }
                    }
                }
            }
        )
    )

    def agent_conf(password: str) -> Path:
        path = tmp_path / f"agent-{password}.json5"
        path.write_text(
            json.dumps({"transport": {"auth": {"usrpwd": {"user": "robot", "password": password}}}})
        )
        return path

    fleet.start_server("--zenoh-config", str(server_conf))
    fleet.start_agent(
        "trusted",
        "--robot",
        "sim",
        "--model",
        "DN",
        "--zenoh-config",
        str(agent_conf("right-password")),
    )
    intruder = fleet.start_agent(
        "intruder",
        "--robot",
        "trivial",
        "--connect-timeout",
        "3",
        "--zenoh-config",
        str(agent_conf("wrong-password")),
    )
    fleet.wait_online("trusted")
    cid = fleet.create_campaign(budget=2, executions_per_trial=2, parallel_trials=1)
    fleet.wait_completed(cid)
    rows = fleet.assert_exact(cid, budget=2, per_trial=2)
    assert {a for _, _, a in rows} == {"trusted"}
    assert intruder.popen.wait(15) == 1
    fleet.agents.pop("intruder")
    fleet.finished.append(intruder)
    assert "cannot connect" in intruder.text() and "user/password" in intruder.text()
    assert "intruder" not in {a["name"] for a in fleet.get("/api/agents")}
    fleet.finish()
