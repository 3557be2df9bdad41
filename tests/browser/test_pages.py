"""The web report in a real browser: headless Chromium against a real uvicorn server.

Every page loads without a console error or page error; the plots are drawn with the expected
traces and points (read from the Plotly graph divs); the numbers shown equal the REST API's; a
running campaign's page updates itself without a reload; the 1,000-trial page is drawn in
under 2 s. Screenshots go to test-artifacts/browser/.
"""

from __future__ import annotations

import json
import os
import re
import statistics
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from scipy import stats

from service import report
from tests.browser.conftest import BIG_DROPPED, VALIDATION_EXECUTIONS, Site
from tuner import analysis

pytestmark = pytest.mark.browser

FIGURE_INFO = """(name) => {
  const el = document.querySelector(`[data-figure="${name}"]`);
  if (!el) { return null; }
  if (!el.data) { return {drawn: false}; }
  const xa = el._fullLayout && el._fullLayout.xaxis, ya = el._fullLayout && el._fullLayout.yaxis;
  return {
    drawn: !!el._fullLayout,
    traces: el.data.map(t => ({type: t.type, name: t.name, x: (t.x || []).length,
                               y: (t.y || []).length})),
    points: el.querySelectorAll(".scatterlayer .trace:first-child .point").length,
    boxes: el.querySelectorAll(".boxlayer .trace").length,
    xtitle: xa && xa.visible ? xa.title.text : null,
    ytitle: ya && ya.visible ? ya.title.text : null,
    yvisible: !!(ya && ya.visible),
    ytype: ya ? ya.type : null,
    yrange: ya ? ya.range : null,
  };
}"""


class Page:
    """A browser page that records console errors and page errors."""

    def __init__(self, browser: Any) -> None:
        self.context = browser.new_context(viewport={"width": 1400, "height": 1000})
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}")
                     if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))

    def open(self, url: str, *, ready: bool = True) -> Any:
        response = self.page.goto(url)
        if ready:
            self.page.wait_for_function("window.apeReport && window.apeReport.ready",
                                        timeout=20_000)
        return response

    def figure(self, name: str) -> dict[str, Any] | None:
        return self.page.evaluate(FIGURE_INFO, name)

    def text(self, testid: str) -> str:
        return self.page.locator(f'[data-testid="{testid}"]').first.inner_text().strip()

    def shot(self, path: Path) -> None:
        self.page.screenshot(path=str(path), full_page=True)

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def page(browser: Any) -> Iterator[Page]:
    p = Page(browser)
    yield p
    p.close()


def api(site: Site, path: str, **params: Any) -> Any:
    r = httpx.get(site.url + path, params=params or None, timeout=30)
    r.raise_for_status()
    return r.json()


def api_all(site: Site, path: str) -> list[Any]:
    """Every item of a paged REST list, following its ``Link: rel="next"`` headers."""
    items: list[Any] = []
    url: str | None = f"{path}?limit=1000"
    while url is not None:
        r = httpx.get(site.url + url, timeout=30)
        r.raise_for_status()
        items += r.json()
        url = r.links.get("next", {}).get("url")
    return items


