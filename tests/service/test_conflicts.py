"""Conflicts are data: a second, different result for one execution is acknowledged as such,
stored, counted, shown by the API and the pages, and handled by the campaign's policy; and a
trial made the best by one outlying execution is flagged on the campaign page."""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import pytest

from robot_agent.contract import messages as wire
from service.api import create_app
from service.engine import CampaignSpec, Engine
from service.report import campaign_report
from tests.support import Robot, execution_result, seen
from tuner.spread import execution_spread

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")

ROBOT = Robot(name="r1", systems=["sim"])
OTHER = Robot(name="r2", systems=["sim"])


def honest(k: int, i: int) -> dict[str, float]:
    """Execution ``i`` of trial ``k``: APE about 0.03 m²/s², a little apart per trial."""
    ape = 0.030 + 0.001 * k + 0.0002 * i
    return {"ape": ape, "sol": 100.0 + i, "n_obs": 100, "sse": ape * 2}


def spec(**overrides: object) -> CampaignSpec:
    values: dict[str, object] = dict(
        name="conflicts", system="sim", model="DN", objective="ape", strategy="random",
        budget=3, executions_per_trial=5, parallel_trials=1, seed=5)
    values.update(overrides)
    return CampaignSpec(**values)  # type: ignore[arg-type]


