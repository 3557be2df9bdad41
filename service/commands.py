"""``apetune server`` and ``apetune agent`` (the fleet's two processes), ``apetune report`` (the
web report as one HTML file) and ``apetune demo`` (everything at once), as typer commands.

:func:`register` adds them to the main typer app (``service.cli``); ``agent`` itself lives
with the agent (``robot_agent.cli``), which a robot installs without the server's stack.
Heavy imports (uvicorn, the database stack, the simulator) happen inside the commands so that
``apetune --help`` stays fast. Bad arguments become a one-line ``error: ...`` on stderr with
exit status 2.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from robot_agent.cli import agent, config_file, endpoints, fail, load_systems, setup_logging
from service.output_paths import prepare_output


def register(app: typer.Typer) -> None:
    """Add the ``server``, ``agent``, ``report`` and ``demo`` commands to ``app``."""
    app.command("server")(server)
    app.command("agent")(agent)
    app.command("report", help=_REPORT_HELP)(report)
    app.command("export")(export)
    app.command("demo", help=_DEMO_HELP)(demo)


# Help texts as single paragraphs (typer keeps a docstring's line breaks).
_REPORT_HELP = (
    "Write a campaign's report, or with --compare the comparison (followed by both campaigns' "
    "analyses), as ONE self-contained HTML file: plotly.js, styles and data inline, so it "
    "opens in any browser, offline."
)
_DEMO_HELP = (
    "Tune sim/DNR+C by APE and by SSE at once on an embedded server with two simulated agents "
    "(with ground truth), validate both best θ with fresh executions, and say whether the "
    "APE-tuned parameters are as good as the SSE-tuned ones; writes demo-report.html. With a "
    "desktop browser the comparison page opens and the demo serves until Ctrl-C; without one "
    "(or with --no-browser) it exits when done."
)


def server(
    http: Annotated[
        str, typer.Option(help="HTTP bind address host:port (non-loopback needs a token)")
    ] = "127.0.0.1:8000",
    zenoh: Annotated[
        list[str] | None,
        typer.Option(
            "--zenoh",
            metavar="ENDPOINT",
            help="Zenoh listen endpoint (repeatable) [default: tcp/127.0.0.1:7447]",
        ),
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(
            metavar="ENDPOINT", help="also connect to this Zenoh endpoint, e.g. a zenohd router"
        ),
    ] = None,
    db: Annotated[
        str | None,
        typer.Option(help="database URL [default: APETUNE_DATABASE_URL or sqlite:///./data/…]"),
    ] = None,
    zenoh_config: Annotated[
        Path | None, typer.Option(help="Zenoh JSON5 config file: user/password auth, TLS")
    ] = None,
    zenoh_mode: Annotated[str | None, typer.Option(help="router (default), peer or client")] = None,
    systems: Annotated[
        list[Path] | None,
        typer.Option("--systems", metavar="FILE",
                     help="TOML system declarations to serve besides sim, vo, lo (repeatable)"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="debug logging")] = False,
) -> None:
    """Run the server: REST API + web UI over HTTP, and the Zenoh side agents connect to."""
    from service.server import ServerError, parse_http, run_server

    load_systems(systems)
    listen = endpoints(zenoh, "--zenoh") or None
    connects = endpoints(connect, "--connect") or None
    if zenoh_mode is not None and zenoh_mode not in ("router", "peer", "client"):
        raise fail(f"--zenoh-mode must be router, peer or client, not {zenoh_mode!r}")
    try:
        parse_http(http)
    except ValueError as exc:
        raise fail(str(exc)) from None
    setup_logging(verbose)
    try:
        run_server(
            http=http,
            zenoh_listen=listen,
            zenoh_connect=connects,
            db_url=db,
            zenoh_config_file=config_file(zenoh_config),
            zenoh_mode=zenoh_mode,
        )
    except ServerError as exc:
        raise fail(str(exc), 1) from None
    except ValueError as exc:
        raise fail(str(exc)) from None


def report(
    campaign: Annotated[int, typer.Option(help="campaign id (A)", min=1)],
    out: Annotated[Path, typer.Option(help="HTML file to write")] = Path("report.html"),
    compare: Annotated[
        int | None,
        typer.Option(help="compare with this campaign (B), e.g. the SSE-tuned one", min=1),
    ] = None,
    db: Annotated[
        str | None,
        typer.Option(help="read this database [default: APETUNE_DATABASE_URL or ./data/…]"),
    ] = None,
    url: Annotated[
        str | None, typer.Option(help="or ask this running server, e.g. http://127.0.0.1:8000")
    ] = None,
    margin: Annotated[
        float, typer.Option(help="verdict margin: 'as good' allows this much higher mean SSE")
    ] = 0.10,
    systems: Annotated[
        list[Path] | None,
        typer.Option("--systems", metavar="FILE",
                     help="with --db: the TOML system declarations the server was given"),
    ] = None,
) -> None:
    """Write a campaign's report, or a comparison, as one self-contained HTML file.

    The campaign page (or with --compare the comparison page, followed by both campaigns'
    analyses), with plotly.js, styles and data inline: it opens in any browser, offline.
    """
    from service import report as rep

    if db and url:
        raise fail("give --db or --url, not both")
    load_systems(systems)
    if not 0 < margin < 10:
        raise fail("--margin must be in (0, 10), e.g. 0.1 for 10%")
    try:
        prepare_output(out)
    except ValueError as exc:
        raise fail(str(exc)) from None
    try:
        data = _report_from_url(url, campaign, compare, margin) if url else _report_from_db(
            db, campaign, compare, margin)
    except LookupError as exc:
        raise fail(str(exc).strip("'\""), 1) from None
    except (OSError, ValueError) as exc:
        raise fail(_reading_error(exc), 1) from None
    html = rep.render("compare.html" if compare else "campaign.html", data, standalone=True)
    try:
        out.write_text(html)
    except OSError as exc:
        raise fail(f"cannot write {out}: {exc.strerror or exc}", 1) from None
    what = f"campaigns {campaign} and {compare}" if compare else f"campaign {campaign}"
    print(f"wrote {out} ({len(html) / 1e6:.1f} MB, self-contained) for {what}")
    if compare:
        print(f"verdict: {data['verdict']['headline']}")


def _reading_error(exc: Exception) -> str:
    """One line for a failed read; a campaign of a system declared in a file names the fix."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if text.startswith("unknown system"):
        text += " (a system declared in a TOML file: give --systems FILE, or ask the server " \
                "with --url)"
    return text


