"""A load harness shared by the load test (``tests/e2e/test_load.py``) and the benchmarks
(``benchmarks/bench_load.py``, ``bench_zenoh.py``): a real server process on a fresh database,
many agents as threads, and the exactness check of the database afterwards.

* :class:`Fleet`: ``python -m service.cli server`` on free loopback ports (HTTP and a Zenoh
  router, scouting off) on a database from :func:`database` (a SQLite file, or a throw-away
  PostgreSQL schema at ``APETUNE_TEST_POSTGRES_URL``); its log is ``workdir/server-0.log``.
* :func:`run_load`: agents on the trivial backend (``robot_agent.backends.TrivialBackend``:
  instant metrics, so the server, Zenoh and the database are the only work). To fit 50 agents
  on 2 shared cores they are threads: a few agent processes (``python -m service.loadtest
  --agent-pool``), each with one Zenoh client session and one thread per agent name running
  the agent's protocol (pull → run every execution, optionally taking ``execution_s`` s each →
  report each until acknowledged → pull), logging latencies and each idle agent's wait for a
  job. Optionally a py-spy profile of the server during the load phase.
  They declare no liveliness tokens (the server registers agents on their pulls).
* :func:`check_database`: every execution acknowledged ``recorded`` is stored, none was
  acknowledged ``recorded`` twice, nothing stored was never acknowledged, every completed trial
  has exactly its executions; and the rate of recording.

Nothing here is imported by the server; it lives in the package so that tests and benchmarks
share one copy (as ``service.storage.testing`` does for schemas).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import zenoh
from sqlalchemy import create_engine, text

from robot_agent.backends import TrivialBackend
from robot_agent.contract import messages as wire
from robot_agent.contract.zenoh_config import zenoh_config
from service.demo import free_port
from service.storage.testing import temporary_schema

#: Executions per trial of the load's campaigns.
EXECUTIONS = 3
REPO = Path(__file__).resolve().parents[1]
POSTGRES_URL = os.environ.get(
    "APETUNE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
def wait_for(predicate: Callable[[], Any], timeout: float, what: str, poll: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise RuntimeError(f"timed out after {timeout} s waiting for {what}")


def percentiles(samples: list[float]) -> dict[str, float]:
    ms = sorted(s * 1000 for s in samples)
    q = statistics.quantiles(ms, n=100, method="inclusive")
    return {
        "n": len(ms),
        "p50": round(q[49], 3),
        "p99": round(q[98], 3),
        "mean": round(statistics.fmean(ms), 3),
    }


@contextmanager
def database(kind: str, workdir: Path) -> Iterator[str]:
    if kind == "sqlite":
        yield f"sqlite:///{workdir / 'bench.db'}"
        return
    with temporary_schema(POSTGRES_URL, "apetune_bench") as url:
        yield url


class Fleet:
    """A server process and agent processes on one database (cleaned up by ``close``)."""

    def __init__(self, db_url: str, workdir: Path) -> None:
        self.db_url = db_url
        self.workdir = workdir
        self.http = f"127.0.0.1:{free_port()}"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.env = {
            **os.environ,
            "PYTHONPATH": str(REPO),
            "APETUNE_DATABASE_URL": db_url,
            "APETUNE_ENGINE_TICK_SECONDS": "0.05",
            "APETUNE_AGENT_BACKOFF_MIN_SECONDS": "0.05",
            "APETUNE_LEASE_SECONDS": "60",
            "APETUNE_MAX_PARALLEL_TRIALS": "64",
        }
        self.procs: list[subprocess.Popen] = []
        self.server = self._spawn(
            "server", ["server", "--http", self.http, "--zenoh", self.endpoint]
        )
        wait_for(self._healthy, 60, "the server")

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        out = (self.workdir / f"{name}-{len(self.procs)}.log").open("w")
        p = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *args],
            cwd=REPO,
            env=self.env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        self.procs.append(p)
        return p

    def _healthy(self) -> bool:
        if self.server.poll() is not None:
            raise RuntimeError("server exited; see its log in " + str(self.workdir))
        try:
            return httpx.get(f"http://{self.http}/api/health", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def campaign(self, **spec: Any) -> int:
        body = {
            "name": "bench",
            "system": "sim",
            "model": "DN",
            "objective": "ape",
            "strategy": "random",
            **spec,
        }
        r = httpx.post(f"http://{self.http}/api/campaigns", json=body, timeout=10)
        r.raise_for_status()
        return r.json()["id"]

    def status(self, cid: int) -> dict[str, Any]:
        return httpx.get(f"http://{self.http}/api/campaigns/{cid}", timeout=10).json()

    def agents(self, n: int) -> list[str]:
        names = [f"bench-{i}" for i in range(n)]
        for name in names:
            self._spawn(
                name,
                [
                    "agent",
                    "--robot",
                    "trivial",
                    "--name",
                    name,
                    "--connect",
                    self.endpoint,
                    "--max-backoff",
                    "0.2",
                ],
            )

        def online() -> bool:
            rows = httpx.get(f"http://{self.http}/api/agents", timeout=10).json()
            return {a["name"] for a in rows if a["online"]} >= set(names)

        wait_for(online, 90, "the agents")
        return names

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def agent_pool(endpoint: str, names: list[str], out: Path, stop_file: Path,
               execution_s: float = 0.0) -> None:
    """Run one agent per name as threads over one Zenoh session until ``stop_file`` exists;
    write every timing and acknowledgement to ``out`` (JSON). ``execution_s``: seconds each
    execution takes on the robot (a sleep on top of the trivial backend's instant metrics).

    ``job_wait``: [wall-clock time it ended, s] of every wait for a job, from the moment the
    agent was idle (its last report acknowledged, or its start) until a pull gave it a job.
    """
    session = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
    backend = TrivialBackend()
    caps = backend.capabilities()
    lock = threading.Lock()
    log: dict[str, list[Any]] = {"pull_job": [], "pull_empty": [], "report": [], "acks": [],
                                 "errors": [], "jobs_by": [], "job_wait": []}

    def query(key: str, payload: bytes) -> Any | None:
        t0 = time.perf_counter()
        replies = list(session.get(key, payload=payload, timeout=10))
        dt = time.perf_counter() - t0
        if not replies or replies[0].ok is None:
            with lock:
                log["errors"].append(bytes(replies[0].err.payload).decode("utf-8", "replace")
                                     if replies else "no reply")
            return None
        return dt, wire.decode_any(bytes(replies[0].ok.payload))

    def agent(name: str) -> None:
        request = wire.encode(wire.JobRequest(agent=name, capabilities=caps))
        idle_since = time.perf_counter()
        while not stop_file.exists():
            got = query(wire.JOBS_PULL, request)
            if got is None:
                time.sleep(0.05)
                continue
            dt, reply = got
            if reply.job is None:
                with lock:
                    log["pull_empty"].append(dt)
                time.sleep(min(0.2, max(0.02, reply.retry_after)))
                continue
            job = reply.job
            with lock:
                log["pull_job"].append(dt)
                log["jobs_by"].append(name)
                log["job_wait"].append([time.time(), time.perf_counter() - idle_since])
            for index, seed in zip(job.executions, job.seeds, strict=True):
                started = datetime.now(UTC)
                if execution_s > 0:
                    time.sleep(execution_s)
                metrics = backend.run_execution(job.params, job.theta, seed,
                                                context=job.context, system=job.system)
                result = wire.encode(wire.ExecutionResult(
                    job_id=job.job_id, trial_id=job.trial_id, index=index,
                    metrics=wire.Metrics.model_validate(metrics), agent=name, started_at=started,
                    finished_at=datetime.now(UTC),
                ))
                while True:  # as the agent does: retry until acknowledged
                    got = query(wire.RESULTS_REPORT, result)
                    if got is not None:
                        break
                    time.sleep(0.05)
                dt, ack = got
                with lock:
                    log["report"].append(dt)
                    log["acks"].append([int(job.trial_id), index, ack.status])
            idle_since = time.perf_counter()

    threads = [threading.Thread(target=agent, args=(n,), daemon=True) for n in names]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    session.close()
    out.write_text(json.dumps(log))


# -- the server and the database ------------------------------------------------------------


def proc_stats(pid: int) -> tuple[float, float]:
    """(user + system CPU seconds, peak resident memory in MiB) of a process, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    hwm = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            hwm = int(line.split()[1]) / 1024
    return cpu, hwm


def process_tree(pid: int) -> dict[int, str]:
    """``pid`` and its descendants, each with its role in a server: ``server`` (``pid``),
    ``engine`` (``service.engine_process``), ``proposals`` (``service.proposal_processes``),
    or ``helper`` (anything else: multiprocessing's resource tracker), by the names those
    processes give themselves (``/proc/PID/comm``)."""
    from service.engine_process import PROCESS_NAME
    from service.proposal_processes import WORKER_NAME

    by_name = {PROCESS_NAME: "engine", WORKER_NAME: "proposals"}
    parents: dict[int, int] = {}
    names: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            parents[int(entry.name)] = int(
                (entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            names[int(entry.name)] = (entry / "comm").read_text().strip()
        except (OSError, ValueError, IndexError):
            continue  # ended while we looked
    roles = {pid: "server"}
    grew = True
    while grew:
        grew = False
        for child, parent in parents.items():
            if parent in roles and child not in roles:
                roles[child] = by_name.get(names.get(child, ""), "helper")
                grew = True
    return roles


def tree_cpu(pid: int) -> dict[int, tuple[str, float]]:
    """(role, user + system CPU seconds) of ``pid`` and each of its descendants
    (:func:`process_tree`) now; a process that ends between the scans is left out."""
    out = {}
    for p, role in process_tree(pid).items():
        try:
            out[p] = (role, proc_stats(p)[0])
        except (OSError, ValueError, IndexError):
            continue
    return out


def as_utc(value: Any) -> datetime:
    """A timestamp read back from either database, as aware UTC."""
    if isinstance(value, str):  # SQLite returns the stored (naive UTC) text
        value = datetime.fromisoformat(value)
    return value if value.tzinfo else value.replace(tzinfo=UTC)


def check_database(
    db_url: str, cids: list[int], slow: set[int], acks: list[list[Any]],
    executions: int = EXECUTIONS,
) -> dict[str, Any]:
    """Exactness of the executions of campaigns ``cids`` against the agents' ``acks``, and
    the recording rate (``slow``: campaigns whose tail is left out of it, e.g. gp-bo ones).
    ``_trials`` holds (campaign, seq, created_at, completed_at) of every trial."""
    ids = ",".join(str(int(c)) for c in cids)  # our own integers
    db = create_engine(db_url)
    try:
        with db.connect() as conn:
            stored = {
                (int(t), int(i))
                for t, i in conn.execute(text(
                    "SELECT e.trial_id, e.exec_index FROM executions e JOIN trials t "
                    f"ON t.id = e.trial_id WHERE t.campaign_id IN ({ids})"
                ))
            }
            bad_trials = conn.execute(text(
                "SELECT count(*) FROM trials t WHERE t.state = 'completed' AND t.campaign_id IN "
                f"({ids}) AND (SELECT count(*) FROM executions e "
                f"WHERE e.trial_id = t.id) != {int(executions)}"
            )).scalar()
            recorded = [
                (int(c), as_utc(at)) for c, at in conn.execute(text(
                    "SELECT t.campaign_id, e.recorded_at FROM executions e JOIN trials t "
                    f"ON t.id = e.trial_id WHERE t.campaign_id IN ({ids})"
                ))
            ]
            trials = conn.execute(text(
                "SELECT campaign_id, seq, created_at, completed_at FROM trials WHERE "
                f"campaign_id IN ({ids}) ORDER BY campaign_id, seq"
            )).all()
    finally:
        db.dispose()
    ok = [(t, i) for t, i, status in acks if status == "recorded"]
    acked = set(ok)
    n = len(recorded)
    first = min(at for _, at in recorded)
    # The rate while every campaign has work: up to the last execution of the random ones
    # (the gp-bo campaigns' tail runs at the speed of their GP fits, not of the server).
    fast = [at for c, at in recorded if c not in slow] or [at for _, at in recorded]
    end = max(fast)
    window = sum(at <= end for _, at in recorded)
    span = (end - first).total_seconds()
    whole = (max(at for _, at in recorded) - first).total_seconds()
    return {
        "executions_stored": n,
        "acknowledged_recorded": len(ok),
        "lost": len(acked - stored),
        "acknowledged_twice": len(ok) - len(acked),
        "stored_never_acknowledged": len(stored - acked),
        "completed_trials_with_wrong_execution_count": int(bad_trials),
        "seconds": round(span, 3),
        "executions_per_s": round(window / span, 1) if span > 0 else None,
        "executions_per_s_including_gp_tail": round(n / whole, 1) if whole > 0 else None,
        "_trials": trials,
    }


@dataclass
class LoadRun:
    """What :func:`run_load` saw: wall time (s) until every campaign completed, the server's
    CPU seconds over it, its peak resident memory (MiB), and the agents' merged log
    (``pull_job``, ``pull_empty``, ``report``: latencies in s; ``acks``: [trial, index,
    status]; ``errors``: error replies and missing replies; ``jobs_by``: the agent of each
    job; ``job_wait``: [end, s] of each idle agent's wait for a job, see :func:`agent_pool`)."""

    wall_s: float
    server_cpu_s: float
    server_peak_rss_mib: float
    log: dict[str, list[Any]]
    #: CPU seconds over the run of the server's process and each role of its descendants
    #: (:func:`process_tree`: ``server``, ``engine``, ``proposals``, ``helper``); processes
    #: that ended before the run did are not counted
    cpu_s_by_role: dict[str, float] = field(default_factory=dict)


@contextmanager
def sampling_profile(py_spy: str | None, pid: int, output: Path | None) -> Iterator[None]:
    """While the block runs, a py-spy sampling profile of process ``pid`` into ``output``
    (collapsed stacks of the GIL holder, one line per stack: "frame;frame;... count"), for
    finding where a request's time goes; nothing when ``py_spy`` (the binary) is None."""
    if py_spy is None:
        yield
        return
    if output is None:
        raise ValueError("a py-spy profile needs an output path")
    output.parent.mkdir(parents=True, exist_ok=True)
    spy = subprocess.Popen(
        # --subprocesses: the engine process and the proposal workers too (each stack's first
        # frame names its process)
        [py_spy, "record", "--pid", str(pid), "--rate", "250", "--format", "raw", "--gil",
         "--subprocesses", "--output", str(output)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        yield
    finally:
        spy.send_signal(signal.SIGINT)  # py-spy writes its profile on SIGINT
        spy.wait(60)


def run_load(fleet: Fleet, cids: list[int], agents: int, processes: int,
             timeout: float, *, execution_s: float = 0.0, poll: float = 0.25,
             py_spy: str | None = None, profile: Path | None = None) -> LoadRun:
    """Serve campaigns ``cids`` with ``agents`` agents in ``processes`` processes until all
    are completed (RuntimeError after ``timeout`` s); the agents are stopped either way.

    ``execution_s``: robot time per execution (s, :func:`agent_pool`); ``poll``: seconds
    between the completion checks (each one status read per campaign); ``py_spy`` and
    ``profile``: a sampling profile of the server during the load phase
    (:func:`sampling_profile`)."""
    names = [f"load-{i}" for i in range(agents)]
    # No pool without agents (fewer agents than processes): a pool needs at least one name.
    groups = [g for g in (names[k::processes] for k in range(processes)) if g]
    stop_file = fleet.workdir / "stop"
    outs = [fleet.workdir / f"pool-{k}.json" for k in range(len(groups))]
    wait_for(lambda: all(fleet.status(c)["progress"]["trials_queued"] > 0 for c in cids), 60,
             "the first trials")
    cpu0 = tree_cpu(fleet.server.pid)
    t0 = time.monotonic()
    pools = [
        subprocess.Popen(
            [sys.executable, "-m", "service.loadtest", "--agent-pool", fleet.endpoint,
             str(out), str(stop_file), str(execution_s), *group], cwd=REPO, env=fleet.env,
        )
        for group, out in zip(groups, outs, strict=True)
    ]
    try:
        with sampling_profile(py_spy, fleet.server.pid, profile):
            wait_for(lambda: all(fleet.status(c)["status"] == "completed" for c in cids),
                     timeout, "the campaigns", poll=poll)
            wall = time.monotonic() - t0
            cpu1 = tree_cpu(fleet.server.pid)
            _, hwm = proc_stats(fleet.server.pid)
    finally:
        stop_file.touch()
        for p in pools:
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGKILL)
    logs = [json.loads(out.read_text()) for out in outs]
    merged = {k: [x for log in logs for x in log[k]] for k in logs[0]}
    by_role: dict[str, float] = {}
    for p, (role, cpu) in cpu1.items():
        by_role[role] = by_role.get(role, 0.0) + cpu - cpu0.get(p, (role, 0.0))[1]
    return LoadRun(wall, by_role.get("server", 0.0), hwm, merged, by_role)


USAGE = ("usage: python -m service.loadtest --agent-pool ENDPOINT OUT STOP_FILE "
         "EXECUTION_SECONDS NAME...")


def main() -> None:
    """``python -m service.loadtest --agent-pool ENDPOINT OUT STOP_FILE EXECUTION_SECONDS
    NAME...`` (started by :func:`run_load`)."""
    if len(sys.argv) < 7 or sys.argv[1] != "--agent-pool":  # at least one NAME
        sys.exit(USAGE)
    endpoint, out, stop_file, execution_s, *names = sys.argv[2:]
    try:
        seconds = float(execution_s)
    except ValueError:
        sys.exit(f"error: EXECUTION_SECONDS must be a number, not {execution_s!r}\n{USAGE}")
    agent_pool(endpoint, names, Path(out), Path(stop_file), seconds)


if __name__ == "__main__":
    main()
