"""The campaign list at 5,000 campaigns: ``/api/overview`` and ``/`` against two baselines.

    python benchmarks/bench_overview.py [--campaigns 5000] [--trials 8] [--executions 3]
                                        [--requests 200] [--legacy-repeats 3]
                                        [--backends sqlite,postgres] [--postgres-url URL]

For each backend: a fresh database (a temporary SQLite file; a throw-away PostgreSQL schema)
filled in bulk with ``--campaigns`` tuning campaigns of ``--trials`` completed trials with
``--executions`` executions each (objectives APE / SSE / SOL in turn, three sensor models, one in
20 still running with a queued and a leased trial, one in 20 cancelled) and a completed
validation of 10 executions for one in 10; then the real server (uvicorn on loopback, the engine
worker running) is asked ``--requests`` times, one request at a time over a keep-alive
connection, for the overview's first page, a page deep in the list, the index page and
``/api/campaigns``. Baselines measured in the same run:

* ``bare_select``: the page's campaign rows alone, ``SELECT ... FROM campaigns WHERE kind =
  'tuning' ORDER BY id DESC LIMIT 50`` (a page) on the store's connection pool (no HTTP);
* ``health``: ``GET /api/health`` (HTTP round trip and a ``SELECT 1``);
* ``legacy_overview``: the old overview's database work in-process (``Engine.list_campaigns``,
  a best-trial query per campaign, then ``Engine.get_validation`` per campaign), timed
  ``--legacy-repeats`` times, beside the new ``report.index_report`` in-process.

Prints JSON with p50/p99/mean in milliseconds, and the ratios legacy / new.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import numpy as np
from bench_store import DEFAULT_PG, database, measure, serve
from sqlalchemy import insert, select, text

from service import paging, report
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from service.storage.tables import CampaignModel, ExecutionModel, LeaseModel, TrialModel

OBJECTIVES = ("ape", "sse", "sol")
MODELS = ("DN", "DNR", "DNRC")
VALIDATION_EXECUTIONS = 10


def fill(store: SqlStore, n: int, trials: int, executions: int) -> dict[str, int]:
    """``n`` campaigns as the module docstring says, in bulk (ids chosen here); the counts."""
    rng = np.random.default_rng(0)
    t0 = datetime(2026, 12, 1, tzinfo=UTC)
    camp, tri, exe, leases = [], [], [], []
    tid = 0
    vid = n
    validations = 0
    for cid in range(1, n + 1):
        status = "running" if cid % 20 == 0 else "cancelled" if cid % 20 == 1 else "completed"
        objective = OBJECTIVES[cid % 3]
        at = t0 + timedelta(seconds=cid)
        busy = 2 if status == "running" else 0
        camp.append(dict(
            id=cid, name=f"bench {cid}", system="sim", context=MODELS[(cid // 3) % 3],
            objective=objective, strategy="random", strategy_options={}, options={},
            budget=trials + busy, executions_per_trial=executions, parallel_trials=4,
            seed=cid, status=status, created_at=at, updated_at=at,
            finished_at=None if status == "running" else at, kind="tuning"))
        for seq in range(1, trials + busy + 1):
            tid += 1
            done = seq <= trials
            theta = rng.uniform(-1, 1, 6).tolist()
            sse = float(1e-3 + 0.05 * np.sum(np.square(theta)))
            ape = sse * float(rng.lognormal(0, 0.3))
            aol = float(-np.log(ape))
            means = {"sse": sse, "ape": ape, "aol": aol, "sol": aol * 1000, "n_obs": 1000.0}
            tri.append(dict(
                id=tid, campaign_id=cid, seq=seq, theta=theta,
                params={f"theta_{i + 1}": v for i, v in enumerate(theta)},
                state="completed" if done else ("queued", "leased")[seq - trials - 1],
                objective_value=means[objective] if done else None,
                metrics=means if done else None, dropped=False, created_at=at, updated_at=at,
                completed_at=at + timedelta(milliseconds=seq) if done else None))
            if not done and seq == trials + 2:
                leases.append(dict(id=f"lease-{tid}", trial_id=tid, agent="bench",
                                   executions=list(range(executions)), active=True,
                                   expires_at=at + timedelta(days=3650), created_at=at))
            for i in range(executions if done else 0):
                exe.append(dict(trial_id=tid, exec_index=i, agent="bench", recorded_at=at,
                                metrics={**means, "n_obs": 1000}))
        if cid % 10 == 5 and status == "completed":
            vid += 1
            tid += 1
            validations += 1
            theta = tri[-trials]["theta"]
            camp.append(dict(
                id=vid, name=f"validation of campaign {cid}", system="sim",
                context=camp[-1]["context"], objective="sse", strategy="fixed",
                strategy_options={"trial_id": tid - trials - 1, "trial_seq": 1}, options={},
                budget=1, executions_per_trial=VALIDATION_EXECUTIONS, parallel_trials=1,
                seed=cid, status="completed", created_at=at, updated_at=at, finished_at=at,
                kind="validation", parent_id=cid))
            tri.append(dict(id=tid, campaign_id=vid, seq=1, theta=theta, params={},
                            state="completed", objective_value=0.01, metrics={"sse": 0.01},
                            dropped=False, created_at=at, updated_at=at, completed_at=at))
            for i in range(VALIDATION_EXECUTIONS):
                exe.append(dict(trial_id=tid, exec_index=i, agent="gt", recorded_at=at,
                                metrics={"sse": float(rng.uniform(0.005, 0.02)), "ape": 0.01,
                                         "aol": 4.0, "sol": 4000.0, "n_obs": 1000}))
    with store.db.write() as s:
        # Validations name their parent: tuning campaigns go in first.
        s.execute(insert(CampaignModel.__table__), [c for c in camp if c["kind"] == "tuning"])
        s.execute(insert(CampaignModel.__table__), [c for c in camp if c["kind"] == "validation"])
        for k in range(0, len(tri), 5000):
            s.execute(insert(TrialModel.__table__), tri[k:k + 5000])
        for k in range(0, len(exe), 10000):
            s.execute(insert(ExecutionModel.__table__), exe[k:k + 10000])
        s.execute(insert(LeaseModel.__table__), leases)
        if store.db.dialect == "postgresql":
            # Ids were given: move the sequences past them, as inserts of the server would.
            for table in ("campaigns", "trials", "executions"):
                s.execute(text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                               f"(SELECT max(id) FROM {table}))"))
        if store.db.dialect == "postgresql":
            s.execute(text("ANALYZE"))
    return {"campaigns": n, "validations": validations, "trials": len(tri),
            "executions": len(exe)}


def legacy_overview(engine: Engine) -> int:
    """The database work of the overview before paging: every campaign, one best-trial query
    each (``Engine.list_campaigns``), then a validation lookup each; returns the rows."""
    views = engine.list_campaigns()
    for v in views:
        engine.get_validation(v.campaign.id)
    return len(views)


def timed(fn: Any, repeats: int, *, warm_up: bool = True) -> dict[str, float]:
    if warm_up:
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2),
            "p99_ms": round(float(np.percentile(ms, 99)), 2),
            "mean_ms": round(statistics.fmean(ms), 2), "repeats": repeats}


def run(backend: str, args: argparse.Namespace) -> dict[str, Any]:
    with database(backend, args.postgres_url) as url:
        store = SqlStore(url)
        try:
            t = time.perf_counter()
            counts = fill(store, args.campaigns, args.trials, args.executions)
            fill_s = time.perf_counter() - t
            engine = Engine(store, Settings(database_url=url))
            page = (select(CampaignModel.__table__).where(CampaignModel.kind == "tuning")
                    .order_by(CampaignModel.id.desc()).limit(paging.DEFAULT_LIMIT))

            def bare() -> None:
                with store.db.read() as s:
                    assert len(s.execute(page).all()) == paging.DEFAULT_LIMIT

            in_process = {
                "bare_select": timed(bare, args.requests),
                "index_report": timed(lambda: report.index_report(engine), args.requests),
                # Warmed by the runs above; each of its runs takes seconds.
                "legacy_overview": timed(lambda: legacy_overview(engine), args.legacy_repeats,
                                         warm_up=False),
            }
        finally:
            store.close()
        settings = Settings(database_url=url)
        with serve(settings) as base, httpx.Client(base_url=base, timeout=120) as client:
            first = client.get("/api/overview")
            data = first.json()
            assert len(data["campaigns"]) == paging.DEFAULT_LIMIT
            assert data["page"]["total"] == args.campaigns
            deep = "/api/overview"
            for _ in range(args.campaigns // (2 * paging.DEFAULT_LIMIT)):  # halfway down
                deep = first.links["next"]["url"]
                first = client.get(deep)
            http = {
                "health": measure(client, "/api/health", args.requests),
                "overview": measure(client, "/api/overview", args.requests),
                "overview_deep_page": measure(client, deep, args.requests),
                "index_page": measure(client, "/", args.requests),
                "campaigns_list": measure(client, "/api/campaigns", args.requests),
            }
    legacy, new = in_process["legacy_overview"], in_process["index_report"]
    return {
        "filled": counts, "fill_s": round(fill_s, 1), "in_process": in_process, "http": http,
        "legacy_over_new_p50": round(legacy["p50_ms"] / new["p50_ms"], 1),
        "new_over_bare_select_p50": round(new["p50_ms"] / in_process["bare_select"]["p50_ms"],
                                          1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaigns", type=int, default=5000)
    ap.add_argument("--trials", type=int, default=8, help="completed trials per campaign")
    ap.add_argument("--executions", type=int, default=3, help="executions per trial")
    ap.add_argument("--requests", type=int, default=200, help="timed requests per endpoint")
    ap.add_argument("--legacy-repeats", type=int, default=3,
                    help="timed runs of the old overview path (seconds each)")
    ap.add_argument("--backends", default="sqlite,postgres")
    ap.add_argument("--postgres-url", default=DEFAULT_PG)
    args = ap.parse_args()
    out: dict[str, Any] = {
        "campaigns": args.campaigns, "trials_per_campaign": args.trials,
        "executions_per_trial": args.executions, "requests": args.requests,
        "cpus": os.cpu_count(), "load_before": os.getloadavg(),
    }
    for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
        out[backend] = run(backend, args)
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
