"""The web report's pages and static files, added to the REST app by ``service.api.create_app``.

``/``                       campaigns with status, best value, validation; compare links;
                            one page, newest first (``?limit=&cursor=`` as ``/api/overview``)
``/campaigns/{id}``         one campaign, live while it runs (``service.report.campaign_report``)
``/campaigns/{id}/trials/{trial_id}``  one trial: θ, means and executions (``trial_report``)
``/compare?a={id}&b={id}``  two campaigns side by side with the verdict (``compare_report``)
``/static/...``             CSS and the page script (``service/static``); ``plotly.min.js``
                            comes from the installed plotly package, so nothing is loaded from
                            the internet

Handlers only parse the URL, call ``service.report`` and render; an unknown id is a 404 page,
never a 500. The campaign and comparison pages are streamed: the head goes out at once, so the
browser loads plotly.js while the report is assembled (``service.report.render_stream``); ids
are checked before that, so that a 404 is still a 404. A page's data is also served as JSON by
``/api/campaigns/{id}/report`` and ``/api/compare`` (``service.api``): the pages poll those.
"""

from __future__ import annotations

import gzip
import threading
from collections.abc import Iterator
from typing import Annotated, Any

from fastapi import FastAPI, Query, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import HTMLResponse, RedirectResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from service import paging, report
from service.engine import Engine, NotFound

_MAX_ID = 2**31 - 1
_PLOTLY_GZ: bytes | None = None
_PLOTLY_LOCK = threading.Lock()


def _parse_id(text: str | None) -> int | None:
    """A campaign id from the URL, or None if it cannot be one (the page is then a 404)."""
    text = (text or "").strip()
    # ASCII digits only: str.isdigit() accepts "²", which int() refuses.
    if not text or len(text) > 12 or not all("0" <= ch <= "9" for ch in text):
        return None
    value = int(text)
    return value if 1 <= value <= _MAX_ID else None


def not_found(message: str, status_code: int = 404) -> HTMLResponse:
    title = "Not found" if status_code == 404 else "Bad request"
    body = report.render("error.html", {"flags": {}, "display": {}}, status=title,
                         message=message)
    return HTMLResponse(body, status_code=status_code)


def _plotly_gz() -> bytes:
    # 4.8 MB of JavaScript is about 1.4 MB gzipped; compress once, on first use.
    global _PLOTLY_GZ
    with _PLOTLY_LOCK:
        if _PLOTLY_GZ is None:
            _PLOTLY_GZ = gzip.compress(report.plotly_js_path().read_bytes(), compresslevel=6)
        return _PLOTLY_GZ


def _html_stream(parts: Iterator[str]) -> StreamingResponse:
    # A sync iterator: Starlette runs it in the thread pool, so the database work of the
    # second part never blocks the event loop.
    return StreamingResponse(parts, media_type="text/html; charset=utf-8",
                             headers={"Cache-Control": "no-store"})


