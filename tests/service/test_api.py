"""REST API over a real database: lifecycle, validation, 404s, auth, and no 500 from input."""

from __future__ import annotations

import threading
import time
import warnings
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import quote

import pytest
from fastapi import FastAPI
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from pydantic import SecretStr

from service.api import create_app
from service.engine import Engine
from service.settings import Settings
from service.storage import SqlStore
from tests import support
from tests.support import Robot, execution_result, seen

# Starlette 1.x deprecates httpx in its TestClient (warning at import and per client); it still
# works, and unlike a bare httpx ASGI transport it runs the app's lifespan.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
#: Every mutating request declares JSON, a body-less cancel too (service.http_guard).
JSON = {"Content-Type": "application/json"}
BODY: dict[str, Any] = {
    "name": "rest", "system": "sim", "model": "DN", "objective": "ape", "strategy": "random",
    "budget": 3, "executions_per_trial": 2, "parallel_trials": 2, "seed": 1,
}


@pytest.fixture
def app_settings(settings: Settings) -> Settings:
    return settings.model_copy(update={"api_token": None})


@pytest.fixture
def client(app_settings: Settings) -> Iterator[TestClient]:
    """The app with its own store and a running engine worker (lifespan)."""
    with TestClient(create_app(app_settings), raise_server_exceptions=False) as c:
        yield c


def engine_of(client: TestClient) -> Engine:
    app = client.app
    assert isinstance(app, FastAPI)
    return app.state.engine


def wait_for(predicate: Callable[[], bool], timeout: float = 20.0) -> None:
    assert support.wait_for(predicate, timeout), "timed out"


def test_campaign_lifecycle(client: TestClient, sim_agent: Robot,
                            run_execution: Callable[..., dict[str, float]]) -> None:
    r = client.post("/api/campaigns", json=BODY)
    assert r.status_code == 201, r.text
    created = r.json()
    cid = created["id"]
    assert created["status"] == "pending" and created["model"] == "DN"
    assert created["progress"]["budget"] == 3 and created["best"] is None

    # An agent in this process, as the Zenoh layer would drive it.
    engine = engine_of(client)

    def agent_loop() -> None:
        while engine.get_campaign(cid).campaign.status in ("pending", "running"):
            job = engine.pull_job(sim_agent.request)
            if job is None:
                time.sleep(0.02)
                continue
            for i, seed in zip(job.executions, job.seeds, strict=True):
                m = run_execution(job.context, job.theta, seed)
                engine.report_execution(execution_result(job.job_id, job.trial_id, i, m,
                                                        sim_agent.name))

    agent = threading.Thread(target=agent_loop)
    agent.start()
    wait_for(lambda: client.get(f"/api/campaigns/{cid}").json()["status"] == "completed")
    agent.join(10)

    detail = client.get(f"/api/campaigns/{cid}").json()
    assert detail["progress"]["trials_completed"] == 3
    assert detail["progress"]["executions_recorded"] == 6 == detail["progress"]["executions_total"]
    assert detail["progress"]["fraction"] == 1.0
    best = detail["best"]
    assert set(best) >= {"trial_id", "theta", "params", "value", "objective"}
    assert len(best["theta"]) == 6 and set(best["params"]) == {f"theta_{i}" for i in range(1, 7)}

    trials = client.get(f"/api/campaigns/{cid}/trials").json()
    assert [t["seq"] for t in trials] == [1, 2, 3]
    assert all(t["id"] and t["state"] == "completed" for t in trials)
    assert min(t["objective_value"] for t in trials) == best["value"]
    page = client.get(f"/api/campaigns/{cid}/trials", params={"offset": 1, "limit": 1}).json()
    assert [t["seq"] for t in page] == [2]
    execs = client.get(f"/api/campaigns/{cid}/trials/{trials[0]['id']}/executions").json()
    assert [e["index"] for e in execs] == [0, 1]
    assert all(e["agent"] == sim_agent.name and e["n_obs"] > 0 for e in execs)

    listed = client.get("/api/campaigns").json()
    assert [c["id"] for c in listed] == [cid]
    agents = client.get("/api/agents").json()
    assert agents[0]["name"] == sim_agent.name and agents[0]["has_ground_truth"] is True
    assert client.post(f"/api/campaigns/{cid}/cancel", headers=JSON).status_code == 409


