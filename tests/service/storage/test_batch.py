"""Group commit in the store (``SqlStore.batch`` / ``Database.batch``), SQLite and PostgreSQL:
writes of one thread commit together, each as its own transaction would, nothing before the
end, nothing at all when a statement of the batch failed."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from sqlalchemy.exc import IntegrityError

from robot_agent.contract.messages import Capabilities
from service.storage import WILDCARD, InvalidReport, NewCampaign, SqlStore, UnknownJob
from service.storage.tables import BatchAborted, ExecutionModel, utcnow

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": (WILDCARD,)}, has_ground_truth=True)
METRICS = {"sse": 0.1, "ape": 0.01, "sol": 100.0, "aol": 1.0, "n_obs": 100}


@pytest.fixture
def queued(store: SqlStore, make_campaign: Callable[..., NewCampaign]) -> Callable[[int, int], int]:
    """``queued(n, executions)``: a running campaign with ``n`` queued trials; its id."""

    def make(n: int, executions: int) -> int:
        c = store.create_campaign(make_campaign(budget=n, parallel_trials=n,
                                                executions_per_trial=executions))
        assert len(store.add_trials(c.id, [([0.01 * k] * 6, {"k": k}) for k in range(n)])) == n
        return c.id

    return make


def _stored(db_url: str, trial_id: int) -> int:
    """Executions of a trial as another connection sees them (committed ones only)."""
    other = SqlStore(db_url)
    try:
        return len(other.list_executions(trial_id))
    finally:
        other.close()


def test_a_batch_commits_its_writes_together_and_only_at_its_end(
    store: SqlStore, db_url: str, queued: Callable[[int, int], int]
) -> None:
    queued(3, 2)
    with store.batch():
        leases = [store.take_lease(f"a{k}", ANY_SIM) for k in range(3)]
        assert all(lease is not None for lease in leases)
        assert len({lease.trial_id for lease in leases}) == 3  # three trials, not one thrice
        results = [store.record_execution(lease.job_id, lease.trial_id, i, METRICS, lease.agent)
                   for lease in leases for i in (0, 1)]
        assert results == ["recorded"] * 6
        assert _stored(db_url, leases[0].trial_id) == 0  # nothing visible before the commit
    assert _stored(db_url, leases[0].trial_id) == 2
    for lease in leases:
        trial = store.get_trial(lease.trial_id)
        assert trial.state == "completed" and trial.executions_recorded == 2
        assert not store.get_lease(lease.job_id).active


def test_a_batch_reads_its_own_writes_as_separate_transactions_would(
    store: SqlStore, queued: Callable[[int, int], int]
) -> None:
    """Rows changed by an earlier write of the batch are read afresh by the next one (the
    store's Core UPDATEs bypass the ORM): a repeat is a duplicate, a completed trial is not
    completed again, and a second lease by the same agent supersedes the first."""
    queued(2, 1)
    with store.batch():
        first = store.take_lease("a", ANY_SIM)
        assert first is not None
        assert store.record_execution(first.job_id, first.trial_id, 0, METRICS, "a") == "recorded"
        assert store.record_execution(first.job_id, first.trial_id, 0, METRICS, "a") == "duplicate"
        second = store.take_lease("b", ANY_SIM)
        third = store.take_lease("b", ANY_SIM)  # supersedes b's lease: its trial is queued again
    assert second is not None and third is not None
    assert second.trial_id != first.trial_id and third.trial_id == second.trial_id
    trial = store.get_trial(first.trial_id)
    assert trial.state == "completed" and trial.executions_recorded == 1
    assert not store.get_lease(second.job_id).active and store.get_lease(third.job_id).active


def test_a_write_refused_before_it_wrote_leaves_the_other_writes_of_the_batch(
    store: SqlStore, db_url: str, queued: Callable[[int, int], int]
) -> None:
    """Hostile reports (an unknown job, another agent's job) are refused having only read: the
    batch goes on, so they cannot make the other agents' requests run twice."""
    queued(1, 3)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    with store.batch():
        assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
        with pytest.raises(UnknownJob):
            store.record_execution("nope", lease.trial_id, 1, METRICS, "a")
        with pytest.raises(InvalidReport):
            store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "intruder")
        assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"
    assert sorted(e.index for e in store.list_executions(lease.trial_id)) == [0, 1]
    assert _stored(db_url, lease.trial_id) == 2


@pytest.mark.parametrize("flushed", [True, False])
def test_a_write_that_raises_after_it_changed_something_aborts_the_batch(
    store: SqlStore, db_url: str, queued: Callable[[int, int], int], flushed: bool
) -> None:
    """There are no savepoints to undo half a write: the batch is rolled back as a whole (its
    caller runs each write again alone), whether the change reached the database or was only
    pending in the session."""
    queued(1, 3)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    with pytest.raises(BatchAborted), store.batch():
        assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
        with pytest.raises(RuntimeError), store.db.write() as s:
            s.add(ExecutionModel(trial_id=lease.trial_id, index=2, metrics=METRICS, agent="x",
                                 recorded_at=utcnow()))
            if flushed:
                s.flush()
            raise RuntimeError("after a write")
        assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"
    assert store.list_executions(lease.trial_id) == []
    assert _stored(db_url, lease.trial_id) == 0
    # Run again one by one, as the group commit does: the failing write alone is lost.
    assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
    assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"
    assert sorted(e.index for e in store.list_executions(lease.trial_id)) == [0, 1]


def test_an_exception_in_the_batch_rolls_all_of_it_back(
    store: SqlStore, queued: Callable[[int, int], int]
) -> None:
    queued(1, 2)
    lease = store.take_lease("a", ANY_SIM)
    assert lease is not None
    with pytest.raises(KeyError), store.batch():
        store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a")
        raise KeyError("the caller failed before the commit")
    assert store.list_executions(lease.trial_id) == []
    # The store is usable afterwards, inside and outside batches.
    with store.batch():
        assert store.record_execution(lease.job_id, lease.trial_id, 0, METRICS, "a") == "recorded"
    assert store.record_execution(lease.job_id, lease.trial_id, 1, METRICS, "a") == "recorded"


def test_a_failed_statement_aborts_the_whole_batch_even_when_a_write_caught_it(
    store: SqlStore, db_url: str, queued: Callable[[int, int], int]
) -> None:
    """A unique-constraint violation that ``record_execution`` turns into "duplicate" still
    aborts the batch: on PostgreSQL the transaction may be unusable, and nothing of the batch
    may be acknowledged."""
    queued(2, 1)
    a, b = store.take_lease("a", ANY_SIM), store.take_lease("b", ANY_SIM)
    assert a is not None and b is not None
    with pytest.raises(BatchAborted), store.batch():
        assert store.record_execution(a.job_id, a.trial_id, 0, METRICS, "a") == "recorded"
        # A writer that bypasses the store's checks: the unique constraint refuses it.
        with pytest.raises(IntegrityError), store.db.write() as s:
            s.add(ExecutionModel(trial_id=a.trial_id, index=0, metrics=METRICS, agent="x",
                                 recorded_at=utcnow()))
            s.flush()
    assert store.list_executions(a.trial_id) == []  # the recorded one went with the batch
    assert _stored(db_url, a.trial_id) == 0
    # Run again one by one, as the group commit does: each gets its own answer.
    assert store.record_execution(a.job_id, a.trial_id, 0, METRICS, "a") == "recorded"
    assert store.record_execution(b.job_id, b.trial_id, 0, METRICS, "b") == "recorded"


def test_batches_do_not_nest(store: SqlStore) -> None:
    with store.batch(), pytest.raises(RuntimeError, match="nest"), store.batch():
        pass
    assert not store.db.in_batch
