"""Every REST list pages one way (``service.paging``), and attacked it answers 422, never 500.

Walking a list with ``Link: rel="next"`` gives every item once in the stated order, with
``X-Total-Count`` the list's length; limits that are negative, zero, huge, fractional or not a
number, and cursors that are bogus, foreign, truncated, huge or of another list, all get a 422
naming the parameter, with a short body. The overview and the index page page the same way,
and an overview call costs as many SQL statements at 36 campaigns as at 6.
"""

from __future__ import annotations

import base64
import json
import re
import warnings
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from robot_agent.contract.messages import Capabilities
from service import paging
from service.api import create_app
from service.engine import Engine
from service.storage import WILDCARD, NewCampaign, SqlStore
from tests.support import sql_statements
from tuner.registry import SYSTEMS

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": (WILDCARD,)}, has_ground_truth=True)
METRICS = {"sse": 0.2, "ape": 0.1, "aol": 1.9, "sol": 190.0, "n_obs": 100}


def _campaign(store: SqlStore, k: int, *, trials: int = 0, executions: int = 2,
              objective: str = "ape") -> int:
    c = store.create_campaign(NewCampaign(
        name=f"c{k}", system="sim", context="DN", objective=objective, strategy="random",
        budget=max(trials, 1), executions_per_trial=executions,
        parallel_trials=max(trials, 1), seed=k))
    store.add_trials(c.id, [([0.01 * j + 0.001 * k] * 6, {"j": j}) for j in range(trials)])
    for _ in range(trials):
        lease = store.take_lease(f"a{k}", ANY_SIM)
        assert lease is not None
        for i in lease.executions:
            m = {**METRICS, "ape": 0.1 + 0.01 * ((k * 7 + lease.trial.seq) % 5)}
            store.record_execution(lease.job_id, lease.trial_id, i, m, f"a{k}")
    return c.id


@pytest.fixture
def client(engine: Engine) -> Iterator[TestClient]:
    with TestClient(create_app(engine=engine, start_engine=False),
                    raise_server_exceptions=False) as c:
        yield c


@pytest.fixture
def lists(engine: Engine) -> dict[str, str]:
    """Seven campaigns (one with 7 trials of 5 executions), seven agents: every list's URL."""
    store = engine.store
    big = _campaign(store, 0, trials=7, executions=5)
    for k in range(1, 7):
        _campaign(store, k, trials=1 if k % 2 else 0)
    for name in ("zeta", "alpha", "mu", "beta", "omega", "kappa", "delta"):
        store.upsert_agent(name, ANY_SIM)
    trial = store.list_trials(big)[3].id
    return {"campaigns": "/api/campaigns", "trials": f"/api/campaigns/{big}/trials",
            "executions": f"/api/campaigns/{big}/trials/{trial}/executions",
            "agents": "/api/agents", "systems": "/api/systems"}


def _next(r: Any) -> str | None:
    link = r.headers.get("link")
    if link is None:
        return None
    m = re.fullmatch(r'<([^>]+)>; rel="next"', link)
    assert m, link
    return m.group(1)


def _walk(client: TestClient, url: str, limit: int) -> tuple[list[Any], int]:
    items: list[Any] = []
    pages = 0
    nxt: str | None = f"{url}?limit={limit}"
    while nxt is not None:
        r = client.get(nxt)
        assert r.status_code == 200, r.text
        page = r.json()
        assert 1 <= len(page) <= limit or (not items and page == [])
        assert int(r.headers["x-total-count"]) >= len(items) + len(page)
        items += page
        pages += 1
        nxt = _next(r)
        assert pages < 50
    return items, pages


ORDER = {"campaigns": "id", "trials": "seq", "executions": "index", "agents": "name"}


