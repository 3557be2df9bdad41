"""Helpers the test packages share (one copy each): robots that drive the engine directly,
execution results as an agent sends them, and polling."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import event

from robot_agent.contract.messages import Capabilities, ExecutionResult, JobRequest, Metrics
from service.demo import free_port  # noqa: F401  (one copy, re-exported for the tests)


@dataclass(frozen=True)
class Robot:
    """An agent as a test drives the engine without Zenoh: a name and what it can run.

    A system without listed contexts runs every context (``"*"``), as the CLI's agents do.
    """

    name: str
    systems: list[str]
    contexts: dict[str, list[str]] = field(default_factory=dict)
    has_ground_truth: bool = False

    @property
    def capabilities(self) -> Capabilities:
        contexts = {s: list(self.contexts.get(s) or self.contexts.get(s.lower()) or ["*"])
                    for s in self.systems}
        return Capabilities(systems=self.systems, contexts=contexts,
                            has_ground_truth=self.has_ground_truth)

    @property
    def request(self) -> JobRequest:
        """The job request this robot sends."""
        return JobRequest(agent=self.name, capabilities=self.capabilities)


def execution_result(
    job_id: str, trial_id: Any, index: int, metrics: Mapping[str, Any], agent: str
) -> ExecutionResult:
    """The execution result an agent reports (now as both timestamps)."""
    now = datetime.now(UTC)
    return ExecutionResult(
        job_id=job_id, trial_id=str(trial_id), index=index, agent=agent,
        metrics=Metrics.from_values(metrics), started_at=now, finished_at=now,
    )


def wait_for(predicate: Callable[[], Any], timeout: float = 15.0, step: float = 0.05) -> bool:
    """Poll ``predicate`` until it is truthy or ``timeout`` seconds pass; its last verdict."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())


def seen(robot: Robot) -> tuple[str, Capabilities]:
    """``Engine.agent_seen``'s arguments for ``robot``: its name and capabilities."""
    return robot.name, robot.capabilities


@contextmanager
def sql_statements(store: Any) -> Iterator[list[str]]:
    """The SQL statements ``store`` (a ``SqlStore``) sends while the block runs, on both of its
    engines (for "statements do not grow" tests, not timings)."""
    seen: list[str] = []

    def count(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        seen.append(statement)

    engines = {id(e): e for e in (store.db.engine, store.db._write_engine)}.values()
    for e in engines:
        event.listen(e, "before_cursor_execute", count)
    try:
        yield seen
    finally:
        for e in engines:
            event.remove(e, "before_cursor_execute", count)


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs: a zombie (exited, not yet reaped) counts as gone; /proc
    tells the state (after the last ')', since the command name may hold spaces)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"