@contextmanager
def _reading_engine(db: str | None) -> Iterator[Any]:
    """An engine on an existing database that is never started (reports and exports only
    read); ValueError for a missing SQLite file rather than creating an empty one."""
    from sqlalchemy import make_url
    from sqlalchemy.exc import SQLAlchemyError

    from service.engine import Engine
    from service.settings import Settings
    from service.storage import SqlStore

    settings = Settings(**({"database_url": db} if db else {}))
    parsed = make_url(settings.database_url)
    file = parsed.database if parsed.get_backend_name() == "sqlite" else None
    if file not in (None, "", ":memory:") and not Path(file).expanduser().is_file():
        # Opening it would create an empty database; say what is wrong instead.
        raise ValueError(f"no database at {file} (give --db or --url)")
    try:
        store = SqlStore(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    except SQLAlchemyError as exc:
        raise ValueError(f"cannot open the database: {str(exc).splitlines()[0]}") from None
    try:
        yield Engine(store, settings)
    finally:
        store.close()


def _report_from_db(db: str | None, campaign: int, compare: int | None, margin: float) -> dict:
    from service import report as rep

    with _reading_engine(db) as engine:
        if compare:
            return rep.compare_report(engine, campaign, compare, margin=margin)
        return rep.with_parameters(rep.campaign_report(engine, campaign),
                                   rep.parameters_report(engine, campaign))


def _report_from_url(url: str, campaign: int, compare: int | None, margin: float) -> dict:
    import httpx

    base = url.rstrip("/")
    if compare:
        path, params = "/api/compare", {"a": campaign, "b": compare, "margin": margin}
    else:
        path, params = f"/api/campaigns/{campaign}/report", {}
    try:
        r = httpx.get(base + path, params=params, timeout=60.0)
    except httpx.HTTPError as exc:
        raise OSError(f"cannot reach {base}: {exc}") from None
    if r.status_code == 404:
        raise LookupError(r.json().get("detail", "not found"))
    if r.status_code != 200:
        raise OSError(f"{base}{path} answered {r.status_code}: {r.text[:200]}")
    if compare:
        return r.json()
    from service import report as rep

    path = f"/api/campaigns/{campaign}/parameters"
    try:
        views = httpx.get(base + path, timeout=60.0)
    except httpx.HTTPError as exc:
        raise OSError(f"cannot reach {base}: {exc}") from None
    if views.status_code != 200:
        raise OSError(f"{base}{path} answered {views.status_code}: {views.text[:200]}")
    return rep.with_parameters(r.json(), views.json())


def export(
    campaign: Annotated[int, typer.Option(help="campaign id", min=1)],
    format: Annotated[str, typer.Option(help="json, yaml, ros2 (a parameters file for "
                                        "'ros2 param load'), or tum (the best trial's "
                                        "trajectories, replayed from --recordings)")] = "json",
    node: Annotated[str | None, typer.Option(help="ros2: the node [default: /<system>_node]")
                    ] = None,
    out: Annotated[Path | None, typer.Option(help="write here [default: stdout]; tum: a "
                                             "folder")] = None,
    recordings: Annotated[Path | None, typer.Option(
        metavar="DIR", help="tum: the recordings the campaign's replay agent ran (vo/lo)")
    ] = None,
    db: Annotated[str | None, typer.Option(help="read this database [default: "
                                           "APETUNE_DATABASE_URL or ./data/…]")] = None,
    url: Annotated[str | None, typer.Option(help="or ask this running server")] = None,
    systems: Annotated[
        list[Path] | None,
        typer.Option("--systems", metavar="FILE",
                     help="with --db: the TOML system declarations the server was given"),
    ] = None,
) -> None:
    """Export a campaign's best parameters in physical units, as the robot wants them, or
    (--format tum) the best trial's trajectories for evo."""
    from service import report as rep

    if db and url:
        raise fail("give --db or --url, not both")
    load_systems(systems)
    if format not in ("json", "yaml", "ros2", "tum"):
        raise fail(f"--format must be json, yaml, ros2 or tum, not {format!r}")
    if format == "tum":
        _export_tum(campaign, recordings, out, db, url)
        return
    if recordings is not None:
        raise fail("--recordings goes with --format tum")
    if out is not None:
        try:
            prepare_output(out)
        except ValueError as exc:
            raise fail(str(exc)) from None
    try:
        if url:
            text = _export_from_url(url, campaign, format, node)
        else:
            with _reading_engine(db) as engine:
                text = rep.best_params_file(engine, campaign, format, node).text
    except (LookupError, rep.Conflict) as exc:
        raise fail(str(exc).strip("'\""), 1) from None
    except (OSError, ValueError) as exc:
        raise fail(_reading_error(exc), 1) from None
    if out is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        return
    try:
        out.write_text(text)
    except OSError as exc:
        raise fail(f"cannot write {out}: {exc.strerror or exc}", 1) from None
    print(f"wrote {out}: the best parameters of campaign {campaign} ({format})", file=sys.stderr)


def _export_tum(campaign: int, recordings: Path | None, out: Path | None, db: str | None,
                url: str | None) -> None:
    """The best trial's trajectories (``tuner.trajectories``): its parameters from the
    database or server, replayed here on the recordings its campaign ran. The server keeps
    metrics, not trajectories; a command-backend robot keeps its own (``--keep-outputs``)."""
    import json

    from service import report as rep

    if recordings is None:
        raise fail("--format tum needs --recordings DIR, the recordings the campaign's replay "
                   "agent ran (for your own program: 'apetune agent --keep-outputs DIR' keeps "
                   "each execution's odometry.tum and filter.tum)")
    if out is None:
        raise fail("--format tum needs --out DIR (a folder for the TUM files)")
    try:
        prepare_output(out, directory=True)
    except ValueError as exc:
        raise fail(str(exc)) from None
    try:
        if url:
            text = _export_from_url(url, campaign, "json", None)
        else:
            with _reading_engine(db) as engine:
                text = rep.best_params_file(engine, campaign, "json").text
    except (LookupError, rep.Conflict) as exc:
        raise fail(str(exc).strip("'\""), 1) from None
    except (OSError, ValueError) as exc:
        raise fail(_reading_error(exc), 1) from None
    best = json.loads(text)
    try:
        from tuner.odometry import load_recordings, replay_system
        from tuner.trajectories import export_trajectories

        system = replay_system(load_recordings(recordings))
        if (system.name, system.context) != (best["system"], best["context"]):
            raise ValueError(
                f"{recordings} holds {system.name}/{system.context} recordings; campaign "
                f"{campaign} tuned {best['system']}/{best['context']}")
        written = export_trajectories(
            system, best["params"], out,
            label=f"campaign {campaign} best trial {best['trial_seq']} "
                  f"({best['objective']} {best['value']:.4g} {best['unit']})")
    except KeyError as exc:
        raise fail(f"the best parameters of campaign {campaign} lack {exc}", 1) from None
    except (OSError, ValueError) as exc:
        raise fail(_reading_error(exc), 1) from None
    print(f"wrote {len(written)} TUM files to {out}: the best trial of campaign {campaign} "
          f"replayed on {len(system.recordings or [])} recordings", file=sys.stderr)


def _export_from_url(url: str, campaign: int, fmt_name: str, node: str | None) -> str:
    import httpx

    base = url.rstrip("/")
    params = {"format": fmt_name, **({"node": node} if node else {})}
    try:
        r = httpx.get(f"{base}/api/campaigns/{campaign}/best-params", params=params, timeout=30)
    except httpx.HTTPError as exc:
        raise OSError(f"cannot reach {base}: {exc}") from None
    if r.status_code in (404, 409):
        raise LookupError(r.json().get("detail", "not found"))
    if r.status_code != 200:
        raise OSError(f"{base} answered {r.status_code}: {r.text[:200]}")
    return r.text


def demo(
    db: Annotated[
        str | None, typer.Option(help="database URL [default: SQLite in --data-dir]")
    ] = None,
    data_dir: Annotated[
        Path, typer.Option(help="folder of the demo's database and agent logs (kept)")
    ] = Path("demo-data"),
    budget: Annotated[int, typer.Option(help="trials per campaign", min=2)] = 24,
    executions: Annotated[int, typer.Option(help="executions per trial", min=1)] = 5,
    parallel: Annotated[int, typer.Option(help="trials in flight per campaign", min=1)] = 2,
    validate: Annotated[
        int, typer.Option(help="validation executions of each best θ", min=2)
    ] = 30,
    model: Annotated[str, typer.Option(help="sim sensor model: DN, DNR or DNRC")] = "DNRC",
    seed: Annotated[int, typer.Option(help="seed of the APE campaign (SSE: seed + 1)")] = 0,
    replicates: Annotated[int, typer.Option(
        help="campaigns per side (seeds seed + 2i and seed + 2i + 1); the verdict rests on "
        "all of them, separating tuning luck from validation noise; 1: one pair, whose "
        "verdict can flip with the seed", min=1, max=10)] = 3,
    http: Annotated[
        str, typer.Option(help="HTTP address of the embedded server (port 0: any free one)")
    ] = "127.0.0.1:0",
    out: Annotated[Path, typer.Option(help="self-contained HTML report")] = Path(
        "demo-report.html"),
    browser: Annotated[
        bool | None,
        typer.Option("--browser/--no-browser",
                     help="open the comparison page [default: if a desktop browser is there]"),
    ] = None,
    serve: Annotated[
        bool | None,
        typer.Option("--serve/--exit",
                     help="after the report, keep serving until Ctrl-C, or exit [default: "
                     "serve if a browser was opened, else exit]"),
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="server logs")] = False,
) -> None:
    """Tune sim/DNR+C by APE and by SSE at once (3 campaigns each), validate, and compare.

    An embedded server and two simulated agents (with ground truth); both best θ are run
    again with ground truth and the verdict says whether the APE-tuned parameters are as good
    as the SSE-tuned ones. Writes demo-report.html. With a desktop browser the comparison page
    opens and the demo serves until Ctrl-C; without one (or --no-browser) it exits at the end.
    """
    from service.demo import DemoError, DemoOptions, run_demo
    from service.server import ServerError, parse_http

    try:
        parse_http(http, allow_any=True)
        prepare_output(out)
    except ValueError as exc:
        raise fail(str(exc)) from None
    if verbose:
        setup_logging(True)
    else:
        logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                            format="%(name)s %(levelname)s %(message)s")
    options = DemoOptions(
        db_url=db, data_dir=data_dir, budget=budget, executions=executions,
        parallel_trials=parallel, validate=validate, model=model, seed=seed,
        replicates=replicates, http=http, out=out,
        browser=browser, serve=serve,
    )
    try:
        run_demo(options)
    except (DemoError, ServerError) as exc:
        raise fail(str(exc), 1) from None
    except OSError as exc:  # the report could not be written after all
        raise fail(f"{exc.strerror or exc}: {exc.filename or options.out}", 1) from None
    except ValueError as exc:
        raise fail(str(exc)) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
