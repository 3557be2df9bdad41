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
from concurrent.futures import ProcessPoolExecutor

#: How often a worker checks that its server is still there (s).
PARENT_CHECK_SECONDS = 1.0
#: How much nicer than its server a worker runs: a fit is background work, and a pull or a
#: report waiting for the CPU behind it (or behind a worker's start, importing scikit-learn for
#: 2-3 CPU s) holds up an agent that has a job to run.
NICENESS = 10


def proposal_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes, nicer than this one (``NICENESS``), that exit when the
    process that made them is gone.

    spawn, not fork: the server runs Zenoh's and the database's threads, which a forked
    child would inherit in whatever state they were in. A worker blocked on its call queue
    does not notice its parent dying (it holds both ends of that queue's pipe), so after a
    kill -9 of the server it would live on, holding a GP's memory; each one watches its
    parent instead."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(os.getpid(),))


def _start_worker(parent: int) -> None:
    """In each worker: lower its priority (``NICENESS``), and exit once ``parent`` is gone."""
    os.nice(NICENESS)
    exit_with_parent(parent)


def exit_with_parent(parent: int) -> None:
    """End this process (``os._exit(0)``) once ``parent`` is no longer its parent: orphaned,
    its results could not be delivered any more (checked every ``PARENT_CHECK_SECONDS``)."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_SECONDS)
        os._exit(0)

    threading.Thread(target=watch, name="apetune-parent-watch", daemon=True).start()
