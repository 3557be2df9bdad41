"""What agent credentials cost a pull: Zenoh round trips with and without a credential.

    python benchmarks/bench_identity.py [--db sqlite|postgres] [--queries 400]

One in-process server (Dispatcher + Engine, Zenoh router on a free 127.0.0.1 port, scouting
off) on a fresh database, no campaign (every pull is an empty reply: the request path alone).
Two client agents alternate query by query, so both see the same load: ``open`` sends no
credential (the baseline: protocol v1 as before credentials), ``credential`` sends a valid
token. Also times ``AgentIdentity.check`` alone, cached and with its cache cleared (one
database read). Prints one JSON object (p50/p99 in ms, and the ratio of the p50s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.demo import free_port
from service.dispatch import Dispatcher
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from service.storage.testing import temporary_schema

POSTGRES_URL = os.environ.get(
    "APETUNE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
CAPS = wire.Capabilities(systems=["sim"], contexts={"sim": ["DN"]})


@contextmanager
def database(kind: str) -> Iterator[str]:
    if kind == "postgres":
        with temporary_schema(POSTGRES_URL, "apetune_bench") as url:
            yield url
    else:
        with tempfile.TemporaryDirectory() as tmp:
            yield f"sqlite:///{Path(tmp) / 'bench.db'}"


def stats(ms: list[float]) -> dict[str, float]:
    ms = sorted(ms)
    return {"p50_ms": round(statistics.median(ms), 3),
            "p99_ms": round(ms[int(0.99 * (len(ms) - 1))], 3)}


def run(kind: str, queries: int) -> dict[str, Any]:
    with database(kind) as url:
        port = free_port()
        settings = Settings(database_url=url, zenoh_listen=[f"tcp/127.0.0.1:{port}"])
        store = SqlStore(url)
        engine = Engine(store, settings)
        _, token = engine.identity.issue("cred-1")
        payloads = {
            "open": wire.encode(wire.JobRequest(agent="open-1", capabilities=CAPS)),
            "credential": wire.encode(wire.JobRequest(agent="cred-1", capabilities=CAPS,
                                                      credential=token)),
        }
        times: dict[str, list[float]] = {k: [] for k in payloads}
        with Dispatcher(engine, settings):
            session = zenoh.open(zenoh_config(mode="client",
                                              connect=[f"tcp/127.0.0.1:{port}"]))
            try:
                for i in range(queries * 2 + 20):
                    name = ("open", "credential")[i % 2]
                    t0 = time.perf_counter()
                    (reply,) = list(session.get(wire.JOBS_PULL, payload=payloads[name],
                                                timeout=10))
                    dt = (time.perf_counter() - t0) * 1e3
                    assert reply.ok is not None, bytes(reply.err.payload)
                    if i >= 20:  # warm-up
                        times[name].append(dt)
            finally:
                session.close()
        cached, uncached = [], []
        for _ in range(queries):
            t0 = time.perf_counter()
            engine.identity.check("cred-1", token)
            cached.append((time.perf_counter() - t0) * 1e3)
            engine.identity._forget()
            t0 = time.perf_counter()
            engine.identity.check("cred-1", token)
            uncached.append((time.perf_counter() - t0) * 1e3)
        store.close()
    out = {k: stats(v) for k, v in times.items()}
    out["ratio_p50"] = round(out["credential"]["p50_ms"] / out["open"]["p50_ms"], 3)
    out["check_cached"] = stats(cached)
    out["check_uncached"] = stats(uncached)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", choices=["sqlite", "postgres"], default="sqlite")
    ap.add_argument("--queries", type=int, default=400)
    args = ap.parse_args()
    result = {"db": args.db, "queries": args.queries, "machine": platform.platform(),
              "load": os.getloadavg()[0], **run(args.db, args.queries)}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
