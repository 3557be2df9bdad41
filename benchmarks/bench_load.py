"""Load on one server: 50 trivial agents, 10 concurrent campaigns, SQLite and PostgreSQL.

    python benchmarks/bench_load.py [--db sqlite|postgres|both] [--agents 50] [--processes 5]
                                    [--campaigns 10] [--gp-campaigns 2] [--trials 60]

For each database a real server process is started on a fresh database (the load harness
shared with ``tests/e2e/test_load.py``, ``service.loadtest``: ``Fleet`` runs
``python -m service.cli server``, Zenoh router on loopback, a SQLite file or a throw-away
PostgreSQL schema), then:

1. **Unloaded round trips** (``bench_zenoh.round_trips``): one client, one query at a time:
   pull-with-job, empty pull and report, p50/p99 in ms.
2. **Load**: ``--campaigns`` campaigns at once (``--gp-campaigns`` of them gp-bo, the rest
   random; ``--trials`` trials × 3 executions, 8 trials in flight each) served by ``--agents``
   agents on the trivial backend (``robot_agent.backends.TrivialBackend``: instant metrics, so
   the server, Zenoh and the database are the only work). To fit 50 agents on 2 shared cores,
   the agents are threads (``service.loadtest.run_load``): ``--processes`` agent processes,
   each with one Zenoh client session and ``agents / processes`` threads, each thread an agent
   of its own name running
   the agent's protocol (pull → run every execution → report each until acknowledged → pull).
   They do not declare liveliness tokens (the server registers agents on their pulls).
   Reported: executions/s (first to last ``recorded_at`` in the database), pull-with-job,
   empty-pull and report latency under load (p50/p99, ms, as seen by the agents), the
   server process's CPU (% of one core, from ``/proc``; and of each role of its child
   processes: the engine process, the proposal workers) and peak resident memory (MiB),
   and per campaign the **proposal latency**: for each trial queued to refill the campaign,
   the time from the completion that made room for it to its ``created_at`` (ms).
3. **Store alone**: the two hot transactions in this process, one at a time, on the same kind
   of database (``SqlStore.take_lease`` and ``SqlStore.record_execution`` over
   ``--store-trials`` trials × 3 executions): p50/p99 in ms and SQL statements per call
   (SQLite's ``BEGIN IMMEDIATE`` counted, COMMIT not). No Zenoh, no queueing: what a
   request costs the database.
4. **Exactness**, against the database: every execution an agent saw acknowledged
   ``recorded`` is stored, none was acknowledged ``recorded`` twice, the database holds no
   execution that was never acknowledged, and every completed trial has exactly its
   executions.

Options for issue 18's other questions: ``--group-commit 1`` runs the server without group
commit (each pull and report its own transaction) for a before/after in one session;
``--execution-seconds S`` makes every execution take S s on the robot, and
``--gp-campaigns 10 --trials 500`` gives the "10 campaigns of 500 trials" case, whose figure
is ``job_wait_while_budget_left_ms``: how long idle agents waited for a job while some
campaign could still queue trials (p50/p99/max, how many waits exceeded 1 s, and how many
of those the server owed a job for more than 1 s: ``owed_seconds``).
``--skip-unloaded`` leaves out parts 1 and 3; ``--py-spy PATH`` records a sampling profile of
the server during the load phase (collapsed stacks of the GIL holder, ``--profile-out``).

Also measured in the same run: a bare Zenoh query (``bench_zenoh.zenoh_baseline``), and the
ratios of the round trips to it. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from bench_zenoh import round_trips, zenoh_baseline
from sqlalchemy import event

from robot_agent.backends import TrivialBackend
from robot_agent.contract import messages as wire
from service.loadtest import (
    EXECUTIONS,
    Fleet,
    as_utc,
    check_database,
    database,
    percentiles,
    run_load,
)
from service.storage import WILDCARD, NewCampaign, SqlStore

#: Each campaign's parallel_trials unless --in-flight says otherwise. With 10 campaigns and 50
#: agents, 80 trials in flight leave 30 queued when every agent holds one: the reserve a burst
#: of completions draws on before the refills' proposals are in.
IN_FLIGHT = 8


def by_campaign(trials: list[Any]) -> dict[int, list[Any]]:
    """``check_database``'s trial rows (campaign id first) grouped by campaign id."""
    out: dict[int, list[Any]] = {}
    for row in trials:
        out.setdefault(int(row[0]), []).append(row)
    return out


