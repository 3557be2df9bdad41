"""``apetune demo``: the whole product in one command, on one machine.

1. Two simulated robot agents start as subprocesses (``python -m robot_agent.cli``, sensor
   model DNR+C, with ground truth), before anything else so that no thread of this process is
   forked; on Linux they get SIGTERM if this process dies.
2. An embedded server (``service.server.EmbeddedServer``: HTTP + Zenoh + engine) starts on a
   SQLite database in ``./demo-data/`` (or ``--db``); the agents connect to it over Zenoh. The
   database and the agents' logs stay there, and the last line says so.
3. Two campaigns start at once through the REST API: one tuned by APE (no ground truth used),
   one by SSE (ground truth). When each finishes, its best θ is validated with M fresh
   executions on the agents (``POST /api/campaigns/{id}/validate``).
4. Progress shows as rich progress bars on stderr; the comparison page (live) is printed and,
   when a desktop browser is available, opened.
5. At the end the verdict and the path of the comparison, written as one self-contained HTML
   file (``demo-report.html``), go to stdout (``apetune demo > result.txt`` keeps them).
   Then the demo keeps serving until Ctrl-C if it opened a browser (or ``--serve``), printing
   the URL again, else it stops: in a terminal without a display it never waits for a key.

Shutdown always stops the agents (SIGTERM, then SIGKILL after 10 s) and the server (its Zenoh
session is closed: a process with an open session would not exit).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import webbrowser
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from service.paging import MAX_LIMIT

REPO_ROOT = Path(__file__).resolve().parents[1]


class DemoError(RuntimeError):
    """The demo cannot go on (agents did not connect, a campaign failed, a timeout)."""


@dataclass
class DemoOptions:
    """Sizes chosen so that the default demo finishes in about 1.5 minutes on 2 cores."""

    db_url: str | None = None
    #: the database (unless ``db_url``) and the agents' logs; kept after the demo
    data_dir: Path = Path("demo-data")
    budget: int = 24
    executions: int = 5
    parallel_trials: int = 2
    validate: int = 30
    model: str = "DNRC"
    strategy: str = "gp-bo"
    seed: int = 0
    agents: int = 2
    http: str = "127.0.0.1:0"
    out: Path = Path("demo-report.html")
    browser: bool | None = None  # None: open one if a desktop browser is available
    serve: bool | None = None  # None: keep serving iff a browser was opened
    timeout: float = 900.0
    margin: float = 0.10


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def desktop_browser_available() -> bool:
    """Whether ``webbrowser.open`` would show a page to a person (not a console browser)."""
    if sys.platform in ("darwin", "win32"):
        return True
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False  # only text browsers could open, and they would take over the terminal
    try:
        webbrowser.get()
    except webbrowser.Error:
        return False
    return True


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    import ctypes

    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class AgentProcesses:
    """``n`` agent subprocesses connecting to ``endpoint``; ``stop()`` ends them."""

    def __init__(self, n: int, endpoint: str, model: str, log_dir: Path) -> None:
        self.procs: list[tuple[str, subprocess.Popen[bytes], Path]] = []
        env = {
            **os.environ,
            # Idle agents look for work every half second, so a new validation starts at once.
            "APETUNE_AGENT_BACKOFF_MIN_SECONDS": "0.1",
            "APETUNE_AGENT_BACKOFF_MAX_SECONDS": "0.5",
            "PYTHONPATH": os.pathsep.join(
                p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH", "")) if p
            ),
        }
        preexec = _die_with_parent if sys.platform.startswith("linux") else None
        for i in range(1, n + 1):
            name = f"demo-agent-{i}"
            log = log_dir / f"{name}.log"
            with log.open("wb") as out:
                popen = subprocess.Popen(
                    [sys.executable, "-m", "robot_agent.cli", "--connect", endpoint,
                     "--robot", "sim", "--model", model, "--name", name, "--ground-truth"],
                    env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                    preexec_fn=preexec,  # safe: no thread exists yet (module docstring)
                )
            self.procs.append((name, popen, log))

    def check(self) -> None:
        for name, popen, log in self.procs:
            if popen.poll() is not None:
                tail = log.read_text(errors="replace").strip().splitlines()[-5:]
                raise DemoError(f"agent {name} exited with status {popen.returncode}:\n"
                                + "\n".join(tail))

    def stop(self, grace: float = 10.0) -> None:
        for _, popen, _ in self.procs:
            if popen.poll() is None:
                popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        for _, popen, _ in self.procs:
            try:
                popen.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                popen.kill()
                popen.wait(5)


class Api:
    """The demo's REST client (with the API token when the environment sets one)."""

    def __init__(self, base: str, token: str | None) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=base, headers=headers, timeout=30.0)

    def get(self, path: str, **params: Any) -> Any:
        return self._answer("GET", path, self._send(self.http.get, path, params=params or None))

    def post(self, path: str, body: dict[str, Any]) -> Any:
        return self._answer("POST", path, self._send(self.http.post, path, json=body))

    @staticmethod
    def _send(method: Callable[..., httpx.Response], path: str, **kw: Any) -> httpx.Response:
        try:
            return method(path, **kw)
        except httpx.HTTPError as exc:
            raise DemoError(f"the embedded server did not answer {path}: {exc}") from None

    @staticmethod
    def _answer(verb: str, path: str, r: httpx.Response) -> Any:
        if r.status_code >= 400:
            raise DemoError(f"{verb} {path} failed ({r.status_code}): {r.text[:500]}")
        return r.json()

    def close(self) -> None:
        self.http.close()


