"""REST API of the server (FastAPI). Handlers are thin: they map HTTP to :class:`Engine` calls.

``create_app(settings, engine=None, store=None, on_startup=..., on_shutdown=...)`` builds the app.
Its lifespan starts the engine's worker, then runs the ``on_startup`` hooks (the Zenoh layer
opens its session there, so Zenoh callbacks only ever see a running engine); at shutdown it runs
the ``on_shutdown`` hooks first (no more Zenoh callbacks), then stops the worker and closes a
store it created itself. A hook is ``hook(app)``, sync or async; ``app.state.engine`` and
``app.state.settings`` are set before any hook runs.

Besides the REST API the app serves the web report (``service.pages``: ``/``,
``/campaigns/{id}``, ``/compare``), whose data is also REST: ``/api/campaigns/{id}/report``
and ``/api/compare``. Validations (``POST /api/campaigns/{id}/validate``,
``GET /api/campaigns/{id}/validation``) re-run a finished campaign's best θ on agents with
ground truth (``Engine.validate_campaign``).

Lists page one way (``service.paging``): ``limit`` (default 50, at most 1000) and an opaque
``cursor``; the body is the array of items, ``Link: <...>; rel="next"`` names the next page and
``X-Total-Count`` the list's length. ``/api/overview`` pages the campaign list the same way.

Errors: 422 for an invalid request (pydantic's shape, ``loc`` names the field), 404 for an unknown
campaign or trial id, 409 for cancelling a finished campaign or validating one that cannot be
(still running, nothing to validate, no agent with ground truth), 401 for a missing or wrong token
when ``settings.api_token`` is set (every non-GET request needs ``Authorization: Bearer``).
Anything else becomes a JSON 500 ``{"detail": "internal server error", ...}``; the validation
in front of the engine exists so that no input can get there.

Handlers are plain ``def``: they run in the thread pool, so database calls never block the
event loop (nor do they ever run the tuner: that is the engine worker's job).
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import reprlib
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import asynccontextmanager
from datetime import datetime
from importlib import metadata
from pathlib import Path as FilePath
from typing import Annotated, Any, Literal

from fastapi import Depends, FastAPI, Path, Query, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from service import paging, report
from service.agents_api import install_agent_routes
from service.engine import (
    MAX_VALIDATION_EXECUTIONS,
    MIN_VALIDATION_EXECUTIONS,
    AgentRow,
    CampaignSpec,
    CampaignView,
    Conflict,
    Engine,
    NotFound,
    SpecError,
    ValidationView,
)
from service.http_guard import RequestGuard
from service.pages import install_pages
from service.paging import PageRequest
from service.settings import Settings, get_settings
from service.storage import (
    DEFAULT_FAILURE_RETRIES,
    SqlStore,
    Store,
)
from tuner.registry import CONTEXT_PATTERN, SYSTEMS, SystemSpec

log = logging.getLogger(__name__)

Hook = Callable[[FastAPI], Awaitable[None] | None]

MAX_ID = 2**31 - 1  # ids are 32-bit INTEGER columns; larger path ids cannot exist
CampaignId = Annotated[int, Path(ge=1, le=MAX_ID, description="campaign id")]
TrialId = Annotated[int, Path(ge=1, le=MAX_ID, description="trial id")]


# -- response models ------------------------------------------------------------------------


class ProgressOut(BaseModel):
    trials_completed: int
    budget: int
    fraction: float
    trials_dropped: int
    trials_queued: int
    trials_leased: int
    executions_recorded: int
    executions_total: int
    #: trials dropped by the failure rule (an execution kept failing; in trials_dropped too)
    trials_failed: int = 0
    #: conflicting second results stored for the campaign's executions (GET .../conflicts)
    conflicts: int = 0


class BestOut(BaseModel):
    trial_id: int
    seq: int
    theta: list[float]
    params: dict[str, Any]
    objective: str
    value: float
    metrics: dict[str, float | None]


class CampaignOut(BaseModel):
    id: int
    name: str
    system: str
    model: str | None
    context: str
    objective: str
    strategy: str
    budget: int
    executions_per_trial: int
    parallel_trials: int
    seed: int
    status: str
    error: str | None
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None
    progress: ProgressOut
    best: BestOut | None
    #: ``tuning``, or ``validation`` for the re-runs of a campaign's best θ (see /validation)
    kind: str = "tuning"
    #: for a validation, the campaign it validates
    parent_id: int | None = None
    #: the baseline trial (the robot's current parameters), once run
    baseline: BestOut | None = None
    #: baseline / best per metric (> 1: the choice is better; SOL/AOL: best - baseline, nats)
    improvement: dict[str, float] | None = None
    #: θ of earlier campaigns that opened the initial design, and those campaigns' ids
    warm_from: list[int] = Field(default_factory=list)
    #: why the campaign completed before its budget (its stop rule), else None
    stop_reason: str | None = None
    #: the failure rule: a failed execution is re-run this many times, then its trial fails
    failure_retries: int = DEFAULT_FAILURE_RETRIES
    #: what a trial with a conflicting result gets: rerun, drop or keep_first
    conflict_policy: Literal["rerun", "drop", "keep_first"] = "rerun"


class ValidateIn(BaseModel):
    """Body of ``POST /api/campaigns/{id}/validate``."""

    model_config = ConfigDict(extra="forbid")

    executions: int = Field(
        default=30, strict=True, ge=MIN_VALIDATION_EXECUTIONS, le=MAX_VALIDATION_EXECUTIONS,
        description="fresh executions of the best θ, run on agents with ground truth",
    )


class ValidationOut(BaseModel):
    campaign_id: int
    validation_id: int
    status: str
    trial_id: int
    trial_seq: int
    theta: list[float]
    params: dict[str, Any]
    executions: int
    executions_recorded: int
    sse: list[float | None]
    sse_mean: float | None
    sse_std: float | None
    sse_ci95: list[float] | None
    agents: list[str]
    created_at: datetime
    finished_at: datetime | None


class TrialOut(BaseModel):
    id: int
    campaign_id: int
    seq: int
    state: str
    theta: list[float]
    params: dict[str, Any]
    objective_value: float | None
    metrics: dict[str, float | None]
    dropped: bool
    executions_recorded: int
    created_at: datetime
    updated_at: datetime
    completed_at: datetime | None
    #: dropped by the failure rule: an execution failed more often than the campaign allows
    #: (``GET .../failures`` says why); then no metric is defined
    failed: bool = False
    #: conflicting second results of its executions (GET .../trials/{id}/conflicts)
    conflicts: int = 0


class FailureOut(BaseModel):
    """One failed attempt of an execution: no metrics, the agent's code and reason."""

    index: int
    trial_id: int
    #: 1 for the index's first failure, 2 for its re-run's, ...
    attempt: int
    #: robot_agent.contract.messages.FAILURE_CODES (exit, timeout, output, ...)
    code: str
    #: one line
    reason: str
    #: the end of the program's stdout/stderr (≤ 2048 bytes)
    output_tail: str
    agent: str
    job_id: str
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime


