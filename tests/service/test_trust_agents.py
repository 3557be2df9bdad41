"""Consistency diagnostics and AKF presets end to end, on SQLite and PostgreSQL.

A real agent (``SystemBackend`` on the simulator) over real Zenoh sessions on loopback reports
its executions' diagnostics with the metrics; the server stores them through the metrics
registry and pools them per trial; the campaign's AKF preset reaches the agent in its jobs
and only agents that list the preset get them. The engine's ``drop_untrusted`` rule and the
trust verdict on the campaign and compare pages are checked here too.
"""

from __future__ import annotations

import json
import threading
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from perception.metrics import OPTIONAL_METRIC_NAMES, aggregate_optional
from robot_agent.agent import Agent, AgentOptions
from robot_agent.backends import SystemBackend
from robot_agent.contract import messages as wire
from service import report
from service.api import create_app
from service.dispatch import Dispatcher
from service.engine import CampaignSpec, Engine, job_seed
from service.settings import Settings
from service.storage import NewCampaign, SqlStore
from tests.support import Robot, execution_result, free_port, seen, wait_for
from tuner import trust
from tuner.campaign import Campaign

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")
RunExecution = Callable[..., dict[str, float]]


@pytest.fixture
def zenoh_server(db_url: str) -> Iterator[tuple[int, Engine, SqlStore]]:
    port = free_port()
    settings = Settings(database_url=db_url, zenoh_listen=[f"tcp/127.0.0.1:{port}"],
                        agent_backoff_min_seconds=0.05, lease_seconds=60.0)
    store = SqlStore(db_url)
    engine = Engine(store, settings)
    with Dispatcher(engine, settings):
        yield port, engine, store
    store.close()


def agent_options(port: int, name: str) -> AgentOptions:
    return AgentOptions(name=name, connect=[f"tcp/127.0.0.1:{port}"], backoff_min=0.02,
                        backoff_max=0.2, pull_timeout=2.0, report_timeout=2.0, stop_grace=5.0)


