"""The wire protocol stays version 1: the agent of the last release before the contract moved
(commit ``V1_COMMIT``: ``service/protocol.py``, ``robot_agent/``) runs, unchanged, against
today's server and completes a campaign.

The old agent is taken from git history into a temporary folder and run in a subprocess with
only that folder on its path (its trivial backend needs nothing else of the project).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tarfile
from io import BytesIO
from pathlib import Path

import pytest

from service.engine import Engine
from service.settings import Settings
from service.storage import NewCampaign, SqlStore
from tests.support import wait_for

ROOT = Path(__file__).resolve().parents[2]
#: The last commit whose agent spoke version 1 through ``service.protocol``.
V1_COMMIT = "be91141"
V1_FILES = ("robot_agent", "service/__init__.py", "service/protocol.py", "service/dispatch.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _old_agent(into: Path) -> Path:
    try:
        blob = subprocess.run(["git", "archive", "--format=tar", V1_COMMIT, *V1_FILES],
                              cwd=ROOT, capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"git history with {V1_COMMIT} is not available here: {exc}")
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    return into


@pytest.mark.slow
def test_a_version_1_agent_of_the_previous_release_completes_a_campaign(tmp_path) -> None:
    from service.dispatch import Dispatcher

    old = _old_agent(tmp_path / "v1")
    port = _free_port()
    settings = Settings(database_url=f"sqlite:///{tmp_path / 's.db'}",
                        zenoh_listen=[f"tcp/127.0.0.1:{port}"], agent_backoff_min_seconds=0.05,
                        engine_tick_seconds=0.05)
    store = SqlStore(settings.database_url)
    engine = Engine(store, settings)
    cid = store.create_campaign(NewCampaign(
        name="v1", system="sim", context="DN", objective="ape", strategy="random", budget=3,
        executions_per_trial=2, parallel_trials=1, seed=4)).id
    code = (
        "import sys; sys.path.insert(0, sys.argv[1])\n"
        "from robot_agent.agent import Agent, AgentOptions, run_agent\n"
        "from robot_agent.backends import TrivialBackend\n"
        "import service.protocol  # the old contract, as the old agent imports it\n"
        "assert service.protocol.__file__.startswith(sys.argv[1]), service.protocol.__file__\n"
        "run_agent(TrivialBackend(), AgentOptions(name='v1-agent', connect=[sys.argv[2]],"
        " backoff_min=0.05, backoff_max=0.2))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    engine.start()
    with Dispatcher(engine, settings):
        proc = subprocess.Popen([sys.executable, "-c", code, str(old), f"tcp/127.0.0.1:{port}"],
                                cwd=old, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            done = wait_for(lambda: store.get_campaign(cid).status == "completed", timeout=60)
        finally:
            proc.terminate()
            output = proc.communicate(timeout=30)[0]
    engine.stop()
    trials = store.list_trials(cid)
    store.close()
    assert done, output[-2000:]
    assert len(trials) == 3 and all(t.executions_recorded == 2 for t in trials)
    assert all(t.metrics["ape"] is not None for t in trials)


def test_a_version_1_agent_takes_a_conflict_ack_as_final(tmp_path) -> None:
    """The conflict signal is an optional field on a ``duplicate`` ack: the version-1 decoder
    (which knows only ``recorded`` and ``duplicate``) accepts it, so an old agent is done with
    the result instead of retrying it forever."""
    from robot_agent.contract import messages as wire

    old = _old_agent(tmp_path / "v1")
    ack = wire.ResultAck(job_id="j1", trial_id="7", index=2, status="duplicate", conflict=True)
    code = (
        "import sys; sys.path.insert(0, sys.argv[1])\n"
        "import service.protocol as p\n"
        "assert p.__file__.startswith(sys.argv[1]), p.__file__\n"
        "a = p.decode_result_ack(sys.argv[2].encode())\n"
        "print(a.status, a.index)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code, str(old), wire.encode(ack).decode()],
                         cwd=old, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["duplicate", "2"]
    # A third status would not have been: the old decoder refuses it.
    bad = wire.encode(ack).decode().replace('"duplicate"', '"conflict"')
    out = subprocess.run([sys.executable, "-c", code, str(old), bad], cwd=old, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "ProtocolError" in out.stderr
