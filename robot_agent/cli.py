"""``apetune agent``: run a robot agent from the command line, plus the CLI helpers it shares.

The command lives with the agent, not the server, so that a robot runs it with nothing of the
server's stack (``service.cli`` registers it into the ``apetune`` app). Bad arguments become a
one-line ``error: ...`` on stderr with exit status 2; an agent that cannot go on (cannot
connect within ``--connect-timeout``, job pulls refused) exits with status 1; a failed
execution is reported to the server and the agent goes on.

Which robots it can serve comes from the system registry (``tuner.registry``): every system
that this process can evaluate (``sim``, ``vo``, ``lo``, and systems of ``--systems FILE``
run with ``--run``), plus ``trivial`` (fake metrics, for benchmarks of the server only).
"""

from __future__ import annotations

import logging
import math
import os
import re
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from pydantic import SecretStr

_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
TRIVIAL = "trivial"
REPLAY = "replay"


def fail(message: str, status: int = 2) -> typer.Exit:
    """Print ``error: message`` on one line (stderr) and return the Exit to raise."""
    print(f"error: {message}", file=sys.stderr)
    return typer.Exit(status)


def endpoints(values: list[str] | None, option: str) -> list[str]:
    """Zenoh endpoints from repeated and/or comma-separated options (Exit 2 if malformed)."""
    out = []
    for value in values or []:
        for part in value.split(","):
            part = part.strip()
            if not part:
                continue
            if not _ENDPOINT_RE.match(part):
                raise fail(f"{option} {part!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
            out.append(part)
    return out


def config_file(path: Path | None, option: str = "--zenoh-config") -> Path | None:
    if path is None:
        return None
    if not path.is_file():
        raise fail(f"{option} {path} is not a readable file")
    return path


def read_credential(path: Path | None, env: SecretStr | None) -> str | None:
    """The agent's credential: the first line of ``--credential-file`` (surrounding blanks
    dropped), else ``APETUNE_AGENT_TOKEN``, else None. ValueError (never quoting it) when the
    file cannot be read or holds no printable ASCII token."""
    if path is None:
        token = None if env is None else env.get_secret_value().strip()
        where = "APETUNE_AGENT_TOKEN"
    else:
        where = f"--credential-file {path}"
        try:
            data = path.read_bytes()[: 1 << 16]
        except OSError as exc:
            raise ValueError(f"{where} cannot be read: {exc.strerror or exc}") from None
        try:
            lines = data.decode("ascii").strip().splitlines()
        except UnicodeDecodeError:
            raise ValueError(f"{where} is not a credential (not ASCII text)") from None
        token = lines[0].strip() if lines else ""
    if token is None:
        return None
    if not token or not token.isprintable() or " " in token or len(token) > 256:
        raise ValueError(f"{where} is not a credential (one line of printable ASCII)")
    return token


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
    )


def default_agent_name(robot: str) -> str:
    """``<host>-<robot>-<pid>``, squeezed into the protocol's name alphabet."""
    host = re.sub(r"[^A-Za-z0-9_.-]+", "-", socket.gethostname()).strip("-.") or "host"
    return f"{host[:40]}-{robot}-{os.getpid()}"


def load_systems(files: list[Path] | None) -> list[str]:
    """Register the systems of ``--systems FILE`` (one-line error, exit 2, if a file is bad);
    returns their names."""
    if not files:
        return []
    from tuner.system_file import register_system_files

    try:
        return [spec.name for spec in register_system_files(files)]
    except ValueError as exc:
        raise fail(str(exc)) from None


def agent_contexts(robot: str, model: str | None, context: list[str] | None) -> list[str]:
    """The contexts an agent serves, from ``--model`` or ``--context`` as the system calls them
    (``tuner.registry.SystemSpec.context_label``); ValueError naming the right option."""
    from tuner.registry import SYSTEMS

    given = [c for c in (context or []) if c]
    if robot in (TRIVIAL, REPLAY):  # replay: the recordings say which contexts
        return [model] if model else given
    spec = SYSTEMS.get(robot)
    if spec.context_label == "model":
        if model and given and [model] != given:
            raise ValueError(f"--robot {robot} takes its model in --model; omit --context")
        chosen, option = ([model] if model else given), "--model"
    else:
        if model:
            raise ValueError(f"--model applies to systems whose contexts are models; "
                             f"--robot {robot} takes --context")
        chosen, option = given, "--context"
    if not chosen:
        raise ValueError(f"{option} is required for --robot {robot} ({', '.join(spec.contexts)})")
    return [spec.normalise_context(c) for c in chosen]


