"""One server process: the FastAPI app under uvicorn, plus the Zenoh side, on one database.

:func:`run_server` wires Store → Engine → (REST app, Zenoh :class:`~service.dispatch.Dispatcher`)
and serves until SIGINT/SIGTERM. Start-up order is chosen so that every failure is a one-line
:class:`ServerError` before anything is served: the settings, the database, the HTTP socket
(bound here, not by uvicorn, so a taken port is reported plainly), then the Zenoh session. The
Zenoh session is opened before uvicorn starts for the same reason, and closed by the app's
lifespan shutdown (``on_shutdown``) and again, idempotently, on the way out; an unclosed Zenoh
session would keep the process alive after uvicorn returns.

The engine's worker runs in a process of its own beside this one (``settings.engine_process``,
on by default with two CPUs or more; ``service.engine_process``): this process then serves the
agents and REST only. :class:`EmbeddedServer` keeps the worker on a thread.

Security: the HTTP server binds 127.0.0.1 by default. Binding any other address without
``APETUNE_API_TOKEN`` serves mutating REST calls to anyone who can reach the port, so the server
then prints how to set a token (it still starts, for trusted networks and containers).
"""

from __future__ import annotations

import ipaddress
import logging
import signal
import socket
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

log = logging.getLogger("apetune.server")


class ServerError(RuntimeError):
    """The server cannot start (database unreachable, port taken, bad Zenoh config)."""


def parse_http(http: str, *, allow_any: bool = False) -> tuple[str, int]:
    """``host:port``, ``[v6]:port``, ``:port`` or ``port`` → (host, port); ValueError if bad.

    ``allow_any`` accepts port 0 (any free port, for embedded servers).
    """
    text = http.strip()
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
        if not sep:
            raise ValueError(f"--http {http!r}: write an IPv6 address as [addr]:port")
    elif ":" in text:
        host, _, port = text.rpartition(":")
    else:
        host, port = "", text
    host = host or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--http {http!r}: expected host:port, e.g. 127.0.0.1:8000") from None
    if not (0 if allow_any else 1) <= number < 65536:
        raise ValueError(f"--http {http!r}: port must be 1..65535")
    return host, number


def is_loopback(host: str) -> bool:
    """Whether ``host`` only accepts local connections (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: assume reachable from elsewhere


def token_warning(host: str, port: int) -> str:
    return (
        f"warning: serving HTTP on {host}:{port} without an API token: anyone who can reach "
        "it can create and cancel campaigns. Set one, e.g.\n"
        '  export APETUNE_API_TOKEN="$(openssl rand -hex 32)"\n'
        "and send 'Authorization: Bearer $APETUNE_API_TOKEN' with mutating requests."
    )


def build_settings(
    *,
    db_url: str | None = None,
    zenoh_listen: Sequence[str] | None = None,
    zenoh_connect: Sequence[str] | None = None,
    zenoh_config_file: str | Path | None = None,
    zenoh_mode: str | None = None,
    http: tuple[str, int] | None = None,
    **overrides: Any,
) -> Any:
    """Settings from the environment, overridden by the given (non-None) values."""
    from pydantic import ValidationError

    from service.settings import Settings

    values: dict[str, Any] = {k: v for k, v in overrides.items() if v is not None}
    for key, value in (
        ("database_url", db_url),
        ("zenoh_listen", None if zenoh_listen is None else list(zenoh_listen)),
        ("zenoh_connect", None if zenoh_connect is None else list(zenoh_connect)),
        ("zenoh_config_file", zenoh_config_file),
        ("zenoh_mode", zenoh_mode),
    ):
        if value is not None:
            values[key] = value
    if http is not None:
        values["http_host"], values["http_port"] = http
    try:
        return Settings(**values)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ValueError(f"invalid setting {where}: {first['msg']}") from None


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP explicitly: with protocol 0 asyncio does not set TCP_NODELAY on accepted
    # connections, and every keep-alive response then waits ~40 ms for a delayed ACK.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ServerError(
            f"cannot listen for HTTP on {host}:{port}: {exc.strerror or exc}"
        ) from None
    return sock


@contextmanager
def _signals_end_quietly() -> Iterator[None]:
    """Make the SIGINT/SIGTERM that uvicorn re-raises after its graceful shutdown harmless.

    uvicorn handles the signals itself while serving, then re-raises them once it is done; with
    the default handlers that would be a KeyboardInterrupt (SIGINT) or an abrupt exit (SIGTERM)
    before the Zenoh session is closed. Only in the main thread.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, lambda *_: None) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _safe_url(url: str) -> str:
    from sqlalchemy import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return "<unparsable URL>"


