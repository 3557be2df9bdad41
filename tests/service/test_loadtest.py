"""The load harness's agent-pool entry point (``python -m service.loadtest --agent-pool``,
started by ``run_load``): a malformed command line is one ``error:``/usage message and a
non-zero exit, never a traceback or a pool that runs with a wrong execution time."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.loadtest import REPO


def pool(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "service.loadtest", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("seconds", ["x", "", "1s"])
def test_a_non_numeric_execution_time_is_an_error(seconds: str, tmp_path: Path) -> None:
    r = pool("--agent-pool", "tcp/127.0.0.1:1", str(tmp_path / "out.json"),
             str(tmp_path / "stop"), seconds, "agent-0")
    assert r.returncode != 0
    assert "error: EXECUTION_SECONDS must be a number" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out.json").exists()


@pytest.mark.parametrize("args", [[], ["--agent-pool"], ["--agent-pool", "e", "o", "s", "0"],
                                  ["--pool", "e", "o", "s", "0", "a"]])
def test_a_short_or_wrong_command_line_prints_the_usage(args: list[str]) -> None:
    r = pool(*args)
    assert r.returncode != 0
    assert r.stderr.startswith("usage: python -m service.loadtest --agent-pool")
    assert "Traceback" not in r.stderr
