"""The web report's data (``service.report``), its pages over HTTP, and ``apetune report``.

Browser rendering is tested in tests/browser; here: the verdict rule, the analyses against
``tuner.analysis``, pages for every campaign state (never a 500), 404 pages, and the
self-contained file written from a database and from a running server.
"""

from __future__ import annotations

import html
import json
import re
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import uvicorn
from scipy import stats
from typer.testing import CliRunner

from service import report
from service.api import create_app
from service.cli import app as cli_app
from service.engine import CampaignSpec, Engine
from tests.support import Robot, execution_result, seen
from tuner import analysis

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

RunExecution = Callable[..., dict[str, float]]


# -- the verdict ----------------------------------------------------------------------------


def test_welch_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 0.1, 30), rng.normal(1.05, 0.2, 20)
    diff, lo, hi, df, p = report.welch(a, b)
    ref = stats.ttest_ind(a, b, equal_var=False)
    assert p == pytest.approx(ref.pvalue)
    ci = ref.confidence_interval(0.95)
    assert (lo, hi) == pytest.approx((ci.low, ci.high))
    assert diff == pytest.approx(a.mean() - b.mean()) and df == pytest.approx(ref.df)


@pytest.mark.parametrize(
    ("mean_a", "outcome"),
    [(0.80, "better"), (1.00, "as_good"), (1.04, "as_good"), (1.30, "worse"),
     (1.10, "inconclusive")],
)
def test_verdict_outcomes(mean_a: float, outcome: str) -> None:
    rng = np.random.default_rng(1)
    b = 1.0 + 0.02 * rng.standard_normal(30)
    b = b - b.mean() + 1.0
    a = (b - 1.0) + mean_a  # same spread, shifted mean
    v = report.verdict(list(a), list(b), margin=0.10, label_a="APE", label_b="SSE")
    assert v.outcome == outcome, v
    lo, hi = v.diff_ci95  # type: ignore[misc]
    delta = 0.10 * 1.0
    rule = {"better": hi < 0, "as_good": 0 <= hi <= delta or hi < 0, "worse": lo > delta,
            "inconclusive": lo <= delta < hi}
    assert rule[outcome]
    assert "APE" in v.headline and "SSE" in v.detail


def test_verdict_wide_interval_is_inconclusive_and_missing_data_pending() -> None:
    v = report.verdict([1.0, 2.0, 0.5], [1.0, 1.5, 0.7])
    assert v.outcome == "inconclusive" and "more executions" in v.detail
    assert report.verdict(None, [1.0, 2.0]).outcome == "pending"
    assert report.verdict([1.0], [1.0, 2.0]).outcome == "pending"
    same = report.verdict([1.0, 1.0], [1.0, 1.0])  # zero variance: d = 0, no interval width
    assert same.outcome == "as_good" and same.diff == 0


def test_replicate_verdict_uses_the_spread_between_campaigns() -> None:
    rng = np.random.default_rng(2)

    def runs(means: list[float]) -> list[list[float]]:  # 30 executions each, SE ≈ 0.0036
        return [list(m + 0.02 * rng.standard_normal(30)) for m in means]

    # Tuning luck (campaign means 0.8..1.3) dwarfs validation noise: each pairing alone
    # gives a firm verdict, and they disagree, while all six together cannot tell the sides.
    lucky = report.replicate_verdict(runs([0.8, 1.0, 1.3]), runs([0.9, 1.2, 1.0]),
                                     label_a="APE", label_b="SSE")
    assert lucky.outcome == "inconclusive" and "tuning luck" in lucky.headline
    assert lucky.luck_a > 10 * lucky.noise_a and lucky.luck_b > 10 * lucky.noise_b
    assert lucky.pairings["better"] >= 1 and lucky.pairings["worse"] >= 1
    assert sum(lucky.pairings.values()) == 9 and "flip" in lucky.detail
    assert lucky.replicates == (3, 3) and "APE" in lucky.detail and "(m/s)²" in lucky.detail
    # Replicates that agree give the verdict the pairs give.
    firm = report.replicate_verdict(runs([0.50, 0.52, 0.51]), runs([1.0, 1.02, 0.99]))
    assert firm.outcome == "better" and firm.pairings == {
        "better": 9, "as_good": 0, "worse": 0, "inconclusive": 0}
    assert report.replicate_verdict(runs([1.3, 1.31]), runs([1.0, 1.01])).outcome == "worse"
    same = report.replicate_verdict(runs([1.0, 1.001, 0.999]), runs([1.0, 1.0005, 0.9995]))
    assert same.outcome == "as_good" and same.luck_a < same.noise_a  # spread ≈ validation noise
    with pytest.raises(ValueError, match="at least 2"):
        report.replicate_verdict(runs([1.0]), runs([1.0, 1.1]))
    with pytest.raises(ValueError, match="at least 2"):
        report.replicate_verdict([[1.0], [1.0]], runs([1.0, 1.1]))