def proposal_latency(trials: list[Any], strategies: dict[int, str],
                     parallel_trials: int = IN_FLIGHT) -> dict[str, Any]:
    """Per campaign: completion that made room → refill trial created, in ms."""
    out: dict[str, Any] = {}
    for cid, rows in sorted(by_campaign(trials).items()):
        completions = sorted(as_utc(r[3]) for r in rows if r[3] is not None)
        waits = []
        for r in rows:
            if r[1] <= parallel_trials:  # queued with the campaign, not a refill
                continue
            created = as_utc(r[2])
            before = [c for c in completions if c <= created]
            if before:
                waits.append((created - before[-1]).total_seconds())
        entry: dict[str, Any] = {"strategy": strategies[cid], "refills": len(waits)}
        if len(waits) >= 2:
            entry.update(percentiles(waits))
            entry["max"] = round(max(waits) * 1000, 3)
        out[str(cid)] = entry
    return out


def owed_seconds(start: float, end: float, trials: list[Any], budget: int,
                 step: float = 0.05, parallel_trials: int = IN_FLIGHT) -> float:
    """Of a wait from ``start`` to ``end`` (Unix s), the seconds during which the server owed
    the agent a job: some campaign still had budget to propose and fewer than ``parallel_trials``
    trials queued or running (so it could queue one, and had not yet). The rest of the wait
    is the campaigns' own limit: every campaign with budget left already had its
    ``parallel_trials`` in flight on other agents, so there was nothing to hand out."""
    t = np.arange(start, end, step)
    if len(t) == 0:
        return 0.0
    owed = np.zeros(len(t), dtype=bool)
    for rows in by_campaign(trials).values():
        created = np.array([as_utc(r[2]).timestamp() for r in rows])
        done = np.array([np.inf if r[3] is None else as_utc(r[3]).timestamp() for r in rows])
        n_created = (created[:, None] <= t).sum(axis=0)
        in_flight = n_created - (done[:, None] <= t).sum(axis=0)
        owed |= (n_created < budget) & (in_flight < parallel_trials)
    return float(owed.sum() * step)


def job_waits(waits: list[list[float]], trials: list[Any], budget: int,
              parallel_trials: int = IN_FLIGHT) -> dict[str, Any]:
    """How long idle agents waited for a job (ms), counting the waits that ended before the
    last trial of all campaigns was queued: until then some campaign still had budget to
    propose. ``over_1_s`` counts those over 1 s as the issue words its floor;
    ``over_1_s_owed`` those in which the server owed a job for more than 1 s
    (:func:`owed_seconds`): near the end, when fewer campaigns are left than agents /
    ``parallel_trials``, the agents outnumber the trials the campaigns allow in flight, and they
    wait for a running trial to complete, whatever the server does."""
    last_queued = max(as_utc(r[2]).timestamp() for r in trials)
    counted = [(end, w) for end, w in waits if end <= last_queued]
    if len(counted) < 2:
        return {"n": len(counted)}
    first = min(end - w for end, w in waits)
    long = sorted((round(end - w - first, 1), round(w, 2),
                   round(owed_seconds(end - w, end, trials, budget,
                                      parallel_trials=parallel_trials), 2))
                  for end, w in counted if w > 1.0)
    return {**percentiles([w for _, w in counted]),
            "max": round(max(w for _, w in counted) * 1000, 1),
            "over_1_s": len(long), "over_1_s_owed": sum(o > 1.0 for *_, o in long),
            "all_waits": len(waits),
            # when each long wait began (s after the first agent's), how long it was (s) and
            # for how much of it the server owed a job (s)
            "over_1_s_began_at_lasted_owed_s": long[:50]}