class ExecutionOut(BaseModel):
    index: int
    trial_id: int
    sse: float | None
    ape: float | None
    sol: float | None
    aol: float | None
    n_obs: int
    #: every registered metric the agent reported (the core ones above, plus optional ones)
    metrics: dict[str, float | None]
    agent: str
    job_id: str | None
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime


class ConflictOut(BaseModel):
    """A second, different result reported for an execution already recorded: stored as
    data, never in the trial's means."""

    index: int
    trial_id: int
    #: the second result's metrics, as reported
    metrics: dict[str, float | None]
    agent: str
    job_id: str | None
    started_at: datetime | None
    finished_at: datetime | None
    recorded_at: datetime
    #: what the campaign's conflict policy did: kept (the first result stands), dropped (the
    #: trial), rerun (the trial was cancelled and its θ queued again as ``rerun_trial_id``)
    action: Literal["kept", "dropped", "rerun"]
    rerun_trial_id: int | None


class AgentOut(BaseModel):
    name: str
    systems: list[str]
    contexts: dict[str, list[str]]
    has_ground_truth: bool
    max_leases: int = Field(1, description="jobs it may hold at once (its capability, capped)")
    online: bool = Field(description="a Zenoh liveliness token of this name is declared, as "
                         "confirmed by a server within the last 30 s (requests never set it)")
    first_seen: datetime
    last_seen: datetime = Field(description="its last job pull (at most 5 s stale while it "
                                "polls); liveliness does not change it")


class ErrorOut(BaseModel):
    """Every error but 422: a one-line ``detail``."""

    detail: str


