"""SqlStore contract on SQLite and PostgreSQL: leases, idempotent reports, expiry, cancel."""

from __future__ import annotations

import itertools
import math
import threading
from collections import Counter
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import replace
from datetime import timedelta
from typing import TYPE_CHECKING

import pytest
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from robot_agent.contract.messages import Capabilities
from service.storage import (
    WILDCARD,
    Conflict,
    InvalidReport,
    NewCampaign,
    NotFound,
    SqlStore,
    TrialCounts,
    UnknownJob,
)
from service.storage.sql import _is_duplicate_execution
from service.storage.tables import ExecutionModel, utcnow
from tests.support import sql_statements

if TYPE_CHECKING:
    from tests.service.conftest import FakeClock

Queue = Callable[..., int]

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": (WILDCARD,)}, has_ground_truth=True)
METRICS = {"sse": 0.1, "ape": 0.01, "sol": 100.0, "aol": 1.0, "n_obs": 100}


@pytest.fixture
def queue(make_campaign: Callable[..., NewCampaign]) -> Callable[..., int]:
    """``queue(store, n, **spec)``: a running campaign with ``n`` queued trials; its id."""

    def make(store: SqlStore, n: int, **overrides: object) -> int:
        overrides.setdefault("budget", n)
        overrides.setdefault("parallel_trials", max(n, 1))  # add_trials holds the cap
        c = store.create_campaign(make_campaign(**overrides))
        added = store.add_trials(c.id, [([0.01 * k] * 6, {"k": k}) for k in range(n)])
        assert len(added) == n
        return c.id

    return make


