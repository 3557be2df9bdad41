"""The pages of a server with an API token, in headless Chromium against a real uvicorn server:
the actions send the token typed into the page (sessionStorage, ``Authorization: Bearer``) and
are refused without it; with ``api_protect_reads`` the pages open through the unlock page, and
everything they fetch afterwards (polls, parameter views, downloads, the next page) carries the
token."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from service.api import create_app
from service.engine import CampaignSpec, Engine
from service.settings import Settings
from service.storage import SqlStore
from tests.browser.conftest import _free_port, insert_completed_campaign
from tests.browser.test_pages import Page

pytestmark = pytest.mark.browser

TOKEN = "browser-s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _serve(tmp: Path, protect_reads: bool) -> Iterator[tuple[str, dict[str, int]]]:
    settings = Settings(database_url=f"sqlite:///{tmp / 'apetune.db'}", api_token=TOKEN,
                        api_protect_reads=protect_reads, engine_tick_seconds=0.05)
    store = SqlStore(settings.database_url)
    engine = Engine(store, settings)
    ids = {"done": insert_completed_campaign(store, 12, 3, seed=5)}
    # No agent runs vo here: its trials stay queued, so it can be cancelled from its page.
    ids["running"] = engine.create_campaign(CampaignSpec(
        name="queued", system="vo", context="carpet", objective="ape", strategy="random",
        budget=3, executions_per_trial=2)).campaign.id
    engine.step()
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(engine=engine, start_engine=False),
                                           host="127.0.0.1", port=port, log_level="warning",
                                           access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}", ids
    finally:
        server.should_exit = True
        thread.join(15)
        store.close()


@pytest.fixture(scope="module")
def locked(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, int]]]:
    yield from _serve(tmp_path_factory.mktemp("locked"), protect_reads=True)


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, int]]]:
    yield from _serve(tmp_path_factory.mktemp("secured"), protect_reads=False)


@pytest.fixture
def page(browser: Any) -> Iterator[Page]:
    p = Page(browser)
    yield p
    p.close()


def _api(url: str, path: str) -> Any:
    r = httpx.get(url + path, headers=AUTH, timeout=30)
    r.raise_for_status()
    return r.json()


def _not_401(errors: list[str]) -> list[str]:
    """Console errors other than Chromium's line for a refused request (the locked page
    itself, a POST sent without the token): those are what the test provokes."""
    return [e for e in errors if "status of 401" not in e]


def test_protected_reads_pages_open_with_the_token_and_keep_working(
    locked: tuple[str, dict[str, int]], page: Page, shots: Path
) -> None:
    url, ids = locked
    cid = ids["done"]
    # Without the token: the unlock page, none of the server's data.
    response = page.page.goto(f"{url}/campaigns/{cid}")
    assert response is not None and response.status == 401
    assert page.page.locator('[data-testid="unlock"]').is_visible()
    assert page.page.locator('[data-testid="best-value"]').count() == 0
    page.page.locator('[data-testid="unlock-token"]').fill("wrong")
    page.page.locator('[data-testid="unlock-submit"]').click()
    page.page.wait_for_function(
        "document.querySelector('[data-testid=\"unlock-message\"]').textContent"
        ".includes('wrong token')", timeout=10_000)
    # With it: the real page, drawn from its data, as after a normal load.
    page.page.locator('[data-testid="unlock-token"]').fill(TOKEN)
    page.page.locator('[data-testid="unlock-submit"]').click()
    page.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=30_000)
    best = _api(url, f"/api/campaigns/{cid}")["best"]
    assert float(page.text("best-value")) == pytest.approx(best["value"], rel=1e-3)
    assert page.figure("convergence")["drawn"]  # type: ignore[index]
    page.shot(shots / "token-unlocked-campaign.png")
    # The parameter views are fetched when opened: with the token.
    page.page.locator('[data-testid="params-views"] summary').click()
    page.page.wait_for_function("window.apeReport.lazyDrawn === true", timeout=30_000)
    assert page.figure("slices")["drawn"]  # type: ignore[index]
    # A download is fetched with the token and saved.
    with page.page.expect_download() as dl:
        page.page.locator('[data-testid="export-json"]').click()
    assert json.loads(Path(dl.value.path()).read_text())["params"] == best["params"]
    assert dl.value.suggested_filename.endswith(".json")
    # The next page opens by itself: the token is in this tab's sessionStorage.
    tid = best["trial_id"]
    page.page.goto(f"{url}/campaigns/{cid}/trials/{tid}")
    page.page.wait_for_function("window.apeReport && window.apeReport.ready"
                                " && document.querySelector('[data-testid=\"trial-objective\"]')",
                                timeout=30_000)
    assert float(page.text("trial-objective")) == pytest.approx(best["value"], rel=1e-3)
    # A live page polls with the token, and its cancel button sends it.
    running = ids["running"]
    page.page.goto(f"{url}/campaigns/{running}")
    page.page.wait_for_function("window.apeReport && window.apeReport.ready"
                                " && window.apeReport.polls >= 1", timeout=30_000)
    assert page.page.evaluate("window.apeReport.errors") == 0
    page.page.locator('[data-testid="cancel"]').click()
    page.page.wait_for_function(
        """() => document.querySelector('.badge').className === "badge s-cancelled" """,
        timeout=15_000)
    assert _api(url, f"/api/campaigns/{running}")["status"] == "cancelled"
    assert _not_401(page.errors) == []


def test_with_a_token_the_actions_ask_for_it_and_send_it(
    secured: tuple[str, dict[str, int]], page: Page, shots: Path
) -> None:
    url, ids = secured
    running = ids["running"]
    page.open(f"{url}/campaigns/{running}")
    # The server has a token: the field is there from the start, next to the actions.
    token_box = page.page.locator("#actions [data-token-box]")
    assert token_box.is_visible()
    page.page.locator('[data-testid="cancel"]').click()
    message = page.page.locator("#actions [data-action-message]")
    message.wait_for(timeout=10_000)
    page.page.wait_for_function(
        "document.querySelector('#actions [data-action-message]').textContent.includes('401')",
        timeout=10_000)
    assert httpx.get(f"{url}/api/campaigns/{running}").json()["status"] == "running"
    page.page.locator("#actions [data-token]").fill(TOKEN)
    page.page.locator('[data-testid="cancel"]').click()
    page.page.wait_for_function(
        """() => document.querySelector('.badge').className === "badge s-cancelled" """,
        timeout=15_000)
    assert httpx.get(f"{url}/api/campaigns/{running}").json()["status"] == "cancelled"
    page.shot(shots / "token-cancelled.png")
    # Downloads still work as plain links (reads are open) and, with the token typed, fetched.
    page.open(f"{url}/campaigns/{ids['done']}")
    with page.page.expect_download() as dl:
        page.page.locator('[data-testid="export-ros2"] button').click()
    assert "ros__parameters:" in Path(dl.value.path()).read_text()
    assert _not_401(page.errors) == []
