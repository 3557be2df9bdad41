"""Failed executions, end to end: the wire's ``failure``, the store's rule (re-run, then drop),
the campaign that still completes, the API and the pages; and leases renewed while a long
execution runs. Real Zenoh over loopback, real subprocesses, SQLite and PostgreSQL.
"""

from __future__ import annotations

import json
import sys
import textwrap
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest

from perception.params import ParamSpace, ParamSpec
from robot_agent.agent import Agent, AgentOptions
from robot_agent.command import CommandBackend
from robot_agent.contract import messages as wire
from service.dispatch import Dispatcher
from service.server import EmbeddedServer
from service.settings import Settings
from service.storage import SqlStore
from tests.service import test_hostile_agents as hostile
from tests.service.test_dispatch import ask
from tests.service.test_hostile_agents import report_obj
from tests.support import free_port, wait_for
from tuner.registry import SYSTEMS, FilterSettings, SystemSpec

PY = sys.executable
CAPS = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]}, has_ground_truth=True)
T0 = datetime(2026, 12, 20, 12, 0, tzinfo=UTC)
METRICS = {"sse": 0.03, "ape": 0.029, "sol": 120.0, "aol": 1.2, "n_obs": 100}


def failure_obj(job: wire.Job, **failure: Any) -> dict[str, Any]:
    obj = report_obj(job)
    del obj["metrics"]
    obj["failure"] = {"code": "exit", "reason": "the command exited with status 3",
                      "output_tail": "Traceback ...\nValueError: boom\n", **failure}
    return obj


# -- the store's rule (SQLite and PostgreSQL) -------------------------------------------------


def _one_trial(store: SqlStore, make_campaign, executions: int = 2, **options: Any) -> int:
    c = store.create_campaign(make_campaign(budget=1, executions_per_trial=executions,
                                            options=options))
    (t,) = store.add_trials(c.id, [([0.1] * 6, {f"theta_{i}": 0.1 for i in range(1, 7)})],
                            now=T0)
    return t.id


def _fail(store: SqlStore, job: str, trial: int, index: int, reason: str = "exit 3",
          now: datetime = T0) -> str:
    return store.record_failure(job, trial, index, "exit", reason, "tail\n", "sim-1", now=now,
                                extend_lease_seconds=30)


def test_a_failed_index_is_rerun_then_its_trial_fails(store: SqlStore, make_campaign) -> None:
    tid = _one_trial(store, make_campaign)  # default rule: one re-run
    lease = store.take_lease("sim-1", CAPS, now=T0)
    assert lease.executions == [0, 1]
    assert _fail(store, lease.job_id, tid, 0) == "recorded"
    assert _fail(store, lease.job_id, tid, 0) == "duplicate"  # a retried report
    # The lease is still needed for index 1; once that is in, the trial is queued again for 0.
    assert store.get_lease(lease.job_id).active and store.get_trial(tid).state == "leased"
    assert store.record_execution(lease.job_id, tid, 1, METRICS, "sim-1", now=T0) == "recorded"
    assert not store.get_lease(lease.job_id).active
    assert store.get_trial(tid).state == "queued"
    again = store.take_lease("sim-1", CAPS, now=T0 + timedelta(seconds=1))
    assert again.trial_id == tid and again.executions == [0]
    assert _fail(store, again.job_id, tid, 0, reason="exit 4") == "recorded"
    t = store.get_trial(tid)
    assert (t.state, t.dropped, t.failed, t.objective_value) == ("completed", True, True, None)
    assert all(v is None for v in t.metrics.values())  # no metric made up
    assert not store.get_lease(again.job_id).active
    assert store.take_lease("sim-1", CAPS, now=T0 + timedelta(seconds=2)) is None
    fs = store.list_failures(tid)
    assert [(f.index, f.attempt, f.reason, f.job_id) for f in fs] == [
        (0, 1, "exit 3", lease.job_id), (0, 2, "exit 4", again.job_id)]
    assert [e.index for e in store.list_executions(tid)] == [1]  # only the success
    counts = store.trial_counts([t.campaign_id])[t.campaign_id]
    assert (counts.completed, counts.dropped, counts.failed) == (1, 1, 1)
    assert store.best_trial(t.campaign_id) is None