def number(text: str) -> float:
    """The first number in a page text ("12 / 24" -> 12)."""
    m = re.search(r"[-+−]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text)
    assert m, text
    return float(m.group(0).replace("−", "-"))


def rest_taus(site: Site, cid: int) -> dict[str, float]:
    """τ-b recomputed from the REST trial list, as the paper defines it."""
    trials = [t for t in api_all(site, f"/api/campaigns/{cid}/trials")
              if t["state"] == "completed" and not t["dropped"]]
    means = {f: np.array([t["metrics"][f] for t in trials]) for f in ("sse", "ape", "sol", "aol")}
    return analysis.taus(means)


def test_index_lists_campaigns_with_their_best_values(site: Site, page: Page,
                                                      shots: Path) -> None:
    r = page.open(site.url + "/")
    assert r.status == 200
    page.shot(shots / "index.png")
    for c in api_all(site, "/api/campaigns"):
        best = api(site, f"/api/campaigns/{c['id']}")["best"]
        shown = page.text(f"best-{c['id']}")
        if best is None:
            assert shown == "—"
        else:
            assert shown.startswith(report.fmt(best["value"]))
            assert report.unit(c["objective"]) in shown
            assert number(shown) == pytest.approx(best["value"], rel=1e-3)
    link = page.page.locator(f'a[href="/compare?a={site.ids["ape"]}&b={site.ids["sse"]}"]')
    assert link.count() == 1
    assert page.errors == []


def test_campaign_page_plots_and_numbers_match_the_api(site: Site, page: Page,
                                                       shots: Path) -> None:
    cid = site.ids["ape"]
    r = page.open(f"{site.url}/campaigns/{cid}")
    assert r.status == 200
    page.shot(shots / "campaign-ape.png")
    c = api(site, f"/api/campaigns/{cid}")
    trials = [t for t in api_all(site, f"/api/campaigns/{cid}/trials") if t["state"] == "completed"]
    kept = [t for t in trials if not t["dropped"]]
    n_exec = c["executions_per_trial"]

    conv = page.figure("convergence")
    assert conv and conv["drawn"]
    assert [t["name"] for t in conv["traces"]] == ["APE of each trial", "best so far"]
    assert conv["traces"][0]["y"] == len(kept) == conv["points"]
    assert conv["traces"][1]["x"] == len(trials)
    sse_unit = report.UNITS["sse"]
    assert conv["ytitle"] == f"trial mean APE [{sse_unit}]"
    scatter = page.figure("ape_sse")
    assert scatter and scatter["drawn"]
    assert [t["name"] for t in scatter["traces"]] == ["trials", "y = x (APE equals SSE)"]
    assert scatter["traces"][0]["x"] == len(kept) == scatter["points"]
    assert scatter["xtitle"] == f"trial mean SSE (ground truth) [{sse_unit}]"
    assert scatter["ytitle"] == f"trial mean APE [{sse_unit}]"
    part = page.figure("partition")
    # SSE, the ideal, first (a wide band under the others): APE on it stays visible.
    assert part and [t["name"] for t in part["traces"]] == [
        "SSE (ground truth)", "APE", "SOL", "AOL"]
    assert part["ytitle"] == f"mean SSE [{sse_unit}]"
    assert all(t["x"] == t["y"] == len(report.PARTITION_RS) for t in part["traces"])
    boot = page.figure("bootstrap")
    assert boot and len(boot["traces"]) == 6  # three ±3σ bands, three means
    assert [t["x"] for t in boot["traces"][3:]] == [n_exec] * 3  # N = 1..executions_per_trial
    val = page.figure("validation")
    assert val and val["boxes"] == 1 and val["traces"][0]["y"] == VALIDATION_EXECUTIONS
    assert val["ytype"] == "linear" and val["yrange"][0] == 0  # zero-based
    assert val["ytitle"] == f"SSE per execution [{sse_unit}]"
    # Every metric header in the page's tables carries its unit.
    for header in ("Best APE so far", "Mean SSE", "95% interval of the mean"):
        row = page.page.locator("th", has_text=header).first.inner_text()
        assert sse_unit in row, row

    assert page.text("best-value") == report.fmt(c["best"]["value"])
    assert number(page.text("best-value")) == pytest.approx(c["best"]["value"], rel=1e-3)
    for name, value in c["best"]["params"].items():
        assert number(page.text(f"param-{name}")) == pytest.approx(value, rel=1e-3, abs=1e-4)
    taus = rest_taus(site, cid)
    for a in ("ape", "sol", "aol"):
        assert page.text(f"tau-{a}") == report.fmt_tau(taus[a])
    v = api(site, f"/api/campaigns/{cid}/validation")
    assert page.text("val-mean") == report.fmt(v["sse_mean"])
    assert number(page.text("val-mean")) == pytest.approx(v["sse_mean"], rel=1e-3)
    lo, hi = (number(x) for x in page.text("val-ci").split(".."))
    assert (lo, hi) == pytest.approx(tuple(v["sse_ci95"]), rel=1e-3)
    assert page.text("trials").startswith(f"{len(trials)} / {c['budget']}")
    assert page.errors == []


def test_compare_page_of_a_demo_like_run_states_its_verdict(site: Site, page: Page,
                                                            shots: Path) -> None:
    a, b = site.ids["ape"], site.ids["sse"]
    r = page.open(f"{site.url}/compare?a={a}&b={b}")
    assert r.status == 200
    page.shot(shots / "compare.png")
    va = api(site, f"/api/campaigns/{a}/validation")
    vb = api(site, f"/api/campaigns/{b}/validation")
    # The verdict recomputed here from the REST validation SSE with SciPy's Welch test.
    x, y = np.array(va["sse"]), np.array(vb["sse"])
    ci = stats.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    delta = 0.10 * y.mean()
    expected = ("better" if ci.high < 0 else "as_good" if ci.high <= delta
                else "worse" if ci.low > delta else "inconclusive")
    verdict = page.page.locator('[data-testid="verdict"]')
    assert f"v-{expected}" in (verdict.get_attribute("class") or "")
    headline = {"better": "is better than", "as_good": "is as good as", "worse": "is worse than",
                "inconclusive": "Inconclusive"}[expected]
    assert headline in verdict.inner_text()
    assert api(site, "/api/compare", a=a, b=b)["verdict"]["outcome"] == expected

    assert page.text("a.val-mean") == report.fmt(va["sse_mean"])
    assert page.text("b.val-mean") == report.fmt(vb["sse_mean"])
    for side, cid in (("a", a), ("b", b)):
        c = api(site, f"/api/campaigns/{cid}")
        assert page.text(f"{side}.trials") == f"{c['progress']['trials_completed']} / {c['budget']}"
        for name, value in c["best"]["params"].items():
            assert number(page.text(f"{side}.param-{name}")) == pytest.approx(value, rel=1e-3,
                                                                            abs=1e-4)
        conv = page.figure(f"{side}.convergence")
        assert conv and conv["drawn"] and len(conv["traces"]) == 2
    val = page.figure("validation")
    assert val and val["boxes"] == 2
    assert [t["y"] for t in val["traces"]] == [VALIDATION_EXECUTIONS] * 2
    assert val["yrange"][0] == 0
    detail = page.text("verdict-detail")
    assert detail.startswith(f"APE-tuned #{a}: mean validation SSE ")
    assert f"{report.UNITS['sse']}, " in detail and f"SSE-tuned #{b}" in detail
    assert "one campaign per side" in page.text("verdict-scope")
    x, y = _point_centre(page, "validation", selector=".boxlayer .trace:first-child .point")
    page.page.mouse.move(x, y)
    hover = page.page.locator('[data-figure="validation"] .hoverlayer .hovertext').first
    hover.wait_for(timeout=5_000)
    assert "theta_1 = " in (hover.text_content() or "")
    # A click on a point of B's convergence opens B's trial: a point off the "best so far"
    # line, which passes through every new best and would take the click instead.
    xs, ys, best = page.page.evaluate(
        "n => { const d = document.querySelector(`[data-figure='${n}']`).data;"
        " return [d[0].x, d[0].y, d[1].y]; }", "b.convergence")
    off = next(i for i, (x, y) in enumerate(zip(xs, ys, strict=True)) if y != best[x - 1])
    x, y = _point_centre(page, "b.convergence", index=off)
    with page.page.expect_navigation(timeout=10_000):
        page.page.mouse.click(x, y)
    assert re.search(rf"/campaigns/{b}/trials/\d+$", page.page.url), page.page.url
    assert page.errors == []


def test_compare_refuses_a_campaign_with_itself(site: Site, page: Page, shots: Path) -> None:
    a = site.ids["ape"]
    r = page.open(f"{site.url}/compare?a={a}&b={a}", ready=False)
    assert r.status == 400
    assert "Cannot compare campaign" in page.page.locator("main").inner_text()
    page.shot(shots / "compare-same.png")
    rest = httpx.get(f"{site.url}/api/compare", params={"a": a, "b": a}, timeout=30)
    assert rest.status_code == 422
    assert "itself" in rest.json()["detail"][0]["msg"]


def test_running_campaign_pages_update_without_a_reload(site: Site, browser: Any,
                                                        shots: Path) -> None:
    """The campaign page and a comparison page of a running campaign both follow it."""
    cid = site.engine.create_campaign(report_spec("live")).campaign.id
    site.drive(cid, max_jobs=1)
    campaign, compare = Page(browser), Page(browser)
    try:
        campaign.open(f"{site.url}/campaigns/{cid}")
        compare.open(f"{site.url}/compare?a={cid}&b={site.ids['sse']}")
        for p in (campaign, compare):
            p.page.evaluate("window.__sameDocument = true")
        assert campaign.text("trials").startswith("1 / ")
        assert compare.text("a.trials") == "1 / 4"
        assert campaign.figure("convergence")["traces"][0]["y"] == 1  # type: ignore[index]
        site.drive(cid, max_jobs=1)  # one more trial completes on the server
        campaign.page.wait_for_function(
            """() => document.querySelector('[data-testid="trials"]').innerText
                     .startsWith("2 / ")""", timeout=10_000)
        compare.page.wait_for_function(
            """() => document.querySelector('[data-testid="a.trials"]').innerText
                     === "2 / 4" """, timeout=10_000)
        for p in (campaign, compare):
            assert p.page.evaluate("window.__sameDocument") is True  # updated, not reloaded
            assert p.page.evaluate("window.apeReport.polls") >= 1
        assert campaign.figure("convergence")["traces"][0]["y"] == 2  # type: ignore[index]
        assert compare.figure("a.convergence")["traces"][0]["y"] == 2  # type: ignore[index]
        campaign.shot(shots / "campaign-live.png")
        assert campaign.errors == [] and compare.errors == []
    finally:
        campaign.close()
        compare.close()
        site.engine.cancel_campaign(cid)  # DN is free again for the next test


def test_campaign_list_follows_running_campaigns_and_shows_new_ones(site: Site, page: Page,
                                                                     shots: Path) -> None:
    """``/`` updates a running campaign's row in place and reloads when a campaign appears."""
    cid = site.engine.create_campaign(report_spec("live list")).campaign.id
    try:
        site.drive(cid, max_jobs=1)
        page.open(site.url + "/")
        page.page.evaluate("window.__sameDocument = true")
        assert page.text(f"progress-{cid}") == "1 / 4"
        assert page.text(f"status-{cid}") == "running"
        site.drive(cid, max_jobs=1)
        page.page.wait_for_function(
            f"""() => document.querySelector('[data-testid="progress-{cid}"]').innerText
                     === "2 / 4" """, timeout=10_000)
        assert page.page.evaluate("window.__sameDocument") is True  # updated, not reloaded
        best = api(site, f"/api/campaigns/{cid}")["best"]
        assert number(page.text(f"best-{cid}")) == pytest.approx(best["value"], rel=1e-3)
        site.drive(cid)  # to the end: the badge follows the status
        page.page.wait_for_function(
            f"""() => document.querySelector('[data-testid="status-{cid}"] .badge').className
                     === "badge s-completed" """, timeout=10_000)
        assert page.text(f"status-{cid}") == "completed"
        new = site.engine.create_campaign(report_spec("appears")).campaign.id
        page.page.wait_for_selector(f'[data-testid="progress-{new}"]', timeout=15_000)
        assert page.text(f"progress-{new}") == "0 / 4"
        page.shot(shots / "index-live.png")
        assert page.errors == []
        site.engine.cancel_campaign(new)  # DN is free again for the next test
    finally:
        if site.engine.store.get_campaign(cid).status in ("pending", "running"):
            site.engine.cancel_campaign(cid)


def test_validate_button_starts_a_validation(site: Site, page: Page, shots: Path) -> None:
    """On a finished campaign without validation, the button POSTs and the page follows."""
    cid = site.engine.create_campaign(report_spec("to validate")).campaign.id
    site.drive(cid, max_jobs=1)
    site.engine.cancel_campaign(cid)
    page.open(f"{site.url}/campaigns/{cid}")
    button = page.page.locator("[data-validate]")
    assert button.is_visible()
    button.click()
    page.page.get_by_text("validation started").wait_for(timeout=10_000)
    v = api(site, f"/api/campaigns/{cid}/validation")
    assert v["status"] == "running" and v["executions"] == 30
    # The page polls again (a validation is running) and shows it.
    page.page.wait_for_function(
        """() => document.querySelector('[data-testid="val-mean"]').offsetParent !== null""",
        timeout=10_000)
    assert page.page.locator('[data-bind="val.progress"]').first.inner_text() == "0 / 30"
    site.drive(v["validation_id"])  # the validation runs on the server
    page.page.wait_for_function(
        """() => document.querySelector('[data-bind="val.progress"]').innerText === "30 / 30" """,
        timeout=15_000)
    done = api(site, f"/api/campaigns/{cid}/validation")
    assert page.text("val-mean") == report.fmt(done["sse_mean"])
    val = page.figure("validation")
    assert val and val["traces"][0]["y"] == 30
    page.shot(shots / "campaign-validated-from-the-page.png")
    assert page.errors == []


def report_spec(name: str) -> Any:
    from service.engine import CampaignSpec

    # DN: the only active campaign of that model (the "cancelled" one is over).
    return CampaignSpec(name=name, system="sim", model="DN", objective="ape",
                        strategy="random", budget=4, executions_per_trial=2, parallel_trials=1)


@pytest.mark.parametrize("which", ["running", "empty", "cancelled"])
def test_running_empty_and_cancelled_pages_render(site: Site, page: Page, shots: Path,
                                                  which: str) -> None:
    r = page.open(f"{site.url}/campaigns/{site.ids[which]}")
    assert r.status == 200
    page.shot(shots / f"campaign-{which}.png")
    status = api(site, f"/api/campaigns/{site.ids[which]}")["status"]
    assert page.page.locator(".badge").first.inner_text() == status
    if which == "empty":
        assert page.page.get_by_text("No trial has completed yet").is_visible()
    if which == "cancelled":
        assert page.page.get_by_text("This campaign was cancelled").is_visible()
    assert page.errors == []


def test_unknown_ids_give_a_404_page(site: Site, page: Page, shots: Path) -> None:
    for url in ("/campaigns/424242", "/campaigns/x", f"/compare?a={site.ids['ape']}&b=424242"):
        r = page.open(site.url + url, ready=False)
        assert r.status == 404, url
        assert "Not found" in page.page.locator("h1").inner_text()
    page.shot(shots / "not-found.png")


def test_thousand_trial_page_loads_in_under_two_seconds(site: Site, browser: Any,
                                                        shots: Path, artifact_dir: Path) -> None:
    """From navigation start until every plot is drawn (performance.now() when the last
    Plotly.react resolves), in a fresh browser context each time (empty caches).

    The first request after a campaign changes also computes its analyses on the server
    (bootstrap of 1,000 trials x 5: 100 resamples x N = 1..5); that one is timed separately,
    then three page loads are. The figure for docs/BENCHMARKS.md is the median (target: under
    2 s on an idle machine). Wall-clock floors fail on a shared machine, so the assertion is
    relative to the baseline measured in the same run: what the page adds on top of loading
    plotly.js into an empty page must stay under 2 s.
    """
    cid = site.ids["big"]
    url = f"{site.url}/campaigns/{cid}"
    t0 = time.perf_counter()
    assert httpx.get(url, timeout=60).status_code == 200
    first_html_ms = 1000 * (time.perf_counter() - t0)
    loads = []
    for k in range(3):
        p = Page(browser)
        try:
            r = p.open(url)
            assert r.status == 200
            timing = p.page.evaluate("""() => {
              const n = performance.getEntriesByType("navigation")[0];
              return {ready: window.apeReport.readyAt, response: n.responseEnd,
                      plotly: window.apeReport.plotlyAt};
            }""")
            loads.append(timing)
            conv = p.figure("convergence")
            kept = 1000 - BIG_DROPPED
            assert conv and conv["traces"][0]["y"] == kept == conv["points"]
            assert conv["traces"][2] == {"type": "scatter", "name": "dropped (no value)",
                                         "x": BIG_DROPPED, "y": BIG_DROPPED}
            scatter = p.figure("ape_sse")
            assert scatter and scatter["points"] == kept
            if k == 0:
                p.shot(shots / "campaign-1000-trials.png")
            assert p.errors == []
        finally:
            p.close()
    # For scale: how long plotly.js alone takes to load and start here, on an empty page.
    baseline = []
    for _ in range(3):
        p = Page(browser)
        try:
            p.page.route(f"{site.url}/__empty", lambda route: route.fulfill(
                content_type="text/html",
                body='<html><body><script src="/static/plotly.min.js"></script>'
                     "<script>window.__at = performance.now()</script></body></html>"))
            p.page.goto(f"{site.url}/__empty")
            baseline.append(p.page.evaluate("window.__at"))
        finally:
            p.close()
    ready = [t["ready"] for t in loads]
    figure = {
        "page": f"/campaigns/{cid} (1,000 trials x 5 executions)",
        "first_request_html_ms (server computes the analyses)": round(first_html_ms),
        "ready_ms": [round(x) for x in ready],
        "html_received_ms": [round(t["response"]) for t in loads],
        "plotly_ready_ms": [round(t["plotly"]) for t in loads],
        "median_ready_ms": round(statistics.median(ready)),
        "empty_page_with_plotly_ms": [round(x) for x in baseline],
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    (artifact_dir / "browser" / "thousand-trials-timing.json").write_text(
        json.dumps(figure, indent=2) + "\n")
    print(f"\n1,000-trial page: first request (analyses computed) {first_html_ms:.0f} ms of "
          f"HTML; loads ready (plots drawn) after {figure['ready_ms']} ms, HTML received after "
          f"{figure['html_received_ms']} ms, plotly.js ready after "
          f"{figure['plotly_ready_ms']} ms; an empty page with plotly.js alone: "
          f"{figure['empty_page_with_plotly_ms']} ms (load average {os.getloadavg()[0]:.1f})")
    added = statistics.median(ready) - statistics.median(baseline)
    assert added < 2000, figure


def test_self_contained_report_renders_offline(site: Site, page: Page, shots: Path,
                                               tmp_path: Path) -> None:
    """The file of `apetune report` draws its plots from a file:// URL, nothing fetched."""
    data = api(site, "/api/compare", a=site.ids["ape"], b=site.ids["sse"])
    html = report.render("compare.html", data, standalone=True)
    assert not re.search(r"<script[^>]+src=", html)
    path = tmp_path / "report.html"
    path.write_text(html)
    requests: list[str] = []
    page.page.on("request", lambda rq: requests.append(rq.url))
    page.open(path.as_uri())
    assert [u for u in requests if not u.startswith(("file:", "data:"))] == []
    for name in ("validation", "a.convergence", "b.convergence", "a.partition", "b.bootstrap"):
        fig = page.figure(name)
        assert fig and fig["drawn"], name
    assert page.page.evaluate("window.apeReport.polls") == 0
    page.shot(shots / "report-file.png")
    assert page.errors == []


def _point_centre(page: Page, name: str, index: int = 0,
                  selector: str = ".scatterlayer .trace:first-child .point") -> tuple[float, float]:
    point = page.page.locator(f'[data-figure="{name}"] {selector}').nth(index)
    point.scroll_into_view_if_needed()  # the mouse works in viewport coordinates
    box = point.bounding_box()
    assert box, f"no point {index} in {name}"
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def test_hover_shows_theta_and_a_click_opens_the_trial(site: Site, page: Page,
                                                        shots: Path) -> None:
    cid = site.ids["ape"]
    page.open(f"{site.url}/campaigns/{cid}")
    trials = {t["id"]: t for t in api_all(site, f"/api/campaigns/{cid}/trials")}
    for name in ("convergence", "ape_sse"):
        x, y = _point_centre(page, name)
        page.page.mouse.move(x, y)
        hover = page.page.locator(f'[data-figure="{name}"] .hoverlayer .hovertext').first
        hover.wait_for(timeout=5_000)
        text = hover.text_content() or ""
        assert "theta_1 = " in text and "theta_6 = " in text, text
        assert report.UNITS["ape"] in text, text
    page.shot(shots / "campaign-hover.png")
    x, y = _point_centre(page, "convergence")
    with page.page.expect_navigation(timeout=10_000):
        page.page.mouse.click(x, y)
    m = re.search(rf"/campaigns/{cid}/trials/(\d+)$", page.page.url)
    assert m, page.page.url
    trial = trials[int(m.group(1))]
    page.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=20_000)
    assert page.text("trial-status") == "completed"
    for name, value in trial["params"].items():
        assert number(page.text(f"trial-param-{name}")) == pytest.approx(value, rel=1e-3,
                                                                        abs=1e-4)
    assert number(page.text("trial-ape")) == pytest.approx(trial["metrics"]["ape"], rel=1e-3)
    rows = page.page.locator('[data-testid="executions"] tbody tr')
    executions = api(site, f"/api/campaigns/{cid}/trials/{trial['id']}/executions")
    assert rows.count() == len(executions) == trial["executions_recorded"]
    headers = page.page.locator('[data-testid="executions"] thead').inner_text()
    assert f"SSE [{report.UNITS['sse']}]" in headers and "SOL [nats]" in headers
    page.shot(shots / "trial.png")
    assert page.errors == []


def test_trials_table_sorts_filters_and_pages_a_thousand_trials(site: Site, page: Page,
                                                                shots: Path) -> None:
    cid = site.ids["big"]
    page.open(f"{site.url}/campaigns/{cid}")
    rest = api_all(site, f"/api/campaigns/{cid}/trials")
    table = page.page.locator('[data-testid="trials-table"]')
    body = table.locator("tbody tr")
    assert body.count() == 50  # one page
    assert page.text("trials-count") == "1000 of 1000 trials"
    assert page.text("trials-page") == "page 1 / 20"
    headers = table.locator("thead th").all_inner_texts()
    assert "theta_1 [dimensionless]" in headers
    assert f"mean APE [{report.UNITS['ape']}]" in headers and "mean SOL [nats]" in headers
    # Sort by APE: the first row is the trial with the lowest mean APE.
    table.locator("thead th", has_text="mean APE").click()
    lowest = min(rest, key=lambda t: t["metrics"]["ape"])
    assert body.first.get_attribute("data-trial") == str(lowest["id"])
    table.locator("thead th", has_text="mean APE").click()  # again: descending
    highest = max(rest, key=lambda t: t["metrics"]["ape"])
    assert body.first.get_attribute("data-trial") == str(highest["id"])
    # Filters: by status, by text and by a condition on a column.
    page.page.select_option('[data-testid="trials-status"]', "dropped")
    dropped = [t for t in rest if t["dropped"]]
    assert page.text("trials-count") == f"{len(dropped)} of 1000 trials"
    assert body.count() == len(dropped) == BIG_DROPPED
    assert "no observations" in body.first.inner_text()
    page.shot(shots / "campaign-1000-trials-dropped.png")
    page.page.select_option('[data-testid="trials-status"]', "")
    page.page.fill('[data-testid="trials-filter"]', "ape < 0.01, theta_1 > 0")
    expected = [t for t in rest if t["metrics"]["ape"] < 0.01 and t["params"]["theta_1"] > 0]
    assert page.text("trials-count") == f"{len(expected)} of 1000 trials"
    page.page.fill('[data-testid="trials-filter"]', "")
    page.page.locator("[data-trials-next]").click()
    assert page.text("trials-page") == "page 2 / 20"
    # A dropped trial's page says why.
    page.page.goto(f"{site.url}/campaigns/{cid}/trials/{dropped[0]['id']}")
    assert page.text("trial-status") == "dropped"
    assert "execution 0 had no observations" in page.text("trial-reason")
    page.shot(shots / "trial-dropped.png")
    assert page.errors == []


def test_unknown_trials_give_a_404_page(site: Site, page: Page) -> None:
    ape, sse = site.ids["ape"], site.ids["sse"]
    other = api_all(site, f"/api/campaigns/{sse}/trials")[0]["id"]
    for url in (f"/campaigns/{ape}/trials/{other}", f"/campaigns/{ape}/trials/x",
                f"/campaigns/{ape}/trials/99999999"):
        r = page.open(site.url + url, ready=False)
        assert r.status == 404, url
    assert httpx.get(f"{site.url}/api/campaigns/{ape}/trials/{other}/report").status_code == 404


def test_the_form_creates_a_campaign_and_its_page_cancels_it(site: Site, page: Page,
                                                             shots: Path) -> None:
    """Inline errors for a bad budget, then a campaign created by the form (vo: no agent here
    runs it, so it stays queued), cancelled from its page; the token is kept per session."""
    page.open(site.url + "/")
    form = page.page.locator('[data-testid="create-form"]')
    form.locator('[name="name"]').fill("from the form")
    form.locator('[name="system"]').select_option("vo")
    assert form.locator("[data-context-label]").inner_text() == "Context"
    form.locator('[name="context"]').select_option("concrete")
    form.locator('[name="objective"]').select_option("aol")
    form.locator('[name="budget"]').fill("lots")
    page.page.locator('[data-testid="token"]').first.fill("not-needed-here")
    page.page.locator('[data-testid="create"]').click()
    error = form.locator('[data-error-for="budget"]')
    error.wait_for(timeout=10_000)
    assert "integer" in error.inner_text().lower()
    page.shot(shots / "index-form-error.png")
    before = {c["id"] for c in api_all(site, "/api/campaigns")}
    form.locator('[name="budget"]').fill("7")
    form.locator('[name="seed"]').fill("42")
    with page.page.expect_navigation(timeout=10_000):
        page.page.locator('[data-testid="create"]').click()
    page.page.wait_for_function("window.apeReport && window.apeReport.ready", timeout=20_000)
    created = [c for c in api_all(site, "/api/campaigns") if c["id"] not in before]
    assert len(created) == 1
    c = created[0]
    assert page.page.url.endswith(f"/campaigns/{c['id']}")
    assert (c["name"], c["system"], c["context"], c["objective"], c["budget"], c["seed"]) == (
        "from the form", "vo", "concrete", "aol", 7, 42)
    # The token typed on the list is still there on the next page (sessionStorage).
    assert page.page.locator('[data-testid="token"]').first.input_value() == "not-needed-here"
    page.shot(shots / "campaign-created.png")
    page.page.locator('[data-testid="cancel"]').click()
    page.page.wait_for_function(
        """() => document.querySelector('.badge').className === "badge s-cancelled" """,
        timeout=15_000)
    assert api(site, f"/api/campaigns/{c['id']}")["status"] == "cancelled"
    assert not page.page.locator('[data-testid="cancel"]').is_visible()
    # The one console line is Chromium reporting the refused POST (the bad budget).
    assert [e for e in page.errors if "status of 422" not in e] == []
    assert len(page.errors) == 1


def test_export_links_download_the_best_parameters(site: Site, page: Page) -> None:
    cid = site.ids["sse"]
    page.open(f"{site.url}/campaigns/{cid}")
    best = api(site, f"/api/campaigns/{cid}")["best"]["params"]
    href = page.page.locator('[data-testid="export-json"]').get_attribute("href")
    assert httpx.get(site.url + href).json()["params"] == best
    with page.page.expect_download() as dl:
        page.page.locator('[data-testid="export-ros2"] button').click()
    text = Path(dl.value.path()).read_text()
    assert text.splitlines()[1:3] == ["/sim_node:", "  ros__parameters:"]
    assert dl.value.suggested_filename == f"campaign-{cid}-best.ros2.yaml"
    assert page.errors == []


def test_parameter_views_draw_when_opened(site: Site, page: Page, shots: Path) -> None:
    cid = site.ids["big"]
    page.open(f"{site.url}/campaigns/{cid}")
    assert page.figure("slices")["drawn"] is False  # type: ignore[index]  # not on load
    page.page.locator('[data-testid="params-views"] summary').click()
    page.page.wait_for_function("window.apeReport.lazyDrawn === true", timeout=20_000)
    imp = page.figure("importance")
    assert imp and imp["drawn"] and imp["traces"][0]["x"] == 6
    slices = page.figure("slices")
    kept = 1000 - BIG_DROPPED
    assert slices and [t["x"] for t in slices["traces"]] == [kept] * 6
    par = page.figure("parallel")
    assert par and par["drawn"] and par["traces"][0]["type"] == "parcoords"
    assert "variance decomposition" in page.text("importance-method")
    page.page.locator('[data-testid="params-views"]').scroll_into_view_if_needed()
    page.shot(shots / "campaign-1000-parameters.png")
    assert page.errors == []


def test_agents_page_lists_agents_offline_without_a_token(site: Site, page: Page,
                                                          shots: Path) -> None:
    """The site's robots pull through the engine and never declare a liveliness token: the
    agents page lists them offline, with their last pull, and loads without a console error."""
    r = page.open(site.url + "/agents", ready=False)
    assert r.status == 200
    rows = page.page.locator("tr[data-agent]")
    names = sorted(rows.nth(i).get_attribute("data-agent") for i in range(rows.count()))
    assert names == sorted(a.name for a in site.engine.list_agents()) and names
    for i in range(rows.count()):
        assert rows.nth(i).locator("[data-online]").inner_text().strip() == "offline"
    assert page.page.locator("nav a[href='/agents']").count() == 1
    assert page.errors == []
    page.shot(shots / "agents.png")


def test_campaign_page_states_the_baseline_and_why_it_stopped(site: Site, page: Page,
                                                              shots: Path) -> None:
    """A campaign that names a baseline shows the choice against it, with units; every
    finished campaign says why it stopped, as REST has it."""
    from tests.browser.conftest import _spec

    cid = site.engine.create_campaign(_spec(
        name="with a baseline", budget=4, parallel_trials=1,
        baseline={"theta_1": 0.9, "theta_2": -0.9, "theta_3": 0.9})).campaign.id
    site.drive(cid)
    c = api(site, f"/api/campaigns/{cid}")
    assert c["status"] == "completed" and c["stop_reason"] is None
    page.open(f"{site.url}/campaigns/{cid}")
    page.shot(shots / "campaign-baseline.png")
    assert page.page.locator('[data-testid="baseline"]').is_visible()
    assert page.text("stop-reason") == "Ran its whole budget: 4 of 4 trials (15 executions, " \
        "baseline trial on top)."
    for key in ("ape", "sse"):
        b, x = c["baseline"]["metrics"][key], c["best"]["metrics"][key]
        shown = page.text(f"improvement-{key}")
        assert shown.startswith(f"{report.fmt(b)} → {report.fmt(x)} {report.UNITS[key]}: ")
        assert number(shown.split(": ")[1]) == pytest.approx(
            c["improvement"][key], rel=5e-3), shown
    page.open(f"{site.url}/campaigns/{site.ids['cancelled']}")
    assert page.text("stop-reason").startswith("Cancelled after ")
    assert not page.page.locator('[data-testid="baseline"]').is_visible()
    assert page.errors == []
