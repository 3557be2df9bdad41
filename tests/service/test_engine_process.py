"""The engine's worker in a process of its own (``service.engine_process``): it drives the
campaigns the server's process serves, comes back when killed, never outlives the server, and
shares SQLite's writer slot without "database is locked"."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.engine import CampaignSpec, Engine
from service.engine_process import EngineProcess
from service.settings import Settings
from service.storage import SqlStore
from tests.support import Robot, execution_result, process_alive, wait_for

REPO = Path(__file__).resolve().parents[2]
ROBOT = Robot("r1", ["sim"])
SPEC = CampaignSpec(name="split", system="sim", model="DN", objective="ape", strategy="random",
                    budget=6, executions_per_trial=1, parallel_trials=2, seed=3)
#: a spawned child imports the tuner's stack first: seconds on a loaded machine
START = 60.0


@pytest.fixture
def split(db_url: str, settings: Settings) -> Iterator[tuple[Engine, EngineProcess]]:
    """The server's engine (serving only) and its worker in an engine process, on ``db_url``."""
    worker = EngineProcess(settings.model_copy(update={"engine_tick_seconds": 0.05}))
    store = SqlStore(db_url)
    engine = Engine(store, settings, worker=worker)
    engine.start()
    try:
        yield engine, worker
    finally:
        engine.stop()
        store.close()


def _run_one(engine: Engine) -> bool:
    """Pull one job as ROBOT and report its executions; whether there was one."""
    job = engine.pull_job(ROBOT.request)
    if job is None:
        return False
    for index in job.executions:
        ape = 0.01 + sum((u - 0.4) ** 2 for u in job.theta)
        engine.report_execution(execution_result(
            job.job_id, job.trial_id, index,
            {"sse": 2 * ape, "ape": ape, "sol": -50 * ape, "aol": -ape, "n_obs": 50}, ROBOT.name))
    return True


def test_the_engine_process_drives_a_campaign_the_server_serves(
    split: tuple[Engine, EngineProcess],
) -> None:
    engine, worker = split
    assert wait_for(lambda: engine.running, START), "the engine process never became ready"
    assert engine.health()["worker"] == "running"
    assert worker.pid != os.getpid()
    # named for top and ps, and for bench_load's CPU by role
    assert Path(f"/proc/{worker.pid}/comm").read_text().strip() == "apetune-engine"
    from service.loadtest import process_tree

    assert process_tree(os.getpid())[worker.pid] == "engine"
    cid = engine.create_campaign(SPEC).campaign.id
    # This process never steps: every trial queued and the completion come from the other one.
    assert wait_for(lambda: (_run_one(engine) or True)
                    and engine.get_campaign(cid).campaign.status == "completed", 60)
    trials = engine.list_trials(cid)
    assert len(trials) == SPEC.budget and all(t.state == "completed" for t in trials)
    assert len({tuple(t.theta) for t in trials}) == SPEC.budget


def test_a_killed_engine_process_is_replaced_and_the_campaign_goes_on(
    split: tuple[Engine, EngineProcess],
) -> None:
    engine, worker = split
    assert wait_for(lambda: engine.running, START)
    cid = engine.create_campaign(SPEC).campaign.id
    assert wait_for(lambda: _run_one(engine), 30)  # the first trials were queued
    first = worker.pid
    assert first is not None
    os.kill(first, signal.SIGKILL)
    assert wait_for(lambda: worker.starts == 2 and engine.running, START), worker.starts
    assert worker.pid != first and not process_alive(first)
    assert wait_for(lambda: (_run_one(engine) or True)
                    and engine.get_campaign(cid).campaign.status == "completed", 60)
    assert len(engine.list_trials(cid)) == SPEC.budget


def test_stop_ends_the_engine_process_and_health_says_so(
    split: tuple[Engine, EngineProcess],
) -> None:
    engine, worker = split
    assert wait_for(lambda: engine.running, START)
    pid = worker.pid
    assert pid is not None
    engine.stop()
    assert not engine.running and engine.health()["worker"] == "stopped"
    assert wait_for(lambda: not process_alive(pid), 10)
    assert worker.starts == 1  # a stop is not a death: no new process


def test_wake_never_blocks_a_report_on_a_stalled_engine_process(
    split: tuple[Engine, EngineProcess],
) -> None:
    """A stopped (SIGSTOP) engine process reads no wake-ups: once its pipe is full, ``wake``
    (on every report's path) drops the byte instead of blocking; the process, resumed, steps."""
    engine, worker = split
    assert wait_for(lambda: engine.running, START)
    pid = worker.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        for _ in range(200_000):  # the pipe holds 65,536
            worker.wake()
    finally:
        os.kill(pid, signal.SIGCONT)
    cid = engine.create_campaign(SPEC).campaign.id
    assert wait_for(lambda: (_run_one(engine) or True)
                    and engine.get_campaign(cid).campaign.status == "completed", 60)
    assert worker.starts == 1 and worker.pid == pid