def test_fmt_and_json_safe() -> None:
    assert report.fmt(None) == report.fmt(float("nan")) == "—"
    assert report.fmt(3) == "3" and report.fmt(0.000123456) == "0.0001235"
    assert report.fmt_tau(0.81234) == "0.812"
    safe = report.json_safe({"x": [np.float64("nan"), np.int64(2), np.bool_(True)]})
    assert json.dumps(safe, allow_nan=False) == '{"x": [null, 2, true]}'


def test_best_so_far() -> None:
    assert report.best_so_far("ape", [3.0, None, 2.0, 4.0]) == [3.0, 3.0, 2.0, 2.0]
    assert report.best_so_far("aol", [None, 1.0, 0.5, 2.0]) == [None, 1.0, 1.0, 2.0]


# -- data and pages of real campaigns -------------------------------------------------------


def _drive(engine: Engine, agent: Robot, run_execution: RunExecution, cid: int,
           max_jobs: int | None = None) -> None:
    jobs = 0
    for _ in range(400):
        engine.step()
        if engine.store.get_campaign(cid).status not in ("pending", "running"):
            return
        job = engine.pull_job(agent.request)
        if job is None:
            continue
        for i, seed in zip(job.executions, job.seeds, strict=True):
            engine.report_execution(execution_result(
                job.job_id, job.trial_id, i, run_execution(job.context, job.theta, seed),
                agent.name))
        jobs += 1
        if max_jobs is not None and jobs >= max_jobs:
            return
    raise AssertionError("campaign did not finish")


def _spec(**kw: object) -> CampaignSpec:
    values: dict[str, object] = dict(name="r", system="sim", model="DNRC", objective="ape",
                                     strategy="random", budget=6, executions_per_trial=3,
                                     parallel_trials=2, seed=1)
    values.update(kw)
    return CampaignSpec(**values)  # type: ignore[arg-type]


