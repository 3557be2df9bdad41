"""The engine's worker processes for GIL-bound proposals (``Engine._ask_rows``).

A small module of its own because every worker imports it (spawned, it starts from a fresh
interpreter): the workers need ``tuner`` and this, not the server's REST, storage and Zenoh
stacks.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor

#: How often a worker checks that its server is still there (s).
PARENT_CHECK_SECONDS = 1.0
#: How much nicer than its server a worker runs: a fit is background work, and a pull or a
#: report waiting for the CPU behind it (or behind a worker's start, importing scikit-learn for
#: 2-3 CPU s) holds up an agent that has a job to run.
NICENESS = 10
#: The workers' process name, as ``top``, ``ps -o comm`` and ``/proc/PID/comm`` show it.
WORKER_NAME = "apetune-propose"


def proposal_pool(workers: int, warm: Iterable[str] = ()) -> ProcessPoolExecutor:
    """``workers`` spawned processes, nicer than this one (``NICENESS``), that exit when the
    process that made them is gone. With ``warm`` (strategy names), all started now, each
    importing those strategies' modules; else each on the first call that needs it.

    spawn, not fork: the server runs Zenoh's and the database's threads, which a forked
    child would inherit in whatever state they were in. A worker blocked on its call queue
    does not notice its parent dying (it holds both ends of that queue's pipe), so after a
    kill -9 of the server it would live on, holding a GP's memory; each one watches its
    parent instead.

    Started now, warm: a pool starts its workers on demand, and a worker's first ask imported
    the tuner and scikit-learn (2-3 CPU s at nice 10) while the campaigns' first refills were
    due, so agents waited over 1 s for jobs at a server's start (``docs/BENCHMARKS.md``)."""
    warm = tuple(warm)
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(os.getpid(), warm))
    if warm:
        for _ in range(workers):
            pool.submit(os.getpid)  # no worker is idle yet, so each call starts one
    return pool


def _start_worker(parent: int, warm: tuple[str, ...] = ()) -> None:
    """In each worker: lower its priority (``NICENESS``), exit once ``parent`` is gone, and
    import what an ask of the strategies ``warm`` needs."""
    os.nice(NICENESS)
    exit_with_parent(parent)
    name_process(WORKER_NAME)
    if warm:
        import tuner.campaign  # noqa: F401  (ask_from_rows and what it reads with)
        from tuner.strategies import strategy_class

        for name in warm:
            strategy_class(name)


def exit_with_parent(parent: int) -> None:
    """End this process (``os._exit(0)``) once ``parent`` is no longer its parent: orphaned,
    its results could not be delivered any more (checked every ``PARENT_CHECK_SECONDS``)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_SECONDS)
        os._exit(0)

    threading.Thread(target=watch, name="apetune-parent-watch", daemon=True).start()


def name_process(name: str) -> None:
    """Give this process the name ``top`` and ``ps -o comm`` show (Linux: ``prctl
    PR_SET_NAME``, at most 15 bytes): spawned children are otherwise all "python". Elsewhere,
    or if the call fails, nothing happens."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # 15: PR_SET_NAME
    except (OSError, AttributeError):
        pass
