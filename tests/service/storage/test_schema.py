"""Upgrading a database written by the first release (schema 0) in place, on SQLite and
PostgreSQL: every value survives, and the upgraded database works like a new one."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest
from sqlalchemy import create_engine, inspect

from robot_agent.contract.messages import Capabilities
from service.storage import SqlStore
from service.storage.schema import LEGACY_METRIC_COLUMNS
from tests.service.storage.schema_v0 import EXECUTIONS, TRIALS, write_v0_database

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": ["*"]}, has_ground_truth=True)
NOW = datetime(2026, 12, 15, 12, 0, tzinfo=UTC)


def _columns(url: str, table: str) -> set[str]:
    engine = create_engine(url)
    try:
        return {c["name"] for c in inspect(engine).get_columns(table)}
    finally:
        engine.dispose()


def test_a_first_release_database_is_upgraded_losing_nothing(db_url: str) -> None:
    write_v0_database(db_url)
    store = SqlStore(db_url)
    try:
        (c,) = store.list_campaigns()
        assert (c.name, c.system, c.context, c.kind) == ("old", "sim", "DNRC", "tuning")
        done, queued = store.list_trials(c.id)
        old = TRIALS[0]
        assert done.state == "completed" and queued.state == "queued"
        assert {k: done.metrics[k] for k in LEGACY_METRIC_COLUMNS} == {
            k: old[k] for k in LEGACY_METRIC_COLUMNS}
        assert done.objective_value == old["objective_value"]
        assert all(v is None for v in queued.metrics.values())
        rows = store.list_executions(done.id)
        assert [{k: r.metrics[k] for k in LEGACY_METRIC_COLUMNS} for r in rows] == [
            {k: e[k] for k in LEGACY_METRIC_COLUMNS} for e in EXECUTIONS]
        assert [r.n_obs for r in rows] == [1167, 1200] and rows[1].sse is None
        assert store.best_trial(c.id).id == done.id
        (agent,) = store.list_agents()
        assert agent.capabilities.systems == ["sim"] and agent.has_ground_truth
        # The old columns are gone; the maps hold the values.
        for table in ("executions", "trials"):
            cols = _columns(db_url, table)
            assert "metrics" in cols and not cols & set(LEGACY_METRIC_COLUMNS)
        # ... and the upgraded database takes new work like a new one.
        lease = store.take_lease("sim-1", ANY_SIM, now=NOW)
        assert lease is not None and lease.trial_id == queued.id
        metrics = {"sse": 0.1, "ape": 0.2, "sol": 3.0, "aol": 0.5, "n_obs": 6}
        for i in (0, 1):
            assert store.record_execution(lease.job_id, queued.id, i, metrics, "sim-1",
                                          now=NOW) == "recorded"
        assert store.get_trial(queued.id).metrics["ape"] == pytest.approx(0.2)
        # Step 5: old trials are not failed; failures go to their own table.
        assert "failed" in _columns(db_url, "trials") and not done.failed
        assert store.record_failure(lease.job_id, queued.id, 0, "exit", "late", "", "sim-1",
                                    now=NOW) == "duplicate"  # index 0 succeeded already
        assert store.list_failures(queued.id) == []
        from service.storage import NewCampaign

        c2 = store.create_campaign(NewCampaign(
            name="new", system="sim", context="DN", objective="ape", strategy="random",
            budget=1, executions_per_trial=1, parallel_trials=1, seed=0,
            options={"failures": {"retries": 0}}), now=NOW)
        (t2,) = store.add_trials(c2.id, [([0.0] * 6, {f"theta_{i}": 0.0 for i in range(1, 7)})],
                                 now=NOW)
        lease2 = store.take_lease("sim-1", ANY_SIM, now=NOW)
        assert store.record_failure(lease2.job_id, t2.id, 0, "timeout", "hung", "tail\n",
                                    "sim-1", now=NOW) == "recorded"
        assert store.get_trial(t2.id).failed
        assert [f.reason for f in store.list_failures(t2.id)] == ["hung"]
    finally:
        store.close()
    # Opening it again changes nothing (the upgrade is idempotent).
    again = SqlStore(db_url)
    try:
        assert len(again.list_trials(1)) == 2
        assert [r.metrics["ape"] for r in again.list_executions(1)] == [0.004, 0.006]
    finally:
        again.close()


def test_a_new_metric_needs_no_schema_change(db_url: str) -> None:
    """Optional registered metrics are stored in the same map and averaged per trial."""
    from perception.metrics import METRICS, MetricSpec

    METRICS["test_extra"] = MetricSpec("test_extra", "test", "", "minimize", "test metric",
                                      minimum=0.0, core=False)
    store = SqlStore(db_url)
    try:
        from service.storage import NewCampaign

        cid = store.create_campaign(NewCampaign(
            name="n", system="sim", context="DN", objective="ape", strategy="random", budget=1,
            executions_per_trial=2, parallel_trials=1, seed=0), now=NOW).id
        (t,) = store.add_trials(cid, [([0.0] * 6, {})], now=NOW)
        lease = store.take_lease("a", ANY_SIM, now=NOW)
        base = {"sse": 0.1, "ape": 0.2, "sol": 3.0, "aol": 0.5, "n_obs": 6}
        store.record_execution(lease.job_id, t.id, 0, {**base, "test_extra": 1.0, "bogus": 5},
                               "a", now=NOW)
        store.record_execution(lease.job_id, t.id, 1, {**base, "test_extra": 3.0}, "a", now=NOW)
        rows = store.list_executions(t.id)
        assert rows[0].metrics["test_extra"] == 1.0 and "bogus" not in rows[0].metrics
        assert store.get_trial(t.id).metrics["test_extra"] == pytest.approx(2.0)
    finally:
        METRICS.pop("test_extra")
        store.close()


def test_an_old_database_gets_the_identity_tables(db_url: str) -> None:
    """Step 7: ``agents.presence_at`` is added (old agents read as offline: no liveliness
    evidence) and the credentials table is created; credentials then work as on a new one."""
    write_v0_database(db_url)
    store = SqlStore(db_url)
    try:
        assert "presence_at" in _columns(db_url, "agents")
        assert {"id", "agent", "secret_sha256", "revoked_at"} <= _columns(
            db_url, "agent_credentials")
        (agent,) = store.list_agents()
        assert agent.presence_at is None and agent.capabilities.max_leases == 1
        row, token = store.credentials.issue(agent.name, now=NOW)
        assert store.credentials.find(token) == row and store.credentials.has_active(agent.name)
        assert store.set_agents_present([agent.name], now=NOW) == 1
        assert store.list_agents()[0].presence_at == NOW
    finally:
        store.close()
    SqlStore(db_url).close()  # idempotent
def test_a_first_release_database_gets_the_conflicts_table(db_url: str) -> None:
    """Upgrade step 6: an old database stores conflicting results like a new one."""
    write_v0_database(db_url)
    store = SqlStore(db_url)
    try:
        assert "exec_index" in _columns(db_url, "execution_conflicts")
        _, queued = store.list_trials(1)
        lease = store.take_lease("sim-1", ANY_SIM, now=NOW)
        assert lease is not None and lease.trial_id == queued.id
        metrics = {"sse": 0.1, "ape": 0.2, "sol": 3.0, "aol": 0.5, "n_obs": 6}
        assert store.record_execution(lease.job_id, queued.id, 0, metrics, "sim-1",
                                      now=NOW) == "recorded"
        other = {**metrics, "ape": 0.3}
        assert store.record_execution(lease.job_id, queued.id, 0, other, "sim-1",
                                      now=NOW) == "conflict"
        # An old campaign has no stored policy: the default applies (re-run its θ).
        (c,) = store.list_conflicts(queued.id)
        assert c.action == "rerun" and store.get_trial(queued.id).conflicts == 1
    finally:
        store.close()
    again = SqlStore(db_url)  # the step is idempotent
    try:
        assert len(again.list_conflicts(queued.id)) == 1
    finally:
        again.close()
