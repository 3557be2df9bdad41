"""The HTTP boundary (service.http_guard and the API's error handlers) against a careless or
hostile client: surrogates, huge bodies, wrong media types, cross-site forms, DNS rebinding,
empty tokens, HEAD, headers, offline docs and the documented statuses. Each case checks the
answer and that nothing was stored."""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from typing import Any

import pytest
from pydantic import SecretStr, ValidationError

from service.api import create_app
from service.http_guard import CONTENT_SECURITY_POLICY, host_name
from service.settings import Settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

BODY: dict[str, Any] = {
    "name": "guard", "system": "sim", "model": "DN", "objective": "ape", "strategy": "random",
    "budget": 3, "executions_per_trial": 2, "parallel_trials": 1, "seed": 1,
}
JSON = {"Content-Type": "application/json"}
TOKEN = "t0ken-for-tests"


def _client(settings: Settings, base_url: str = "http://127.0.0.1:8000") -> TestClient:
    return TestClient(create_app(settings, start_engine=False), base_url=base_url,
                      raise_server_exceptions=False)


@pytest.fixture
def db_url(tmp_path) -> str:
    """SQLite only: these are checks at the HTTP boundary, in front of any database."""
    return f"sqlite:///{tmp_path / 'apetune.db'}"


@pytest.fixture
def open_settings(settings: Settings) -> Settings:
    """No token, loopback hosts only (the defaults a fresh install has)."""
    return settings.model_copy(update={"api_token": None,
                                       "allowed_hosts": ["127.0.0.1", "localhost", "::1"]})


@pytest.fixture
def client(open_settings: Settings) -> Iterator[TestClient]:
    with _client(open_settings) as c:
        yield c