SERVER = textwrap.dedent("""
    import sys, time
    from service.engine_process import EngineProcess
    from service.settings import Settings
    worker = EngineProcess(Settings(database_url=sys.argv[1]))
    worker.start()
    while not worker.running:
        time.sleep(0.05)
    print(worker.pid, flush=True)
    time.sleep(120)
""")


def test_the_engine_process_exits_when_the_server_is_killed(tmp_path: Path) -> None:
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, f"sqlite:///{tmp_path / 'k.db'}"], cwd=REPO,
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert server.stdout is not None
        child = int(server.stdout.readline())
        assert process_alive(child) and child != server.pid
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        assert wait_for(lambda: not process_alive(child), 15), child
    finally:
        server.kill()


WRITER = textwrap.dedent("""
    import sys
    from service.storage import NewCampaign, SqlStore
    store = SqlStore(sys.argv[1], busy_timeout_ms=1)
    for k in range(int(sys.argv[2])):
        store.create_campaign(NewCampaign(
            name=f"{sys.argv[3]}-{k}", system="sim", context="DN", objective="ape",
            strategy="random", budget=1, executions_per_trial=1, parallel_trials=1, seed=k))
""")


def test_processes_take_turns_at_the_sqlite_writer_slot(tmp_path: Path) -> None:
    """Three processes write back to back with a 1 ms busy_timeout: without the file lock,
    SQLite's busy handler gives up ("database is locked"); with it every write waits its turn."""
    url = f"sqlite:///{tmp_path / 'w.db'}"
    SqlStore(url).close()  # the schema, once
    n = 150
    writers = [
        subprocess.Popen([sys.executable, "-c", WRITER, url, str(n), f"w{k}"], cwd=REPO,
                         stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
        for k in range(3)
    ]
    errors = [w.communicate(timeout=120)[1] for w in writers]
    assert [w.returncode for w in writers] == [0, 0, 0], errors
    store = SqlStore(url)
    try:
        assert len(store.list_campaigns()) == 3 * n
    finally:
        store.close()


def test_the_write_lock_does_without_its_file_where_it_cannot_be_made(tmp_path: Path) -> None:
    from service.storage.tables import WriteLock

    lock = WriteLock(tmp_path / "missing" / "x.db-writer")  # no such directory
    with lock, lock:  # reentrant; no file, no error: busy_timeout alone orders the processes
        pass
    assert not (tmp_path / "missing").exists()


def test_the_engine_process_setting(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from service.server import build_settings

    file_db = f"sqlite:///{tmp_path / 'a.db'}"
    assert Settings(database_url=file_db, engine_process=True).uses_engine_process()
    assert not Settings(database_url=file_db, engine_process=False).uses_engine_process()
    for memory in ("sqlite://", "sqlite:///:memory:", "sqlite:///file:x?mode=memory&uri=true"):
        # an in-memory database exists in one process only
        assert not Settings(database_url=memory, engine_process=True).uses_engine_process()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert not Settings(database_url=file_db).uses_engine_process()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert Settings(database_url=file_db).uses_engine_process()
    monkeypatch.setenv("APETUNE_ENGINE_PROCESS", "sometimes")
    with pytest.raises(ValueError, match=r"engine_process: .*valid boolean"):
        build_settings()


class _Observer:
    """A worker that only watches its wake-ups: what another connection (the engine process's)
    sees of the reported trial at each one."""

    def __init__(self, db_url: str) -> None:
        self.other = SqlStore(db_url)
        self.trial_id: int | None = None
        self.seen: list[int] = []

    running = True

    def start(self) -> None: ...

    def stop(self, timeout: float = 10.0) -> None: ...

    def wake(self) -> None:
        if self.trial_id is not None:
            self.seen.append(len(self.other.list_executions(self.trial_id)))


def test_a_report_in_a_group_commit_wakes_the_engine_process_after_the_commit(
    db_url: str, settings: Settings,
) -> None:
    """The engine process reads the database on its own connection: woken before the batch
    commits, its step could miss the completion and refill only at its next tick."""
    observer = _Observer(db_url)
    store = SqlStore(db_url)
    engine = Engine(store, settings, worker=observer)
    try:
        engine.create_campaign(SPEC)
        engine.step()  # queues the first trials (inline: this is not the worker's thread)
        for batched in (True, False):
            job = engine.pull_job(ROBOT.request)
            assert job is not None
            observer.trial_id, observer.seen = int(job.trial_id), []
            report = execution_result(job.job_id, job.trial_id, 0, {
                "sse": 0.2, "ape": 0.1, "sol": -5.0, "aol": -0.1, "n_obs": 50}, ROBOT.name)
            if batched:
                with engine.batch():
                    engine.report_execution(report)
                    assert observer.seen == []  # not before the commit
            else:
                engine.report_execution(report)  # its own transaction, committed on return
            assert observer.seen == [1]
    finally:
        observer.other.close()
        store.close()
