"""GroupCommit on a real store (SQLite and PostgreSQL): concurrent calls share transactions,
every caller gets its own result only once it is committed, and a batch that cannot commit is
run again call by call."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy.exc import IntegrityError

from robot_agent.contract.messages import Capabilities
from service.group_commit import GroupCommit
from service.storage import WILDCARD, InvalidReport, NewCampaign, SqlStore
from service.storage.tables import ExecutionModel, utcnow

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": (WILDCARD,)}, has_ground_truth=True)
METRICS = {"sse": 0.1, "ape": 0.01, "sol": 100.0, "aol": 1.0, "n_obs": 100}
CALLERS = 12


def _leases(store: SqlStore, make_campaign: Callable[..., NewCampaign], n: int) -> list[Any]:
    c = store.create_campaign(make_campaign(budget=n, parallel_trials=n, executions_per_trial=1))
    store.add_trials(c.id, [([0.01 * k] * 6, {"k": k}) for k in range(n)])
    leases = [store.take_lease(f"a{k}", ANY_SIM) for k in range(n)]
    assert all(lease is not None for lease in leases)
    return leases


def _wait(predicate: Callable[[], bool], what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.001)


def test_concurrent_calls_share_a_commit_and_each_is_answered_after_it(
    store: SqlStore, db_url: str, make_campaign: Callable[..., NewCampaign]
) -> None:
    leases = _leases(store, make_campaign, CALLERS + 1)
    group = GroupCommit(store.batch)
    observer = SqlStore(db_url)  # another connection: it sees committed rows only
    release = threading.Event()
    seen_at_return: dict[int, int] = {}
    results: dict[int, Any] = {}

    def report(k: int) -> None:
        lease = leases[k]

        def call() -> str:
            if k == 0:
                release.wait(20)  # holds the first batch open while the others queue
            return store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, lease.agent)

        results[k] = group.run(call)
        seen_at_return[k] = len(observer.list_executions(lease.trial_id))

    try:
        first = threading.Thread(target=report, args=(0,))
        first.start()
        _wait(lambda: group.stats.batches == 0 and group._leaders == 1, "the first batch")
        others = [threading.Thread(target=report, args=(k,)) for k in range(1, CALLERS + 1)]
        for t in others:
            t.start()
        _wait(lambda: len(group._waiting) == CALLERS, "the others to queue")
        assert results == {}  # nobody answered while the first batch is open
        release.set()
        for t in (first, *others):
            t.join(30)
    finally:
        observer.close()
    assert results == dict.fromkeys(range(CALLERS + 1), "recorded")
    assert seen_at_return == dict.fromkeys(range(CALLERS + 1), 1)  # committed before answered
    assert group.stats.batches == 2 and group.stats.largest == CALLERS
    assert group.stats.calls == CALLERS + 1 and group.stats.aborted == 0


def test_a_call_that_raises_gets_its_error_and_the_others_their_results(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    (lease,) = _leases(store, make_campaign, 1)
    group = GroupCommit(store.batch)
    with pytest.raises(InvalidReport, match="agent"):
        group.run(lambda: store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "x"))
    assert group.run(lambda: store.record_execution(
        lease.job_id, lease.trial_id, 0, METRICS, lease.agent)) == "recorded"
    assert group.stats.aborted == 0


def test_a_batch_that_cannot_commit_is_run_again_call_by_call(
    store: SqlStore, make_campaign: Callable[..., NewCampaign]
) -> None:
    leases = _leases(store, make_campaign, 3)
    store.record_execution(leases[0].job_id, leases[0].trial_id, 0, METRICS, leases[0].agent)
    group = GroupCommit(store.batch)
    release = threading.Event()
    results: dict[int, Any] = {}

    def bypass() -> str:
        # A foreign writer's duplicate: the unique constraint refuses it, which aborts the
        # batch; run alone afterwards it fails alone.
        release.wait(20)
        with store.db.write() as s:
            s.add(ExecutionModel(trial_id=leases[0].trial_id, index=0, metrics=METRICS,
                                 agent="x", recorded_at=utcnow()))
        return "stored"

    def run(k: int, fn: Callable[[], Any]) -> None:
        try:
            results[k] = group.run(fn)
        except IntegrityError:
            results[k] = "refused"

    def record(k: int) -> Callable[[], str]:
        lease = leases[k]
        return lambda: store.record_execution(lease.job_id, lease.trial_id, 0, METRICS,
                                              lease.agent)

    blocker = threading.Thread(target=run, args=(9, lambda: release.wait(20) and "held"))
    blocker.start()
    _wait(lambda: group._leaders == 1, "the first batch")
    threads = [threading.Thread(target=run, args=(0, bypass)),
               *(threading.Thread(target=run, args=(k, record(k))) for k in (1, 2))]
    for t in threads:
        t.start()
    _wait(lambda: len(group._waiting) == 3, "the second batch to queue")
    release.set()
    for t in (blocker, *threads):
        t.join(30)
    assert results == {9: "held", 0: "refused", 1: "recorded", 2: "recorded"}
    assert group.stats.aborted == 1
    assert [len(store.list_executions(lease.trial_id)) for lease in leases] == [1, 1, 1]
