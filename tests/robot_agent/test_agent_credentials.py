"""The reference agent's credential (``--credential-file`` / ``APETUNE_AGENT_TOKEN``) against a
real server that requires credentials, over loopback Zenoh; the token never reaches a log."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import SecretStr

from robot_agent.agent import Agent
from robot_agent.backends import TrivialBackend
from robot_agent.cli import read_credential
from service.dispatch import Dispatcher
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from tests.robot_agent.test_agent import REPO, Running, free_port, options, queue_trials
from tests.support import wait_for


@pytest.fixture
def strict(tmp_path: Path) -> Iterator[tuple[int, Engine, SqlStore]]:
    port = free_port()
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'strict.db'}",
                        zenoh_listen=[f"tcp/127.0.0.1:{port}"], agent_backoff_min_seconds=0.05,
                        require_agent_credentials=True, api_token="admin")
    store = SqlStore(settings.database_url)
    engine = Engine(store, settings)
    with Dispatcher(engine, settings):
        yield port, engine, store
    store.close()


def agent_process(port: int, name: str, *extra: str, env: dict[str, str] | None = None,
                  timeout: float | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "agent", "--robot", "trivial", "--name", name,
         "--connect", f"tcp/127.0.0.1:{port}", "--max-backoff", "0.2", "-v", *extra],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_the_agent_sends_its_credential_and_never_logs_it(
    strict: tuple[int, Engine, SqlStore], tmp_path: Path
) -> None:
    port, engine, store = strict
    cid = queue_trials(store, 2)
    _, token = engine.identity.issue("cred-1")
    path = tmp_path / "token"
    path.write_text(f"\n  {token}  \n")
    proc = agent_process(port, "cred-1", "--credential-file", str(path))
    try:
        assert wait_for(lambda: all(t.state == "completed" for t in store.list_trials(cid)),
                        timeout=60)
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    assert token not in out and token.split(".")[1] not in out
    assert "agent cred-1 stopped" in out and "recorded=4" in out  # -v: verbose logging


def test_the_token_from_the_environment_works(strict: tuple[int, Engine, SqlStore]) -> None:
    port, engine, store = strict
    cid = queue_trials(store, 1)
    _, token = engine.identity.issue("cred-env")
    proc = agent_process(port, "cred-env", env={"APETUNE_AGENT_TOKEN": token})
    try:
        assert wait_for(lambda: all(t.state == "completed" for t in store.list_trials(cid)),
                        timeout=60)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert token not in out


def test_an_agent_without_a_credential_exits_with_one_error_line(
    strict: tuple[int, Engine, SqlStore],
) -> None:
    port, _, store = strict
    proc = agent_process(port, "nocred")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 1
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "unauthorized" in errors[0], out
    assert "Traceback" not in out and store.list_agents() == []


def test_a_revoked_agent_stops(strict: tuple[int, Engine, SqlStore]) -> None:
    port, engine, store = strict
    row, token = engine.identity.issue("robot-1")
    run = Running(Agent(TrivialBackend(), options(port, credential=token)))
    try:
        assert wait_for(lambda: [a.name for a in store.list_agents()] == ["robot-1"])
        engine.identity.revoke("robot-1", row.id)
        run.thread.join(20)
        assert not run.thread.is_alive()
    finally:
        run.agent.stop()
    assert "unauthorized" in str(run.error) and token not in str(run.error)
    assert run.agent.stats.errors == {"unauthorized": 1}


def test_requiring_credentials_needs_an_admin_token() -> None:
    with pytest.raises(ValueError, match="APETUNE_API_TOKEN"):
        Settings(require_agent_credentials=True)


def test_options_hide_the_credential() -> None:
    opts = options(7447, credential="abc.secret-value")
    assert "secret-value" not in repr(opts)
    for bad in ("", "   ", "ключ", "a\nb"):
        with pytest.raises(ValueError, match="credential"):
            options(7447, credential=bad)


@pytest.mark.parametrize("content", [b"", b"\n\n", b"\xff\xfe binary", "ключ".encode(),
                                     b"x" * 300, b"two words"])
def test_a_bad_credential_file_is_refused_without_quoting_it(tmp_path: Path,
                                                             content: bytes) -> None:
    path = tmp_path / "token"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="is not a credential") as exc:
        read_credential(path, None)
    assert content.decode("utf-8", "replace").strip() not in str(exc.value) or not content.strip()


def test_credential_sources() -> None:
    assert read_credential(None, None) is None
    assert read_credential(None, SecretStr(" tok.en ")) == "tok.en"
    with pytest.raises(ValueError, match="cannot be read"):
        read_credential(Path("/nonexistent/token"), None)
    with pytest.raises(ValueError, match="APETUNE_AGENT_TOKEN"):
        read_credential(None, SecretStr(" "))


def test_the_cli_says_error_for_a_missing_credential_file(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "agent", "--robot", "trivial", "--connect",
         "tcp/127.0.0.1:9", "--credential-file", str(tmp_path / "missing")],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True, text=True,
        timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: --credential-file") and "Traceback" not in proc.stderr