@pytest.fixture
def client(engine: Engine) -> Iterator[TestClient]:
    app = create_app(engine.settings, engine=engine, start_engine=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def _run(engine: Engine, robot: Robot, metrics: dict[int, dict[str, float]] | None = None,
         k: int = 0) -> wire.Job:
    """Pull one job and report every execution (``metrics`` overrides by index)."""
    engine.step()
    job = engine.pull_job(robot.request)
    assert job is not None
    for i in job.executions:
        m = (metrics or {}).get(i, honest(k, i))
        ack = engine.report_execution(execution_result(job.job_id, job.trial_id, i, m,
                                                       robot.name))
        assert ack.status == "recorded" and not ack.conflict
    return job


def test_a_conflicting_result_is_acked_stored_shown_and_re_run(
    engine: Engine, client: TestClient, clock
) -> None:
    engine.agent_seen(*seen(ROBOT))
    engine.agent_seen(*seen(OTHER))
    cid = engine.create_campaign(spec()).campaign.id
    job = _run(engine, ROBOT)
    # The same result again is a duplicate; a different one is a conflict.
    same = engine.report_execution(execution_result(job.job_id, job.trial_id, 2,
                                                    honest(0, 2), ROBOT.name))
    assert (same.status, same.conflict) == ("duplicate", False)
    poisoned = {**honest(0, 2), "ape": 1e-6}
    ack = engine.report_execution(execution_result(job.job_id, job.trial_id, 2, poisoned,
                                                   ROBOT.name))
    assert (ack.status, ack.conflict) == ("duplicate", True)
    # On the wire the ack stays a version-1 ack with one more (optional) field.
    assert wire.decode_result_ack(wire.encode(ack)).conflict is True

    tid = int(job.trial_id)
    trials = client.get(f"/api/campaigns/{cid}/trials").json()
    first, rerun = trials
    assert (first["id"], first["state"], first["conflicts"]) == (tid, "cancelled", 1)
    assert rerun["theta"] == first["theta"] and rerun["state"] == "queued"
    (c,) = client.get(f"/api/campaigns/{cid}/trials/{tid}/conflicts").json()
    assert (c["index"], c["agent"], c["action"], c["rerun_trial_id"]) == (
        2, "r1", "rerun", rerun["id"])
    assert c["metrics"]["ape"] == 1e-6 and c["recorded_at"]
    body = client.get(f"/api/campaigns/{cid}").json()
    assert body["progress"]["conflicts"] == 1 and body["conflict_policy"] == "rerun"
    assert client.get("/api/campaigns").json()[0]["progress"]["conflicts"] == 1
    assert client.get(f"/api/campaigns/{cid}/trials/{tid}/conflicts").status_code == 200
    assert client.get(f"/api/campaigns/{cid}/trials/99999/conflicts").status_code == 404
    assert client.get(f"/api/campaigns/{cid + 1}/trials/{tid}/conflicts").status_code == 404
    # The trial's page lists it with the agent and the second result's metrics.
    page = client.get(f"/campaigns/{cid}/trials/{tid}").text
    assert 'data-testid="trial-conflicts"' in page and "Conflicting results (1)" in page
    assert "1e-06" in page and "re-run as trial id" in page
    # The re-run trial is leased next, with fresh seeds (its seq is new).
    engine.step()
    again = engine.pull_job(OTHER.request)
    assert again is not None and int(again.trial_id) == rerun["id"]
    assert set(again.seeds).isdisjoint(job.seeds)


def test_the_policy_is_a_campaign_option(engine: Engine, client: TestClient) -> None:
    body = {"name": "p", "system": "sim", "model": "DN", "objective": "ape",
            "strategy": "random", "budget": 2, "executions_per_trial": 2}
    for bad in ("maybe", 1, None, ["drop"]):
        r = client.post("/api/campaigns", json={**body, "conflicts": bad})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "conflicts", r.text
    r = client.post("/api/campaigns", json={**body, "conflicts": "drop"})
    assert r.status_code == 201 and r.json()["conflict_policy"] == "drop"
    assert engine.store.get_campaign(r.json()["id"]).options["conflicts"] == "drop"
    r = client.post("/api/campaigns", json=body)
    assert r.status_code == 201 and r.json()["conflict_policy"] == "rerun"  # the default


def test_one_poisoned_execution_cannot_make_a_trial_best_unseen(
    engine: Engine, client: TestClient
) -> None:
    """Trial 1 is honest (mean APE 0.0304); trial 2's honest executions are worse (0.0314),
    but one of them reports APE 1e-6, which pulls its mean below trial 1's: it becomes the
    best, and the campaign page must say that this rests on one outlying execution."""
    engine.agent_seen(*seen(ROBOT))
    cid = engine.create_campaign(spec(budget=2, conflicts="keep_first")).campaign.id
    _run(engine, ROBOT, k=0)
    job = _run(engine, ROBOT, {3: {**honest(1, 3), "ape": 1e-6, "sse": 1e-6}}, k=1)
    engine.step()
    view = engine.get_campaign(cid)
    assert view.campaign.status == "completed"
    assert view.best is not None and view.best.trial_id == int(job.trial_id)  # poisoned best

    data = campaign_report(engine, cid)
    spread = data["best"]["spread"]
    assert spread["outliers"] == [3]
    assert spread["still_best_without_outliers"] is False
    assert spread["mean_without_outliers"] == pytest.approx(0.031 + 0.0002 * 1.75, rel=1e-9)
    assert data["flags"]["best_outlier"] is True
    text = data["display"]["best.outliers"]
    assert "execution 3" in text and "would NOT be the best" in text
    page = client.get(f"/campaigns/{cid}").text
    assert 'data-testid="best-outliers"' in page and "would NOT be the best" in page
    # The honest trial's own spread flags nothing (its executions are 0.0002 apart).
    honest_only = engine.store.list_executions(engine.store.list_trials(cid)[0].id)
    assert execution_spread([e.ape for e in honest_only]).outliers == ()


def test_a_conflict_on_the_best_trial_is_shown_on_the_campaign_page(
    engine: Engine, client: TestClient
) -> None:
    engine.agent_seen(*seen(ROBOT))
    cid = engine.create_campaign(spec(budget=1, conflicts="keep_first")).campaign.id
    job = _run(engine, ROBOT)
    ack = engine.report_execution(execution_result(
        job.job_id, job.trial_id, 0, {**honest(0, 0), "sol": 5.0}, ROBOT.name))
    assert ack.conflict
    engine.step()
    data = campaign_report(engine, cid)
    assert data["flags"]["best_conflicts"] and data["best"]["conflicts"] == 1
    assert data["display"]["progress.conflicts"] == "1"
    page = client.get(f"/campaigns/{cid}").text
    assert 'data-testid="best-conflicts"' in page and "1 conflicting result" in page
