"""The engine's proposal worker processes outlive neither their server nor a kill -9 of it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.support import wait_for

REPO = Path(__file__).resolve().parents[2]

PARENT = textwrap.dedent("""
    import os, time
    from service.proposal_processes import proposal_pool
    pool = proposal_pool(2)
    # two calls at once start both workers; each answers with its pid
    pids = {f.result() for f in [pool.submit(time.sleep, 0.3) for _ in range(2)]
            for f in [pool.submit(os.getpid)]}
    print(*sorted(set(pool._processes)), flush=True)
    time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie waiting for its (dead) parent's reaper counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_workers_exit_when_the_server_is_killed() -> None:
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=REPO, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert parent.stdout is not None
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert workers and all(_alive(p) for p in workers) and parent.pid not in workers
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert wait_for(lambda: not any(_alive(p) for p in workers), timeout=15), workers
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
