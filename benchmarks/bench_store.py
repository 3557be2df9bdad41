"""REST latency of campaign detail and trial list at 1,000 trials, on SQLite and PostgreSQL.

    python benchmarks/bench_store.py [--trials 1000] [--executions 2] [--requests 300]
                                     [--backends sqlite,postgres] [--postgres-url URL]

For each backend: a fresh database (a temporary SQLite file; a throw-away PostgreSQL schema),
one campaign filled through the real store API (queue trials, lease each, report every
execution; the rates of that are printed too), then the real server (uvicorn on loopback, the
engine worker running) is asked ``--requests`` times, one request at a time over a keep-alive
connection, for ``GET /api/campaigns/{id}`` and ``GET /api/campaigns/{id}/trials``. Also the
engine step's count of the campaign (``Store.trial_counts(executions=False)``: the trials'
states) against the full count with the executions and conflicts joined, alternating, in the
same run. Prints JSON with p50/p99/mean in milliseconds per endpoint and backend.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx
import numpy as np
import uvicorn

from perception.params import SIM_SPACE
from robot_agent.contract.messages import Capabilities
from service.api import create_app
from service.settings import Settings
from service.storage import WILDCARD, NewCampaign, SqlStore
from service.storage.testing import temporary_schema

DEFAULT_PG = os.environ.get(
    "APETUNE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
CAPS = Capabilities(systems=["sim"], contexts={"sim": [WILDCARD]}, has_ground_truth=True)


@contextmanager
def database(backend: str, pg_url: str) -> Iterator[str]:
    """A fresh, empty database URL for ``backend``; removed afterwards."""
    if backend == "sqlite":
        with tempfile.TemporaryDirectory() as tmp:
            yield f"sqlite:///{tmp}/bench.db"
        return
    with temporary_schema(pg_url, "apetune_bench") as url:
        yield url


def fill(store: SqlStore, trials: int, executions: int) -> tuple[int, dict[str, float]]:
    """One campaign with ``trials`` completed trials; returns its id and write rates."""
    c = store.create_campaign(NewCampaign(
        name="bench", system="sim", context="DN", objective="ape", strategy="random",
        budget=trials, executions_per_trial=executions, parallel_trials=trials, seed=0,
    ))
    rng = np.random.default_rng(0)
    space = SIM_SPACE
    t0 = time.perf_counter()
    for start in range(0, trials, 100):
        batch = rng.uniform(-1, 1, size=(min(100, trials - start), space.dim))
        store.add_trials(c.id, [(list(th), space.to_physical(th)) for th in batch])
    t1 = time.perf_counter()
    n_reports = 0
    lease_time = 0.0
    while True:
        a = time.perf_counter()
        lease = store.take_lease("bench-agent", CAPS)
        lease_time += time.perf_counter() - a
        if lease is None:
            break
        for i in lease.executions:
            metrics = {"sse": float(rng.uniform(0, 1)), "ape": float(rng.uniform(0, 1)),
                       "sol": float(rng.normal(100, 10)), "aol": float(rng.normal(1, 0.1)),
                       "n_obs": 100}
            store.record_execution(lease.job_id, lease.trial_id, i, metrics, "bench-agent")
            n_reports += 1
    t2 = time.perf_counter()
    store.set_campaign_status(c.id, "completed")
    return c.id, {
        "queue_trials_per_s": round(trials / (t1 - t0), 1),
        "take_lease_ms_mean": round(1e3 * lease_time / trials, 3),
        "lease_plus_reports_per_s": round((trials + n_reports) / (t2 - t1), 1),
    }


@contextmanager
def serve(settings: Settings) -> Iterator[str]:
    """The real app under uvicorn on a loopback port, in a thread; yields its base URL."""
    # proto=IPPROTO_TCP matters: asyncio only sets TCP_NODELAY on connections accepted from a
    # socket whose proto is IPPROTO_TCP, and without it every keep-alive response waits ~40 ms
    # for the client's delayed ACK (measured here: 44 ms instead of 1.5 ms for /api/health).
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(create_app(settings), log_level="warning", lifespan="on",
                            access_log=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()


def measure(client: httpx.Client, path: str, n: int) -> dict[str, Any]:
    for _ in range(min(20, n)):  # warm-up: connection, caches, first-call imports
        client.get(path).raise_for_status()
    times = []
    size = 0
    for _ in range(n):
        t = time.perf_counter()
        r = client.get(path)
        times.append(time.perf_counter() - t)
        r.raise_for_status()
        size = len(r.content)
    ms = np.array(times) * 1e3
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p99_ms": round(float(np.percentile(ms, 99)), 2),
        "mean_ms": round(statistics.fmean(ms), 2),
        "bytes": size,
    }


def step_counts(store: SqlStore, cid: int, n: int) -> dict[str, Any]:
    """p50 (ms) of ``trial_counts([cid])`` with the execution joins and without (the engine
    step's), ``n`` calls each, alternating."""
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(n):
        for joins in (True, False):
            t = time.perf_counter()
            store.trial_counts([cid], executions=joins)
            times[joins].append(time.perf_counter() - t)
    full, states = (1e3 * statistics.median(times[k]) for k in (True, False))
    return {"with_executions_p50_ms": round(full, 2), "states_only_p50_ms": round(states, 2),
            "ratio": round(full / states, 2)}


def run(backend: str, args: argparse.Namespace) -> dict[str, Any]:
    with database(backend, args.postgres_url) as url:
        store = SqlStore(url)
        try:
            cid, writes = fill(store, args.trials, args.executions)
            counts = step_counts(store, cid, 50)
        finally:
            store.close()
        settings = Settings(database_url=url)
        with serve(settings) as base, httpx.Client(base_url=base, timeout=30) as client:
            detail = measure(client, f"/api/campaigns/{cid}", args.requests)
            # A list pages (50 by default): ask for the whole 1,000 as before paging.
            trials = measure(client, f"/api/campaigns/{cid}/trials?limit=1000", args.requests)
            got = client.get(f"/api/campaigns/{cid}").json()["progress"]
            assert got["trials_completed"] == args.trials, got
    return {"writes": writes, "step_counts": counts, "campaign_detail": detail,
            "trial_list": trials}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--executions", type=int, default=2, help="executions per trial")
    ap.add_argument("--requests", type=int, default=300, help="timed requests per endpoint")
    ap.add_argument("--backends", default="sqlite,postgres")
    ap.add_argument("--postgres-url", default=DEFAULT_PG)
    args = ap.parse_args()
    out: dict[str, Any] = {
        "trials": args.trials, "executions_per_trial": args.executions,
        "requests": args.requests, "cpus": os.cpu_count(),
    }
    for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
        out[backend] = run(backend, args)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
