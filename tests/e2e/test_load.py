"""The 50-agent load test: one real server process, 50 agents on the trivial backend over real
Zenoh (threads in a few agent processes, ``service.loadtest``), several campaigns at once, on
SQLite and on PostgreSQL. Nothing acknowledged is lost, nothing is recorded twice or without
an acknowledgement, every completed trial has exactly its executions, and the server never
met "database is locked". The same machinery measures throughput in
``benchmarks/bench_load.py`` (docs/BENCHMARKS.md)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from service.loadtest import EXECUTIONS, Fleet, check_database, database, run_load

pytestmark = pytest.mark.slow

AGENTS = 50
PROCESSES = 2  # 25 agents (threads) per process: two interpreters to start, not five
CAMPAIGNS = 4
TRIALS = 30  # 4 × 30 × 3 = 360 executions: seconds of recording, also on 2 loaded cores


@pytest.mark.parametrize("kind", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_fifty_agents_lose_and_duplicate_nothing(kind: str, tmp_path: Path) -> None:
    if kind == "postgres" and os.environ.get("APETUNE_TEST_SKIP_POSTGRES") == "1":
        pytest.skip("APETUNE_TEST_SKIP_POSTGRES=1")
    with database(kind, tmp_path) as url:
        fleet = Fleet(url, tmp_path)
        try:
            cids = [fleet.campaign(name=f"load-{k}", seed=k, budget=TRIALS,
                                   executions_per_trial=EXECUTIONS, parallel_trials=16)
                    for k in range(CAMPAIGNS)]
            run = run_load(fleet, cids, AGENTS, PROCESSES, timeout=120)
            statuses = [fleet.status(c) for c in cids]
        finally:
            fleet.close()
        check = check_database(url, cids, set(), run.log["acks"])
    log = "".join(p.read_text(errors="replace") for p in tmp_path.glob("server-*.log"))
    total = CAMPAIGNS * TRIALS * EXECUTIONS
    assert all(s["status"] == "completed" for s in statuses)
    assert check["executions_stored"] == total
    assert check["acknowledged_recorded"] == total
    assert check["lost"] == 0
    assert check["acknowledged_twice"] == 0
    assert check["stored_never_acknowledged"] == 0
    assert check["completed_trials_with_wrong_execution_count"] == 0
    assert "database is locked" not in log
    assert "Traceback" not in log, log[-3000:]
    # Every agent took part (50 distinct names pulled a job), so the load was real.
    assert len(set(run.log["jobs_by"])) == AGENTS
    print(f"{kind}: {total} executions in {run.wall_s:.1f} s, "
          f"{check['executions_per_s']} executions/s, error replies {len(run.log['errors'])}")