def load(fleet: Fleet, args: argparse.Namespace) -> dict[str, Any]:
    strategies: dict[int, str] = {}
    for k in range(args.campaigns):
        strategy = "gp-bo" if k < args.gp_campaigns else "random"
        cid = fleet.campaign(name=f"load-{k}", strategy=strategy, seed=k, budget=args.trials,
                             executions_per_trial=EXECUTIONS, parallel_trials=args.in_flight)
        strategies[cid] = strategy
    cids = list(strategies)
    kind = fleet.db_url.split(":")[0].split("+")[0]
    # Completion is polled over REST (one status read per campaign per poll): at 0.05 s, as
    # for the figures before 2026-12-20, the benchmark's own polling was ~20 % of the server's
    # CPU under load, so the default is now the load test's 0.25 s.
    run = run_load(fleet, cids, args.agents, args.processes, args.timeout,
                   execution_s=args.execution_seconds, poll=args.poll, py_spy=args.py_spy,
                   profile=args.profile_out / f"{kind}-server.txt")
    merged = run.log
    slow = {c for c, name in strategies.items() if name != "random"}
    check = check_database(fleet.db_url, cids, slow, merged["acks"])
    trials = check.pop("_trials")
    return {
        "agents": args.agents,
        "agent_processes": args.processes,
        "campaigns": {"total": args.campaigns, "gp-bo": args.gp_campaigns,
                      "trials_each": args.trials, "executions_per_trial": EXECUTIONS,
                      "in_flight_each": args.in_flight},
        "wall_s": round(run.wall_s, 2),
        **check,
        "pull_job_ms": percentiles(merged["pull_job"]),
        "pull_empty_ms": percentiles(merged["pull_empty"]) if len(merged["pull_empty"]) > 1
        else {"n": len(merged["pull_empty"])},
        "report_ms": percentiles(merged["report"]),
        "error_replies": len(merged["errors"]),
        "server_cpu_percent_of_one_core": round(100 * run.server_cpu_s / run.wall_s, 1),
        # the server's process and its children by role (the engine process, the proposal
        # workers), each in % of one core over the load phase
        "server_processes_cpu_percent_of_one_core": {
            role: round(100 * cpu / run.wall_s, 1)
            for role, cpu in sorted(run.cpu_s_by_role.items())
        },
        "server_peak_rss_mib": round(run.server_peak_rss_mib, 1),
        "proposal_latency_ms": proposal_latency(trials, strategies, args.in_flight),
        "job_wait_while_budget_left_ms": job_waits(merged["job_wait"], trials, args.trials,
                                                   args.in_flight),
    }


def store_path(db_url: str, trials: int) -> dict[str, Any]:
    """Time take_lease and record_execution in-process and count their statements."""
    store = SqlStore(db_url)
    statements = [0]

    def count(*_: Any) -> None:
        statements[0] += 1

    event.listen(store.db.engine, "before_cursor_execute", count)
    caps = wire.Capabilities(systems=["sim"], contexts={"sim": [WILDCARD]})
    backend = TrivialBackend()
    try:
        c = store.create_campaign(NewCampaign(
            name="store", system="sim", context="DN", objective="ape", strategy="random",
            budget=trials, executions_per_trial=EXECUTIONS, parallel_trials=trials, seed=0,
        ))
        theta = [0.1] * 6
        # Distinct θ: add_trials skips a θ already queued (the same θ twice only doubles cost).
        store.add_trials(c.id, [([0.1] * 5 + [k / trials], {"x": 0.0}) for k in range(trials)])
        lease_s, report_s, lease_n, report_n = [], [], [], []
        while True:
            statements[0] = 0
            t0 = time.perf_counter()
            lease = store.take_lease("store-agent", caps)
            lease_s.append(time.perf_counter() - t0)
            lease_n.append(statements[0])
            if lease is None:
                break
            for index in lease.executions:
                metrics = backend.run_execution(theta, theta, index, system="sim", context="DN")
                statements[0] = 0
                t0 = time.perf_counter()
                store.record_execution(lease.job_id, lease.trial_id, index, metrics,
                                       "store-agent")
                report_s.append(time.perf_counter() - t0)
                report_n.append(statements[0])
    finally:
        store.close()
    return {
        "take_lease_ms": percentiles(lease_s[:-1]),
        "take_lease_statements": round(sum(lease_n[:-1]) / max(1, len(lease_n) - 1), 2),
        "record_execution_ms": percentiles(report_s),
        "record_execution_statements": round(sum(report_n) / max(1, len(report_n)), 2),
    }