def run_server(
    http: str = "127.0.0.1:8000",
    zenoh_listen: Sequence[str] | None = None,
    zenoh_connect: Sequence[str] | None = None,
    db_url: str | None = None,
    *,
    zenoh_config_file: str | Path | None = None,
    zenoh_mode: str | None = None,
    settings: Any = None,
    log_level: str = "info",
) -> None:
    """Serve HTTP and Zenoh until SIGINT/SIGTERM; returns after a clean shutdown.

    Arguments override the environment's settings (``APETUNE_*``); ``settings`` replaces them
    entirely. Raises ServerError when it cannot start, ValueError for bad arguments.
    """
    import uvicorn
    from sqlalchemy.exc import SQLAlchemyError

    from service.api import create_app
    from service.dispatch import Dispatcher
    from service.engine import Engine
    from service.storage import SqlStore

    host, port = parse_http(http)
    if settings is None:
        settings = build_settings(
            db_url=db_url,
            zenoh_listen=zenoh_listen,
            zenoh_connect=zenoh_connect,
            zenoh_config_file=zenoh_config_file,
            zenoh_mode=zenoh_mode,
            http=(host, port),
        )
    if not is_loopback(host) and not settings.api_token:
        print(token_warning(host, port), file=sys.stderr)

    try:
        store = SqlStore(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
        store.ping()
    except (SQLAlchemyError, OSError) as exc:
        raise ServerError(
            f"cannot open database {_safe_url(settings.database_url)}: {str(exc).splitlines()[0]}"
        ) from None
    engine = Engine(store, settings, worker=_engine_process(settings), warm_proposals=True)
    dispatcher = Dispatcher(engine, settings)
    sock: socket.socket | None = None
    try:
        sock = _bind(host, port)
        try:
            dispatcher.start()
        except ValueError as exc:
            raise ServerError(str(exc)) from None
        # The app's lifespan starts and stops the engine's worker; the Zenoh session closes
        # first on the way down, so no query is served by a stopping engine.
        app = create_app(
            settings,
            engine=engine,
            on_shutdown=lambda _app: dispatcher.close(),
        )
        log.info(
            "APE Tuner serving http://%s:%d and zenoh %s (database %s)",
            host if ":" not in host else f"[{host}]",
            port,
            settings.zenoh_listen or settings.zenoh_connect,
            _safe_url(settings.database_url),
        )
        config = uvicorn.Config(
            app, host=host, port=port, log_level=log_level, lifespan="on", access_log=False
        )
        with _signals_end_quietly():
            uvicorn.Server(config).run(sockets=[sock])
    finally:
        dispatcher.close()
        engine.stop()
        store.close()
        if sock is not None:
            sock.close()


def _engine_process(settings: Any) -> Any:
    """The engine's worker process (``service.engine_process``) when the settings ask for one,
    with the declared systems this process registered (``--systems FILE``); else None."""
    if not settings.uses_engine_process():
        return None
    from service.engine_process import EngineProcess
    from tuner.registry import BUILTIN, SYSTEMS

    return EngineProcess(settings, [spec for spec in SYSTEMS if spec.name not in BUILTIN])


class EmbeddedServer:
    """A whole server (database, engine, Zenoh dispatcher, HTTP) on a background thread of this
    process: ``apetune demo`` and tests use it where ``run_server`` would block.

    ``start()`` returns once HTTP is served (the port is known then: ``settings.http_port`` 0
    picks a free one, see ``url``); ``stop()`` shuts uvicorn down, whose lifespan closes the
    Zenoh session and stops the engine worker, then closes the store. Idempotent, and also
    the context manager's exit. Raises ServerError as ``run_server`` does.
    """

    def __init__(self, settings: Any, *, log_level: str = "warning") -> None:
        self.settings = settings
        self.log_level = log_level
        self.store: Any = None
        self.engine: Any = None
        self.dispatcher: Any = None
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.host = settings.http_host
        self.port = int(settings.http_port)

    @property
    def url(self) -> str:
        host = self.host if ":" not in self.host else f"[{self.host}]"
        return f"http://{host}:{self.port}"

    def start(self, timeout: float = 30.0) -> EmbeddedServer:
        import time

        import uvicorn
        from sqlalchemy.exc import SQLAlchemyError

        from service.api import create_app
        from service.dispatch import Dispatcher
        from service.engine import Engine
        from service.storage import SqlStore

        s = self.settings
        try:
            self.store = SqlStore(s.database_url, busy_timeout_ms=s.sqlite_busy_timeout_ms)
            self.store.ping()
        except (SQLAlchemyError, OSError) as exc:
            raise ServerError(
                f"cannot open database {_safe_url(s.database_url)}: {str(exc).splitlines()[0]}"
            ) from None
        try:
            self.engine = Engine(self.store, s)
            self.dispatcher = Dispatcher(self.engine, s)
            self._sock = _bind(self.host, self.port)
            self.port = self._sock.getsockname()[1]
            try:
                self.dispatcher.start()
            except ValueError as exc:
                raise ServerError(str(exc)) from None
            dispatcher = self.dispatcher
            app = create_app(s, engine=self.engine, on_shutdown=lambda _app: dispatcher.close())
            config = uvicorn.Config(
                app, host=self.host, port=self.port, log_level=self.log_level, lifespan="on",
                access_log=False,
            )
            self._server = uvicorn.Server(config)
            sock = self._sock
            self._thread = threading.Thread(
                target=lambda: self._server.run(sockets=[sock]), name="apetune-http", daemon=True
            )
            self._thread.start()
            deadline = time.monotonic() + timeout
            while not self._server.started:
                if not self._thread.is_alive() or time.monotonic() > deadline:
                    raise ServerError(f"the HTTP server did not start on {self.url}")
                time.sleep(0.02)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self, timeout: float = 15.0) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self.dispatcher is not None:
            self.dispatcher.close()  # idempotent; the lifespan normally did it already
            self.dispatcher = None
        if self.engine is not None:
            self.engine.stop()
        if self.store is not None:
            self.store.close()
            self.store = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> EmbeddedServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
