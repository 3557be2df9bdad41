"""The engine's proposal worker processes outlive neither their server nor a kill -9 of it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.support import process_alive, wait_for

REPO = Path(__file__).resolve().parents[2]

PARENT = textwrap.dedent("""
    import time
    from service.proposal_processes import proposal_pool
    pool = proposal_pool(2)
    # two calls at once start both workers
    for f in [pool.submit(time.sleep, 0.3) for _ in range(2)]:
        f.result()
    print(*sorted(pool._processes), flush=True)
    time.sleep(120)
""")


def test_workers_exit_when_the_server_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=REPO, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert parent.stdout is not None
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert workers and all(process_alive(p) for p in workers) and parent.pid not in workers
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert wait_for(lambda: not any(process_alive(p) for p in workers), timeout=15), workers
    finally:
        parent.kill()


def test_workers_run_nicer_than_their_server() -> None:
    from service.proposal_processes import NICENESS, proposal_pool

    pool = proposal_pool(1)
    try:
        child = pool.submit(os.getpriority, os.PRIO_PROCESS, 0).result(timeout=60)
    finally:
        pool.shutdown()
    assert child == min(19, os.getpriority(os.PRIO_PROCESS, 0) + NICENESS)


@pytest.mark.parametrize(("value", "message"), [
    ("two", "valid integer"), ("-1", "greater than or equal to 0"),
    ("65", "less than or equal to 64"), ("", "valid integer"),
])
def test_a_bad_process_count_is_refused_naming_the_setting(
    monkeypatch: pytest.MonkeyPatch, value: str, message: str
) -> None:
    from service.server import build_settings

    monkeypatch.setenv("APETUNE_ENGINE_PROPOSAL_PROCESSES", value)
    with pytest.raises(ValueError, match=f"engine_proposal_processes: .*{message}"):
        build_settings()


def test_the_process_count_defaults_to_the_cpus_up_to_the_threads(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from service.settings import Settings

    assert Settings(engine_proposal_processes=0).proposal_processes() == 0
    assert Settings(engine_proposal_processes=3).proposal_processes() == 3
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert Settings().proposal_processes() == 0  # one CPU: the threads alone
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(32)))
    assert Settings(engine_proposal_workers=4).proposal_processes() == 4


def test_the_pool_starts_its_workers_at_once_with_the_strategies_imported() -> None:
    """No caller's ask starts a worker or imports scikit-learn (2-3 CPU s) at a server's
    start: the workers are there, warm, before the first ask."""
    from service.proposal_processes import proposal_pool

    pool = proposal_pool(2, warm=["gp-bo"])
    try:
        assert wait_for(lambda: len(pool._processes) == 2, timeout=30)
        workers = list(pool._processes)

        def warm() -> bool:
            return all("/sklearn/" in Path(f"/proc/{p}/maps").read_text() for p in workers)

        assert wait_for(warm, timeout=60), "a worker did not import gp-bo's modules"
        assert {Path(f"/proc/{p}/comm").read_text().strip() for p in workers} == {
            "apetune-propose"}
    finally:
        pool.shutdown()
    cold = proposal_pool(1)
    try:
        cold.submit(os.getpid).result(timeout=60)
        (pid,) = cold._processes
        assert "/sklearn/" not in Path(f"/proc/{pid}/maps").read_text()
    finally:
        cold.shutdown()