def test_a_rerun_that_succeeds_completes_the_trial(store: SqlStore, make_campaign) -> None:
    tid = _one_trial(store, make_campaign, executions=1)
    lease = store.take_lease("sim-1", CAPS, now=T0)
    assert _fail(store, lease.job_id, tid, 0) == "recorded"
    assert store.get_trial(tid).state == "queued"  # its only index failed: lease settled
    again = store.take_lease("sim-1", CAPS, now=T0)
    assert store.record_execution(again.job_id, tid, 0, METRICS, "sim-1", now=T0) == "recorded"
    t = store.get_trial(tid)
    assert (t.state, t.dropped, t.failed) == ("completed", False, False)
    assert t.metrics["ape"] == pytest.approx(0.029)
    # A failure reported for an index already recorded with metrics is a duplicate.
    assert _fail(store, again.job_id, tid, 0) == "duplicate"
    assert len(store.list_failures(tid)) == 1


def test_retries_zero_drops_at_the_first_failure(store: SqlStore, make_campaign) -> None:
    tid = _one_trial(store, make_campaign, failures={"retries": 0})
    lease = store.take_lease("sim-1", CAPS, now=T0)
    assert _fail(store, lease.job_id, tid, 1) == "recorded"
    assert store.get_trial(tid).failed
    # The other execution, still running on the robot, is stored but completes nothing.
    assert store.record_execution(lease.job_id, tid, 0, METRICS, "sim-1", now=T0) == "recorded"
    t = store.get_trial(tid)
    assert t.failed and t.objective_value is None


def test_failure_reports_are_checked_like_results(store: SqlStore, make_campaign) -> None:
    from service.storage import InvalidReport, UnknownJob

    tid = _one_trial(store, make_campaign)
    lease = store.take_lease("sim-1", CAPS, now=T0)
    with pytest.raises(UnknownJob):
        _fail(store, "nope", tid, 0)
    with pytest.raises(InvalidReport, match="leased to agent"):
        store.record_failure(lease.job_id, tid, 0, "exit", "x", "", "sim-2", now=T0)
    with pytest.raises(InvalidReport, match="out of range"):
        _fail(store, lease.job_id, tid, 5)
    assert store.list_failures(tid) == []


def test_a_lease_is_renewed_while_active(store: SqlStore, make_campaign) -> None:
    from service.storage import InvalidReport, UnknownJob

    tid = _one_trial(store, make_campaign, executions=1, failures={"retries": 0})
    lease = store.take_lease("sim-1", CAPS, lease_seconds=5, now=T0)
    active, expires = store.renew_lease(lease.job_id, "sim-1", lease_seconds=5,
                                        now=T0 + timedelta(seconds=4))
    assert active and expires == T0 + timedelta(seconds=9)
    # Renewed past its first expiry, it is not taken back.
    assert store.expire_leases(T0 + timedelta(seconds=6)) == 0
    with pytest.raises(InvalidReport):
        store.renew_lease(lease.job_id, "sim-2", lease_seconds=5, now=T0)
    with pytest.raises(UnknownJob):
        store.renew_lease("nope", "sim-1", lease_seconds=5, now=T0)
    _fail(store, lease.job_id, tid, 0, now=T0 + timedelta(seconds=7))
    active, _ = store.renew_lease(lease.job_id, "sim-1", lease_seconds=5,
                                  now=T0 + timedelta(seconds=8))
    assert not active  # the trial failed: the agent must stop the job


# -- hostile failure messages over real Zenoh -------------------------------------------------


# The Zenoh client and a job it leased: the hostile-agent suite's fixtures, defined once there.
client = hostile.client
leased = hostile.leased