def install_pages(app: FastAPI, engine: Engine) -> None:
    """Add the pages, the static files and an HTML 404 for non-API paths to ``app``.

    With an API token set, every page's data says so (``auth.token``): report.js then shows
    the token fields from the start and sends the token with each request (with
    ``api_protect_reads`` the pages themselves are reached through the guard's unlock page).
    """
    auth = {"token": engine.settings.api_token is not None}

    def with_auth(data: Any) -> dict[str, Any]:
        return {**data, "auth": auth}

    def index_page(limit: str | None, cursor: str | None) -> HTMLResponse:
        """One page of the campaign list (``?limit=..&cursor=..`` as ``/api/overview``)."""
        n = paging.DEFAULT_LIMIT if limit is None else _parse_id(limit)
        if n is None or n > paging.MAX_LIMIT:
            return not_found(f"limit must be an integer from 1 to {paging.MAX_LIMIT}.", 400)
        try:
            after = (None if cursor is None
                     else paging.decode_cursor(cursor, report.OVERVIEW_LIST, int))
        except ValueError:
            return not_found("That page of campaigns does not exist: its cursor is not one "
                             "this list gave out. Start from the first page, /.", 400)
        return HTMLResponse(report.render("index.html", with_auth(report.index_report(
            engine, limit=n, after=after))), headers={"Cache-Control": "no-store"})

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index(limit: str | None = None, cursor: str | None = None) -> HTMLResponse:
        return index_page(limit, cursor)

    @app.get("/campaigns/{campaign_id}", response_class=HTMLResponse, include_in_schema=False)
    def campaign_page(campaign_id: str) -> Response:
        cid = _parse_id(campaign_id)
        if cid is None:
            return not_found(f"There is no campaign {campaign_id!r}: ids are positive integers.")
        try:
            c = engine.store.get_campaign(cid)
        except NotFound:
            return not_found(f"There is no campaign {cid}.")
        if c.is_validation:
            # A validation has no page of its own; it is a section of its campaign's.
            return RedirectResponse(f"/campaigns/{c.parent_id}#validation", status_code=303)
        title = f"Campaign {c.id}: {c.name} · APE Tuner"
        return _html_stream(report.render_stream(
            "campaign.html", title, lambda: with_auth(report.campaign_report(engine, cid))))

    @app.get("/campaigns/{campaign_id}/trials/{trial_id}", response_class=HTMLResponse,
             include_in_schema=False)
    def trial_page(campaign_id: str, trial_id: str) -> Response:
        cid, tid = _parse_id(campaign_id), _parse_id(trial_id)
        if cid is None or tid is None:
            return not_found(f"There is no trial {trial_id!r} of campaign {campaign_id!r}: "
                             "ids are positive integers.")
        try:
            data = report.trial_report(engine, cid, tid)
        except NotFound:
            return not_found(f"Campaign {cid} has no trial {tid}.")
        return HTMLResponse(report.render("trial.html", with_auth(data)),
                            headers={"Cache-Control": "no-store"})

    @app.get("/compare", response_class=HTMLResponse, include_in_schema=False)
    def compare_page(
        a: str | None = None,
        b: str | None = None,
        margin: Annotated[float, Query(gt=0, lt=10)] = report.DEFAULT_MARGIN,
    ) -> Response:
        if a is None and b is None:
            return index_page(None, None)
        ia, ib = _parse_id(a), _parse_id(b)
        if ia is None or ib is None:
            return not_found("Compare needs two campaign ids: /compare?a=1&b=2.", 400)
        if ia == ib:
            return not_found(f"Cannot compare campaign {ia} with itself: choose two different "
                             "campaigns, e.g. an APE-tuned and an SSE-tuned one.", 400)
        labels = []
        for cid in (ia, ib):
            try:
                c = engine.store.get_campaign(cid)
            except NotFound:
                return not_found(f"Cannot compare: there is no campaign {cid}.")
            if c.is_validation:
                return not_found(f"Campaign {cid} is a validation of campaign {c.parent_id}; "
                                 f"compare campaign {c.parent_id} instead.")
            labels.append(report.label(c.objective, c.id))
        title = f"{labels[0]} vs {labels[1]} · APE Tuner"
        return _html_stream(report.render_stream(
            "compare.html", title,
            lambda: with_auth(report.compare_report(engine, ia, ib, margin=margin))))

    @app.get("/static/plotly.min.js", include_in_schema=False)
    def plotly_js(request: Request) -> Response:
        headers = {"Cache-Control": "public, max-age=86400", "Vary": "Accept-Encoding"}
        if "gzip" in request.headers.get("accept-encoding", ""):
            headers["Content-Encoding"] = "gzip"
            return Response(_plotly_gz(), media_type="text/javascript", headers=headers)
        return Response(report.plotly_js_path().read_bytes(), media_type="text/javascript",
                        headers=headers)

    app.mount("/static", StaticFiles(directory=str(report.STATIC)), name="static")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Any:
        # People get a page, programs (anything under /api) keep the JSON error.
        if (
            exc.status_code == 404
            and request.method in ("GET", "HEAD")
            and not request.url.path.startswith("/api")
        ):
            return not_found(f"There is no page {request.url.path}.")
        return await http_exception_handler(request, exc)