def test_every_list_walks_to_every_item_once_in_its_order(
    client: TestClient, lists: dict[str, str]
) -> None:
    for name, url in lists.items():
        full = client.get(url, params={"limit": paging.MAX_LIMIT})
        assert full.status_code == 200 and _next(full) is None, (name, full.text)
        everything = full.json()
        total = int(full.headers["x-total-count"])
        assert total == len(everything) >= (len(SYSTEMS) if name == "systems" else 5), name
        for limit in (1, 2, 3):
            got, pages = _walk(client, url, limit)
            assert got == everything, (name, limit)
            assert pages == -(-total // limit), (name, limit)
        if name in ORDER:
            keys = [x[ORDER[name]] for x in everything]
            assert keys == sorted(keys) and len(set(keys)) == len(keys), name
    assert [s["name"] for s in client.get("/api/systems").json()] == [s.name for s in SYSTEMS]


def test_the_default_limit_is_stated_and_applied(client: TestClient, engine: Engine) -> None:
    for k in range(paging.DEFAULT_LIMIT + 5):
        _campaign(engine.store, k)
    r = client.get("/api/campaigns")
    assert len(r.json()) == paging.DEFAULT_LIMIT
    assert r.headers["x-total-count"] == str(paging.DEFAULT_LIMIT + 5)
    rest = client.get(_next(r) or "")
    assert len(rest.json()) == 5 and _next(rest) is None
    doc = client.get("/openapi.json").json()
    for path in ("/api/campaigns", "/api/campaigns/{campaign_id}/trials",
                 "/api/campaigns/{campaign_id}/trials/{trial_id}/executions", "/api/agents",
                 "/api/systems", "/api/overview"):
        op = doc["paths"][path]["get"]
        params = {p["name"]: p for p in op["parameters"]}
        assert params["limit"]["schema"]["maximum"] == paging.MAX_LIMIT, path
        assert params["limit"]["schema"]["default"] == paging.DEFAULT_LIMIT, path
        assert "cursor" in params, path
        assert set(op["responses"]["200"]["headers"]) == {"Link", "X-Total-Count"}, path


def test_a_campaign_created_between_pages_shifts_nothing(
    client: TestClient, engine: Engine
) -> None:
    ids = [_campaign(engine.store, k) for k in range(4)]
    first = client.get("/api/campaigns?limit=2")
    late = _campaign(engine.store, 99)
    second = client.get(_next(first) or "")
    assert [c["id"] for c in first.json() + second.json()] == ids
    third = client.get(_next(second) or "")
    assert [c["id"] for c in third.json()] == [late] and _next(third) is None


def _cursor(payload: Any) -> str:
    raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode()


BAD_LIMITS = ["0", "-1", "-99999999999999999999", str(paging.MAX_LIMIT + 1), "9" * 5000, "1.5",
              "1e3", "abc", "", "true", "0x10", "\u0663", "NaN", "inf"]
BAD_CURSORS = ["", "x", "!!!!", "====", "A" * 5000, "\u00e9t\u00e9", "%00", "..", "null",
               _cursor(["campaigns", -1]), _cursor(["campaigns", 2**40]),
               _cursor(["campaigns", "7"]), _cursor(["campaigns", True]),
               _cursor(["campaigns", 1.5]), _cursor(["campaigns", None]),
               _cursor(["campaigns"]), _cursor(["campaigns", 1, 2]), _cursor({"a": 1}),
               _cursor("campaigns"), _cursor(b"\xff\xfe\x00"), _cursor(b"[" * 250 + b"]" * 0),
               _cursor(["agents", "x" * 300]), _cursor(["nosuchlist", 1]),
               _cursor(["campaigns", 1]) + "!", _cursor(["campaigns", 1])[:-2]]


def test_hostile_limits_and_cursors_get_a_short_422(
    client: TestClient, lists: dict[str, str]
) -> None:
    urls = {**lists, "overview": "/api/overview"}
    for name, url in urls.items():
        own = {"campaigns": 1, "trials": 1, "executions": 1, "agents": "alpha",
               "systems": 0, "overview": 5}[name]
        # A cursor of another list is as bogus as any.
        other = _cursor(["trials" if name != "trials" else "agents", own])
        for value in BAD_LIMITS:
            r = client.get(url, params={"limit": value})
            assert r.status_code == 422, (name, value, r.status_code, r.text[:200])
            assert r.json()["detail"][0]["loc"] == ["query", "limit"], (name, value)
            assert len(r.content) < 2000, (name, value)
        for value in [*BAD_CURSORS, other]:
            r = client.get(url, params={"cursor": value})
            assert r.status_code == 422, (name, value[:40], r.status_code, r.text[:200])
            detail = r.json()["detail"][0]
            assert detail["loc"] == ["query", "cursor"], (name, value[:40])
            assert len(r.content) < 2000, (name, value[:40])
        assert client.get(url, params={"cursor": _cursor([
            "overview" if name == "overview" else name, own])}).status_code == 200, name
    r = client.get(lists["trials"], params={"offset": 2, "limit": 2})
    assert r.status_code == 200 and [t["seq"] for t in r.json()] == [3, 4]  # older clients
    r = client.get(lists["trials"], params={"offset": 2, "cursor": _cursor(["trials", 3])})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "offset"]


