"""The engine's worker in a process of its own, beside the process that serves agents and REST.

In one process, every pull and report shares one GIL with the engine's per-trial work (expiring
leases, counting and completing campaigns, reading a campaign's trials and storing the next
ones): 40-45 % of the server's CPU under 50 trivial agents, so the requests queued behind it.
:class:`EngineProcess` runs that worker (``Engine.start`` in thread mode: its tick, its
proposal threads and its proposal worker processes) in a spawned child on the same database, so
the server's process keeps a core for the requests.

The two processes share nothing but the database, which already serves several servers at once
(``Store`` is safe across processes: ``add_trials(expect_last_seq=...)``, SQLite's write slot
taken under ``WriteLock`` and ``BEGIN IMMEDIATE``, row locks on PostgreSQL). What crosses the
process boundary is deliberately lock-free, since either side may be killed at any instant:

* a **wake pipe**: the server's engine writes a byte after every recorded report, a new
  campaign and a validation (``Engine.wake``; non-blocking: a full pipe already holds a
  wake-up), so refills start as soon as in one process, not at the next tick. Its end of file
  is the **stop**: the server closes its end (``stop``), or dies, and the child stops. (A
  ``multiprocessing.Event`` is not used: its ``set`` waits for every sleeper to wake, so a
  child killed in ``wait`` would hang the server's next report forever.)
* a **ready** byte in shared memory, which the child sets once its engine runs
  (``running``, ``/api/health``'s ``worker``).

The child exits when the server's process is gone (a ``kill -9`` included: the pipe's end of
file, and a watch of its parent id as a backstop), and its proposal workers with it. If the
child dies while the server runs (killed, out of memory), a watch thread in the server starts
a new one: the engine is stateless between steps, so nothing is lost, and refills resume from
the database as it is.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import select
import signal
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from service.proposal_processes import exit_with_parent, name_process

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

    from service.settings import Settings
    from tuner.registry import SystemSpec

log = logging.getLogger("apetune.engine")

#: The engine process's name, as ``top``, ``ps -o comm`` and ``/proc/PID/comm`` show it.
PROCESS_NAME = "apetune-engine"
#: How often the server checks that its engine process is alive (s).
WATCH_SECONDS = 1.0


class EngineProcess:
    """The engine's worker (module docstring) for ``settings`` in a spawned process.

    ``systems``: the declared systems (``--systems FILE``) the server registered, which the
    child registers too (the built-in ones it has already)."""

    def __init__(self, settings: Settings, systems: Sequence[SystemSpec] = ()) -> None:
        # The child runs the engine on threads: one engine process, not a chain of them.
        self._settings = settings.model_copy(update={"engine_process": False})
        self._systems = list(systems)
        self._ctx = multiprocessing.get_context("spawn")
        self._ready = self._ctx.RawValue("b", 0)  # no lock: a killed child cannot hold one
        self._process: Any = None
        self._wake_fd: int | None = None  # the server's end of the current child's wake pipe
        # Guards _wake_fd: a write racing a close could otherwise land on whatever file
        # reused the descriptor's number (the database's, say).
        self._fd_lock = threading.Lock()
        self._lock = threading.Lock()
        self._watch: threading.Thread | None = None
        self._stopping = threading.Event()
        #: how many engine processes were started (1 + restarts), for logs and tests
        self.starts = 0

    @property
    def pid(self) -> int | None:
        p = self._process
        return None if p is None else p.pid

    @property
    def running(self) -> bool:
        """Whether the engine process is alive and its engine started."""
        p = self._process
        return p is not None and p.is_alive() and bool(self._ready.value)

    def start(self) -> None:
        """Start the engine process and the thread that restarts it if it dies (idempotent)."""
        with self._lock:
            if self._watch is not None and self._watch.is_alive():
                return
            self._stopping.clear()
            self._spawn()
            self._watch = threading.Thread(target=self._keep_alive, name="apetune-engine-watch",
                                           daemon=True)
            self._watch.start()

    def _spawn(self) -> None:
        """A new child with a new wake pipe (under ``_lock``)."""
        reader, writer = self._ctx.Pipe(duplex=False)
        self._ready.value = 0
        self._process = self._ctx.Process(
            target=serve, name="apetune-engine",
            args=(self._settings, self._systems, logging.getLogger().getEffectiveLevel(),
                  reader, self._ready, os.getpid()),
        )
        self._process.start()
        reader.close()  # the child has its copy; the pipe's EOF must follow the server's end
        # Only the raw descriptor is kept: os.write of one byte is atomic and never blocks.
        fd = os.dup(writer.fileno())
        writer.close()
        os.set_blocking(fd, False)
        self._close_wake(fd)
        self.starts += 1

    def _close_wake(self, new: int | None = None) -> None:
        """Close the current wake descriptor (the old child's end of file), keep ``new``."""
        with self._fd_lock:
            fd, self._wake_fd = self._wake_fd, new
            if fd is not None:
                os.close(fd)

    def _keep_alive(self) -> None:
        while not self._stopping.wait(WATCH_SECONDS):
            p = self._process
            if p is None or p.is_alive():
                continue
            with self._lock:
                if self._stopping.is_set():
                    return
                log.error("the engine process (pid %s) ended with exit code %s; starting a new "
                          "one", p.pid, p.exitcode)
                self._spawn()

    def wake(self) -> None:
        """Make the engine process step now (after a report, a new campaign, a validation)."""
        with self._fd_lock:
            if self._wake_fd is None:
                return
            # BlockingIOError: the pipe is full of wake-ups the child has yet to read, so it
            # will step anyway; EPIPE: the child is gone, and the watch starts a new one.
            with contextlib.suppress(OSError):
                os.write(self._wake_fd, b"w")

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the engine process: a step or an ask in progress finishes (up to ``timeout``
        s), then it is terminated."""
        self._stopping.set()
        watch, self._watch = self._watch, None
        if watch is not None:
            watch.join(WATCH_SECONDS + 1)
        with self._lock:
            p, self._process = self._process, None
            self._close_wake()  # the child's end of file: its stop
        if p is None:
            return
        p.join(timeout)
        if p.is_alive():
            log.warning("engine process did not stop within %.1f s; terminating it", timeout)
            p.terminate()
            p.join(5)


def serve(settings: Settings, systems: Sequence[SystemSpec], level: int, wake: Connection,
          ready: Any, parent: int) -> None:
    """The engine process's main: an :class:`~service.engine.Engine` on its own store, woken
    by each byte on ``wake`` until its end of file (the server stopped or is gone)."""
    # Ctrl-C reaches the whole process group; the server stops this process itself.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent(parent)
    name_process(PROCESS_NAME)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    from service.engine import Engine
    from service.storage import SqlStore
    from tuner.registry import SYSTEMS

    for spec in systems:
        SYSTEMS.register(spec, replace=True)
    store = SqlStore(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    engine = Engine(store, settings, warm_proposals=True)
    engine.start()
    ready.value = 1
    log.info("engine process %d started", os.getpid())
    fd = wake.fileno()
    try:
        while True:
            readable, _, _ = select.select([fd], [], [], settings.engine_tick_seconds)
            if not readable:
                continue  # the engine's own tick runs meanwhile
            # Read before the step it triggers reads the store: a report recorded after this
            # line writes again, so no wake-up is lost.
            if not os.read(fd, 65536):
                return  # end of file: the server closed its end, or died
            engine.wake()
    finally:
        engine.stop()
        store.close()