HOSTILE = {
    "huge tail": lambda j: failure_obj(j, output_tail="x" * (wire.TAIL_BYTES + 1)),
    "huge tail in multibyte": lambda j: failure_obj(j, output_tail="é" * 1025),
    "multi-line reason": lambda j: failure_obj(j, reason="first\nsecond"),
    "reason with a NUL": lambda j: failure_obj(j, reason="bad\x00reason"),
    "tail with a NUL": lambda j: failure_obj(j, output_tail="a\x00b"),
    "long reason": lambda j: failure_obj(j, reason="r" * (wire.MAX_REASON_CHARS + 1)),
    "blank reason": lambda j: failure_obj(j, reason="   "),
    "empty reason": lambda j: failure_obj(j, reason=""),
    "unknown code": lambda j: failure_obj(j, code="gremlins"),
    "code not a string": lambda j: failure_obj(j, code=3),
    "failure plus metrics": lambda j: {**failure_obj(j), "metrics": METRICS},
    "neither": lambda j: {k: v for k, v in report_obj(j).items() if k != "metrics"},
    "failure not an object": lambda j: {**failure_obj(j), "failure": "exit"},
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_failure_reports_are_refused(case: str, client, leased, store) -> None:
    payload = json.dumps(HOSTILE[case](leased)).encode()
    kind, err = ask(client, wire.RESULTS_REPORT, payload)
    assert kind == "error" and err.code in ("invalid", "malformed") and not err.retryable
    trial = int(leased.trial_id)
    assert store.list_failures(trial) == [] and store.list_executions(trial) == []
    # The server keeps serving: the honest failure report is recorded, its retry a duplicate.
    honest = json.dumps(failure_obj(leased)).encode()
    for status in ("recorded", "duplicate"):
        kind, ack = ask(client, wire.RESULTS_REPORT, honest)
        # One failure of index 0 is within the rule; the job's other executions go on.
        assert kind == "ok" and ack.status == status and ack.lease_active is True
    (f,) = store.list_failures(trial)
    assert (f.code, f.reason, f.output_tail) == (
        "exit", "the command exited with status 3", "Traceback ...\nValueError: boom\n")


def test_hostile_renewals_are_refused(client, leased) -> None:
    cases = {
        b'{"version": 1, "kind": "lease_renew", "job_id": "nope", "agent": "sim-1"}':
            "unknown_job",
        json.dumps({"version": 1, "kind": "lease_renew", "job_id": leased.job_id,
                    "agent": "sim-2"}).encode(): "invalid",
        b'{"version": 1, "kind": "lease_renew", "job_id": 7, "agent": "sim-1"}': "malformed",
        b"not json": "malformed",
    }
    for payload, code in cases.items():
        kind, err = ask(client, wire.JOBS_RENEW, payload)
        assert kind == "error" and err.code == code and not err.retryable
    kind, state = ask(client, wire.JOBS_RENEW, wire.encode(
        wire.LeaseRenew(job_id=leased.job_id, agent="sim-1")))
    assert kind == "ok" and state.active and state.expires_at >= leased.lease_expires_at


# -- a campaign through REST, Zenoh and the command backend -------------------------------------

#: The user's program: its parameter decides how it behaves (grid_dim < 12 exits 3, < 17 hangs
#: past the timeout, < 22 writes garbage, else writes a good TUM odometry of a slow drive).
PROGRAM = r'''
import json, math, sys, time
from pathlib import Path
params = json.loads(Path(sys.argv[1]).read_text())
out = Path(sys.argv[2])
g = params["grid_dim"]
print(f"program started with grid_dim={g}", flush=True)
if g < 12:
    print("<b>fatal</b>: cannot open camera", file=sys.stderr, flush=True)
    sys.exit(3)
if g < 17:
    time.sleep(60)
if g < 22:
    (out / "odometry.tum").write_text("1.0 0 0 0 0 0 0 1\n0.5 garbage here\n")
    sys.exit(0)
sleep = float(params["lk_min_eps"]) > 2.0  # never: a slow run is another test's
lines = []
for i in range(301):
    t = 1_700_000_000.0 + i / 100.0
    v = 0.0 if i < 100 else min(1.0, (i - 100) / 50.0) * 0.3
    x = sum(0.0 if k < 100 else min(1.0, (k - 100) / 50.0) * 0.3 for k in range(i)) / 100.0
    lines.append(f"{t:.6f} {x!r} 0 0 0 0 0 1")
(out / "odometry.tum").write_text("\n".join(lines) + "\n")
'''


def _spec(name: str) -> SystemSpec:
    return SystemSpec(
        name=name,
        space=ParamSpace(name, (ParamSpec("grid_dim", "points", 5, 30, "int"),
                                ParamSpec("lk_min_eps", "px", 0.5, 3.0, "float"))),
        contexts=("warehouse",), state="planar",
        filter=FilterSettings(rate_hz=100.0, max_accel=(2.0, 2.0, 4.0)),
    )


def _mode(params: dict[str, Any]) -> str:
    g = params["grid_dim"]
    return "exit" if g < 12 else "timeout" if g < 17 else "output" if g < 22 else "ok"


@pytest.fixture
def command_system(tmp_path: Path) -> Iterator[tuple[SystemSpec, Path]]:
    spec = _spec("fail_vo")
    SYSTEMS.register(spec)
    program = tmp_path / "program.py"
    program.write_text(textwrap.dedent(PROGRAM))
    yield spec, program
    SYSTEMS.unregister(spec.name)


@pytest.mark.slow
def test_failing_executions_are_rerun_dropped_and_the_campaign_completes(
        db_url: str, command_system, tmp_path: Path) -> None:
    spec, program = command_system
    zport = free_port()
    settings = Settings(database_url=db_url, http_port=free_port(),
                        zenoh_listen=[f"tcp/127.0.0.1:{zport}"], engine_tick_seconds=0.05,
                        agent_backoff_min_seconds=0.05,
                        allowed_hosts=["127.0.0.1", "localhost"])
    backend = CommandBackend(spec, f"{PY} {program} {{params_json}} {{out}}", timeout_s=1.5)
    agent = Agent(backend, AgentOptions(name="cmd-1", connect=[f"tcp/127.0.0.1:{zport}"],
                                        backoff_min=0.02, backoff_max=0.2))
    with EmbeddedServer(settings) as server:
        thread = threading.Thread(target=agent.run, daemon=True)
        thread.start()
        try:
            with httpx.Client(base_url=server.url, timeout=20) as http:
                r = http.post("/api/campaigns", json={
                    "name": "flaky", "system": spec.name, "context": "warehouse",
                    "objective": "ape", "strategy": "random", "budget": 8,
                    "executions_per_trial": 2, "seed": SEED, "failures": {"retries": 1}})
                assert r.status_code == 201, r.text
                cid = r.json()["id"]
                assert wait_for(
                    lambda: http.get(f"/api/campaigns/{cid}").json()["status"] == "completed",
                    timeout=240)
                campaign = http.get(f"/api/campaigns/{cid}").json()
                trials = http.get(f"/api/campaigns/{cid}/trials").json()
                failures = {t["id"]: http.get(f"/api/campaigns/{cid}/trials/{t['id']}/failures")
                            .json() for t in trials}
                failed = [t for t in trials if t["failed"]]
                trial_page = http.get(f"/campaigns/{cid}/trials/{failed[0]['id']}").text
                campaign_page = http.get(f"/campaigns/{cid}").text
                report = http.get(f"/api/campaigns/{cid}/report").json()
                bad = [http.post("/api/campaigns", json={
                    "name": "x", "system": spec.name, "context": "warehouse",
                    "objective": "ape", "failures": rule}) for rule in (
                        {"retries": -1}, {"retries": 11}, {"retries": "1"},
                        {"retries": True}, {"tries": 1})]
        finally:
            agent.stop()
            thread.join(30)
    modes = {t["id"]: _mode(t["params"]) for t in trials}
    assert set(modes.values()) == {"exit", "timeout", "output", "ok"}, modes  # every case ran
    assert campaign["failure_retries"] == 1
    assert campaign["progress"]["trials_completed"] == 8  # the budget, failures included
    assert campaign["progress"]["trials_failed"] == len(failed) >= 3
    for t in trials:
        fs = failures[t["id"]]
        if modes[t["id"]] == "ok":
            assert not t["failed"] and fs == [] and t["objective_value"] is not None
            continue
        # Each execution index failed at most twice (a run and one re-run); the trial failed
        # on the second failure of one index; never a metric.
        assert t["failed"] and t["dropped"] and t["objective_value"] is None, t
        assert all(v is None for v in t["metrics"].values())
        assert {f["code"] for f in fs} == {modes[t["id"]]}
        by_index: dict[int, list[int]] = {}
        for f in fs:
            by_index.setdefault(f["index"], []).append(f["attempt"])
        assert max(len(v) for v in by_index.values()) == 2
        assert all(v == list(range(1, len(v) + 1)) for v in by_index.values())
        f = fs[-1]
        assert "\n" not in f["reason"] and f["agent"] == "cmd-1"
        if f["code"] == "exit":
            assert f["reason"] == "the command exited with status 3"
            assert "<b>fatal</b>: cannot open camera" in f["output_tail"]
        elif f["code"] == "timeout":
            assert "did not finish within 1.5 s" in f["reason"]
            assert "program started" in f["output_tail"]
        else:
            assert f["reason"].startswith("odometry.tum:2:")
    assert campaign["best"] is not None and modes[campaign["best"]["trial_id"]] == "ok"
    # The pages: the reason visible, the tail folded, both escaped.
    for page in (trial_page, campaign_page):
        assert "Failed executions" in page and "<details><summary>output tail</summary>" in page
        assert "&lt;b&gt;fatal&lt;/b&gt;" in page or "did not finish" in page
        assert "<b>fatal</b>" not in page
    assert "Failed:" in trial_page
    rows = report["trials_table"]["rows"]
    assert {r[2] for r in rows if modes[r[0]] != "ok"} == {"failed"}
    for b in bad:
        assert b.status_code == 422 and "failures" in b.text, b.text


#: A campaign seed under which the random strategy's 8 trials meet every behaviour above.
SEED = 3


# -- a long execution keeps its lease -------------------------------------------------------------

SLOW = r'''
import sys, time
from pathlib import Path
print("driving...", flush=True)
time.sleep(float(sys.argv[2]))
x = lambda t: 0.3 * max(0.0, t - 1.0)
lines = [f"{1_700_000_000.0 + i / 100.0:.6f} {x(i / 100.0)!r} 0 0 0 0 0 1" for i in range(301)]
Path(sys.argv[1], "odometry.tum").write_text("\n".join(lines) + "\n")
'''


@pytest.mark.slow
def test_an_execution_longer_than_the_lease_keeps_it(db_url: str, command_system,
                                                    tmp_path: Path) -> None:
    spec, _ = command_system
    program = tmp_path / "slow.py"
    program.write_text(textwrap.dedent(SLOW))
    zport = free_port()
    lease = 1.5
    settings = Settings(database_url=db_url, zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
                        engine_tick_seconds=0.05, agent_backoff_min_seconds=0.05,
                        lease_seconds=lease)
    store = SqlStore(db_url)
    from service.engine import CampaignSpec, Engine

    engine = Engine(store, settings)
    backend = CommandBackend(spec, f"{PY} {program} {{out}} {4 * lease}", timeout_s=60)
    agent = Agent(backend, AgentOptions(name="slow-1", connect=[f"tcp/127.0.0.1:{zport}"],
                                        backoff_min=0.02, backoff_max=0.2))
    with Dispatcher(engine, settings):
        engine.start()
        view = engine.create_campaign(CampaignSpec(
            name="slow", system=spec.name, context="warehouse", objective="ape",
            strategy="random", budget=1, executions_per_trial=1))
        thread = threading.Thread(target=agent.run, daemon=True)
        thread.start()
        try:
            assert wait_for(lambda: store.get_campaign(view.campaign.id).status == "completed",
                            timeout=60)
        finally:
            agent.stop()
            thread.join(30)
            engine.stop()
    (t,) = store.list_trials(view.campaign.id)
    assert t.state == "completed" and not t.failed and t.executions_recorded == 1
    (e,) = store.list_executions(t.id)
    assert (e.finished_at - e.started_at).total_seconds() >= 4 * lease
    # One lease, never expired nor handed out again: the renewals kept it.
    from sqlalchemy import text

    with store.db.read() as s:
        ends = s.execute(text("SELECT end_reason FROM leases WHERE trial_id = :t"),
                         {"t": t.id}).scalars().all()
    assert ends == ["done"]
    assert agent.stats.renewals >= 3
    store.close()



# -- the engine: the rule as a campaign option, the tuner told a failed trial as dropped ----------


def test_the_engine_drops_a_failed_trial_and_completes_the_budget(engine, store, clock) -> None:
    from service.engine import CampaignSpec

    view = engine.create_campaign(CampaignSpec(
        name="f", system="sim", model="DN", objective="ape", strategy="gp-bo", budget=3,
        executions_per_trial=1, failures={"retries": 0}, seed=4))
    cid = view.campaign.id
    assert view.campaign.options["failures"] == {"retries": 0}
    request = wire.JobRequest(agent="sim-1", capabilities=CAPS)
    outcomes = []
    for k in range(3):
        engine.step()
        job = engine.pull_job(request)
        assert job is not None
        now = clock()
        fields = dict(job_id=job.job_id, trial_id=job.trial_id, index=0, agent="sim-1",
                      started_at=now, finished_at=now)
        if k == 0:
            result = wire.ExecutionResult(**fields, failure=wire.Failure(
                code="timeout", reason="did not finish within 600 s", output_tail="..."))
        else:
            result = wire.ExecutionResult(**fields, metrics=wire.Metrics(**METRICS))
        ack = engine.report_execution(result)
        outcomes.append((ack.status, ack.lease_active))
    engine.step()
    # The failure dropped its trial at once (retries 0): its ack tells the agent to stop.
    assert outcomes == [("recorded", False), ("recorded", None), ("recorded", None)]
    c = engine.get_campaign(cid)
    assert c.campaign.status == "completed"
    assert (c.progress.trials_completed, c.progress.trials_failed) == (3, 1)
    trials = store.list_trials(cid, order="completion")
    assert [t.failed for t in trials] == [True, False, False]
    assert c.best is not None and c.best.trial_id != trials[0].id
    # What the strategy learns from: the failed θ as a dropped (penalised) trial, not nothing.
    tuner = engine._tuner(c.campaign, trials, [])
    assert [r.dropped for r in tuner.records] == [True, False, False]
    assert len({tuple(t.theta) for t in trials}) == 3