_ERROR_TEXT = {
    400: "the Host is not allowed (no token set: APETUNE_ALLOWED_HOSTS), or a bad Content-Length",
    401: "missing or wrong bearer token (mutating requests; reads with APETUNE_API_PROTECT_READS)",
    403: "a browser request from another origin (no token set)",
    404: "no such campaign or trial",
    409: "the campaign's state does not allow it",
    413: "request body larger than APETUNE_MAX_BODY_BYTES",
    415: "Content-Type is not application/json",
    500: "a server bug (logged); never the answer to any input",
}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for the error statuses a route returns, besides 422."""
    return {c: {"model": ErrorOut, "description": _ERROR_TEXT[c]} for c in codes}


#: What the guard (service.http_guard) may answer on any read / any mutating request.
_READ_ERRORS = _errors(400, 401, 500)
_WRITE_ERRORS = _errors(400, 401, 403, 413, 415, 500)


class HealthOut(BaseModel):
    status: str
    database: str
    worker: str
    version: str


def _campaign_out(view: CampaignView) -> CampaignOut:
    c, p, b = view.campaign, view.progress, view.best
    return CampaignOut(
        id=c.id, name=c.name, system=c.system,
        model=c.context if _context_label(c.system) == "model" else None,
        context=c.context, objective=c.objective, strategy=c.strategy, budget=c.budget,
        executions_per_trial=c.executions_per_trial, parallel_trials=c.parallel_trials,
        seed=c.seed, status=c.status, error=c.error, created_at=c.created_at,
        updated_at=c.updated_at, finished_at=c.finished_at,
        progress=ProgressOut(
            trials_completed=p.trials_completed, budget=p.budget, fraction=p.fraction,
            trials_dropped=p.trials_dropped, trials_queued=p.trials_queued,
            trials_leased=p.trials_leased, executions_recorded=p.executions_recorded,
            executions_total=p.executions_total, trials_failed=p.trials_failed,
            conflicts=p.conflicts,
        ),
        best=_best_out(b), kind=c.kind, parent_id=c.parent_id,
        baseline=_best_out(view.baseline), improvement=view.improvement,
        warm_from=list(c.options.get("warm_from", [])), stop_reason=c.stop_reason,
        failure_retries=c.failure_retries,
        conflict_policy=c.conflict_policy,
    )


def _best_out(b: Any) -> BestOut | None:
    return None if b is None else BestOut(
        trial_id=b.trial_id, seq=b.seq, theta=b.theta, params=b.params,
        objective=b.objective, value=b.value, metrics=b.metrics,
    )


def context_schemas() -> dict[str, list[dict[str, Any]]]:
    """The OpenAPI alternatives of ``CampaignSpec.model`` and ``.context`` from the systems
    registered now (built-in and declared in files): the enum of their names, a pattern for
    logged contexts when a system takes them (``open_contexts``), or null.

    ``model`` is the context of a system whose contexts are models (sim); ``context`` takes
    every system's contexts (``Engine.validate_spec`` accepts a model there too).
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for field, systems in (("model", [s for s in SYSTEMS if s.context_label == "model"]),
                           ("context", list(SYSTEMS))):
        names = list(dict.fromkeys(c for s in systems for c in s.contexts))
        branches: list[dict[str, Any]] = []
        if names:
            branches.append({"type": "string", "enum": names})
        if any(s.open_contexts for s in systems):
            branches.append({
                "type": "string", "pattern": CONTEXT_PATTERN, "maxLength": 32,
                "description": "a logged context (recordings), accepted when a registered "
                "replay agent serves it"})
        out[field] = [*branches, {"type": "null"}]
    return out


def _enumerate_contexts(app: FastAPI) -> None:
    """Make the OpenAPI document list the systems' models and contexts as of now (the app's
    build: systems from files are registered before it)."""
    schemas = context_schemas()
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = build()  # caches itself in app.openapi_schema; patched in place once
            props = doc["components"]["schemas"]["CampaignSpec"]["properties"]
            for field, branches in schemas.items():
                kept = {k: v for k, v in props[field].items()
                        if k not in ("anyOf", "type", "maxLength")}
                props[field] = {**kept, "anyOf": branches}
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _system_out(s: SystemSpec) -> dict[str, Any]:
    return {
        "name": s.name, "title": s.label, "description": s.description,
        "context_label": s.context_label, "contexts": list(s.contexts),
        "has_ground_truth": s.has_ground_truth, "state": list(s.state_axes),
        "filter": {"rate_hz": s.filter.rate_hz, "max_accel": list(s.filter.max_accel),
                   "window_q": s.filter.window_q, "window_r": s.filter.window_r},
        "parameters": [
            {"name": p.name, "unit": p.unit, "low": p.low, "high": p.high, "type": p.kind,
             "scale": p.scale, "description": p.description,
             "current": None if s.current is None else s.current.get(p.name)}
            for p in s.space.specs
        ],
    }


def _context_label(system: str) -> str:
    return SYSTEMS.get(system).context_label if system in SYSTEMS else "context"


