"""``apetune demo``: the whole product in one command, on one machine.

1. Two simulated robot agents start as subprocesses (``python -m robot_agent.cli``, sensor
   model DNR+C, with ground truth), before anything else so that no thread of this process is
   forked; on Linux they get SIGTERM if this process dies.
2. An embedded server (``service.server.EmbeddedServer``: HTTP + Zenoh + engine) starts on a
   SQLite database in ``./demo-data/`` (or ``--db``); the agents connect to it over Zenoh. The
   database and the agents' logs stay there, and the last line says so.
3. Campaigns start at once through the REST API, ``replicates`` (default 3) per side: tuned by APE
   (no ground truth used) and by SSE (ground truth), each with its own seed. When each
   finishes, its best θ is validated with M fresh executions on the agents
   (``POST /api/campaigns/{id}/validate``). The verdict rests on all of them
   (``service.report.replicate_verdict``: the spread between one side's campaigns is tuning
   luck, a validation's standard error is validation noise); the comparison file shows it
   above the first pair, whose own verdict rests on one run per side.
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
    """Sizes: 3 campaigns per side of 24 trials × 5 executions and 30 validation executions
    each, 900 executions in all: 103-113 s on 2 quiet cores, the same verdict in 10 runs of 10
    (benchmarks/bench_demo.py, docs/BENCHMARKS.md); one pair per side took 53 s."""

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
    #: campaigns per side (APE seeds seed, seed + 2, ...; SSE seed + 1, seed + 3, ...): the
    #: verdict rests on all of them (``report.replicate_verdict``); 1: one campaign per side,
    #: whose verdict flips with the seed (tuning luck is ~15x the validation noise here)
    replicates: int = 3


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

    console.print(f"[bold]APE Tuner demo[/]: {2 * options.replicates} campaigns on "
                  f"sim/{options.model} at once, {options.replicates} tuned by APE (approximate "
                  f"posterior error, no ground truth), {options.replicates} by SSE (ground "
                  "truth); then each best θ is validated with ground truth.")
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
    k = options.replicates
    # runs[side][i]: the i-th campaign of a side; APE seeds are even offsets, SSE odd ones, so
    # replicate 1 is the single-pair demo of before.
    runs: dict[str, list[int]] = {"ape": [], "sse": []}
    for i in range(k):
        for side, offset in (("ape", 0), ("sse", 1)):
            tag = f" ({i + 1}/{k})" if k > 1 else ""
            c = api.post("/api/campaigns", {**spec, "name": f"demo: tuned by {side.upper()}{tag}",
                                            "objective": side,
                                            "seed": options.seed + 2 * i + offset})
            runs[side].append(c["id"])
    ids = {side: r[0] for side, r in runs.items()}
    compare_url = f"{server.url}/compare?a={ids['ape']}&b={ids['sse']}"
    console.print(f"campaigns {', '.join(f'#{i}' for i in runs['ape'])} (APE) and "
                  f"{', '.join(f'#{i}' for i in runs['sse'])} (SSE) started; watch the first "
                  f"pair live at\n  [bold]{compare_url}[/]")
    want_browser = options.browser if options.browser is not None else (
        desktop_browser_available())
    opened = bool(want_browser) and webbrowser.open(compare_url)

    columns = (TextColumn("[bold]{task.description:<22}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TextColumn("{task.fields[note]}"))
    validated: dict[int, bool] = {}
    sse: dict[int, list[float]] = {}
    with Progress(*columns, console=console, transient=False) as bars:
        tune = {side: bars.add_task(f"tune by {side.upper()} ×{k}", total=options.budget * k,
                                    note="") for side in runs}
        # Not started: their clocks run from the first validation request, not from the start.
        check = {side: bars.add_task(f"validate {side.upper()} best ×{k}",
                                     total=options.validate * k, note="waits for its campaigns",
                                     start=False) for side in runs}
        deadline = time.monotonic() + options.timeout
        while not stop.is_set():
            agents.check()
            for side, cids in runs.items():
                trials, vexec, vdone, bests = 0, 0, 0, []
                for cid in cids:
                    c = api.get(f"/api/campaigns/{cid}")
                    trials += c["progress"]["trials_completed"]
                    if c["best"] is not None:
                        bests.append(c["best"]["value"])
                    if c["status"] in ("failed", "cancelled"):
                        raise DemoError(f"campaign {cid} {c['status']}: {c.get('error') or ''}")
                    if c["status"] == "completed" and not validated.get(cid):
                        api.post(f"/api/campaigns/{cid}/validate",
                                 {"executions": options.validate})
                        validated[cid] = True
                        bars.start_task(check[side])
                    if validated.get(cid):
                        v = api.get(f"/api/campaigns/{cid}/validation")
                        vexec += v["executions_recorded"]
                        if v["status"] == "completed":
                            vdone += 1
                            sse[cid] = [x for x in v["sse"] if x is not None]
                bars.update(tune[side], completed=trials, note="" if not bests else (
                    f"best {side.upper()} {min(bests):.4g} {report.unit(side)}"))
                means = [float(sum(sse[c]) / len(sse[c])) for c in cids if sse.get(c)]
                bars.update(check[side], completed=vexec, note=f"{vdone}/{k} done" + (
                    f", SSE {min(means):.4g}..{max(means):.4g} {report.UNITS['sse']}"
                    if means else ""))
            if len(sse) == 2 * k:
                break
            if time.monotonic() > deadline:
                raise DemoError(f"the demo did not finish within {options.timeout:.0f} s")
            stop.wait(0.5)
    if stop.is_set():
        return None

    data = api.get("/api/compare", a=ids["ape"], b=ids["sse"], margin=options.margin)
    if k > 1:
        add_replicates(data, [sse[c] for c in runs["ape"]], [sse[c] for c in runs["sse"]],
                       runs, options.margin)
    path = options.out
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(report.render("compare.html", data, standalone=True))
    v = data["replicates"] if k > 1 else data["verdict"]
    elapsed = time.monotonic() - started
    out.print(f"\n[bold]Verdict: {v['headline']}[/]\n{v['detail']}")
    out.print(data["display"]["replicates.scope" if k > 1 else "verdict.scope"])
    out.print(f"\nTrials used by each of the {k} campaign(s) per side: {options.budget} × "
              f"{options.executions} executions; validation {options.validate} executions "
              f"each; {elapsed:.0f} s.")
    out.print(f"report written to [bold]{path}[/] (self-contained HTML)")
    data["campaigns"] = runs
    data["browser_opened"] = opened
    data["compare_url"] = compare_url
    data["seconds"] = elapsed
    return data


def add_replicates(data: dict[str, Any], ape: list[list[float]], sse: list[list[float]],
                   runs: dict[str, list[int]], margin: float) -> None:
    """Put the verdict of all replicate campaigns into a comparison's data (``/api/compare``
    of the first pair), for its page and the demo's output; the first pair's own verdict
    stays, labelled as one pairing."""
    from service import report

    r = report.replicate_verdict(ape, sse, margin=margin, label_a="APE-tuned",
                                 label_b="SSE-tuned")
    data["replicates"] = {
        "outcome": r.outcome, "headline": r.headline, "detail": r.detail, "margin": r.margin,
        "replicates": list(r.replicates), "mean_a": r.mean_a, "mean_b": r.mean_b,
        "diff_ci95": list(r.diff_ci95), "luck": [r.luck_a, r.luck_b],
        "noise": [r.noise_a, r.noise_b], "pairings": r.pairings, "campaigns": runs,
    }
    data["display"].update({
        "replicates.headline": r.headline, "replicates.detail": r.detail,
        "replicates.outcome": r.outcome,
        "replicates.scope": (
            f"This verdict rests on {r.replicates[0]} campaigns per side (APE "
            f"#{', #'.join(map(str, runs['ape']))}; SSE #{', #'.join(map(str, runs['sse']))}, "
            "each with its own seed, on the same agents). The pair below is the first of "
            "them; its own verdict rests on one run per side."),
    })
    data["flags"]["has_replicates"] = True