def make_backend(robot: str, contexts: list[str], ground_truth: bool,
                 recordings: Path | None = None, filters: list[str] | None = None):
    """The backend of ``--robot`` (built eagerly: a bad system or context fails at start-up);
    ``filters`` the AKF presets it offers (None: all)."""
    from robot_agent.backends import ReplayBackend, SystemBackend, TrivialBackend

    if robot == REPLAY:
        from tuner.odometry import load_recordings

        if recordings is None:
            raise ValueError("--robot replay needs --recordings DIR")
        return ReplayBackend(load_recordings(recordings), ground_truth=ground_truth,
                             filters=filters)
    if recordings is not None:
        raise ValueError("--recordings goes with --robot replay")
    if robot == TRIVIAL:
        return TrivialBackend({"sim": contexts or ["*"]}, ground_truth=ground_truth)
    return SystemBackend(robot, contexts, ground_truth=ground_truth, filters=filters)


def make_command_backend(
    robot: str,
    context: list[str] | None,
    run: str,
    *,
    ground_truth_from: str | None,
    timeout: float,
    keep_outputs: Path | None,
    shell: bool,
    filters: list[str] | None = None,
):
    """The command backend (``robot_agent.command``) of ``--run``: system ``robot`` from the
    registry, the contexts given (default: all of the system's); ValueError if anything is off."""
    from robot_agent.command import CommandBackend, ground_truth_source
    from tuner.registry import SYSTEMS

    spec = SYSTEMS.get(robot)
    truth = ground_truth_source(ground_truth_from) if ground_truth_from is not None else None
    return CommandBackend(
        spec, run, contexts=[c for c in context or [] if c] or None, ground_truth=truth,
        timeout_s=timeout, keep_outputs=keep_outputs, shell=shell, filters=filters,
    )


def robot_choices() -> list[str]:
    from tuner.registry import SYSTEMS

    return [s.name for s in SYSTEMS if s.can_evaluate] + [REPLAY, TRIVIAL]