@pytest.fixture
def filled(engine: Engine, sim_agent: Robot, run_execution: RunExecution) -> dict[str, int]:
    """APE and SSE campaigns, both validated; a running, an empty and a cancelled one."""
    engine.agent_seen(*seen(sim_agent))
    ids = {}
    for name, objective in (("ape", "ape"), ("sse", "sse")):
        cid = engine.create_campaign(_spec(name=name, objective=objective)).campaign.id
        _drive(engine, sim_agent, run_execution, cid)
        vid = engine.validate_campaign(cid, 4)[0].validation.id
        _drive(engine, sim_agent, run_execution, vid)
        ids[name] = cid
    ids["running"] = engine.create_campaign(_spec(name="running")).campaign.id
    _drive(engine, sim_agent, run_execution, ids["running"], max_jobs=1)
    ids["empty"] = engine.create_campaign(_spec(name="empty", model="DN")).campaign.id
    ids["cancelled"] = engine.create_campaign(_spec(name="cancelled", model="DNR")).campaign.id
    engine.cancel_campaign(ids["cancelled"])
    return ids


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_campaign_report_agrees_with_tuner_analysis(engine: Engine,
                                                    filled: dict[str, int]) -> None:
    data = report.campaign_report(engine, filled["ape"])
    json.dumps(data, allow_nan=False)
    trials = [t for t in engine.list_trials(filled["ape"]) if t.state == "completed"]
    means = {f: np.array([t.metrics[f] for t in trials]) for f in ("sse", "ape", "sol", "aol")}
    assert data["tau"] == pytest.approx(analysis.taus(means))
    assert data["display"]["tau.ape"] == report.fmt_tau(analysis.taus(means)["ape"])
    figs = data["figures"]
    assert len(figs["convergence"]["data"]) == 2 and len(figs["convergence"]["data"][0]["y"]) == 6
    assert [len(t["y"]) for t in figs["partition"]["data"]] == [20] * 4
    assert len(figs["bootstrap"]["data"]) == 6 and figs["bootstrap"]["data"][3]["x"] == [1, 2, 3]
    assert len(figs["validation"]["data"][0]["y"]) == 4
    best = engine.get_campaign(filled["ape"]).best
    assert data["display"]["best.value"] == report.fmt(best.value)  # type: ignore[union-attr]
    assert [r["name"] for r in data["params"]] == [f"theta_{i}" for i in range(1, 7)]
    assert data["flags"]["live"] is False and data["flags"]["has_gt"] is True

    running = report.campaign_report(engine, filled["running"])
    assert running["flags"]["live"] and running["flags"]["has_trials"]
    empty = report.campaign_report(engine, filled["empty"])
    assert empty["flags"]["no_trials"] and not empty["flags"]["has_gt"]
    assert empty["display"]["best.value"] == "—"
    cancelled = report.campaign_report(engine, filled["cancelled"])
    assert cancelled["flags"]["cancelled"] and not cancelled["flags"]["live"]

    cmp = report.compare_report(engine, filled["ape"], filled["sse"])
    va, vb = engine.get_validation(filled["ape"]), engine.get_validation(filled["sse"])
    ref = report.verdict(va.sse, vb.sse, label_a="A", label_b="B")  # type: ignore[union-attr]
    assert cmp["verdict"]["outcome"] == ref.outcome
    assert cmp["verdict"]["diff"] == pytest.approx(ref.diff)
    assert [r["name"] for r in cmp["params"]] == [f"theta_{i}" for i in range(1, 7)]
    assert len(cmp["figures"]["validation"]["data"]) == 2


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_pages_of_every_state_render_and_unknown_ids_are_404(
    engine: Engine, filled: dict[str, int]
) -> None:
    app = create_app(engine=engine, start_engine=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/")
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        assert f'/compare?a={filled["ape"]}&amp;b={filled["sse"]}' in r.text
        for name, cid in filled.items():
            r = c.get(f"/campaigns/{cid}")
            assert r.status_code == 200, (name, r.text[:500])
            assert "approximate posterior error" in r.text
        r = c.get(f"/compare?a={filled['ape']}&b={filled['sse']}")
        assert r.status_code == 200 and "Verdict" in r.text
        assert c.get(f"/compare?a={filled['ape']}&b={filled['empty']}").status_code == 200
        assert c.get("/compare").status_code == 200
        vid = engine.get_validation(filled["ape"]).validation.id  # type: ignore[union-attr]
        r = c.get(f"/campaigns/{vid}", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"].startswith(
            f"/campaigns/{filled['ape']}")
        for url in ("/campaigns/9999", "/campaigns/abc", "/campaigns/0", "/nope",
                    "/campaigns/%C2%B2", "/campaigns/99999999999999999999",
                    f"/compare?a={filled['ape']}&b=9999"):
            r = c.get(url)
            assert r.status_code == 404 and "<html" in r.text, url
        assert c.get("/compare?a=x&b=1").status_code == 400
        assert c.get("/api/nope").headers["content-type"].startswith("application/json")
        js = c.get("/static/plotly.min.js", headers={"Accept-Encoding": "gzip"})
        assert js.status_code == 200 and len(js.content) > 1_000_000  # decoded by the client
        assert c.get("/static/style.css").status_code == 200
        assert c.get("/static/report.js").status_code == 200


def test_overview_lists_every_campaign_as_the_index_shows_it(
    engine: Engine, filled: dict[str, int]
) -> None:
    """``/api/overview`` is what ``/`` polls: one set of cells per campaign, live while any
    campaign runs, and the same values as the campaign's own REST resource."""
    app = create_app(engine=engine, start_engine=False)
    with TestClient(app) as c:
        data = c.get("/api/overview").json()
        campaigns = c.get("/api/campaigns").json()
    assert data["kind"] == "index" and data["urls"]["api"] == "/api/overview"
    assert data["flags"] == {"live": True, "poll": True}  # "running" and "empty" are active
    # The list pages oldest first, the overview newest first (its first page is the news).
    assert data["display"]["ids"] == ",".join(str(x["id"]) for x in reversed(campaigns))
    for x in campaigns:
        key = f"c{x['id']}."
        assert data["display"][key + "status"] == x["status"]
        p = x["progress"]
        assert data["display"][key + "progress"] == f"{p['trials_completed']} / {p['budget']}"
        with TestClient(app) as c:
            best = c.get(f"/api/campaigns/{x['id']}").json()["best"]  # the list has no best
        shown = data["display"][key + "best"]
        if best is None:
            assert shown == "\u2014" and data["display"][key + "best_trial"] == ""
        else:
            assert float(shown) == pytest.approx(best["value"], rel=1e-3)
    assert data["display"][f"c{filled['ape']}.validation"].endswith("(4)")
    for name in ("running", "empty"):
        engine.cancel_campaign(filled[name])
    with TestClient(app) as c:
        assert c.get("/api/overview").json()["flags"] == {"live": False, "poll": True}


# -- apetune report -------------------------------------------------------------------------


def _assert_self_contained(html: str) -> None:
    assert not re.search(r"<script[^>]+src=", html), "a script is loaded from elsewhere"
    assert not re.search(r"<link[^>]+stylesheet", html), "a stylesheet is loaded from elsewhere"
    assert "plotly.js v" in html and "window.apeReport" in html
    data = re.search(r'<script type="application/json" id="report-data">(.*?)</script>', html,
                     re.S)
    assert data is not None
    parsed = json.loads(data.group(1))
    assert parsed["flags"]["live"] is False and all(v is None for v in parsed["urls"].values())


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_apetune_report_from_a_database(
    engine: Engine, filled: dict[str, int], db_url: str, tmp_path: Path
) -> None:
    runner = CliRunner()
    out = tmp_path / "one.html"
    r = runner.invoke(cli_app, ["report", "--campaign", str(filled["ape"]), "--db", db_url,
                                "--out", str(out)])
    assert r.exit_code == 0, r.output
    _assert_self_contained(out.read_text())
    out2 = tmp_path / "cmp.html"
    r = runner.invoke(cli_app, ["report", "--campaign", str(filled["ape"]), "--compare",
                                str(filled["sse"]), "--db", db_url, "--out", str(out2)])
    assert r.exit_code == 0, r.output
    html = out2.read_text()
    _assert_self_contained(html)
    assert "Verdict" in html and "in detail" in html
    assert "verdict:" in r.output
    r = runner.invoke(cli_app, ["report", "--campaign", "999", "--db", db_url, "--out",
                                str(tmp_path / "x.html")])
    assert r.exit_code == 1 and "999" in r.output
    r = runner.invoke(cli_app, ["report", "--campaign", "1", "--db",
                                f"sqlite:///{tmp_path / 'missing.db'}"])
    assert r.exit_code == 1 and "no database" in r.output


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def http_server(engine: Engine) -> Iterator[str]:
    """A real uvicorn server on the engine's database (worker not started)."""
    port = _free_port()
    config = uvicorn.Config(create_app(engine=engine, start_engine=False), host="127.0.0.1",
                            port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive()
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_apetune_report_from_a_server(
    filled: dict[str, int], http_server: str, tmp_path: Path
) -> None:
    runner = CliRunner()
    out = tmp_path / "cmp.html"
    r = runner.invoke(cli_app, ["report", "--campaign", str(filled["ape"]), "--compare",
                                str(filled["sse"]), "--url", http_server, "--out", str(out)])
    assert r.exit_code == 0, r.output
    _assert_self_contained(out.read_text())
    r = runner.invoke(cli_app, ["report", "--campaign", "999", "--url", http_server])
    assert r.exit_code == 1 and "999" in r.output


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_no_url_makes_a_page_fail(engine: Engine) -> None:
    """Whatever is in the URL, a page answers 2xx/3xx/4xx, never a 500."""
    from urllib.parse import quote

    from hypothesis import HealthCheck, given
    from hypothesis import settings as hsettings
    from hypothesis import strategies as st

    app = create_app(engine=engine, start_engine=False)
    ids = st.integers(-(2**65), 2**65).map(str) | st.text(max_size=14)
    with TestClient(app, raise_server_exceptions=False) as client:

        @hsettings(max_examples=150, deadline=None,
                   suppress_health_check=[HealthCheck.function_scoped_fixture])
        @given(a=ids, b=ids, margin=st.text(max_size=6) | st.floats().map(str))
        def check(a: str, b: str, margin: str) -> None:
            for url in (f"/campaigns/{quote(a, safe='') or '_'}",
                        f"/compare?a={quote(a)}&b={quote(b)}&margin={quote(margin)}",
                        f"/api/campaigns/{quote(a, safe='') or '_'}/report",
                        f"/api/campaigns/{quote(a, safe='') or '_'}/validation",
                        f"/api/compare?a={quote(a)}&b={quote(b)}"):
                r = client.get(url, follow_redirects=False)
                assert r.status_code < 500, (url, r.status_code, r.text[:300])

        check()


# -- units, the comparison's wording, trials, the campaign list ----------------------------


def test_verdict_wording_names_campaigns_and_units() -> None:
    a = [0.00199, 0.00201, 0.00198, 0.00202]
    b = [0.00249, 0.00251, 0.00248, 0.00252]
    v = report.verdict(a, b, label_a="APE-tuned #1", label_b="SSE-tuned #2")
    assert v.outcome == "better"
    assert v.detail.startswith("APE-tuned #1: mean validation SSE 0.002 (m/s)² + (rad/s)², "
                               "20.0 % below SSE-tuned #2 (0.0025 (m/s)² + (rad/s)²).")
    worse = report.verdict(b, a, label_a="APE-tuned #1", label_b="SSE-tuned #2")
    assert "25.0 % above SSE-tuned #2" in worse.detail


def test_positive_interval_is_clipped_and_says_so() -> None:
    assert report.fmt_positive_ci(0.001, 0.003) == "0.001 .. 0.003"
    text = report.fmt_positive_ci(-0.0012, 0.003)
    assert text == "0 .. 0.003 (lower bound -0.0012 clipped at 0)"


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_compare_refuses_a_campaign_with_itself(engine: Engine, filled: dict[str, int]) -> None:
    with pytest.raises(report.SameCampaign, match="itself"):
        report.compare_report(engine, filled["ape"], filled["ape"])
    client = TestClient(create_app(engine=engine, start_engine=False))
    cid = filled["ape"]
    r = client.get("/api/compare", params={"a": cid, "b": cid})
    assert r.status_code == 422 and "itself" in r.json()["detail"][0]["msg"]
    r = client.get(f"/compare?a={cid}&b={cid}")
    assert r.status_code == 400 and "Cannot compare campaign" in r.text
    ok = client.get("/api/compare", params={"a": cid, "b": filled["sse"]}).json()
    assert "one campaign per side" in ok["display"]["verdict.scope"]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_every_figure_axis_of_a_metric_has_its_unit(engine: Engine,
                                                    filled: dict[str, int]) -> None:
    data = report.campaign_report(engine, filled["ape"])
    units = set(report.UNITS.values())
    for name, fig in data["figures"].items():
        for axis in ("xaxis", "yaxis"):
            ax = fig["layout"][axis]
            title = ax.get("title", {}).get("text", "")
            if any(m in title for m in ("SSE", "APE", "SOL", "AOL")):
                assert any(u in title for u in (*units, "[unitless]")), (name, axis, title)
    val = data["figures"]["validation"]["layout"]["yaxis"]
    assert val["rangemode"] == "tozero" and val["type"] == "linear"
    empty = report.campaign_report(engine, filled["empty"])["figures"]["convergence"]
    assert empty["data"] == [] and empty["layout"]["yaxis"]["visible"] is False
    scatter = data["figures"]["ape_sse"]["data"]
    assert scatter[1]["x"] == scatter[1]["y"]  # y = x
    lo, hi = scatter[1]["x"]
    assert lo <= min(scatter[0]["x"] + scatter[0]["y"]) and hi >= max(scatter[0]["x"])


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_trials_table_and_trial_report_agree_with_the_rest_api(
        engine: Engine, filled: dict[str, int]) -> None:
    client = TestClient(create_app(engine=engine, start_engine=False))
    cid = filled["ape"]
    table = report.campaign_report(engine, cid)["trials_table"]
    keys = [c["key"] for c in table["columns"]]
    rest = {t["id"]: t for t in client.get(f"/api/campaigns/{cid}/trials").json()}
    assert len(table["rows"]) == len(rest)
    for row in table["rows"]:
        t = rest[row[0]]
        assert row[keys.index("seq")] == t["seq"]
        # 6 significant digits (the page shows 4)
        assert row[keys.index("ape")] == pytest.approx(t["metrics"]["ape"], rel=1e-5)
        assert row[keys.index("param.theta_3")] == pytest.approx(t["params"]["theta_3"],
                                                                 rel=1e-5, abs=1e-9)
    labels = [c["label"] for c in table["columns"]]
    assert "mean SSE [(m/s)² + (rad/s)²]" in labels and "mean AOL [nats]" in labels
    tid = table["rows"][0][0]
    data = client.get(f"/api/campaigns/{cid}/trials/{tid}/report").json()
    execs = client.get(f"/api/campaigns/{cid}/trials/{tid}/executions").json()
    assert [e["index"] for e in data["executions"]] == [e["index"] for e in execs]
    assert [e["sse"] for e in data["executions"]] == [e["sse"] for e in execs]
    page = client.get(f"/campaigns/{cid}/trials/{tid}")
    assert page.status_code == 200 and "SSE <span class=\"unit\">[(m/s)² + (rad/s)²]" in page.text
    other = next(iter(client.get(f"/api/campaigns/{filled['sse']}/trials").json()))["id"]
    assert client.get(f"/api/campaigns/{cid}/trials/{other}/report").status_code == 404
    assert client.get(f"/campaigns/{cid}/trials/{other}").status_code == 404
    assert client.get(f"/campaigns/{cid}/trials/0").status_code == 404
    assert client.get(f"/api/campaigns/{cid}/trials/0/report").status_code == 422


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_campaign_list_has_the_best_of_each_campaign(engine: Engine,
                                                     filled: dict[str, int]) -> None:
    client = TestClient(create_app(engine=engine, start_engine=False))
    listed = {c["id"]: c for c in client.get("/api/campaigns").json()}
    for cid in filled.values():
        detail = client.get(f"/api/campaigns/{cid}").json()
        assert listed[cid]["best"] == detail["best"]
    assert listed[filled["ape"]]["best"] is not None  # completed: it has one


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_the_comparison_file_has_each_campaigns_best_and_validation(
        engine: Engine, filled: dict[str, int]) -> None:
    data = report.compare_report(engine, filled["ape"], filled["sse"])
    html = report.render("compare.html", data, standalone=True)
    for side in ("a", "b"):
        assert f'data-testid="{side}.best-section"' in html
        assert f'data-testid="{side}.validation-section"' in html
        assert f'data-testid="{side}.detail.param-theta_1"' in html
        assert f'data-testid="{side}.detail.val-mean"' in html
    assert html.count('data-testid="a.val-mean"') == 1


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_best_params_export_in_each_format(engine: Engine, filled: dict[str, int]) -> None:
    import yaml

    client = TestClient(create_app(engine=engine, start_engine=False))
    cid = filled["ape"]
    best = client.get(f"/api/campaigns/{cid}").json()["best"]
    r = client.get(f"/api/campaigns/{cid}/best-params")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert f'filename="campaign-{cid}-best.json"' in r.headers["content-disposition"]
    assert r.json()["params"] == best["params"] and r.json()["unit"] == report.UNITS["ape"]
    r = client.get(f"/api/campaigns/{cid}/best-params", params={"format": "yaml"})
    assert r.headers["content-type"].startswith("application/yaml")
    assert yaml.safe_load(r.text) == best["params"]
    r = client.get(f"/api/campaigns/{cid}/best-params",
                   params={"format": "ros2", "node": "/robot/vo_node"})
    assert yaml.safe_load(r.text) == {"/robot/vo_node": {"ros__parameters": best["params"]}}
    default = client.get(f"/api/campaigns/{cid}/best-params", params={"format": "ros2"})
    assert list(yaml.safe_load(default.text)) == ["/sim_node"]
    for params, code in (({"format": "ros2", "node": "vo_node"}, 422),
                         ({"format": "ros2", "node": "/a b"}, 422),
                         ({"format": "xml"}, 422), ({"node": "/x" * 200}, 422)):
        bad = client.get(f"/api/campaigns/{cid}/best-params", params=params)
        assert bad.status_code == code, (params, bad.text)
        assert "detail" in bad.json()
    assert client.get("/api/campaigns/99999/best-params").status_code == 404
    empty = client.get(f"/api/campaigns/{filled['empty']}/best-params")
    assert empty.status_code == 409 and "no best trial" in empty.json()["detail"]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_parameter_views_are_served_apart_from_the_page(engine: Engine,
                                                        filled: dict[str, int]) -> None:
    client = TestClient(create_app(engine=engine, start_engine=False))
    cid = filled["ape"]
    page = client.get(f"/api/campaigns/{cid}/report").json()
    assert not {"importance", "slices", "parallel"} & set(page["figures"])
    assert page["urls"]["parameters"] == f"/api/campaigns/{cid}/parameters"
    views = client.get(page["urls"]["parameters"]).json()
    figs = views["figures"]
    kept = [t for t in client.get(f"/api/campaigns/{cid}/trials").json()
            if t["state"] == "completed" and not t["dropped"]]
    assert views["n_trials"] == len(kept) == 6  # budget 6, sim never drops
    assert "importance" not in figs  # fewer than 8 trials: no importances
    assert page["flags"]["few_for_importance"] is True
    assert [len(t["x"]) for t in figs["slices"]["data"]] == [len(kept)] * 6
    dims = figs["parallel"]["data"][0]["dimensions"]
    assert [d["label"] for d in dims][:6] == [f"theta_{i} [dimensionless]" for i in range(1, 7)]
    assert "(m/s)² + (rad/s)²" in dims[-1]["label"]
    assert client.get(f"/api/campaigns/{filled['empty']}/parameters").json()["figures"] == {}
    assert client.get("/api/campaigns/99999/parameters").status_code == 404


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_campaign_page_states_the_baseline_and_why_it_stopped(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    engine.agent_seen(*seen(sim_agent))
    base = engine.create_campaign(_spec(name="base", budget=4, parallel_trials=1, baseline={
        "theta_1": 0.9, "theta_2": -0.9, "theta_3": 0.9})).campaign.id
    pending = report.campaign_report(engine, base)
    assert pending["flags"]["baseline_pending"] and not pending["flags"]["has_baseline"]
    assert pending["display"]["stop.reason"] == "Still running: 0 of 4 trials so far."
    _drive(engine, sim_agent, run_execution, base)
    early = engine.create_campaign(_spec(name="early", strategy="gp-bo", budget=30,
                                         executions_per_trial=1, parallel_trials=1,
                                         stop={"ei_fraction": 0.9, "patience": 1})).campaign.id
    _drive(engine, sim_agent, run_execution, early)
    cancelled = engine.create_campaign(_spec(name="gone")).campaign.id
    _drive(engine, sim_agent, run_execution, cancelled, max_jobs=1)
    engine.cancel_campaign(cancelled)

    data = report.campaign_report(engine, base)
    view = engine.get_campaign(base)
    b, x = view.baseline.metrics, view.best.metrics  # type: ignore[union-attr]
    assert data["flags"]["has_baseline"] and data["flags"]["baseline_has_sse"]
    assert data["baseline"]["improvement"]["ape"] == pytest.approx(b["ape"] / x["ape"])
    ape = data["display"]["improvement.ape"]
    assert ape.startswith(f"{report.fmt(b['ape'])} → {report.fmt(x['ape'])} "
                          f"{report.UNITS['ape']}: ")
    assert f"{b['ape'] / x['ape']:.3g}× lower" in ape  # θ far from 0 is worse on the sim
    sse = data["display"]["improvement.sse"]
    assert f"{report.UNITS['sse']}: " in sse and "× lower" in sse
    assert data["display"]["stop.reason"] == (
        "Ran its whole budget: 4 of 4 trials (15 executions, baseline trial on top).")
    stop = report.campaign_report(engine, early)
    assert stop["flags"]["stopped_early"] and not stop["flags"]["has_baseline"]
    reason = engine.get_campaign(early).campaign.stop_reason
    assert stop["display"]["stop.reason"] == f"Stopped early by the stopping rule: {reason}."
    assert "below 0.9" in reason and "for 1 proposals" in reason  # type: ignore[operator]
    gone = report.campaign_report(engine, cancelled)["display"]["stop.reason"]
    assert gone.startswith("Cancelled after ") and "of 6 trials" in gone

    app = create_app(engine=engine, start_engine=False)
    with TestClient(app) as c:
        page = c.get(f"/campaigns/{base}").text
        assert 'data-testid="baseline"' in page and "APE, baseline → best" in page
        assert html.escape(ape) in page and html.escape(sse) in page
        assert "Ran its whole budget: 4 of 4 trials" in page
        page = c.get(f"/campaigns/{early}").text
        assert html.escape(f"Stopped early by the stopping rule: {reason}.") in page
        assert 'data-show-if="has_baseline" hidden data-testid="baseline"' in page
        assert "Cancelled after " in c.get(f"/campaigns/{cancelled}").text