class Running:
    """An agent on a background thread."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.agent.run()
        except BaseException as exc:
            self.error = exc

    def stop(self) -> None:
        self.agent.stop()
        self.thread.join(20)
        assert not self.thread.is_alive()
        if self.error is not None:
            raise self.error


def queue(store: SqlStore, *, akf: str | None, n: int = 1, executions: int = 2) -> int:
    c = store.create_campaign(NewCampaign(
        name="diag", system="sim", context="DNRC", objective="ape", strategy="random",
        budget=n, executions_per_trial=executions, parallel_trials=n, seed=5,
        options={} if akf is None else {"akf": akf}))
    store.add_trials(c.id, [([0.1 * k] * 6, {f"theta_{i}": 0.1 * k for i in range(1, 7)})
                            for k in range(n)])
    return c.id


def test_a_real_agent_reports_diagnostics_that_are_stored_and_pooled(
    zenoh_server: tuple[int, Engine, SqlStore],
) -> None:
    port, _, store = zenoh_server
    cid = queue(store, akf="paper")
    # An agent that runs the default filter only is never handed the paper campaign's job.
    default_only = Running(Agent(SystemBackend("sim", "DNRC", filters=["default"]),
                                 agent_options(port, "default-only")))
    try:
        assert wait_for(lambda: any(a.name == "default-only" for a in store.list_agents()))
        assert not wait_for(lambda: store.list_trials(cid)[0].state != "queued", timeout=1.5)
    finally:
        default_only.stop()
    run = Running(Agent(SystemBackend("sim", "DNRC"), agent_options(port, "both-filters")))
    try:
        assert wait_for(lambda: store.list_trials(cid)[0].state == "completed", timeout=120)
    finally:
        run.stop()
    agents = {a.name: a for a in store.list_agents()}
    assert agents["both-filters"].capabilities.filters == ["default", "paper"]
    assert agents["default-only"].capabilities.filters == ["default"]
    (trial,) = store.list_trials(cid)
    executions = store.list_executions(trial.id)
    assert [e.agent for e in executions] == ["both-filters"] * 2
    local = SystemBackend("sim", "DNRC")
    for e in executions:
        # the same execution run here with the job's seed and preset: same metrics, same
        # diagnostics (from the same filter run), and not what the default filter gives
        again = local.run_execution(trial.params, trial.theta, job_seed(5, trial.seq, e.index),
                                    system="sim", context="DNRC", akf="paper")
        for name in ("ape", "nis_ratio", "rho1", "ljung_box_p", "gap_ape_share",
                     "longest_gap_s", "variance_ratio"):
            assert e.metrics[name] == pytest.approx(again[name], rel=1e-9), name
        default = local.run_execution(trial.params, trial.theta,
                                      job_seed(5, trial.seq, e.index), system="sim",
                                      context="DNRC")
        assert e.metrics["ape"] != pytest.approx(default["ape"], rel=1e-6)
        assert set(OPTIONAL_METRIC_NAMES) <= set(e.metrics)
    pooled = aggregate_optional([e.metrics for e in executions])
    for name, value in pooled.items():
        assert trial.metrics[name] == pytest.approx(value), name
    # n_innovations is pooled as a sum over the executions, not a mean
    assert trial.metrics["n_innovations"] == sum(e.metrics["n_innovations"] for e in executions)
    assert trust.judge(trial.metrics) is not None


def test_leases_follow_the_campaigns_preset(store: SqlStore) -> None:
    paper = queue(store, akf="paper")
    plain = queue(store, akf=None)
    old = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]})  # predates filters
    lease = store.take_lease("old", old)
    assert lease is not None and lease.campaign.id == plain
    assert store.take_lease("old-2", old) is None  # the paper campaign is not for it
    both = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]},
                             filters=["default", "paper"])
    lease = store.take_lease("new", both)
    assert lease is not None and lease.campaign.id == paper


def test_the_job_carries_the_preset_and_v1_jobs_default(engine: Engine) -> None:
    robot = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]},
                              filters=["default", "paper"])
    engine.agent_seen("r", robot)
    cid = engine.create_campaign(CampaignSpec(
        name="p", system="sim", model="DN", objective="ape", strategy="random", budget=1,
        executions_per_trial=1, akf="paper")).campaign.id
    assert engine.store.get_campaign(cid).options["akf"] == "paper"
    engine.step()
    job = engine.pull_job(wire.JobRequest(agent="r", capabilities=robot))
    assert job is not None and job.akf == "paper"
    body = json.loads(wire.encode(job))
    assert body["akf"] == "paper"
    del body["akf"]  # a v1 server's job: the default filter
    assert wire.Job.model_validate(body).akf == "default"
    with pytest.raises(Exception, match="akf"):
        CampaignSpec(name="p", system="sim", model="DN", objective="ape", akf="kalman")
    with pytest.raises(Exception, match="drop_untrusted"):
        CampaignSpec(name="p", system="sim", model="DN", objective="ape", drop_untrusted="yes")


def _drive(engine: Engine, agent: Robot, run: RunExecution, cid: int) -> None:
    for _ in range(400):
        engine.step()
        if engine.store.get_campaign(cid).status not in ("pending", "running"):
            return
        job = engine.pull_job(agent.request)
        if job is None:
            continue
        for i, seed in zip(job.executions, job.seeds, strict=True):
            engine.report_execution(execution_result(
                job.job_id, job.trial_id, i, run(job.context, job.theta, seed), agent.name))
    raise AssertionError("campaign did not finish")


@pytest.fixture
def doubtful_runs(run_execution: RunExecution) -> Callable[[], RunExecution]:
    """Real simulated executions with diagnostics; the first θ seen is made to look best by
    APE (its APE divided by 1000) while its innovations are 10× too large (NIS/m = 10), so
    its verdict is 'APE may mislead'. A fresh script per campaign."""

    def make() -> RunExecution:
        first: list[list[float]] = []

        def run(model: str, theta: list[float], seed: int) -> dict[str, float]:
            m = dict(run_execution(model, theta, seed))
            if not first:
                first.append(list(theta))
            if list(theta) == first[0]:
                m["ape"] /= 1000.0
                m.update(nis_ratio=10.0, gap_ape_share=0.0, rho1=0.0)
            else:
                m.update(nis_ratio=1.0, gap_ape_share=0.0, rho1=0.0)
            return m

        return run

    return make


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_drop_untrusted_keeps_a_misleading_trial_from_being_best(
    engine: Engine, sim_agent: Robot, doubtful_runs: Callable[[], RunExecution],
) -> None:
    engine.agent_seen(*seen(sim_agent))
    ids = {}
    for drop in (False, True):
        spec = CampaignSpec(name=f"drop={drop}", system="sim", model="DN", objective="ape",
                            strategy="random", budget=4, executions_per_trial=1,
                            parallel_trials=1, seed=2, drop_untrusted=drop)
        ids[drop] = engine.create_campaign(spec).campaign.id
        _drive(engine, sim_agent, doubtful_runs(), ids[drop])
    for drop, cid in ids.items():
        done = engine.store.list_trials(cid, states=("completed",), order="completion")
        first = min(done, key=lambda t: t.seq)
        assert not trust.judge(first.metrics).sound  # type: ignore[union-attr]
        best = engine.get_campaign(cid).best
        assert best is not None
        # without the rule the misleading trial wins by APE; with it, it cannot be best
        assert (best.seq == first.seq) is (not drop)
        rebuilt = Campaign.from_rows("ape", "random", 2, 4,
                                     [(t.theta, t.metrics, t.dropped) for t in done], dim=6,
                                     drop_untrusted=drop)
        idx = [t.seq for t in done].index(first.seq)
        assert rebuilt.records[idx].dropped is drop
        values = rebuilt.model_values()
        # the strategy is told the dropped-trial penalty: no better than any kept trial
        assert (values[idx] >= max(v for i, v in enumerate(values) if i != idx)) is drop
    page = report.campaign_report(engine, ids[True])
    assert page["trust"]["drop_untrusted"] is True
    assert page["trust"]["campaign"]["may_mislead"] == 1
    assert page["trust"]["best"]["sound"] is True


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_the_verdict_is_on_the_campaign_and_compare_pages(
    engine: Engine, sim_agent: Robot, doubtful_runs: Callable[[], RunExecution],
    run_execution: RunExecution,
) -> None:
    engine.agent_seen(*seen(sim_agent))
    a = engine.create_campaign(CampaignSpec(
        name="doubtful", system="sim", model="DN", objective="ape", strategy="random",
        budget=3, executions_per_trial=1)).campaign.id
    _drive(engine, sim_agent, doubtful_runs(), a)
    b = engine.create_campaign(CampaignSpec(
        name="no-diagnostics", system="sim", model="DN", objective="ape", strategy="random",
        budget=2, executions_per_trial=1)).campaign.id
    _drive(engine, sim_agent, run_execution, b)  # an agent without diagnostics
    app = create_app(engine=engine, start_engine=False)
    with TestClient(app, raise_server_exceptions=False) as c:
        page = c.get(f"/campaigns/{a}")
        assert page.status_code == 200
        assert "Can APE be trusted here?" in page.text
        assert "APE may mislead here on 1 of 3 trials (mostly: over-confident)" in page.text
        assert "may mislead: over-confident" in page.text  # the trials table's column
        other = c.get(f"/campaigns/{b}")
        assert "reported no consistency diagnostics" in other.text
        cmp = c.get(f"/compare?a={a}&b={b}")
        assert cmp.status_code == 200 and "Can APE be trusted?" in cmp.text
        assert "APE may mislead here on 1 of 3 trials" in cmp.text
        api = c.get(f"/api/campaigns/{a}/report").json()
        assert api["trust"]["campaign"]["may_mislead"] == 1
        assert api["trust"]["campaign"]["commonest_reason"] == "over-confident"
        first = min(t.seq for t in engine.list_trials(a))
        assert api["trust"]["trials"][str(first)]["sound"] is False
        assert api["trust"]["trials"][str(first)]["codes"] == ["over-confident"]
        assert all(v["sound"] for k, v in api["trust"]["trials"].items() if k != str(first))
        assert c.get(f"/api/campaigns/{b}/report").json()["trust"]["campaign"]["trials"] == 0
        created = c.post("/api/campaigns", json={
            "name": "x", "system": "sim", "model": "DN", "objective": "ape",
            "akf": "paper", "drop_untrusted": True})
        assert created.status_code in (200, 201), created.text
        for bad in ({"akf": "kalman"}, {"akf": 1}, {"drop_untrusted": "yes"}):
            r = c.post("/api/campaigns", json={"name": "x", "system": "sim", "model": "DN",
                                               "objective": "ape", **bad})
            assert r.status_code == 422, (bad, r.status_code)


def test_system_backend_refuses_unknown_presets_and_jobs_it_was_not_offered() -> None:
    with pytest.raises(ValueError, match="unknown AKF preset"):
        SystemBackend("sim", "DN", filters=["kalman"])
    backend = SystemBackend("sim", "DN", filters=["default"])
    assert backend.capabilities().filters == ["default"]
    with pytest.raises(ValueError, match="with paper"):
        backend.run_execution({f"theta_{i}": 0.0 for i in range(1, 7)}, [0.0] * 6, 1,
                              system="sim", context="DN", akf="paper")


def test_diagnostics_do_not_change_the_metrics(tmp_path: Path) -> None:
    """The agent's filter run with innovations kept gives the metrics it gave without."""
    from tuner.registry import SYSTEMS

    plain = SYSTEMS.get("sim").make("DNRC")
    with_diag = SYSTEMS.get("sim").make("DNRC")
    with_diag.diagnostics = True
    theta = np.full((1, 6), 0.2)
    a = plain.run(theta, 2, np.random.default_rng(4))
    b = with_diag.run(theta, 2, np.random.default_rng(4))
    for f in ("ape", "sse", "sol", "n_obs"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert not a.extras and set(b.extras) == set(OPTIONAL_METRIC_NAMES)