def test_cancel(client: TestClient) -> None:
    cid = client.post("/api/campaigns", json=BODY).json()["id"]
    r = client.post(f"/api/campaigns/{cid}/cancel", headers=JSON)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert client.post(f"/api/campaigns/{cid}/cancel", headers=JSON).json()["status"] == "cancelled"
    assert client.post("/api/campaigns/999/cancel", headers=JSON).status_code == 404


INVALID: list[tuple[dict[str, Any], str]] = [
    ({"system": "radar"}, "system"),
    ({"objective": "mse"}, "objective"),
    ({"strategy": "tpe"}, "strategy"),
    ({"model": "DNX"}, "model"),
    ({"model": None}, "model"),
    ({"system": "vo", "model": None, "context": "grass"}, "context"),
    ({"system": "vo", "model": None}, "context"),
    ({"system": "lo", "context": "clear"}, "model"),
    ({"budget": 0}, "budget"),
    ({"budget": 10**6}, "budget"),
    ({"budget": "3"}, "budget"),
    ({"budget": 2.5}, "budget"),
    ({"budget": True}, "budget"),
    ({"executions_per_trial": 0}, "executions_per_trial"),
    ({"executions_per_trial": 10**4}, "executions_per_trial"),
    ({"parallel_trials": -1}, "parallel_trials"),
    ({"parallel_trials": 10**4}, "parallel_trials"),
    ({"seed": -1}, "seed"),
    ({"seed": 2**32}, "seed"),
    ({"name": ""}, "name"),
    ({"name": "x" * 201}, "name"),
    ({"name": "nul\x00byte"}, "name"),
    ({"budjet": 3}, "budjet"),
    ({"objective": "sse"}, "objective"),  # no agent with ground truth is registered
    ({"baseline": "yesterday"}, "baseline"),
    ({"baseline": {"theta_1": "high"}}, "baseline"),
    ({"baseline": {"theta_1": 7}}, "baseline"),
    ({"baseline": {"focal": 1}}, "baseline"),
    ({"warm_start": [12345]}, "warm_start"),
    ({"warm_start": ["1"]}, "warm_start"),
    ({"warm_start": list(range(1, 30))}, "warm_start"),
    ({"executions": {"policy": "adaptive", "min": 2, "max": 10}}, "executions"),
    ({"executions": {"policy": "fixed", "n": "ten"}}, "executions"),
    ({"executions": [2, 10]}, "executions"),
    ({"stop": {"ei_fraction": 0.01, "patience": 5}}, "stop"),
]


def test_validation_names_the_field(client: TestClient) -> None:
    for change, field in INVALID:
        r = client.post("/api/campaigns", json={**BODY, **change})
        assert r.status_code == 422, (change, r.text)
        detail = r.json()["detail"]
        assert any(field in map(str, d["loc"]) for d in detail), (change, detail)
        assert all(d["msg"] for d in detail)
    assert client.get("/api/campaigns").json() == []


def test_missing_fields_and_malformed_bodies(client: TestClient) -> None:
    r = client.post("/api/campaigns", json={})
    assert r.status_code == 422
    missing = {d["loc"][-1] for d in r.json()["detail"]}
    assert missing == {"name", "system", "objective"}
    for raw in ("{", "[]", "null", '"x"', '{"budget": NaN}', "\xff"):
        r = client.post("/api/campaigns", content=raw.encode("utf-8", "surrogateescape"),
                        headers={"content-type": "application/json"})
        assert r.status_code == 422, (raw, r.text)


def test_sse_accepted_once_a_ground_truth_agent_is_registered(client: TestClient) -> None:
    engine_of(client).agent_seen(*seen(Robot("gt", ["sim"], {}, has_ground_truth=True)))
    r = client.post("/api/campaigns", json={**BODY, "objective": "sse"})
    assert r.status_code == 201, r.text