def test_fuzzed_paging_parameters_never_give_a_500(
    client: TestClient, lists: dict[str, str]
) -> None:
    urls = [*lists.values(), "/api/overview"]

    @hsettings(max_examples=60, deadline=None,
               suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(limit=st.none() | st.text(max_size=30) | st.integers(-(2**70), 2**70),
           cursor=st.none() | st.text(max_size=60) | st.binary(max_size=40).map(_cursor),
           which=st.integers(0, len(urls) - 1))
    def check(limit: Any, cursor: Any, which: int) -> None:
        params = {k: str(v) for k, v in (("limit", limit), ("cursor", cursor)) if v is not None}
        r = client.get(urls[which], params=params)
        assert r.status_code in (200, 422), (urls[which], params, r.status_code, r.text[:200])

    check()


def test_overview_and_index_page_page_alike(client: TestClient, engine: Engine) -> None:
    ids = [_campaign(engine.store, k, trials=1, objective=("ape", "sse")[k % 2])
           for k in range(5)]
    r = client.get("/api/overview?limit=2")
    data = r.json()
    assert data["display"]["ids"] == f"{ids[4]},{ids[3]}"  # newest first
    assert data["page"]["total"] == 5 and r.headers["x-total-count"] == "5"
    assert data["urls"]["api"] == "/api/overview?limit=2"
    api_next = _next(r)
    assert api_next is not None and data["page"]["next"] is not None
    cursor = api_next.split("cursor=")[1]
    assert data["page"]["next"] == f"/?limit=2&cursor={cursor}"
    second = client.get(api_next).json()
    assert second["display"]["ids"] == f"{ids[2]},{ids[1]}"
    assert second["urls"]["api"] == api_next  # a page polls itself only
    # The pair of an APE campaign names the newest SSE one, even from another page.
    assert {"a": ids[2], "b": ids[3]} == {k: second["pairs"][0][k] for k in ("a", "b")}
    last = client.get(_next(client.get(api_next)) or "").json()
    assert last["display"]["ids"] == f"{ids[0]}" and last["page"]["next"] is None

    page1 = client.get("/?limit=2")
    assert page1.status_code == 200
    assert f'data-campaign="{ids[4]}"' in page1.text and f'data-campaign="{ids[2]}"' not in (
        page1.text)
    assert f'href="{data["page"]["next"]}"'.replace("&", "&amp;") in page1.text
    page2 = client.get(data["page"]["next"])
    assert f'data-campaign="{ids[2]}"' in page2.text and 'href="/?limit=2"' in page2.text
    for bad in ("/?cursor=bogus", "/?limit=0", "/?limit=-3", "/?limit=x", "/?limit=1001",
                f"/?cursor={_cursor(['campaigns', 3])}"):
        r = client.get(bad)
        assert r.status_code == 400 and r.headers["content-type"].startswith("text/html"), bad


def test_an_overview_call_costs_the_same_statements_at_6_and_36_campaigns(
    client: TestClient, engine: Engine
) -> None:
    """The query count, not a timing: what made 467 campaigns cost a second was per-campaign
    queries (a best trial and a validation lookup each)."""
    store = engine.store

    def add(n: int) -> None:
        for k in range(n):
            cid = _campaign(store, k, trials=1, objective=("ape", "sse", "sol")[k % 3])
            best = store.best_trial(cid)
            assert best is not None
            v, _ = store.create_validation(cid, best.id, 2, seed=k)
            lease = store.take_lease("gt", ANY_SIM)
            assert lease is not None and lease.campaign.id == v.id
            for i in lease.executions:
                store.record_execution(lease.job_id, lease.trial_id, i, METRICS, "gt")

    def cost() -> tuple[int, int]:
        with sql_statements(store) as api:
            r = client.get("/api/overview?limit=5")
        assert r.status_code == 200 and len(r.json()["campaigns"]) == 5
        assert any(c["validation"] for c in r.json()["campaigns"])
        with sql_statements(store) as page:
            assert client.get("/?limit=5").status_code == 200
        return len(api), len(page)

    add(6)
    small = cost()
    add(30)
    assert cost() == small
    assert max(small) <= 12, small