def test_campaign_roundtrip_and_not_found(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    c = store.create_campaign(make_campaign(name="roundtrip", seed=2**32 - 1))
    assert c.status == "pending" and c.id >= 1
    got = store.get_campaign(c.id)
    assert got == c
    assert got.created_at.tzinfo is not None
    assert [x.id for x in store.list_campaigns()] == [c.id]
    assert store.list_campaigns(["running"]) == []
    with pytest.raises(NotFound):
        store.get_campaign(c.id + 1)
    with pytest.raises(NotFound):
        store.list_trials(c.id + 1)
    with pytest.raises(NotFound):
        store.get_trial(12345)


def test_add_trials_numbers_them_and_respects_budget(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    c = store.create_campaign(make_campaign(budget=3, parallel_trials=3))
    first = store.add_trials(c.id, [([0.1] * 6, {}), ([0.2] * 6, {})])
    assert [t.seq for t in first] == [1, 2]
    assert store.get_campaign(c.id).status == "running"
    more = store.add_trials(c.id, [([0.3] * 6, {}), ([0.4] * 6, {})])
    assert [t.seq for t in more] == [3]  # the budget caps the number of trials
    assert [t.state for t in store.list_trials(c.id)] == ["queued"] * 3
    store.cancel_campaign(c.id)
    assert store.add_trials(c.id, [([0.5] * 6, {})]) == []
    with pytest.raises(NotFound):
        store.add_trials(c.id + 1, [([0.5] * 6, {})])


def test_add_trials_holds_the_parallel_cap_and_refuses_duplicate_theta(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    c = store.create_campaign(make_campaign(budget=10, parallel_trials=2))
    a, b = [0.1] * 6, [0.2] * 6
    # The same θ twice in one batch, then a θ already queued: each queued once.
    assert [t.theta for t in store.add_trials(c.id, [(a, {}), (a, {}), (b, {})])] == [a, b]
    assert store.add_trials(c.id, [([0.3] * 6, {})]) == []  # two in flight: the cap
    assert len(store.list_trials(c.id)) == 2
    lease = store.take_lease("sim-1", ANY_SIM)
    assert lease is not None
    for i in lease.executions:
        store.record_execution(lease.job_id, lease.trial.id, i, METRICS, "sim-1", None, None)
    # One slot is free; a proposer that saw seq 2 may fill it, but not with a queued θ.
    other = b if lease.trial.theta == a else a
    assert store.add_trials(c.id, [(other, {})], expect_last_seq=2) == []
    # A proposer that did not see the last trials (expected seq 1) adds nothing.
    assert store.add_trials(c.id, [([0.4] * 6, {})], expect_last_seq=1) == []
    added = store.add_trials(c.id, [([0.4] * 6, {}), ([0.5] * 6, {})], expect_last_seq=2)
    assert [t.seq for t in added] == [3]


def test_take_lease_matches_capabilities(store: SqlStore, queue: Queue) -> None:
    dn = queue(store, 1, context="DN")
    sse = queue(store, 1, context="DNR", objective="sse")
    vo = Capabilities(systems=["vo"], contexts={"vo": ("carpet",)})
    assert store.take_lease("vo-1", vo) is None
    dnrc_only = Capabilities(systems=["sim"], contexts={"sim": ("DNRC",)}, has_ground_truth=True)
    assert store.take_lease("a", dnrc_only) is None
    no_gt = Capabilities(systems=["sim"], contexts={"sim": ("DN", "DNR")}, has_ground_truth=False)
    lease = store.take_lease("b", no_gt)
    assert lease is not None and lease.campaign.id == dn
    assert store.take_lease("b2", no_gt) is None  # only the sse campaign is left
    lease = store.take_lease("c", ANY_SIM)
    assert lease is not None and lease.campaign.id == sse
    assert lease.executions == [0, 1]
    assert lease.trial.state == "leased"


@pytest.mark.parametrize("threads", [8])
def test_concurrent_leases_never_share_a_trial(store: SqlStore, threads: int, queue: Queue) -> None:
    """8 threads take leases and report until the queue is empty: every trial is leased once,
    every execution recorded once, and no thread sees an error (e.g. "database is locked")."""
    n_trials = 40
    cid = queue(store, n_trials, executions_per_trial=2)
    leased: list[int] = []
    errors: list[BaseException] = []
    results: Counter[str] = Counter()
    guard = threading.Lock()
    start = threading.Barrier(threads)

    def worker(k: int) -> None:
        name = f"agent-{k}"
        try:
            start.wait()
            while (lease := store.take_lease(name, ANY_SIM)) is not None:
                with guard:
                    leased.append(lease.trial_id)
                for i in lease.executions:
                    for _ in range(2):  # every report is sent twice
                        r = store.record_execution(lease.job_id, lease.trial_id, i, METRICS, name)
                        with guard:
                            results[r] += 1
        except BaseException as exc:
            errors.append(exc)

    pool = [threading.Thread(target=worker, args=(k,)) for k in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join(60)
    assert errors == []
    assert len(leased) == n_trials
    assert len(set(leased)) == n_trials, "a trial was leased twice"
    assert results == {"recorded": 2 * n_trials, "duplicate": 2 * n_trials}
    counts = store.trial_counts([cid])[cid]
    assert counts.completed == n_trials and counts.executions == 2 * n_trials


def test_concurrent_leases_from_two_stores_on_one_database(db_url: str, queue: Queue) -> None:
    """Two store objects (as an old and a new server) on one database share the work safely."""
    a, b = SqlStore(db_url), SqlStore(db_url)
    try:
        queue(a, 20)
        got: list[int] = []
        guard = threading.Lock()
        errors: list[BaseException] = []

        def worker(s: SqlStore, name: str) -> None:
            # A robot holds one lease at a time, so each lease goes to a robot of its own.
            try:
                for i in itertools.count():
                    if (lease := s.take_lease(f"{name}-{i}", ANY_SIM)) is None:
                        break
                    with guard:
                        got.append(lease.trial_id)
            except BaseException as exc:
                errors.append(exc)

        pool = [threading.Thread(target=worker, args=(s, f"w{k}")) for k, s in
                enumerate([a, b, a, b, a, b, a, b])]
        for t in pool:
            t.start()
        for t in pool:
            t.join(60)
        assert errors == []
        assert sorted(got) == sorted(set(got)) and len(got) == 20
    finally:
        a.close()
        b.close()


def test_duplicate_report_is_idempotent(store: SqlStore, queue: Queue) -> None:
    queue(store, 1, executions_per_trial=2)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
    # The same result again (a retry; JSON from another encoder may round the last digit).
    again = {**METRICS, "ape": METRICS["ape"] * (1 + 1e-12)}
    assert store.record_execution(lease.job_id, lease.trial_id, 0, again, "a") == "duplicate"
    (row,) = store.list_executions(lease.trial_id)
    assert row.ape == METRICS["ape"]  # the first report stands
    assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"
    assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "duplicate"
    trial = store.get_trial(lease.trial_id)
    assert trial.state == "completed" and trial.executions_recorded == 2
    assert trial.conflicts == 0 and store.list_conflicts(trial.id) == []
    assert not store.get_lease(lease.job_id).active


def _conflicted_trial(store: SqlStore, queue: Queue, policy: str | None, *,
                     in_batch: bool = False) -> tuple[int, int]:
    """A running campaign whose one trial (2 executions) completed, then got a second,
    different result for execution 0 from another agent after a re-lease; (campaign, trial).
    ``in_batch``: that last report is made inside a group commit (``store.batch()``)."""
    options = {} if policy is None else {"conflicts": policy}
    cid = queue(store, 1, executions_per_trial=2, budget=2, parallel_trials=1, options=options)
    now = utcnow()
    first = store.take_lease("a", ANY_SIM, lease_seconds=1, now=now)
    assert first is not None
    # a is slow: its lease expires, b runs the trial with the same seeds and reports first.
    store.expire_leases(now + timedelta(seconds=2))
    second = store.take_lease("b", ANY_SIM, now=now + timedelta(seconds=2))
    assert second is not None and second.trial_id == first.trial_id
    for i in (0, 1):
        assert store.record_execution(second.job_id, second.trial_id, i, METRICS, "b") == (
            "recorded")
    assert store.get_trial(first.trial_id).state == "completed"
    # a's late result of execution 0 disagrees (a poisoned or non-deterministic run).
    poisoned = {**METRICS, "ape": 1e-6, "sse": 1e-6}
    with store.batch() if in_batch else nullcontext():
        assert store.record_execution(first.job_id, first.trial_id, 0, poisoned, "a") == (
            "conflict")
    return cid, first.trial_id


@pytest.mark.parametrize("policy", [None, "rerun"])
def test_a_conflicting_result_is_stored_and_the_trial_re_run(
    store: SqlStore, queue: Queue, policy: str | None
) -> None:
    cid, tid = _conflicted_trial(store, queue, policy)
    trial = store.get_trial(tid)
    # Kept as data: the first result is the execution, the second a conflict row.
    assert [e.ape for e in store.list_executions(tid)] == [METRICS["ape"]] * 2
    (c,) = store.list_conflicts(tid)
    assert (c.index, c.agent, c.metrics["ape"], c.action) == (0, "a", 1e-6, "rerun")
    assert c.recorded_at is not None and c.job_id is not None
    # Re-run (the default): the trial is cancelled, its θ queued again as a new trial.
    assert trial.state == "cancelled" and trial.conflicts == 1
    rerun = store.get_trial(c.rerun_trial_id)
    assert rerun.theta == trial.theta and rerun.params == trial.params
    assert rerun.state == "queued" and rerun.seq == trial.seq + 1
    counts = store.trial_counts([cid])[cid]
    assert (counts.completed, counts.queued, counts.conflicts) == (0, 1, 1)
    assert store.best_trial(cid) is None  # nothing completed stands
    # A re-run that conflicts again is dropped, not re-run forever.
    lease = store.take_lease("c", ANY_SIM)
    assert lease is not None and lease.trial_id == rerun.id
    for i in (0, 1):
        store.record_execution(lease.job_id, rerun.id, i, METRICS, "c")
    odd = {**METRICS, "ape": 0.5}
    assert store.record_execution(lease.job_id, rerun.id, 1, odd, "c") == "conflict"
    again = store.get_trial(rerun.id)
    assert again.state == "completed" and again.dropped and again.conflicts == 1
    assert store.list_conflicts(rerun.id)[0].action == "dropped"
    assert store.trial_counts([cid])[cid].conflicts == 2
    # the engine's step reads the states alone: the same states, nothing joined
    with sql_statements(store) as sent:
        states = store.trial_counts([cid, 10**6], executions=False)
    assert states[10**6] == TrialCounts()
    full = store.trial_counts([cid])[cid]
    assert states[cid] == replace(full, executions=0, conflicts=0)
    assert full.executions > 0
    assert not [q for q in sent if "executions" in q or "execution_conflicts" in q], sent
    with pytest.raises(NotFound):
        store.list_conflicts(10**6)


def test_an_agent_that_keeps_sending_different_results_cannot_grow_the_table(
    store: SqlStore, queue: Queue
) -> None:
    from service.storage.sql import MAX_CONFLICTS_PER_EXECUTION

    queue(store, 1, executions_per_trial=2, options={"conflicts": "keep_first"})
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a")
    for k in range(3 * MAX_CONFLICTS_PER_EXECUTION):
        other = {**METRICS, "ape": 0.5 + k}
        assert store.record_execution(lease.job_id, lease.trial_id, 0, other, "a") == "conflict"
    assert len(store.list_conflicts(lease.trial_id)) == MAX_CONFLICTS_PER_EXECUTION
    assert store.get_trial(lease.trial_id).conflicts == MAX_CONFLICTS_PER_EXECUTION


def test_conflict_policy_drop_and_keep_first(store: SqlStore, queue: Queue) -> None:
    cid, tid = _conflicted_trial(store, queue, "drop")
    trial = store.get_trial(tid)
    assert trial.state == "completed" and trial.dropped and trial.conflicts == 1
    assert store.list_conflicts(tid)[0].action == "dropped"
    assert store.best_trial(cid) is None
    assert [t.conflicts for t in store.list_trials(cid)] == [1]

    cid, tid = _conflicted_trial(store, queue, "keep_first")
    trial = store.get_trial(tid)
    assert trial.state == "completed" and not trial.dropped and trial.conflicts == 1
    assert trial.metrics["ape"] == pytest.approx(METRICS["ape"])  # the conflict is not averaged
    assert store.list_conflicts(tid)[0].action == "kept"
    best = store.best_trial(cid)
    assert best is not None and best.id == tid and best.conflicts == 1


def test_writes_inside_a_batch_keep_their_changes_to_loaded_rows(
    store: SqlStore, queue: Queue, make_campaign: Callable[..., NewCampaign]
) -> None:
    """A write of a group commit that changes a row it loaded (the campaign's status, a
    trial's drop) must not lose the change when the batch expires its objects for the next
    write."""
    _, tid = _conflicted_trial(store, queue, "drop", in_batch=True)
    trial = store.get_trial(tid)
    assert trial.dropped and trial.conflicts == 1
    c = store.create_campaign(make_campaign(budget=2, parallel_trials=2))
    with store.batch():
        (added,) = store.add_trials(c.id, [([0.1] * 6, {})])
        store.add_trials(c.id, [([0.2] * 6, {})], expect_last_seq=added.seq)
    assert store.get_campaign(c.id).status == "running"
    assert [t.seq for t in store.list_trials(c.id)] == [1, 2]


def test_a_conflict_before_the_trial_completes_keeps_it_dropped(
    store: SqlStore, queue: Queue
) -> None:
    queue(store, 1, executions_per_trial=3, options={"conflicts": "drop"})
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a")
    assert store.record_execution(lease.job_id, lease.trial_id, 0, {**METRICS, "sol": 1.0,
                                  "aol": 0.01}, "a") == "conflict"
    for i in (1, 2):
        store.record_execution(lease.job_id, lease.trial_id, i, METRICS, "a")
    trial = store.get_trial(lease.trial_id)
    assert trial.state == "completed" and trial.dropped  # completion did not undo the drop


def test_report_errors(store: SqlStore, queue: Queue) -> None:
    queue(store, 2, executions_per_trial=2)
    lease = store.take_lease("a", ANY_SIM)
    other = store.take_lease("b", ANY_SIM)
    assert lease is not None and other is not None
    with pytest.raises(UnknownJob):
        store.record_execution("nope", lease.trial_id, 0, METRICS, "a")
    with pytest.raises(InvalidReport, match="trial"):
        store.record_execution(lease.job_id, other.trial_id, 0, METRICS, "a")
    with pytest.raises(InvalidReport, match="agent"):
        store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "b")
    with pytest.raises(InvalidReport, match="out of range"):
        store.record_execution(lease.job_id, lease.trial_id, 2, METRICS, "a")
    with pytest.raises(InvalidReport, match="n_obs"):
        store.record_execution(lease.job_id, lease.trial_id, 0, {**METRICS, "n_obs": -1}, "a")
    with pytest.raises(InvalidReport, match="n_obs"):
        store.record_execution(lease.job_id, lease.trial_id, 0, {"ape": 1.0}, "a")
    assert store.list_executions(lease.trial_id) == []


def test_expiry_requeues_only_missing_executions(
    store: SqlStore, clock: FakeClock, queue: Queue
) -> None:
    queue(store, 1, executions_per_trial=3)
    lease = store.take_lease("a", ANY_SIM, lease_seconds=10, now=clock())
    assert lease is not None and lease.executions == [0, 1, 2]
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a", now=clock())
    assert store.expire_leases(clock.advance(5)) == 0
    assert store.expire_leases(clock.advance(6)) == 1
    assert store.get_trial(lease.trial_id).state == "queued"
    assert not store.get_lease(lease.job_id).active
    again = store.take_lease("b", ANY_SIM, lease_seconds=10, now=clock())
    assert again is not None and again.trial_id == lease.trial_id
    assert again.executions == [1, 2]
    # The slow agent's late report of a still-missing execution is accepted ...
    assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"
    # ... so the new agent's report of it is a duplicate, and only index 2 remains.
    assert store.record_execution(again.job_id, again.trial_id, 1, METRICS, "b") == "duplicate"
    assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "duplicate"
    assert store.get_trial(lease.trial_id).state == "leased"
    assert store.record_execution(again.job_id, again.trial_id, 2, METRICS, "b") == "recorded"
    trial = store.get_trial(lease.trial_id)
    assert trial.state == "completed"
    assert [e.index for e in store.list_executions(trial.id)] == [0, 1, 2]
    assert [e.agent for e in store.list_executions(trial.id)] == ["a", "a", "b"]


def test_report_extends_an_active_lease(store: SqlStore, clock: FakeClock, queue: Queue) -> None:
    queue(store, 1, executions_per_trial=3)
    lease = store.take_lease("a", ANY_SIM, lease_seconds=10, now=clock())
    assert lease is not None
    clock.advance(8)
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a", now=clock(),
                           extend_lease_seconds=10)
    assert store.get_lease(lease.job_id).expires_at == clock() + timedelta(seconds=10)
    assert store.expire_leases(clock.advance(5)) == 0  # past the original expiry
    assert store.expire_leases(clock.advance(6)) == 1


def test_release_agent_requeues_its_trials(store: SqlStore, queue: Queue) -> None:
    queue(store, 2, executions_per_trial=2)
    a = store.take_lease("a", ANY_SIM)
    b = store.take_lease("b", ANY_SIM)
    assert a is not None and b is not None
    store.record_execution(a.job_id, a.trial_id, 1, METRICS, "a")
    assert store.release_agent("a") == 1
    assert store.get_trial(a.trial_id).state == "queued"
    assert store.get_trial(b.trial_id).state == "leased"
    again = store.take_lease("c", ANY_SIM)
    assert again is not None and again.trial_id == a.trial_id and again.executions == [0]


def test_trial_means_dropped_and_best(store: SqlStore, queue: Queue) -> None:
    cid = queue(store, 3, executions_per_trial=2, objective="sol")
    reports = {
        # trial seq -> two executions
        1: [METRICS, {**METRICS, "sol": 300.0, "aol": 3.0}],
        2: [{**METRICS, "sol": 900.0}, {**METRICS, "sol": float("nan"), "aol": float("nan"),
                                         "n_obs": 0}],
        3: [{**METRICS, "sol": 50.0, "sse": float("nan")}, METRICS],
    }
    for _ in range(3):
        lease = store.take_lease("a", ANY_SIM)
        assert lease is not None
        for i in lease.executions:
            metrics = reports[lease.trial.seq][i]
            store.record_execution(lease.job_id, lease.trial_id, i, metrics, "a")
    trials = {t.seq: t for t in store.list_trials(cid)}
    assert trials[1].metrics["sol"] == pytest.approx(200.0)
    assert trials[1].metrics["aol"] == pytest.approx(2.0)
    assert trials[1].objective_value == pytest.approx(200.0) and not trials[1].dropped
    assert trials[2].dropped and trials[2].metrics["aol"] is None
    assert trials[3].metrics["sse"] is None  # undefined in one execution -> undefined mean
    (missing,) = [e for e in store.list_executions(trials[3].id) if e.index == 0]
    assert missing.sse is None
    best = store.best_trial(cid)
    assert best is not None and best.seq == 1  # sol is maximised; trial 2 is dropped
    counts = store.trial_counts([cid])[cid]
    assert (counts.completed, counts.dropped, counts.executions) == (3, 1, 6)
    by_completion = [t.seq for t in store.list_trials(cid, order="completion")]
    assert by_completion == [1, 2, 3]


def test_trial_history_is_what_list_trials_holds_for_a_rebuild(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    c = store.create_campaign(make_campaign(budget=6, parallel_trials=6, executions_per_trial=1))
    empty = store.trial_history(c.id)
    assert (empty.told, empty.pending, empty.ei_trace, empty.last_seq) == ([], [], [], 0)
    store.add_trials(c.id, [([0.1 * k] * 6, {"k": k}) for k in range(1, 6)],
                     ei=[0.5, None, 0.25, 0.125, None])
    first, second, third = (store.take_lease(f"a{k}", ANY_SIM) for k in range(3))
    assert first is not None and second is not None and third is not None
    # completed out of seq order, the second one dropped (no observation); the third stays
    # leased, the last two queued
    store.record_execution(second.job_id, second.trial_id, 0, {**METRICS, "ape": 0.5}, "a1")
    store.record_execution(first.job_id, first.trial_id, 0, {**METRICS, "n_obs": 0}, "a0")
    history = store.trial_history(c.id)
    trials = store.list_trials(c.id, order="completion")
    done = [t for t in trials if t.state == "completed"]
    assert [t.seq for t in done] == [2, 1]
    assert history.told == [(t.theta, t.metrics, t.dropped) for t in done]
    assert history.told[1][2] and not history.told[0][2]
    assert history.pending == [t.theta for t in trials if t.state in ("queued", "leased")]
    assert len(history.pending) == 3
    assert history.ei_trace == [0.5, 0.25, 0.125]  # seq order, Nones left out
    assert history.last_seq == 5
    # Cancelled trials are neither told nor evidence, but their seq is still taken.
    store.cancel_campaign(c.id)
    cancelled = store.trial_history(c.id)
    assert cancelled.told == history.told and cancelled.pending == []
    assert cancelled.ei_trace == [0.5] and cancelled.last_seq == 5
    with pytest.raises(NotFound):
        store.trial_history(c.id + 1)


def test_cancel_campaign(store: SqlStore, queue: Queue) -> None:
    cid = queue(store, 3, executions_per_trial=2)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    c = store.cancel_campaign(cid)
    assert c.status == "cancelled" and c.finished_at is not None
    assert {t.state for t in store.list_trials(cid)} == {"cancelled"}
    assert not store.get_lease(lease.job_id).active
    assert store.take_lease("b", ANY_SIM) is None
    assert store.cancel_campaign(cid).status == "cancelled"  # idempotent
    # The agent had already run an execution: it is stored, but completes nothing.
    assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
    assert store.get_trial(lease.trial_id).state == "cancelled"

    done = queue(store, 1, executions_per_trial=1)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a")
    assert store.set_campaign_status(done, "completed", expect=["running"])
    with pytest.raises(Conflict):
        store.cancel_campaign(done)
    with pytest.raises(NotFound):
        store.cancel_campaign(9999)


def test_agents(store: SqlStore, clock: FakeClock) -> None:
    caps = Capabilities(systems=["sim", "vo"], contexts={"sim": ("*",), "vo": ("carpet",)},
                        has_ground_truth=True)
    row = store.upsert_agent("robot", caps, now=clock())
    assert row.online and row.capabilities == caps and row.first_seen == clock()
    later = clock.advance(3)
    store.upsert_agent("robot", caps, now=later)
    assert store.set_agent_offline("robot", now=later)
    assert not store.set_agent_offline("ghost")
    (agent,) = store.list_agents()
    assert not agent.online and agent.last_seen == later and agent.first_seen < later


def test_non_finite_metrics_are_stored_as_undefined(store: SqlStore, queue: Queue) -> None:
    queue(store, 1, executions_per_trial=1)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    bad = {"sse": None, "ape": math.inf, "sol": -math.inf, "aol": math.nan, "n_obs": 3}
    store.record_execution(lease.job_id, lease.trial_id, 0, bad, "a")
    (e,) = store.list_executions(lease.trial_id)
    assert (e.sse, e.ape, e.sol, e.aol, e.n_obs) == (None, None, None, None, 3)
    t = store.get_trial(lease.trial_id)
    assert t.state == "completed" and t.objective_value is None
    assert store.best_trial(t.campaign_id) is None


def test_sqlite_connection_settings(tmp_path) -> None:
    s = SqlStore(f"sqlite:///{tmp_path / 'sub' / 'x.db'}")
    try:
        with s.db.read() as session:
            assert session.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert session.execute(text("PRAGMA foreign_keys")).scalar() == 1
            assert session.execute(text("PRAGMA busy_timeout")).scalar() == 30_000
    finally:
        s.close()


def test_rejects_unsupported_urls() -> None:
    with pytest.raises(ValueError, match="unsupported"):
        SqlStore("mysql://x@localhost/db")
    with pytest.raises(ValueError, match="psycopg"):
        SqlStore("postgresql+psycopg2://x@localhost/db")


def test_unique_constraint_backs_up_idempotence(store: SqlStore, queue: Queue) -> None:
    """A writer that bypasses the store's locks still cannot record an index twice, and the
    store recognises that violation as a duplicate on both backends."""
    queue(store, 1, executions_per_trial=1)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a")
    with pytest.raises(IntegrityError) as info, store.db.write() as s:
        s.add(ExecutionModel(trial_id=lease.trial_id, index=0, metrics={"n_obs": 1}, agent="x",
                             recorded_at=utcnow()))
    assert _is_duplicate_execution(info.value)
