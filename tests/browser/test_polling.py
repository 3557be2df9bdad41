"""Polling in a real browser: headless Chromium against a real uvicorn server.

The campaign list polls only the page of campaigns it shows, and sends no request at all while
its tab is hidden; shown again, it polls at once and then as before. Requests are those the
browser really sends (Playwright's network events).

Headless Chromium keeps every page ``visible`` whatever is done to it: tried with Chromium 156,
a minimised window (``Browser.setWindowBounds``), a background tab (``Target.createTarget``
with ``background``), another tab activated (``Target.activateTarget``, ``bringToFront``),
``Emulation.setFocusEmulationEnabled`` and ``Page.setWebLifecycleState``; Playwright has no
visibility API (microsoft/playwright#2286). So the tab's visibility is the one emulated thing:
an init script makes ``document.visibilityState`` report what the test sets and fires
``visibilitychange`` as the browser would; timers, page script, network and server are real.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest

from service.engine import CampaignSpec
from tests.browser.conftest import Site

pytestmark = pytest.mark.browser

VISIBILITY = """(() => {
  let state = "visible";
  const proto = Document.prototype;
  Object.defineProperty(proto, "visibilityState", {configurable: true, get: () => state});
  Object.defineProperty(proto, "hidden", {configurable: true, get: () => state === "hidden"});
  window.__setVisibility = (s) => {
    state = s;
    document.dispatchEvent(new Event("visibilitychange"));
  };
})();"""


class Tab:
    """A browser page whose visibility the test sets; it records every request to /api/."""

    def __init__(self, browser: Any) -> None:
        self.context = browser.new_context(viewport={"width": 1400, "height": 1000})
        self.context.add_init_script(VISIBILITY)
        self.page = self.context.new_page()
        self.requests: list[tuple[float, str]] = []
        self.errors: list[str] = []
        self.page.on("request", lambda r: self.requests.append((time.monotonic(), r.url))
                     if "/api/" in r.url else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))

    def set_visibility(self, state: str) -> None:
        self.page.evaluate("(s) => window.__setVisibility(s)", state)
        assert self.page.evaluate("document.visibilityState") == state

    def wait_requests(self, n: int, timeout: float) -> float:
        """Wait until ``n`` requests are recorded; the seconds it took."""
        start = time.monotonic()
        while len(self.requests) < n:
            if time.monotonic() - start > timeout:
                raise AssertionError(f"{len(self.requests)} of {n} requests after {timeout} s")
            self.page.wait_for_timeout(50)
        return time.monotonic() - start

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def tab(browser: Any) -> Iterator[Tab]:
    t = Tab(browser)
    yield t
    t.close()


@pytest.fixture
def live(site: Site) -> Iterator[int]:
    """A new pending campaign (no agent runs vo here): the newest, so the first page is live."""
    cid = site.engine.create_campaign(CampaignSpec(
        name="polling", system="vo", context="carpet", objective="ape", strategy="random",
        budget=4, executions_per_trial=2, parallel_trials=2)).campaign.id
    yield cid
    site.engine.cancel_campaign(cid)


def test_a_hidden_tab_sends_no_requests_and_polls_at_once_when_shown(
    site: Site, tab: Tab, live: int
) -> None:
    tab.page.goto(site.url + "/?limit=2")
    tab.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=20_000)
    assert tab.page.evaluate("window.apeReport.data.flags.live") is True
    tab.wait_requests(2, timeout=10)  # polling every 2 s while something runs
    tab.set_visibility("hidden")
    tab.page.wait_for_timeout(500)  # a poll already in flight may still land
    before = len(tab.requests)
    tab.page.wait_for_timeout(6_000)  # three polling periods
    assert tab.requests[before:] == []
    assert tab.page.evaluate("window.apeReport.paused") is True
    polls = tab.page.evaluate("window.apeReport.polls")
    tab.set_visibility("visible")
    waited = tab.wait_requests(before + 1, timeout=5)
    assert waited < 1.0  # at once, not after a polling period
    tab.wait_requests(before + 2, timeout=10)  # ... and then as before
    tab.page.wait_for_function(f"window.apeReport.polls >= {polls + 2}", timeout=10_000)
    assert {url for _, url in tab.requests} == {site.url + "/api/overview?limit=2"}
    assert tab.errors == []


def test_the_campaign_list_polls_only_the_page_it_shows(
    site: Site, tab: Tab, live: int
) -> None:
    tab.page.goto(site.url + "/?limit=2")
    tab.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=20_000)
    shown = tab.page.eval_on_selector_all("tr[data-campaign]",
                                          "rows => rows.map(r => +r.dataset.campaign)")
    assert shown[0] == live and len(shown) == 2
    with tab.page.expect_navigation():
        tab.page.click('[data-testid="page-next"]')
    tab.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=20_000)
    older = tab.page.eval_on_selector_all("tr[data-campaign]",
                                          "rows => rows.map(r => +r.dataset.campaign)")
    assert len(older) == 2 and max(older) < min(shown)
    api = tab.page.evaluate("window.apeReport.data.urls.api")
    assert api.startswith("/api/overview?limit=2&cursor=")
    start = len(tab.requests)
    with tab.page.expect_response(lambda r: "/api/overview" in r.url, timeout=15_000) as got:
        pass
    polled = got.value.json()
    assert got.value.url == site.url + api
    assert [c["id"] for c in polled["campaigns"]] == older  # this page, not the newest
    assert {url for _, url in tab.requests[start:]} == {site.url + api}
    assert tab.page.locator('[data-testid="page-first"]').get_attribute("href") == "/?limit=2"
    assert tab.errors == []