def agent(
    connect: Annotated[
        list[str] | None,
        typer.Option(
            metavar="ENDPOINT", help="server Zenoh endpoint (repeatable), e.g. tcp/127.0.0.1:7447"
        ),
    ] = None,
    robot: Annotated[
        str | None,
        typer.Option(help="a system this process can run (sim, vo, lo, or one of --systems), "
                     "or trivial (fake metrics, benchmark only); with --run: the system it "
                     "runs [default: sim; with --run, the one system of --systems]"),
    ] = None,
    model: Annotated[
        str | None, typer.Option(help="for systems whose contexts are models: sim DN|DNR|DNRC")
    ] = None,
    context: Annotated[
        list[str] | None,
        typer.Option(metavar="CONTEXT", help="vo: carpet|concrete; lo: clear|clutter (repeatable)"),
    ] = None,
    systems: Annotated[
        list[Path] | None,
        typer.Option("--systems", metavar="FILE", help="TOML system declarations (repeatable)"),
    ] = None,
    recordings: Annotated[
        Path | None,
        typer.Option(metavar="DIR", help="--robot replay: folder of recordings (*.npz) to replay"),
    ] = None,
    name: Annotated[
        str | None, typer.Option(help="unique agent name [default: <host>-<robot>-<pid>]")
    ] = None,
    ground_truth: Annotated[
        bool,
        typer.Option(
            "--ground-truth/--no-ground-truth",
            help="the robot has motion capture (reports SSE); off: SSE is not reported",
        ),
    ] = True,
    run: Annotated[
        str | None,
        typer.Option(
            "--run", metavar="CMD",
            help="run this command once per execution (the command backend); placeholders "
            "{params_json} {params_yaml} {out} {seed} {context} {<parameter>}; it writes "
            "{out}/odometry.tum, odometry.csv or odometry/ (a ROS 2 bag)",
        ),
    ] = None,
    ground_truth_from: Annotated[
        str | None,
        typer.Option(
            "--ground-truth-from", metavar="FILE|CMD",
            help="with --run: ground truth from a file (TUM, EuRoC .csv, a bag; placeholders "
            "allowed) or a command writing {out}/ground_truth.tum|.csv|/ (more than one word, "
            "or an executable file)",
        ),
    ] = None,
    timeout: Annotated[
        float | None,
        typer.Option(help="with --run: seconds an execution's command may take [default: 600]"),
    ] = None,
    keep_outputs: Annotated[
        Path | None,
        typer.Option(help="with --run: keep every execution's folder here (default: removed)"),
    ] = None,
    shell: Annotated[
        bool,
        typer.Option(help="with --run: run CMD through /bin/sh -c, placeholder values quoted "
                     "(default: no shell, the line is split into words)"),
    ] = False,
    zenoh_config: Annotated[
        Path | None, typer.Option(help="Zenoh JSON5 config file: user/password, TLS")
    ] = None,
    credential_file: Annotated[
        Path | None,
        typer.Option(metavar="FILE", help="file holding this agent's credential (the token "
                     "POST /api/agents/{name}/credentials returned) [default: "
                     "APETUNE_AGENT_TOKEN, else none]"),
    ] = None,
    mode: Annotated[str, typer.Option(help="Zenoh mode: client or peer")] = "client",
    key_prefix: Annotated[str | None, typer.Option(help="key expression prefix")] = None,
    connect_timeout: Annotated[
        float | None,
        typer.Option(help="give up (exit 1) if not connected after this many seconds"),
    ] = None,
    max_backoff: Annotated[
        float | None,
        typer.Option(
            help="cap in seconds of the wait between empty pulls and report retries "
            "[default: APETUNE_AGENT_BACKOFF_MAX_SECONDS or 5]"
        ),
    ] = None,
    akf: Annotated[
        list[str] | None,
        typer.Option(metavar="PRESET", help="AKF preset this robot filters with: default "
                     "(this product's) or paper (Eq. 12 as printed); repeatable "
                     "[default: both]; a campaign's preset reaches it through the job"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="debug logging")] = False,
) -> None:
    """Run a robot agent: pull jobs over Zenoh, run executions, report metrics."""
    from robot_agent.agent import AgentError, AgentOptions, run_agent
    from robot_agent.settings import AgentSettings

    loaded = load_systems(systems)
    if run is None:
        options = {"--ground-truth-from": ground_truth_from, "--keep-outputs": keep_outputs,
                   "--shell": True if shell else None, "--timeout": timeout}
        given = [k for k, v in options.items() if v is not None]
        if given:
            raise fail(f"{', '.join(given)}: only with --run CMD")
        robot = robot or "sim"
        choices = robot_choices()
        if robot not in choices:
            raise fail(f"--robot must be one of {', '.join(choices)}, not {robot!r}")
    else:
        from tuner.registry import SYSTEMS

        if robot is None:
            if len(loaded) != 1:
                raise fail("--run needs --robot SYSTEM (or exactly one --systems FILE)")
            robot = loaded[0]
        if robot not in SYSTEMS or robot == TRIVIAL:
            names = ", ".join(SYSTEMS.names())
            raise fail(f"--robot {robot!r} is not a declared system ({names}); "
                       "declare it with --systems FILE")
        if ground_truth_from is not None and not ground_truth:
            raise fail("--ground-truth-from contradicts --no-ground-truth")
        if recordings is not None:
            raise fail("--recordings is for --robot replay; --run runs your program instead")
        timeout = 600.0 if timeout is None else timeout
        if not 0 < timeout < math.inf:
            raise fail("--timeout must be a positive number of seconds")
    where = endpoints(connect, "--connect")
    conf = config_file(zenoh_config)
    if not where and conf is None:
        raise fail("--connect ENDPOINT is required (e.g. --connect tcp/127.0.0.1:7447)")
    if connect_timeout is not None and connect_timeout <= 0:
        raise fail("--connect-timeout must be positive")
    try:
        settings = AgentSettings()
        if run is not None:
            if model:
                raise ValueError("--run takes its contexts in --context")
            backend = make_command_backend(
                robot, context, run, ground_truth_from=ground_truth_from, timeout=timeout,
                keep_outputs=keep_outputs, shell=shell, filters=akf,
            )
        else:
            contexts = agent_contexts(robot, model, context)
            backend = make_backend(robot, contexts, ground_truth, recordings, filters=akf)
        backoff_max = settings.agent_backoff_max_seconds if max_backoff is None else max_backoff
        credential = read_credential(credential_file, settings.agent_token)
        options = AgentOptions(
            name=name or default_agent_name(robot),
            connect=where,
            mode=mode,
            zenoh_config_file=conf,
            key_prefix=key_prefix or settings.zenoh_key_prefix,
            connect_timeout=connect_timeout,
            backoff_min=min(settings.agent_backoff_min_seconds, backoff_max),
            backoff_max=backoff_max,
            credential=credential,
        )
    except ValueError as exc:  # ProtocolError (bad name) and pydantic errors are ValueErrors
        raise fail((getattr(exc, "message", None) or str(exc)).splitlines()[0]) from None
    setup_logging(verbose)
    try:
        run_agent(backend, options)
    except AgentError as exc:
        raise fail(str(exc), 1) from None
    except ValueError as exc:  # a Zenoh config the library refuses
        raise fail(str(exc)) from None


def main(argv: list[str] | None = None) -> int:
    """``python -m robot_agent.cli``: the ``apetune agent`` command without the server's CLI."""
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(agent)
    return app(args=argv, standalone_mode=True) or 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