def _campaigns(c: TestClient, headers: dict[str, str] | None = None) -> list[Any]:
    r = c.get("/api/campaigns", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


# -- bodies -------------------------------------------------------------------------------------


def _with(field: str, raw_value: str) -> bytes:
    body = {**BODY, field: "PLACEHOLDER"}
    return json.dumps(body).replace('"PLACEHOLDER"', raw_value).encode()


@pytest.mark.parametrize(
    "content",
    [
        _with("name", '"\\ud800"'),
        _with("name", '"ok\\udfff"'),
        _with("system", '"\\ud800"'),
        _with("extra_key", '"\\ud800"'),
        json.dumps({**BODY, "PLACEHOLDER": 1}).replace("PLACEHOLDER", "\\ud800").encode(),
        _with("name", '["\\ud83d", 1]'),
    ],
)
def test_a_lone_surrogate_anywhere_is_a_422_not_a_500(client: TestClient, content: bytes) -> None:
    r = client.post("/api/campaigns", content=content, headers=JSON)
    assert r.status_code == 422, r.text
    assert "surrogate" in r.json()["detail"][0]["msg"]
    assert _campaigns(client) == []


def test_a_surrogate_pair_and_an_escaped_backslash_are_fine(client: TestClient) -> None:
    r = client.post("/api/campaigns", content=_with("name", '"robot \\ud83e\\udd16"'), headers=JSON)
    assert r.status_code == 201 and r.json()["name"] == "robot \U0001f916"
    r = client.post("/api/campaigns", content=_with("name", '"C:\\\\ud800"'), headers=JSON)
    assert r.status_code == 201 and r.json()["name"] == "C:\\ud800"


def test_validate_with_a_surrogate_is_a_422(client: TestClient) -> None:
    r = client.post("/api/campaigns/1/validate", content=b'{"executions": "\\ud800"}',
                    headers=JSON)
    assert r.status_code == 422


def test_invalid_utf8_and_deep_nesting_get_the_422_shape(client: TestClient) -> None:
    for content in (b'{"name": "\xff\xfe"}', b"[" * 5000 + b"]" * 5000):
        r = client.post("/api/campaigns", content=content, headers=JSON)
        assert r.status_code == 422, r.text
        (item,) = r.json()["detail"]
        assert item["loc"] == ["body"] and item["type"] and item["msg"]
    assert _campaigns(client) == []


def test_a_huge_body_is_413_and_never_echoed(client: TestClient) -> None:
    big = json.dumps({**BODY, "name": "x" * (2 << 20)}).encode()
    r = client.post("/api/campaigns", content=big, headers=JSON)
    assert r.status_code == 413 and len(r.content) < 200
    # Streamed without Content-Length: counted as it arrives.
    def chunks() -> Iterator[bytes]:
        for i in range(0, len(big), 65536):
            yield big[i : i + 65536]

    r = client.post("/api/campaigns", content=chunks(), headers=JSON)
    assert r.status_code == 413
    assert _campaigns(client) == []


def test_a_422_echoes_only_a_short_prefix(client: TestClient) -> None:
    for value in ("y" * 400_000, ["z" * 1000] * 400, 10**40, 1e308):
        r = client.post("/api/campaigns", json={**BODY, "name": value, "budget": value},
                        headers=JSON)
        assert r.status_code == 422
        assert len(r.content) < 2000, len(r.content)
    r = client.post("/api/campaigns", content=_with("budget", "NaN"), headers=JSON)
    assert r.status_code == 422 and len(r.content) < 2000


# -- media type, origin, host -------------------------------------------------------------------


@pytest.mark.parametrize(
    "headers",
    [{}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"},
     {"Content-Type": "multipart/form-data; boundary=x"}, {"Content-Type": "application/jsonx"}],
)
def test_mutating_requests_need_json(client: TestClient, headers: dict[str, str]) -> None:
    r = client.post("/api/campaigns", content=json.dumps(BODY).encode(), headers=headers)
    assert r.status_code == 415, r.text
    assert _campaigns(client) == []


def test_a_bodyless_post_may_omit_the_content_type_but_not_send_another(
    client: TestClient,
) -> None:
    cid = client.post("/api/campaigns", json=BODY).json()["id"]
    form = {"Content-Type": "application/x-www-form-urlencoded"}
    assert client.post(f"/api/campaigns/{cid}/cancel", headers=form).status_code == 415
    assert client.post(f"/api/campaigns/{cid}/cancel", headers={"Content-Type": "text/plain"},
                       content=b"").status_code == 415
    assert client.get(f"/api/campaigns/{cid}").json()["status"] == "pending"
    assert client.post(f"/api/campaigns/{cid}/cancel").status_code == 200  # curl -X POST


def test_cross_site_form_cannot_cancel(client: TestClient) -> None:
    cid = client.post("/api/campaigns", json=BODY).json()["id"]
    hostile = [
        {"Origin": "http://evil.example", "Content-Type": "application/json"},
        {"Origin": "null", "Content-Type": "application/json"},
        {"Sec-Fetch-Site": "cross-site", "Content-Type": "application/json"},
        {"Sec-Fetch-Site": "same-site", "Origin": "http://127.0.0.1:8001", **JSON},
        {"Origin": "http://evil.example", "Content-Type": "application/x-www-form-urlencoded"},
        {"Origin": "http://evil.example"},  # fetch(url, {method: "POST", mode: "no-cors"})
        {"Sec-Fetch-Site": "cross-site"},
    ]
    for headers in hostile:
        r = client.post(f"/api/campaigns/{cid}/cancel", headers=headers)
        assert r.status_code in (403, 415), (headers, r.status_code)
        assert r.status_code == 403 or "Origin" not in headers or headers["Origin"] == ""
    assert client.get(f"/api/campaigns/{cid}").json()["status"] == "pending"
    # The server's own page (same origin) and programs (no Origin) may.
    own = {"Origin": "http://127.0.0.1:8000", "Sec-Fetch-Site": "same-origin", **JSON}
    assert client.post(f"/api/campaigns/{cid}/cancel", headers=own).status_code == 200


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "127.0.0.2", "", "[::2]"])
def test_dns_rebinding_hosts_are_refused(open_settings: Settings, host: str) -> None:
    with _client(open_settings) as c:
        for method, url, kw in (("GET", "/api/campaigns", {}), ("GET", "/", {}),
                                ("POST", "/api/campaigns", {"json": BODY})):
            r = c.request(method, url, headers={"Host": host}, **kw)
            assert r.status_code == 400, (method, url, host, r.status_code)
        assert _campaigns(c) == []


def test_allowed_hosts_are_configurable(open_settings: Settings) -> None:
    s = open_settings.model_copy(update={"allowed_hosts": ["tuner.lab"]})
    with _client(s, base_url="http://tuner.lab:8000") as c:
        assert c.get("/api/campaigns").status_code == 200
        assert c.get("/api/campaigns", headers={"Host": "localhost"}).status_code == 400
    anything = open_settings.model_copy(update={"allowed_hosts": ["*"]})
    with _client(anything, base_url="http://whatever.example") as c:
        assert c.get("/api/campaigns").status_code == 200
    env = Settings(allowed_hosts="a.lab, b.lab")
    assert env.allowed_hosts == ["a.lab", "b.lab"]


def test_host_names_parse_ports_and_brackets() -> None:
    assert host_name("[::1]:8000") == "::1" and host_name("LocalHost:80") == "localhost"
    assert host_name("127.0.0.1") == "127.0.0.1" and host_name("") is None
    assert host_name("[::1") is None


