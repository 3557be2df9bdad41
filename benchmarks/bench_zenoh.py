"""Zenoh dispatch speed: job pull and result report round trips, and fleet throughput.

    python benchmarks/bench_zenoh.py [--db sqlite|postgres|both] [--agents 8] [--budget 200]

For each database it starts a real server process (``python -m service.cli server``, Zenoh
router on a free 127.0.0.1 port, scouting off) on a fresh database (a SQLite file, or a fresh
PostgreSQL schema at ``APETUNE_TEST_POSTGRES_URL``, dropped afterwards), then:

0. **Zenoh alone**: the same get → worker thread → reply path with no database behind it.
1. **Round trips** from this process, one query at a time, as an agent makes them:
   ``pull_job`` with a job (leases a trial), ``pull_empty`` (nothing this agent can run) and
   ``report`` (one execution stored; completes the trial at its last index). Each is a Zenoh
   ``get`` → server worker → database transaction → reply, timed end to end; p50/p99 in ms.
2. **Throughput**: ``--agents`` agent processes on ``--robot trivial`` (instant fake metrics, so
   the server, Zenoh and the database are the only work) run a campaign of ``--budget`` trials
   × 3 executions (random strategy, 32 trials in flight); executions recorded per second between
   the first and the last ``recorded_at`` in the database. Also checks exactness: budget × 3
   rows, one lease per trial.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import zenoh
from sqlalchemy import create_engine, text

from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.loadtest import Fleet, database, free_port, percentiles, wait_for

METRICS = wire.Metrics(sse=0.1, ape=0.01, sol=100.0, aol=1.0, n_obs=100)


def round_trips(fleet: Fleet, trials: int) -> dict[str, Any]:
    cid = fleet.campaign(budget=trials, executions_per_trial=2, parallel_trials=32)
    session = zenoh.open(zenoh_config(mode="client", connect=[fleet.endpoint]))
    sim = wire.encode(
        wire.JobRequest(
            agent="bench-rtt",
            capabilities=wire.Capabilities(
                systems=["sim"], contexts={"sim": ["DN"]}, has_ground_truth=True
            ),
        )
    )
    # A "vo" robot while only sim campaigns exist: the server looks and finds nothing.
    idle = wire.encode(
        wire.JobRequest(
            agent="bench-idle",
            capabilities=wire.Capabilities(
                systems=["vo"], contexts={"vo": ["carpet"]}, has_ground_truth=True
            ),
        )
    )

    def ask(key: str, payload: bytes) -> tuple[float, Any]:
        t0 = time.perf_counter()
        (reply,) = list(session.get(key, payload=payload, timeout=10))
        dt = time.perf_counter() - t0
        assert reply.ok is not None, bytes(reply.err.payload)
        return dt, wire.decode_any(bytes(reply.ok.payload))

    pulls, empties, reports = [], [], []
    try:
        wait_for(lambda: fleet.status(cid)["progress"]["trials_queued"] > 0, 30, "trials")
        for _ in range(50):  # warm-up: connections, caches, the engine's first ask
            ask(wire.JOBS_PULL, idle)
        done = 0
        while done < trials:
            dt, reply = ask(wire.JOBS_PULL, sim)
            if reply.job is None:  # the engine is refilling the queue
                time.sleep(0.01)
                continue
            pulls.append(dt)
            job = reply.job
            for index in job.executions:
                now = datetime.now(UTC)
                result = wire.ExecutionResult(
                    job_id=job.job_id,
                    trial_id=job.trial_id,
                    index=index,
                    metrics=METRICS,
                    agent="bench-rtt",
                    started_at=now,
                    finished_at=now,
                )
                dt, ack = ask(wire.RESULTS_REPORT, wire.encode(result))
                assert ack.status == "recorded"
                reports.append(dt)
            done += 1
            dt, _ = ask(wire.JOBS_PULL, idle)
            empties.append(dt)
    finally:
        session.close()
    return {
        "pull_job_ms": percentiles(pulls),
        "pull_empty_ms": percentiles(empties),
        "report_ms": percentiles(reports),
    }


def zenoh_baseline(samples: int = 500) -> dict[str, Any]:
    """The same query path without a database: a router whose queryable hands the query to a
    worker thread that replies at once, as the dispatcher does. What is left of a round trip
    above this is the database transaction."""
    from concurrent.futures import ThreadPoolExecutor

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pool = ThreadPoolExecutor(4)
    server = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))

    def answer(query: zenoh.Query) -> None:
        query.reply(query.key_expr, bytes(query.payload))
        query.drop()

    server.declare_queryable("bench/echo", lambda q: pool.submit(answer, q))
    client = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
    payload = wire.encode(
        wire.JobRequest(
            agent="echo", capabilities=wire.Capabilities(systems=["sim"], contexts={"sim": ["DN"]})
        )
    )
    times = []
    try:
        for i in range(samples + 50):
            t0 = time.perf_counter()
            (reply,) = list(client.get("bench/echo", payload=payload, timeout=10))
            if i >= 50:
                times.append(time.perf_counter() - t0)
            assert reply.ok is not None
    finally:
        client.close()
        server.close()
        pool.shutdown()
    return percentiles(times)


def throughput(fleet: Fleet, agents: int, budget: int, executions: int = 3) -> dict[str, Any]:
    fleet.agents(agents)
    cid = fleet.campaign(budget=budget, executions_per_trial=executions, parallel_trials=32)
    t0 = time.monotonic()
    wait_for(lambda: fleet.status(cid)["status"] == "completed", 600, "the campaign")
    wall = time.monotonic() - t0
    db = create_engine(fleet.db_url)
    try:
        with db.connect() as conn:
            count, first, last = conn.execute(
                text(
                    "SELECT count(*), min(e.recorded_at), max(e.recorded_at) FROM executions e "
                    "JOIN trials t ON t.id = e.trial_id WHERE t.campaign_id = :c"
                ),
                {"c": cid},
            ).one()
            max_leases = conn.execute(
                text(
                    "SELECT max(n) FROM (SELECT count(*) AS n FROM leases l JOIN trials t "
                    "ON t.id = l.trial_id WHERE t.campaign_id = :c GROUP BY l.trial_id) x"
                ),
                {"c": cid},
            ).scalar()
    finally:
        db.dispose()
    if isinstance(first, str):  # SQLite returns the stored text
        first, last = datetime.fromisoformat(first), datetime.fromisoformat(last)
    span = (last - first).total_seconds()
    return {
        "agents": agents,
        "trials": budget,
        "executions_per_trial": executions,
        "executions": count,
        "exact": count == budget * executions,
        "max_leases_per_trial": max_leases,
        "seconds": round(span, 3),
        "executions_per_s": round(count / span, 1) if span > 0 else None,
        "campaign_wall_s": round(wall, 2),
    }


def bench(kind: str, agents: int, budget: int, rtt_trials: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix=f"bench-zenoh-{kind}-") as tmp:
        workdir = Path(tmp)
        with database(kind, workdir) as url:
            fleet = Fleet(url, workdir)
            try:
                out = round_trips(fleet, rtt_trials)
                out["throughput"] = throughput(fleet, agents, budget)
            finally:
                fleet.close()
            logs = "".join(p.read_text() for p in workdir.glob("*.log"))
            out["database_is_locked_in_logs"] = "database is locked" in logs
            return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--budget", type=int, default=200, help="trials of the throughput run")
    parser.add_argument("--rtt-trials", type=int, default=200, help="trials of the RTT run")
    args = parser.parse_args()
    kinds = ["sqlite", "postgres"] if args.db == "both" else [args.db]
    result: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            # Other work on the machine skews every figure; this says how much there was.
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
        "date": datetime.now(UTC).date().isoformat(),
        "zenoh_only_round_trip_ms": zenoh_baseline(),
    }
    for kind in kinds:
        result["postgresql" if kind == "postgres" else kind] = bench(
            kind, args.agents, args.budget, args.rtt_trials
        )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