@contextlib.contextmanager
def _interrupts() -> Iterator[threading.Event]:
    """SIGINT/SIGTERM set an event (the demo then stops cleanly) instead of raising anywhere."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, _frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt  # a second Ctrl-C: stop waiting at once
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_demo(options: DemoOptions, console: Console | None = None,
             out: Console | None = None) -> dict[str, Any]:
    """Run the demo (module docstring); returns the comparison data. Raises DemoError.

    ``console`` gets the progress (stderr), ``out`` the results (stdout)."""
    from service.server import EmbeddedServer, build_settings, parse_http

    console = console or Console(stderr=True)
    out = out or Console()
    started = time.monotonic()
    data_dir = options.data_dir
    try:
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemoError(f"cannot create the demo's folder {data_dir}: {exc.strerror}") from None
    db_url = options.db_url or f"sqlite:///{(data_dir / 'demo.db').resolve()}"
    host, port = parse_http(options.http, allow_any=True)
    port = port or free_port(host)
    zenoh_port = free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    settings = build_settings(
        db_url=db_url, zenoh_listen=[endpoint], zenoh_connect=[], http=(host, port),
        zenoh_mode="router", engine_tick_seconds=0.2, lease_seconds=30.0,
    )
    token = settings.api_token.get_secret_value() if settings.api_token else None

    console.print(f"[bold]APE Tuner demo[/]: two campaigns on sim/{options.model} at once, one "
                  "tuned by APE (approximate posterior error, no ground truth), one by SSE "
                  "(ground truth); then each best θ is validated with ground truth.")
    console.print(f"database {db_url}; agent logs in {data_dir}/")
    agents = AgentProcesses(options.agents, endpoint, options.model, data_dir)
    server = EmbeddedServer(settings)
    api: Api | None = None
    try:
        with _interrupts() as stop:
            server.start()
            api = Api(server.url, token)
            result = _run(options, console, out, server, agents, api, stop, started)
            if result is None:
                console.print("[yellow]interrupted[/]: stopping")
                raise KeyboardInterrupt
            if _keep_serving(options, result):
                out.print(f"comparison page: {result['compare_url']} (served until Ctrl-C)")
                while not stop.wait(0.5):
                    pass
            return result
    finally:
        if api is not None:
            api.close()
        agents.stop()
        server.stop()
        console.print(f"stopped the agents and the server ({time.monotonic() - started:.0f} s "
                      "in all)")
        kept = "database and agent logs" if options.db_url is None else "agent logs"
        out.print(f"{kept} kept in {data_dir}/ (database {db_url}); see the campaigns again "
                  f"with: apetune server --db {db_url}")


def _keep_serving(options: DemoOptions, result: dict[str, Any]) -> bool:
    if options.serve is not None:
        return options.serve
    return bool(result.get("browser_opened"))


def _run(
    options: DemoOptions,
    console: Console,
    out: Console,
    server: Any,
    agents: AgentProcesses,
    api: Api,
    stop: threading.Event,
    started: float,
) -> dict[str, Any] | None:
    from service import report

    def wait(predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while not stop.is_set():
            agents.check()
            value = predicate()
            if value:
                return value
            if time.monotonic() > deadline:
                raise DemoError(f"timed out after {timeout:.0f} s waiting for {what}")
            stop.wait(0.25)
        return None

    def agents_online() -> bool:
        online = [a for a in api.get("/api/agents", limit=MAX_LIMIT)
                  if a["online"] and a["has_ground_truth"]
                  and a["name"].startswith("demo-agent-")]
        return len(online) >= options.agents

    if wait(agents_online, 120, f"{options.agents} agents to connect") is None:
        return None
    spec = {
        "system": "sim", "model": options.model, "strategy": options.strategy,
        "budget": options.budget, "executions_per_trial": options.executions,
        "parallel_trials": options.parallel_trials,
    }
    ape = api.post("/api/campaigns", {**spec, "name": "demo: tuned by APE", "objective": "ape",
                                      "seed": options.seed})
    sse = api.post("/api/campaigns", {**spec, "name": "demo: tuned by SSE", "objective": "sse",
                                      "seed": options.seed + 1})
    ids = {"ape": ape["id"], "sse": sse["id"]}
    compare_url = f"{server.url}/compare?a={ids['ape']}&b={ids['sse']}"
    console.print(f"campaigns #{ids['ape']} (APE) and #{ids['sse']} (SSE) started; watch them "
                  f"live at\n  [bold]{compare_url}[/]")
    want_browser = options.browser if options.browser is not None else (
        desktop_browser_available())
    opened = bool(want_browser) and webbrowser.open(compare_url)

    columns = (TextColumn("[bold]{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("{task.fields[note]}"))
    validated: dict[str, bool] = {}
    with Progress(*columns, console=console, transient=False) as bars:
        tune = {k: bars.add_task(f"tune by {k.upper()} #{i}", total=options.budget, note="")
                for k, i in ids.items()}
        # Not started: their clocks run from the validation request, not from the start.
        check = {k: bars.add_task(f"validate {k.upper()} best", total=options.validate,
                                  note="waits for its campaign", start=False) for k in ids}
        deadline = time.monotonic() + options.timeout
        while not stop.is_set():
            agents.check()
            done = 0
            for k, cid in ids.items():
                c = api.get(f"/api/campaigns/{cid}")
                p = c["progress"]
                best = c["best"]
                note = c["status"] if best is None else (
                    f"best {k.upper()} {best['value']:.4g} {report.unit(k)}")
                bars.update(tune[k], completed=p["trials_completed"], note=note)
                if c["status"] in ("failed", "cancelled"):
                    raise DemoError(f"campaign {cid} {c['status']}: {c.get('error') or ''}")
                if c["status"] == "completed" and not validated.get(k):
                    api.post(f"/api/campaigns/{cid}/validate", {"executions": options.validate})
                    validated[k] = True
                    bars.start_task(check[k])
                if validated.get(k):
                    v = api.get(f"/api/campaigns/{cid}/validation")
                    mean = v["sse_mean"]
                    bars.update(check[k], completed=v["executions_recorded"],
                                note=v["status"] if mean is None else (
                                    f"SSE {mean:.4g} {report.UNITS['sse']}"))
                    done += v["status"] == "completed"
            if done == len(ids):
                break
            if time.monotonic() > deadline:
                raise DemoError(f"the demo did not finish within {options.timeout:.0f} s")
            stop.wait(0.5)
    if stop.is_set():
        return None

    data = api.get("/api/compare", a=ids["ape"], b=ids["sse"], margin=options.margin)
    path = options.out
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(report.render("compare.html", data, standalone=True))
    v = data["verdict"]
    elapsed = time.monotonic() - started
    out.print(f"\n[bold]Verdict: {v['headline']}[/]\n{v['detail']}")
    out.print(data["display"]["verdict.scope"])
    out.print(f"\nTrials used: APE {data['display']['a.progress.trials']}, SSE "
              f"{data['display']['b.progress.trials']}; validation {options.validate} "
              f"executions each; {elapsed:.0f} s.")
    out.print(f"report written to [bold]{path}[/] (self-contained HTML)")
    data["browser_opened"] = opened
    data["compare_url"] = compare_url
    data["seconds"] = elapsed
    return data