def _validation_out(v: ValidationView) -> ValidationOut:
    return ValidationOut(
        campaign_id=v.campaign_id, validation_id=v.validation.id, status=v.status,
        trial_id=v.trial_id, trial_seq=v.trial_seq, theta=v.theta, params=v.params,
        executions=v.executions, executions_recorded=v.executions_recorded, sse=v.sse,
        sse_mean=v.sse_mean, sse_std=v.sse_std,
        sse_ci95=None if v.sse_ci95 is None else list(v.sse_ci95), agents=v.agents,
        created_at=v.validation.created_at, finished_at=v.validation.finished_at,
    )


def _report_json(data: dict[str, Any]) -> Response:
    return Response(json.dumps(data, separators=(",", ":"), allow_nan=False),
                    media_type="application/json", headers={"Cache-Control": "no-store"})


# Row dataclasses carry the response fields under the same names: pydantic-core reads them
# (from_attributes) and writes JSON in one pass, several times faster than building models in
# Python and letting FastAPI validate them again, which matters for 1,000-trial lists.
_TRIALS = TypeAdapter(list[TrialOut])
_EXECUTIONS = TypeAdapter(list[ExecutionOut])
_FAILURES = TypeAdapter(list[FailureOut])
_CONFLICTS = TypeAdapter(list[ConflictOut])
_CAMPAIGNS = TypeAdapter(list[CampaignOut])
_AGENTS = TypeAdapter(list[AgentOut])
_SYSTEMS = TypeAdapter(list[dict[str, Any]])

#: Every list route pages (``service.paging``): ``limit``, ``cursor``, ``Link`` / ``X-Total-Count``.
Page = Annotated[PageRequest, Depends(paging.page)]
_PAGED = {200: {"headers": paging.PAGE_HEADERS, "description": "one page of the list "
                "(service.paging: limit, cursor; Link rel=next, X-Total-Count)"}}


def _dump(adapter: TypeAdapter[Any], rows: Sequence[Any]) -> bytes:
    return adapter.dump_json(adapter.validate_python(rows, from_attributes=True))


def _paged_in_memory(request: Request, page: PageRequest, lst: str, rows: Sequence[Any],
                     key: Callable[[Any], Any], key_type: type[int] | type[str],
                     dump: Callable[[Sequence[Any]], bytes]) -> Response:
    """One page of a short list held in memory, sorted by ``key`` (agents, executions of one
    trial, systems): keyset paging as the stored lists have it."""
    rest = paging.after_key(rows, key, page.after(lst, key_type))
    part = rest[: page.limit]
    last = key(part[-1]) if len(rest) > page.limit else None
    return paging.paged(dump(part), request, page, lst, last, len(rows))


def _paged_by_id(request: Request, page: PageRequest, lst: str, rows: Sequence[Any],
                 adapter: TypeAdapter[Any]) -> Response:
    """One page of a trial's records in the order they arrived (their ids): failures and
    conflicts."""
    return _paged_in_memory(request, page, lst, sorted(rows, key=lambda r: r.id),
                            lambda r: r.id, int, lambda part: _dump(adapter, part))


def _best_params_response(eng: Engine, campaign_id: int, fmt: str, node: str | None) -> Response:
    """``GET /api/campaigns/{id}/best-params``: the file, or 422 for a bad node name."""
    try:
        f = report.best_params_file(eng, campaign_id, fmt, node)
    except report.NotACampaign:
        raise
    except ValueError as exc:
        return JSONResponse({"detail": [{"loc": ["query", "node"], "msg": str(exc),
                                         "type": "value_error", "input": node}]},
                            status_code=422)
    return Response(f.text, media_type=f.media_type,
                    headers={"Content-Disposition": f'attachment; filename="{f.filename}"'})


def _same_campaign(campaign_id: int) -> JSONResponse:
    """422 for ``/api/compare?a=N&b=N``, in the shape of a request validation error."""
    msg = str(report.SameCampaign(campaign_id))
    return JSONResponse({"detail": [{"loc": ["query", "b"], "msg": msg, "type": "value_error",
                                     "input": campaign_id}]}, status_code=422)


def _agent_out(a: AgentRow) -> AgentOut:
    caps = a.capabilities
    return AgentOut(
        name=a.name, systems=list(caps.systems),
        contexts={k: list(v) for k, v in caps.contexts.items()},
        has_ground_truth=a.has_ground_truth, max_leases=caps.max_leases, online=a.online,
        first_seen=a.first_seen,
        last_seen=a.last_seen,
    )


# -- errors ---------------------------------------------------------------------------------


#: An error response quotes at most this many characters of what was sent.
ECHO_CHARS = 64
#: ... and lists at most this many errors (a 50 MB list of bad items gets a short answer).
MAX_ERRORS = 10


