"""Group commit of the dispatcher's pulls and reports: several requests, one transaction.

Each pull (``Engine.pull_job``) and report (``Engine.report_execution``) is a short write
transaction whose fixed cost (BEGIN, COMMIT, on PostgreSQL a WAL flush of ~7 ms here; on SQLite
the process-wide write lock) is larger than its statements'. :class:`GroupCommit` runs the
requests that are waiting at the same moment in one ``Store.batch()``:

* a worker thread hands its call to :meth:`GroupCommit.run` and blocks;
* if fewer than ``batches`` batches are being committed, that thread becomes a *leader*: it
  takes every waiting call (at most ``max_batch``, its own among them), runs them one after the
  other inside one ``batch()``, commits, and only then hands each caller its result. A call
  that raises having only read (a refused report) leaves the others intact; one that raises
  after it wrote aborts the batch (there are no savepoints), as in the next point. Calls that
  arrive meanwhile wait for the next batch, whose leader is one of them. Under light load every
  batch holds one call (no added latency); under load a batch holds what queued during the
  previous commit. SQLite has one writer at a time, so one batch at a time there; on PostgreSQL
  a few batches overlap, so that a call waiting for a row lock (or a WAL flush) does not hold
  up every other agent.
* if the batch cannot commit (``Store.batch`` raised: a statement failed, a call raised after
  it wrote, the connection dropped), nothing of it was acknowledged; every call of it runs
  again on its own, outside any batch, and its caller gets that result (reports are idempotent;
  a pull leases again, and the lost lease, if it was committed after all, is superseded by the
  agent's next pull).

So an acknowledgement is still sent only after the commit that stored it (a ``kill -9`` at any
point loses nothing acknowledged), and the database sees the same statements as without
batching, minus the BEGIN/COMMIT of all but one call per batch.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

MAX_BATCH = 32
"""Calls per transaction at most (a long batch holds its row locks and the SQLite write slot
for longer, and a failed one is run again call by call)."""


@dataclass(eq=False)
class _Call:
    fn: Callable[[], Any]
    taken: bool = False  # by a leader, for its batch
    done: bool = False
    value: Any = None
    error: BaseException | None = None
    ready: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        try:
            self.value, self.error = self.fn(), None
        except Exception as exc:  # the caller's error, delivered to the caller
            self.value, self.error = None, exc


@dataclass
class GroupStats:
    """Counters for logs and tests (approximate while serving)."""

    batches: int = 0
    calls: int = 0
    largest: int = 0
    aborted: int = 0


class GroupCommit:
    """Run callables in shared transactions of ``batch()`` (module docstring).

    ``batch`` returns a context manager like ``Store.batch()``; ``batches`` is how many may
    commit at once. ``max_batch`` 1 turns grouping off (each call still runs through
    ``batch()``, alone).
    """

    def __init__(
        self,
        batch: Callable[[], AbstractContextManager[Any]],
        *,
        max_batch: int = MAX_BATCH,
        batches: int = 1,
    ) -> None:
        self._batch = batch
        self._max = max(1, int(max_batch))
        self._lock = threading.Lock()
        self._waiting: list[_Call] = []
        self._batches = max(1, int(batches))
        self._leaders = 0
        self.stats = GroupStats()

    def run(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` inside a group commit: its return value (or exception) once committed."""
        call = _Call(fn)
        with self._lock:
            self._waiting.append(call)
        while True:
            with self._lock:
                if call.done:
                    break
                free = self._batches - self._leaders
                lead = not call.taken and free > 0
                if lead:
                    calls = self._take(call, free)
                    self._leaders += 1
            if not lead:
                # Batches are committing; ours is in a next one (or in one of these, if its
                # leader took it). Woken when a leader finishes.
                call.ready.wait()
                call.ready.clear()
                continue
            try:
                self._commit(calls)
            finally:
                with self._lock:
                    self._leaders -= 1
                    # Every caller re-checks: done ones return, one of the others leads next.
                    for c in (*calls, *self._waiting):
                        c.ready.set()
        if call.error is not None:
            raise call.error
        return call.value

    def _take(self, own: _Call, free: int) -> list[_Call]:
        """A new leader's batch (under the lock): its own call and the oldest others, an even
        share of the waiting calls among the ``free`` batch slots; the rest are woken to lead
        in the other free slots."""
        n = min(self._max, -(-len(self._waiting) // free))
        calls = [own, *[c for c in self._waiting if c is not own][: n - 1]]
        taken = set(map(id, calls))
        self._waiting = [c for c in self._waiting if id(c) not in taken]
        for c in calls:
            c.taken = True
        if free > 1:
            for c in self._waiting:
                c.ready.set()
        return calls

    def _commit(self, calls: list[_Call]) -> None:
        try:
            with self._batch():
                for c in calls:
                    c.run()
        except Exception as exc:
            # Rolled back as a whole: nothing of it was acknowledged. Run each call alone.
            self.stats.aborted += 1
            log.info("group commit of %d call(s) rolled back (%s: %s); running them one by one",
                     len(calls), type(exc).__name__, exc)
            for c in calls:
                c.run()
        self.stats.batches += 1
        self.stats.calls += len(calls)
        self.stats.largest = max(self.stats.largest, len(calls))
        for c in calls:
            c.done = True
