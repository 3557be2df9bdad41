"""How every list of the REST API pages (``service.api``), in one place.

A list takes ``limit`` (1..``MAX_LIMIT`` items, default ``DEFAULT_LIMIT``) and ``cursor`` (absent
for the first page). The body stays a JSON array of the items, in a stable order each list
states; the response says how to go on in two headers:

* ``Link: </api/...?limit=50&cursor=...>; rel="next"`` (RFC 8288) when another page follows,
  absent on the last page;
* ``X-Total-Count``: how many items the whole list has now.

A cursor is opaque: the key of the page's last item (an id, a seq, an index, a name) and the
list it belongs to, base64url-encoded. It is keyset paging, so an item added between two
requests never shifts a page or repeats an item. A cursor that is not one of the list's own
gives a 422 in the shape of any request validation error (``loc: ["query", "cursor"]``).
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar
from urllib.parse import urlencode

from fastapi import Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response

DEFAULT_LIMIT = 50
MAX_LIMIT = 1000
#: A cursor longer than this is not one of ours (a name key is at most 200 characters).
MAX_CURSOR_CHARS = 400
#: Keys of integer lists (ids, seqs, indices) fit the 32-bit INTEGER columns.
MAX_KEY = 2**31 - 1

Key = int | str
T = TypeVar("T")


@dataclass(frozen=True)
class PageRequest:
    """``limit`` and ``cursor`` of a list request (the ``page`` dependency)."""

    limit: int
    cursor: str | None

    def after(self, lst: str, key_type: type[int] | type[str]) -> Any:
        """The key the previous page ended with (None for the first page); 422 when the
        cursor is not one of list ``lst``'s."""
        if self.cursor is None:
            return None
        try:
            return decode_cursor(self.cursor, lst, key_type)
        except ValueError as exc:
            raise bad_query("cursor", str(exc), self.cursor) from None


def page(
    limit: Annotated[int, Query(
        ge=1, le=MAX_LIMIT,
        description=f"items per page, 1..{MAX_LIMIT} (default {DEFAULT_LIMIT})")] = DEFAULT_LIMIT,
    cursor: Annotated[str | None, Query(
        max_length=MAX_CURSOR_CHARS,
        description='where the page starts: the cursor of the `Link: <...>; rel="next"` header '
                    "of the previous page (none for the first page)")] = None,
) -> PageRequest:
    """The FastAPI dependency of every list route."""
    return PageRequest(limit=limit, cursor=cursor)


def bad_query(name: str, msg: str, value: Any) -> RequestValidationError:
    """A 422 for query parameter ``name``, in the shape FastAPI gives any invalid request."""
    return RequestValidationError([{"type": "value_error", "loc": ("query", name), "msg": msg,
                                    "input": value}])


def encode_cursor(lst: str, key: Key) -> str:
    raw = json.dumps([lst, key], separators=(",", ":"), ensure_ascii=True).encode()
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


def decode_cursor(cursor: str, lst: str, key_type: type[int] | type[str]) -> Key:
    """The key in ``cursor``; ValueError (a short reason) if it is not a cursor of ``lst``."""
    wrong = ValueError("not a cursor of this list; use the one of the previous page's "
                       'Link: rel="next" header, or none for the first page')
    if not cursor or len(cursor) > MAX_CURSOR_CHARS or not cursor.isascii():
        raise wrong
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        data = json.loads(raw.decode("ascii"))
    except (binascii.Error, ValueError, RecursionError):
        raise wrong from None
    if not (isinstance(data, list) and len(data) == 2 and data[0] == lst):
        raise wrong
    key = data[1]
    if key_type is int:
        if isinstance(key, bool) or not isinstance(key, int) or not 0 <= key <= MAX_KEY:
            raise wrong
    elif not isinstance(key, str) or len(key) > 200:
        raise wrong
    return key


def after_key(items: Sequence[T], key: Callable[[T], Key], after: Key | None) -> list[T]:
    """``items`` (sorted by ``key``) past ``after``: keyset paging of a list held in memory."""
    return list(items) if after is None else [x for x in items if key(x) > after]  # type: ignore[operator]


def paged(body: bytes, request: Request, req: PageRequest, lst: str, next_key: Key | None,
          total: int) -> Response:
    """The JSON array ``body`` with the paging headers (module docstring)."""
    return Response(body, media_type="application/json",
                    headers=page_headers(request, req, lst, next_key, total))


def page_headers(request: Request, req: PageRequest, lst: str, next_key: Key | None,
                 total: int) -> dict[str, str]:
    """``X-Total-Count``, and ``Link`` to the page after ``next_key`` if there is one."""
    headers = {"X-Total-Count": str(total)}
    if next_key is not None:
        headers["Link"] = f'<{next_url(request, req, lst, next_key)}>; rel="next"'
    return headers


def next_url(request: Request, req: PageRequest, lst: str, next_key: Key) -> str:
    """This request's path and query, at the page after ``next_key`` (same limit)."""
    query = [(k, v) for k, v in request.query_params.multi_items()
             if k not in ("cursor", "limit", "offset")]
    query += [("limit", str(req.limit)), ("cursor", encode_cursor(lst, next_key))]
    return f"{request.url.path}?{urlencode(query)}"


#: The OpenAPI ``headers`` of a list's 200 response.
PAGE_HEADERS: dict[str, Any] = {
    "Link": {"description": 'the next page: `<url>; rel="next"` (RFC 8288); absent on the '
                            "last page", "schema": {"type": "string"}},
    "X-Total-Count": {"description": "items in the whole list", "required": True,
                      "schema": {"type": "integer", "minimum": 0}},
}