_REPR = reprlib.Repr()  # keyword arguments only from Python 3.12
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist = 2, 4, 4
_REPR.maxstring = _REPR.maxother = ECHO_CHARS


def _clip(text: str, limit: int = ECHO_CHARS) -> str:
    text = text if len(text) <= limit else text[: limit - 1] + "…"
    return text.encode("utf-8", "backslashreplace").decode("utf-8")  # lone surrogates too


def _short(value: Any) -> Any:
    """A JSON-safe, short stand-in for an input value: numbers and bools as they are (non-finite
    ones as text), anything else as a prefix of its text (reprlib: bounded work however big)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int):
        return value if abs(value) < 2**53 else _clip(_REPR.repr(value))
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    return _clip(value if isinstance(value, str) else _REPR.repr(value))


def _validation_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """FastAPI's 422 items (type, loc, msg, input) with every string short and encodable."""
    out = []
    for err in list(errors)[:MAX_ERRORS]:
        item: dict[str, Any] = {
            "type": _clip(str(err.get("type", "value_error"))),
            "loc": [p if isinstance(p, int) else _clip(str(p)) for p in err.get("loc", ())][:8],
            "msg": _clip(str(err.get("msg", "")), 300),
        }
        if "input" in err:
            item["input"] = _short(err["input"])
        out.append(item)
    return out


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        # Never echo the whole input: a 50 MB body must not get a 150 MB answer, and a lone
        # surrogate or a NaN in the input must not turn the 422 into a 500.
        return JSONResponse({"detail": _validation_errors(exc.errors())},
                            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(SpecError)
    async def _spec(_: Request, exc: SpecError) -> JSONResponse:
        detail = [{"type": "value_error", "loc": ["body", exc.field], "msg": exc.message}]
        return JSONResponse({"detail": detail}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_404_NOT_FOUND)

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_409_CONFLICT)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        # The log has the traceback; the client learns nothing about the server's insides.
        return JSONResponse({"detail": "internal server error"},
                            status_code=status.HTTP_500_INTERNAL_SERVER_ERROR)


# -- auth -----------------------------------------------------------------------------------


_bearer = HTTPBearer(
    auto_error=False,
    description="APETUNE_API_TOKEN: mutating calls (and reads with APETUNE_API_PROTECT_READS)",
)