# -- tokens -------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["", "   ", "\t"])
def test_an_empty_token_is_an_error_at_start_up(
    value: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(ValidationError, match="empty"):
        Settings(api_token=value)
    monkeypatch.setenv("APETUNE_API_TOKEN", value)
    with pytest.raises(ValidationError, match="empty"):
        Settings()
    from service.server import build_settings

    with pytest.raises(ValueError, match=r"api_token.*empty"):
        build_settings()


def test_protected_reads(open_settings: Settings) -> None:
    s = open_settings.model_copy(update={"api_token": SecretStr(TOKEN), "api_protect_reads": True})
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with _client(s) as c:
        for url in ("/api/campaigns", "/api/agents", "/", "/openapi.json", "/api/overview"):
            assert c.get(url).status_code == 401, url
            assert c.get(url, headers=auth).status_code == 200, url
        assert c.get("/api/health").status_code == 200
        assert c.get("/static/report.js").status_code == 200
        # A page is refused with the unlock page (it asks for the token; no data of ours),
        # the API and the documents for programs with the JSON 401.
        for url in ("/", "/campaigns/1", "/campaigns/1/trials/2", "/compare?a=1&b=2"):
            r = c.get(url)
            assert r.status_code == 401 and r.headers["content-type"].startswith("text/html")
            assert 'data-testid="unlock"' in r.text and "/static/unlock.js" in r.text
            assert "report-data" not in r.text
            assert c.head(url).status_code == 401 and c.head(url).content == b""
        for url in ("/api/campaigns", "/openapi.json", "/docs"):
            r = c.get(url)
            assert r.status_code == 401 and r.json() == {
                "detail": "missing or invalid bearer token"}, url
        assert c.get("/", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/campaigns/1", json={}).headers["content-type"].startswith(
            "application/json")  # a mutating request never gets the page
    s = s.model_copy(update={"api_protect_reads": False})
    with _client(s) as c:
        assert c.get("/api/campaigns").status_code == 200
        assert c.post("/api/campaigns", json=BODY).status_code == 401


def test_with_a_token_any_host_is_served(open_settings: Settings) -> None:
    s = open_settings.model_copy(update={"api_token": SecretStr(TOKEN)})
    with _client(s, base_url="http://tuner.example") as c:
        assert c.get("/api/campaigns").status_code == 200


# -- HEAD, headers, docs, OpenAPI -----------------------------------------------------------------


def test_head_works_where_get_does(client: TestClient) -> None:
    cid = client.post("/api/campaigns", json=BODY).json()["id"]
    for url in ("/api/health", "/api/campaigns", f"/api/campaigns/{cid}", "/", "/static/style.css",
                f"/campaigns/{cid}", "/docs"):
        get, head = client.get(url), client.head(url)
        assert head.status_code == get.status_code == 200, (url, head.status_code)
        assert head.content == b""
        assert head.headers["content-type"] == get.headers["content-type"]
    assert client.head("/api/campaigns/999").status_code == 404
    assert client.head("/api/campaigns/1/cancel").status_code == 405


def test_security_headers_on_pages_and_api(client: TestClient) -> None:
    for url in ("/", "/api/campaigns", "/docs", "/no/such/page"):
        r = client.get(url)
        assert r.headers["x-content-type-options"] == "nosniff", url
        assert r.headers["x-frame-options"] == "DENY"
        assert r.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
        # Scripts from this origin only (eval for Plotly's WebGL views), never inline.
        assert "script-src 'self' 'unsafe-eval';" in r.headers["content-security-policy"]
        assert "unsafe-inline'; style" not in r.headers["content-security-policy"]


def test_swagger_ui_is_served_offline(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    assert "http" not in page.text.replace("http-equiv", "")  # nothing from another host
    for asset in ("/docs/swagger-ui-bundle.js", "/docs/swagger-ui.css", "/docs/init.js"):
        r = client.get(asset)
        assert r.status_code == 200 and len(r.content) > 50, asset
    assert client.get("/docs/../settings.py").status_code == 404
    assert client.get("/redoc").status_code == 404


def test_openapi_lists_every_status(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    create = paths["/api/campaigns"]["post"]["responses"]
    assert {"201", "400", "401", "403", "413", "415", "422"} <= set(create)
    cancel = paths["/api/campaigns/{campaign_id}/cancel"]["post"]["responses"]
    assert {"200", "404", "409", "415", "422"} <= set(cancel)
    assert {"200", "404", "422"} <= set(paths["/api/campaigns/{campaign_id}"]["get"]["responses"])
    assert {"200", "503"} <= set(paths["/api/health"]["get"]["responses"])


def test_a_500_does_not_name_the_exception(client: TestClient, monkeypatch) -> None:
    def boom() -> list[Any]:
        raise KeyError("secret internals")

    monkeypatch.setattr(client.app.state.engine, "list_agents", boom)  # type: ignore[attr-defined]
    r = client.get("/api/agents")
    assert r.status_code == 500 and r.json() == {"detail": "internal server error"}
    assert "KeyError" not in r.text and "secret" not in r.text