def bench(kind: str, args: argparse.Namespace, baseline: dict[str, Any]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix=f"bench-load-{kind}-") as tmp:
        workdir = Path(tmp)
        with database(kind, workdir) as url:
            fleet = Fleet(url, workdir)
            try:
                out: dict[str, Any] = {}
                if not args.skip_unloaded:
                    out["unloaded"] = round_trips(fleet, args.rtt_trials)
                out["load"] = load(fleet, args)
            finally:
                fleet.close()
        if not args.skip_unloaded:
            with database(kind, workdir) as url:
                out["store_alone"] = store_path(url, args.store_trials)
        base = baseline["p50"]
        out["ratio_to_zenoh_p50"] = {
            f"{phase}_{what}": round(out[phase][f"{what}_ms"]["p50"] / base, 1)
            for phase in ("unloaded", "load") if phase in out for what in ("pull_job", "report")
        }
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--agents", type=int, default=50)
    parser.add_argument("--processes", type=int, default=5, help="agent processes (threads)")
    parser.add_argument("--campaigns", type=int, default=10)
    parser.add_argument("--gp-campaigns", type=int, default=2, help="of them gp-bo")
    parser.add_argument("--trials", type=int, default=60, help="trials per campaign")
    parser.add_argument("--in-flight", type=int, default=IN_FLIGHT,
                        help="each campaign's parallel_trials")
    parser.add_argument("--rtt-trials", type=int, default=100, help="trials of the RTT run")
    parser.add_argument("--store-trials", type=int, default=300,
                        help="trials of the store-alone run")
    parser.add_argument("--timeout", type=float, default=600, help="s for the load phase")
    parser.add_argument("--poll", type=float, default=0.25,
                        help="s between the completion checks (REST status reads)")
    parser.add_argument("--group-commit", type=int, default=None, metavar="N",
                        help="the server's dispatch_group_commit (1: each request its own "
                        "transaction, as before group commit)")
    parser.add_argument("--execution-seconds", type=float, default=0.0,
                        help="robot time per execution (a sleep in the agent), s")
    parser.add_argument("--skip-unloaded", action="store_true",
                        help="skip the one-client round trips and the store-alone run")
    parser.add_argument("--py-spy", default=None, metavar="PATH",
                        help="py-spy binary: profile the server during the load phase")
    parser.add_argument("--profile-out", type=Path, default=Path("out/bench_load"),
                        help="folder for the --py-spy profiles")
    args = parser.parse_args()
    if args.execution_seconds < 0:
        parser.error("--execution-seconds must be >= 0")
    if args.in_flight < 1:
        parser.error("--in-flight must be >= 1")
    if args.py_spy is not None and shutil.which(args.py_spy) is None:
        parser.error(f"--py-spy: no executable {args.py_spy!r}")
    kinds = ["sqlite", "postgres"] if args.db == "both" else [args.db]
    if args.group_commit is not None:
        os.environ["APETUNE_DISPATCH_GROUP_COMMIT"] = str(args.group_commit)  # the server's env
    baseline = zenoh_baseline()
    result: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
        "date": datetime.now(UTC).date().isoformat(),
        "zenoh_only_round_trip_ms": baseline,
    }
    for kind in kinds:
        result["postgresql" if kind == "postgres" else kind] = bench(kind, args, baseline)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