def test_unknown_ids(client: TestClient) -> None:
    assert client.get("/api/campaigns/1").status_code == 404
    assert client.get("/api/campaigns/1/trials").status_code == 404
    cid = client.post("/api/campaigns", json=BODY).json()["id"]
    other = client.post("/api/campaigns", json=BODY).json()["id"]
    wait_for(lambda: len(client.get(f"/api/campaigns/{other}/trials").json()) > 0)
    trial = client.get(f"/api/campaigns/{other}/trials").json()[0]["id"]
    assert client.get(f"/api/campaigns/{cid}/trials/{trial}/executions").status_code == 404
    assert client.get(f"/api/campaigns/{other}/trials/{trial}/executions").json() == []
    assert client.get(f"/api/campaigns/{other}/trials/999999/executions").status_code == 404
    for bad in ("0", "-1", "abc", str(2**31), str(10**40)):
        r = client.get(f"/api/campaigns/{bad}")
        assert r.status_code == 422, (bad, r.status_code)


def test_token_required_for_mutating_calls(app_settings: Settings) -> None:
    secured = app_settings.model_copy(update={"api_token": SecretStr(TOKEN)})
    with TestClient(create_app(secured), raise_server_exceptions=False) as c:
        refused: list[dict[str, str | bytes]] = [
            {}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN},
            {"Authorization": f"Basic {TOKEN}"}, {"Authorization": "Bearer"},
            {"Authorization": "Bearer \xe9".encode("latin-1")},
        ]
        for headers in refused:
            r = c.post("/api/campaigns", json=BODY, headers=headers)
            assert r.status_code == 401, headers
            assert r.headers["www-authenticate"] == "Bearer"
        # Even a malformed body is refused before it is parsed.
        assert c.post("/api/campaigns", content=b"{", headers={}).status_code == 401
        r = c.post("/api/campaigns", json=BODY, headers=AUTH)
        assert r.status_code == 201
        cid = r.json()["id"]
        assert c.post(f"/api/campaigns/{cid}/cancel", headers=JSON).status_code == 401
        assert c.post(f"/api/campaigns/{cid}/cancel", headers=AUTH).status_code == 200
        # Reading needs no token.
        assert c.get(f"/api/campaigns/{cid}").status_code == 200
        assert c.get("/api/health").status_code == 200
        schemes = c.get("/openapi.json").json()["components"]["securitySchemes"]
        assert schemes["HTTPBearer"]["scheme"] == "bearer"


def test_health_docs_and_hooks(app_settings: Settings) -> None:
    events: list[str] = []

    def up(app: FastAPI) -> None:
        events.append("up:" + ("running" if app.state.engine.running else "stopped"))

    async def down(app: FastAPI) -> None:
        events.append("down:" + ("running" if app.state.engine.running else "stopped"))

    app = create_app(app_settings, on_startup=up, on_shutdown=[down])
    with TestClient(app) as c:
        h = c.get("/api/health")
        assert h.status_code == 200
        assert h.json() | {"version": "-"} == {"status": "ok", "database": "ok",
                                                "worker": "running", "version": "-"}
        assert c.get("/docs").status_code == 200
        assert "/api/campaigns" in c.get("/openapi.json").json()["paths"]
    # Hooks see a running engine on the way up and still on the way down (Zenoh closes first).
    assert events == ["up:running", "down:running"]
    assert not app.state.engine.running