def _document_bearer(
    _: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Only puts the bearer scheme into the OpenAPI document; the middleware enforces it."""


# -- docs -----------------------------------------------------------------------------------

_SWAGGER_INIT = """window.ui = SwaggerUIBundle({url: "/openapi.json", dom_id: "#swagger-ui",
  deepLinking: true, presets: [SwaggerUIBundle.presets.apis], layout: "BaseLayout"});
"""
_SWAGGER_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>APE Tuner · REST API</title>
<link rel="stylesheet" href="/docs/swagger-ui.css"></head>
<body><div id="swagger-ui"></div>
<script src="/docs/swagger-ui-bundle.js"></script><script src="/docs/init.js"></script>
</body></html>
"""


def _install_docs(app: FastAPI) -> None:
    """``/docs``: Swagger UI from the installed ``fastapi-offline`` package (no CDN, so an
    offline site has it too), started by a script of ours, so the page's CSP needs no inline
    script. Without the package, ``/docs`` is a 404 and ``/openapi.json`` still works."""
    try:
        import fastapi_offline
    except ImportError:
        return
    static = FilePath(fastapi_offline.__file__).parent / "static"
    files = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css"}
    if not all((static / name).is_file() for name in files):
        return

    @app.get("/docs", include_in_schema=False)
    def docs() -> Response:
        return Response(_SWAGGER_PAGE, media_type="text/html; charset=utf-8")

    @app.get("/docs/init.js", include_in_schema=False)
    def docs_init() -> Response:
        return Response(_SWAGGER_INIT, media_type="text/javascript")

    @app.get("/docs/{name}", include_in_schema=False)
    def docs_asset(name: str) -> Response:
        if name not in files:
            raise NotFound(f"no docs asset {name!r}")
        return Response((static / name).read_bytes(), media_type=files[name],
                        headers={"Cache-Control": "public, max-age=86400"})


# -- app ------------------------------------------------------------------------------------


def _hooks(hooks: Hook | Sequence[Hook] | None) -> list[Hook]:
    if hooks is None:
        return []
    if callable(hooks):
        return [hooks]
    return list(hooks)


async def _run_hook(hook: Hook, app: FastAPI) -> None:
    result = hook(app)
    if inspect.isawaitable(result):
        await result


def _version() -> str:
    try:
        return metadata.version("apetune")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def create_app(
    settings: Settings | None = None,
    engine: Engine | None = None,
    store: Store | None = None,
    *,
    on_startup: Hook | Sequence[Hook] | None = None,
    on_shutdown: Hook | Sequence[Hook] | None = None,
    start_engine: bool = True,
) -> FastAPI:
    """The FastAPI app.

    Without ``engine``, one is built on ``store`` (or on ``SqlStore(settings.database_url)``,
    which creates the schema). A store built here is closed at shutdown; a passed-in engine or
    store belongs to the caller. ``start_engine=False`` leaves the worker alone (for tools that
    drive ``engine.step()`` themselves).
    """
    settings = settings or (engine.settings if engine is not None else get_settings())
    own_store = False
    if engine is None:
        if store is None:
            store = SqlStore(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
            own_store = True
        engine = Engine(store, settings)
    elif store is not None and store is not engine.store:
        raise ValueError("pass either an engine or a store, or the engine's own store")
    startup, shutdown = _hooks(on_startup), _hooks(on_shutdown)
    eng: Engine = engine

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if start_engine:
            eng.start()
        try:
            for hook in startup:
                await _run_hook(hook, app)
            yield
        finally:
            for hook in shutdown:
                try:
                    await _run_hook(hook, app)
                except Exception:
                    log.exception("shutdown hook %r failed", hook)
            if start_engine:
                eng.stop()
            if own_store:
                eng.store.close()

    app = FastAPI(
        title="APE Tuner",
        version=_version(),
        description="Tune perception parameters without ground truth: campaigns, trials, agents.",
        lifespan=lifespan,
        # Swagger UI comes from the installed package (_install_docs), never from a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.state.engine = eng
    app.state.settings = settings
    _install_error_handlers(app)

    app.add_middleware(RequestGuard, settings=settings)
    _install_docs(app)

    # The document declares the bearer scheme only where the guard demands it: with no token
    # set, a client that follows the document sends none and is served.
    secured = settings.api_token is not None
    mutating = [Depends(_document_bearer)] if secured else []
    reading = mutating if settings.api_protect_reads else []

    @app.post("/api/campaigns", status_code=status.HTTP_201_CREATED, dependencies=mutating,
              response_model=CampaignOut, tags=["campaigns"], responses=_WRITE_ERRORS)
    def create_campaign(spec: CampaignSpec) -> CampaignOut:
        """Start a campaign; its trials are queued by the engine within a tick."""
        return _campaign_out(eng.create_campaign(spec))

    @app.get("/api/campaigns", response_model=list[CampaignOut], tags=["campaigns"],
             dependencies=reading, responses={**_PAGED, **_READ_ERRORS})
    def list_campaigns(request: Request, page: Page) -> Response:
        """Campaigns with progress and best trial so far, oldest first (by id); paged."""
        got = eng.campaign_page(page.limit, after=page.after("campaigns", int))
        body = _CAMPAIGNS.dump_json([_campaign_out(v) for v in got.views])
        last = got.views[-1].campaign.id if got.more and got.views else None
        return paging.paged(body, request, page, "campaigns", last, got.total)

    @app.get("/api/campaigns/{campaign_id}", response_model=CampaignOut, tags=["campaigns"],
             dependencies=reading, responses={**_READ_ERRORS, **_errors(404)})
    def get_campaign(campaign_id: CampaignId) -> CampaignOut:
        """Status, progress and the best trial so far (θ, physical params, objective value)."""
        return _campaign_out(eng.get_campaign(campaign_id))

    @app.post("/api/campaigns/{campaign_id}/cancel", dependencies=mutating,
              response_model=CampaignOut, tags=["campaigns"],
              responses={**_WRITE_ERRORS, **_errors(404, 409)})
    def cancel_campaign(campaign_id: CampaignId) -> CampaignOut:
        """Cancel (idempotent); 409 if the campaign already completed or failed."""
        return _campaign_out(eng.cancel_campaign(campaign_id))

    @app.get("/api/campaigns/{campaign_id}/trials", response_model=list[TrialOut],
             dependencies=reading, tags=["campaigns"],
             responses={**_PAGED, **_READ_ERRORS, **_errors(404)})
    def list_trials(
        request: Request,
        campaign_id: CampaignId,
        page: Page,
        offset: Annotated[int | None, Query(
            ge=0, le=MAX_ID, description="first page only: skip this many trials (the "
            "cursor is the way on; kept for older clients)")] = None,
    ) -> Response:
        """Trials by seq, with trial means once completed; paged."""
        after = page.after("trials", int)
        if offset is not None and after is not None:
            raise paging.bad_query("offset", "give cursor or offset, not both", offset)
        rows = eng.list_trials(campaign_id, offset=offset or 0, limit=page.limit + 1,
                               after_seq=after)
        last = rows[page.limit - 1].seq if len(rows) > page.limit else None
        return paging.paged(_dump(_TRIALS, rows[: page.limit]), request, page, "trials", last,
                            eng.count_trials(campaign_id))

    @app.get("/api/campaigns/{campaign_id}/trials/{trial_id}/executions",
             response_model=list[ExecutionOut], tags=["campaigns"], dependencies=reading,
             responses={**_PAGED, **_READ_ERRORS, **_errors(404)})
    def list_executions(
        request: Request, campaign_id: CampaignId, trial_id: TrialId, page: Page
    ) -> Response:
        """Executions recorded for a trial, by index; paged."""
        rows = eng.list_executions(campaign_id, trial_id)  # at most the trial's executions
        return _paged_in_memory(request, page, "executions", rows, lambda e: e.index, int,
                                lambda part: _dump(_EXECUTIONS, part))

    @app.get("/api/campaigns/{campaign_id}/trials/{trial_id}/failures",
             response_model=list[FailureOut], tags=["campaigns"], dependencies=reading,
             responses={**_PAGED, **_READ_ERRORS, **_errors(404)})
    def list_failures(
        request: Request, campaign_id: CampaignId, trial_id: TrialId, page: Page
    ) -> Response:
        """Failed attempts of a trial's executions (code, one-line reason, output tail), in
        the order they arrived; paged. A failed execution has no metrics and is not in
        /executions."""
        return _paged_by_id(request, page, "failures", eng.list_failures(campaign_id, trial_id),
                            _FAILURES)

    @app.get("/api/campaigns/{campaign_id}/trials/{trial_id}/conflicts",
             response_model=list[ConflictOut], tags=["campaigns"], dependencies=reading,
             responses={**_PAGED, **_READ_ERRORS, **_errors(404)})
    def list_conflicts(
        request: Request, campaign_id: CampaignId, trial_id: TrialId, page: Page
    ) -> Response:
        """Second, different results reported for the trial's executions, in the order they
        arrived, with what the campaign's conflict policy did about each; paged."""
        return _paged_by_id(request, page, "conflicts",
                            eng.list_conflicts(campaign_id, trial_id), _CONFLICTS)

    @app.post("/api/campaigns/{campaign_id}/validate", dependencies=mutating,
              response_model=ValidationOut, tags=["validation"],
              status_code=status.HTTP_201_CREATED,
              responses={200: {"model": ValidationOut, "description": "already validating"},
                         **_WRITE_ERRORS, **_errors(404, 409)})
    def validate_campaign(
        campaign_id: CampaignId, response: Response, body: ValidateIn | None = None
    ) -> ValidationOut:
        """Run the finished campaign's best θ ``executions`` more times on agents with ground
        truth (outside its budget and history). 201 when created; 200 with the existing one
        when the same best trial is already validated with as many executions; 409 while the
        campaign runs, without a best trial, or without an agent with ground truth."""
        view, created = eng.validate_campaign(campaign_id, (body or ValidateIn()).executions)
        if not created:
            response.status_code = status.HTTP_200_OK
        return _validation_out(view)

    @app.get("/api/campaigns/{campaign_id}/validation", response_model=ValidationOut,
             dependencies=reading, tags=["validation"], responses={**_READ_ERRORS, **_errors(404)})
    def get_validation(campaign_id: CampaignId) -> ValidationOut:
        """The latest validation: state, per-execution SSE (by index, null until reported),
        mean, sample standard deviation and 95% t-interval of the mean. 404 if none."""
        view = eng.get_validation(campaign_id)
        if view is None:
            raise NotFound(f"campaign {campaign_id} has no validation; POST "
                           f"/api/campaigns/{campaign_id}/validate to start one")
        return _validation_out(view)

    @app.get("/api/campaigns/{campaign_id}/report", dependencies=reading, tags=["report"],
             responses={**_READ_ERRORS, **_errors(404)})
    def campaign_report(campaign_id: CampaignId) -> Response:
        """Everything the campaign page shows: formatted values, flags, Plotly figures
        (convergence; with ground truth τ-b, r-partitions, bootstrap τ vs N; validation)."""
        return _report_json(report.campaign_report(eng, campaign_id))

    @app.get("/api/campaigns/{campaign_id}/best-params", tags=["campaigns"],
             dependencies=reading,
             responses={200: {"content": {"application/yaml": {}}}, **_READ_ERRORS,
                        **_errors(404), 409: {"description": "no best trial yet"}})
    def best_params(
        campaign_id: CampaignId,
        format: Annotated[Literal["json", "yaml", "ros2"], Query(
            description="json, yaml, or ros2 (a ROS 2 parameters file)")] = "json",
        node: Annotated[str | None, Query(
            max_length=256, description="ros2: the node, e.g. /vo_node [default: /<system>_node]")
        ] = None,
    ) -> Response:
        """The best parameters so far in physical units, as a file to download."""
        return _best_params_response(eng, campaign_id, format, node)

    @app.get("/api/campaigns/{campaign_id}/parameters", tags=["report"], dependencies=reading,
             responses={**_READ_ERRORS, **_errors(404)})
    def parameters_report(campaign_id: CampaignId) -> Response:
        """The campaign page's parameter views as Plotly figures: importances (first-order
        variance decomposition, docs/METHOD.md), slice plots, parallel coordinates."""
        return _report_json(report.parameters_report(eng, campaign_id))

    @app.get("/api/campaigns/{campaign_id}/trials/{trial_id}/report", tags=["report"],
             dependencies=reading, responses={**_READ_ERRORS, **_errors(404)})
    def trial_report(campaign_id: CampaignId, trial_id: TrialId) -> Response:
        """Everything the trial page shows: θ in physical units, trial means and executions,
        formatted with units. 404 if the trial is not the campaign's."""
        return _report_json(report.trial_report(eng, campaign_id, trial_id))

    @app.get("/api/overview", dependencies=reading, tags=["report"],
             responses={**_PAGED, **_READ_ERRORS})
    def overview_report(request: Request, page: Page) -> Response:
        """Everything the campaign list (``/``) shows for one page of campaigns, newest
        first: status, progress, best value and validation, formatted, and the suggested
        comparisons; paged as the lists are (``page`` in the body says the same)."""
        data = report.index_report(eng, limit=page.limit,
                                   after=page.after(report.OVERVIEW_LIST, int))
        out = _report_json(data)
        out.headers.update(paging.page_headers(request, page, report.OVERVIEW_LIST,
                                               data["page"]["after"], data["page"]["total"]))
        return out

    @app.get("/api/compare", tags=["report"], dependencies=reading,
             responses={**_READ_ERRORS, **_errors(404)})
    def compare_report(
        a: Annotated[int, Query(ge=1, le=MAX_ID, description="campaign A (e.g. APE-tuned)")],
        b: Annotated[int, Query(ge=1, le=MAX_ID, description="campaign B (e.g. SSE-tuned)")],
        margin: Annotated[float, Query(gt=0, lt=10, description="non-inferiority margin")] = (
            report.DEFAULT_MARGIN),
    ) -> Response:
        """Everything the comparison page shows, with the verdict (docs/METHOD.md); 422 when
        ``a == b``."""
        if a == b:
            return _same_campaign(a)
        return _report_json(report.compare_report(eng, a, b, margin=margin))

    @app.get("/api/agents", dependencies=reading, response_model=list[AgentOut], tags=["agents"],
             responses={**_PAGED, **_READ_ERRORS})
    def list_agents(request: Request, page: Page) -> Response:
        """Agents seen by the server, online or not, by name; paged."""
        rows = sorted(eng.list_agents(), key=lambda a: a.name)
        return _paged_in_memory(request, page, "agents", rows, lambda a: a.name, str,
                                lambda part: _AGENTS.dump_json([_agent_out(a) for a in part]))

    @app.get("/api/systems", tags=["systems"], response_model=list[dict[str, Any]],
             responses={**_PAGED, **_errors(400, 500)})
    def list_systems(request: Request, page: Page) -> Response:
        """Every system this server tunes (the registry, in its order): contexts and what
        they are called, parameters with units, ranges and current values, state and filter
        settings; paged."""
        rows = list(enumerate(SYSTEMS))
        return _paged_in_memory(request, page, "systems", rows, lambda r: r[0], int,
                                lambda part: _SYSTEMS.dump_json([_system_out(s) for _, s in part]))

    @app.get("/api/health", response_model=HealthOut, tags=["health"],
             responses={503: {"model": HealthOut, "description": "database unreachable"},
                        **_errors(400, 500)})
    def health() -> Any:
        """200 when the database answers, else 503."""
        h = eng.health()
        ok = h["database"] == "ok"
        body = HealthOut(status="ok" if ok else "degraded", version=app.version, **h)
        if ok:
            return body
        return JSONResponse(body.model_dump(), status_code=status.HTTP_503_SERVICE_UNAVAILABLE)

    install_agent_routes(app, eng, mutating=mutating, reading=reading, errors=_errors)
    install_pages(app, eng)
    _enumerate_contexts(app)
    return app