def test_health_reports_a_broken_database(app_settings: Settings,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    store = SqlStore(app_settings.database_url)
    engine = Engine(store, app_settings)

    def broken() -> None:
        raise OSError("connection refused")

    monkeypatch.setattr(store, "ping", broken)
    with TestClient(create_app(engine=engine, start_engine=False)) as c:
        r = c.get("/api/health")
        assert r.status_code == 503 and r.json()["database"] == "error: OSError"
    store.close()


def test_unexpected_errors_become_json_500(client: TestClient,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    def boom() -> list[Any]:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(engine_of(client), "list_agents", boom)
    r = client.get("/api/agents")
    assert r.status_code == 500
    assert r.json() == {"detail": "internal server error"}  # no exception name for clients


def test_passing_a_foreign_store_with_an_engine_is_refused(app_settings: Settings) -> None:
    store = SqlStore(app_settings.database_url)
    try:
        with pytest.raises(ValueError, match="either"):
            other: Any = object()
            create_app(app_settings, engine=Engine(store, app_settings), store=other)
    finally:
        store.close()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=40),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner,
                                                                  max_size=4),
    max_leaves=8,
)
field_values = {
    "name": st.text(max_size=250) | json_values,
    "system": st.sampled_from(["sim", "vo", "lo", "SIM", "x"]) | json_values,
    "model": st.sampled_from(["DN", "dnr", "DNRC", "D+N", ""]) | json_values,
    "context": st.sampled_from(["carpet", "concrete", "clear", "clutter", ""]) | json_values,
    "objective": st.sampled_from(["ape", "sse", "sol", "aol", "APE"]) | json_values,
    "strategy": st.sampled_from(["gp-bo", "random", "paper"]) | json_values,
    "budget": st.integers(-5, 2000) | json_values,
    "executions_per_trial": st.integers(-5, 200) | json_values,
    "parallel_trials": st.integers(-5, 100) | json_values,
    "seed": st.integers(-(2**40), 2**40) | json_values,
}
bodies = st.fixed_dictionaries({}, optional=field_values) | json_values


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_no_input_yields_a_500(app_settings: Settings) -> None:
    """Fuzz the mutating endpoint and the id routes: every answer is a 2xx or a 4xx."""
    # No worker: the fuzzer is after the request path, not the tuner, and stays fast.
    with TestClient(create_app(app_settings, start_engine=False),
                    raise_server_exceptions=False) as client:
        run_fuzz(client)


def run_fuzz(client: TestClient) -> None:
    @hsettings(max_examples=120, deadline=None,
               suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
    @given(body=bodies, cid=st.integers(-(2**65), 2**65) | st.text(max_size=12))
    def check(body: Any, cid: Any) -> None:
        r = client.post("/api/campaigns", json=body)
        # (json=None sends no body: a 422 "Field required" too.)
        assert r.status_code in (201, 422), (body, r.status_code, r.text)
        path = quote(str(cid), safe="") or "_"
        for url in (f"/api/campaigns/{path}", f"/api/campaigns/{path}/trials",
                    f"/api/campaigns/{path}/trials/{path}/executions"):
            r = client.get(url)
            assert r.status_code < 500, (url, r.status_code, r.text)

    check()


def test_baseline_through_rest(client: TestClient) -> None:
    r = client.post("/api/campaigns", json={**BODY, "baseline": "current"})
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["baseline"] is None and out["improvement"] is None and out["warm_from"] == []
    assert out["progress"]["executions_total"] == (3 + 1) * 2  # the baseline is on top


FLOOR = """
[system]
name = "floor_enum"
description = "declared in a file"
contexts = ["warehouse", "office-night"]
has_ground_truth = false
state = "planar"

[filter]
rate_hz = 100.0
max_accel = [1.5, 1.5, 3.0]

[[parameter]]
name = "gain"
unit = "1"
low = 0.1
high = 2.0
type = "float"
current = 1.0
"""


def test_openapi_enumerates_every_systems_models_and_contexts(
    app_settings: Settings, tmp_path
) -> None:
    from tuner.registry import SYSTEMS
    from tuner.system_file import register_system_files

    path = tmp_path / "floor.toml"
    path.write_text(FLOOR)
    register_system_files([path])
    try:
        app = create_app(app_settings, start_engine=False)
    finally:
        SYSTEMS.unregister("floor_enum")  # registered at build time is what the app keeps
    with TestClient(app) as c:
        props = c.get("/openapi.json").json()["components"]["schemas"]["CampaignSpec"][
            "properties"]
        model, context = props["model"]["anyOf"], props["context"]["anyOf"]
        assert model == [{"type": "string", "enum": ["DN", "DNR", "DNRC"]}, {"type": "null"}]
        enum = context[0]["enum"]
        assert enum[:3] == ["DN", "DNR", "DNRC"]
        assert {"carpet", "concrete", "clear", "clutter", "warehouse", "office-night"} <= set(enum)
        # vo and lo also take logged contexts: a pattern says which names can be one.
        assert context[1]["pattern"].startswith("^") and context[-1] == {"type": "null"}
        # What the document enumerates is what the server accepts, and nothing outside it.
        body = {**BODY}
        assert c.post("/api/campaigns", json={**body, "model": "DNR"}).status_code == 201
        r = c.post("/api/campaigns", json={**body, "model": "XYZ"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "model"
