"""Engine: campaigns driven end to end by an in-process agent loop with real simulated metrics."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pytest

import tuner.campaign
from robot_agent.contract.messages import Job
from service.engine import (
    CampaignSpec,
    Engine,
    InvalidReport,
    SpecError,
    UnknownJob,
    job_seed,
)
from service.settings import Settings
from service.storage import NewCampaign, SqlStore
from tests.support import Robot, execution_result, seen, wait_for
from tuner.strategies import STRATEGIES
from tuner.strategies.random_search import RandomStrategy

if TYPE_CHECKING:
    from tests.service.conftest import FakeClock

RunExecution = Callable[..., dict[str, float]]


def spec(**overrides: object) -> CampaignSpec:
    values: dict[str, object] = dict(
        name="loop", system="sim", model="DN", objective="ape", strategy="random", budget=4,
        executions_per_trial=2, parallel_trials=2, seed=3,
    )
    values.update(overrides)
    return CampaignSpec(**values)  # type: ignore[arg-type]


def run_job(engine: Engine, job: Job, agent: str, run_execution: RunExecution) -> list[str]:
    """What an agent does with a job: run each execution with its seed and report it."""
    statuses = []
    for index, seed in zip(job.executions, job.seeds, strict=True):
        metrics = run_execution(job.context, job.theta, seed)
        ack = engine.report_execution(
            execution_result(job.job_id, job.trial_id, index, metrics, agent)
        )
        statuses.append(ack.status)
    return statuses


def drive(engine: Engine, agent: Robot, run_execution: RunExecution, campaign_id: int,
          *, max_jobs: int | None = None) -> list[Job]:
    """Step the engine and run jobs until the campaign ends (or ``max_jobs`` were run)."""
    jobs: list[Job] = []
    for _ in range(200):
        engine.step()
        if engine.get_campaign(campaign_id).campaign.status != "running" and jobs:
            return jobs
        job = engine.pull_job(agent.request)
        if job is None:
            continue
        jobs.append(job)
        assert run_job(engine, job, agent.name, run_execution) == ["recorded"] * len(job.seeds)
        if max_jobs is not None and len(jobs) >= max_jobs:
            return jobs
    raise AssertionError("campaign did not finish")


def test_in_process_campaign_completes_with_exact_executions(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    view = engine.create_campaign(spec(budget=4, executions_per_trial=2, parallel_trials=2))
    cid = view.campaign.id
    assert view.campaign.status == "pending"
    jobs = drive(engine, sim_agent, run_execution, cid)
    final = engine.get_campaign(cid)
    assert final.campaign.status == "completed"
    assert final.progress.trials_completed == 4
    assert final.progress.executions_recorded == 4 * 2 == final.progress.executions_total
    trials = engine.list_trials(cid)
    assert [t.seq for t in trials] == [1, 2, 3, 4]
    assert all(t.state == "completed" and t.executions_recorded == 2 for t in trials)
    for job in jobs:
        seq = next(t.seq for t in trials if str(t.id) == job.trial_id)
        assert job.seeds == [job_seed(3, seq, i) for i in job.executions]
    # The best trial is the one with the lowest trial-mean APE, with its physical params.
    best = final.best
    assert best is not None
    lowest = min(trials, key=lambda t: t.metrics["ape"])
    assert best.trial_id == lowest.id and best.value == lowest.metrics["ape"]
    assert best.params == lowest.params and best.theta == lowest.theta
    # Nothing is left to do: no job, no new trial.
    engine.step()
    assert engine.pull_job(sim_agent.request) is None
    assert len(engine.list_trials(cid)) == 4


def test_parallel_trials_in_flight(engine: Engine, sim_agent: Robot) -> None:
    cid = engine.create_campaign(spec(budget=5, parallel_trials=3)).campaign.id
    engine.step()
    engine.step()  # a second step must not add more: 3 are already in flight
    assert [t.state for t in engine.list_trials(cid)] == ["queued"] * 3
    # Four agents (one name holds one lease at a time): three get a trial, the fourth none.
    robots = [Robot(f"sim-{i}", sim_agent.systems, sim_agent.contexts, True) for i in range(4)]
    jobs = [engine.pull_job(r.request) for r in robots]
    assert [j is not None for j in jobs] == [True, True, True, False]


def test_restart_resumes_where_it_stopped(
    db_url: str, settings: Settings, clock: FakeClock, sim_agent: Robot,
    run_execution: RunExecution,
) -> None:
    """A new engine on the same database finishes the campaign, re-running only what was lost,
    and proposes exactly the θ an uninterrupted engine would have."""
    first = Engine(SqlStore(db_url), settings, clock=clock)
    reference = first.create_campaign(spec(budget=3, parallel_trials=1)).campaign
    drive(first, sim_agent, run_execution, reference.id)
    expected = [t.theta for t in first.list_trials(reference.id)]

    cid = first.create_campaign(spec(budget=3, parallel_trials=1)).campaign.id
    drive(first, sim_agent, run_execution, cid, max_jobs=1)
    # The server dies while an agent runs the second trial: one execution reported, one not.
    first.step()
    crashed = first.pull_job(sim_agent.request)
    assert crashed is not None
    metrics = run_execution(crashed.context, crashed.theta, crashed.seeds[0])
    first.report_execution(execution_result(crashed.job_id, crashed.trial_id, 0, metrics,
                                           sim_agent.name))
    first.stop()
    first.store.close()

    second = Engine(SqlStore(db_url), settings, clock=clock)
    try:
        # Still leased to the vanished agent: another robot does not get it (the same name
        # pulling again would supersede its own lease at once).
        other = Robot("sim-2", ["sim"], {"sim": ["*"]}, True)
        assert second.pull_job(other.request) is None
        clock.advance(settings.lease_seconds + 1)
        second.step()  # expires the lease
        resumed = second.pull_job(sim_agent.request)
        assert resumed is not None and resumed.trial_id == crashed.trial_id
        assert resumed.executions == [1] and resumed.seeds == crashed.seeds[1:]
        run_job(second, resumed, sim_agent.name, run_execution)
        drive(second, sim_agent, run_execution, cid)
        final = second.get_campaign(cid)
        assert final.campaign.status == "completed"
        assert final.progress.executions_recorded == 3 * 2
        assert [t.theta for t in second.list_trials(cid)] == expected
    finally:
        second.store.close()


def test_the_tuner_runs_only_on_the_worker_thread(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    threads: list[str] = []
    real_ask = tuner.campaign.Campaign.ask

    def spy(self: tuner.campaign.Campaign, n: int = 1) -> list[np.ndarray]:
        threads.append(threading.current_thread().name)
        return real_ask(self, n)

    monkeypatch.setattr(tuner.campaign.Campaign, "ask", spy)
    cid = engine.create_campaign(spec(budget=3, executions_per_trial=1)).campaign.id
    engine.start()
    done = threading.Event()
    for _ in range(400):
        job = engine.pull_job(sim_agent.request)
        if job is not None:
            run_job(engine, job, sim_agent.name, run_execution)
        if engine.get_campaign(cid).campaign.status == "completed":
            done.set()
            break
        done.wait(0.02)
    engine.stop()
    assert done.is_set()
    assert threads and all(name.startswith("apetune-engine") for name in threads)


def test_report_validation(engine: Engine, sim_agent: Robot) -> None:
    engine.create_campaign(spec())
    engine.step()
    job = engine.pull_job(sim_agent.request)
    assert job is not None
    good = {"sse": 1.0, "ape": 1.0, "sol": 1.0, "aol": 0.1, "n_obs": 10}
    with pytest.raises(UnknownJob):
        engine.report_execution(execution_result("x" * 32, job.trial_id, 0, good, "sim-1"))
    # Ill-typed reports never reach the engine: the contract's models refuse them.
    with pytest.raises(ValueError, match="ape"):
        execution_result(job.job_id, job.trial_id, 0, {"n_obs": 1}, "sim-1")
    with pytest.raises(InvalidReport, match="not one of this server's"):
        engine.report_execution(execution_result(job.job_id, "0x1", 0, good, "sim-1"))
    with pytest.raises(InvalidReport, match="out of range"):
        engine.report_execution(execution_result(job.job_id, job.trial_id, 7, good, "sim-1"))
    ack = engine.report_execution(execution_result(job.job_id, job.trial_id, 0, good, "sim-1"))
    assert ack.status == "recorded"
    again = engine.report_execution(execution_result(job.job_id, job.trial_id, 0, good, "sim-1"))
    assert again.status == "duplicate"
    assert engine.get_job(job.job_id).seeds == job.seeds


def test_agent_lost_requeues_its_job(engine: Engine, sim_agent: Robot) -> None:
    engine.create_campaign(spec(parallel_trials=1))
    engine.step()
    job = engine.pull_job(sim_agent.request)
    assert job is not None
    assert engine.agent_lost(sim_agent.name) == 1
    (agent,) = engine.list_agents()
    assert not agent.online
    other = Robot("sim-2", ["sim"], {"sim": ["dn"]}, True)
    again = engine.pull_job(other.request)
    assert again is not None and again.trial_id == job.trial_id
    assert again.seeds == job.seeds  # same executions, same seeds, whoever runs them


def test_capability_matching_through_the_engine(engine: Engine) -> None:
    engine.create_campaign(spec(model="dnr"))
    engine.step()
    assert engine.pull_job(Robot("vo", ["vo"], {"vo": ["carpet"]}).request) is None
    assert engine.pull_job(Robot("dn", ["sim"], {"sim": ["DN", "DNRC"]}).request) is None
    job = engine.pull_job(Robot("dnr", ["SIM"], {"sim": ["dnr"]}).request)
    assert job is not None and job.context == "DNR" and job.system == "sim"
    with pytest.raises(ValueError, match="agent"):
        engine.pull_job(Robot("", ["sim"]).request)
    with pytest.raises(ValueError, match="control"):
        engine.agent_seen(*seen(Robot("bad\x00name", ["sim"])))


def test_campaign_spec_validation(engine: Engine) -> None:
    cases = {
        "model": dict(model="DNX"),
        "context": dict(system="vo", model=None, context="grass"),
        "budget": dict(budget=engine.settings.max_budget + 1),
        "executions_per_trial": dict(executions_per_trial=10_000),
        "parallel_trials": dict(parallel_trials=10_000),
    }
    for field, overrides in cases.items():
        with pytest.raises(SpecError) as info:
            engine.create_campaign(spec(**overrides))
        assert info.value.field == field
    with pytest.raises(SpecError) as info:
        engine.create_campaign(spec(system="lo", model="DN", context="clear"))
    assert info.value.field == "model"
    with pytest.raises(SpecError) as info:
        engine.create_campaign(spec(model=None))
    assert info.value.field == "model"
    # sse needs an agent with ground truth for that system.
    with pytest.raises(SpecError) as info:
        engine.create_campaign(spec(objective="sse"))
    assert info.value.field == "objective" and "ground truth" in info.value.message
    engine.agent_seen(*seen(Robot("vo-gt", ["vo"], {}, True)))
    engine.agent_seen(*seen(Robot("sim-nogt", ["sim"], {}, False)))
    with pytest.raises(SpecError):
        engine.create_campaign(spec(objective="sse"))
    engine.agent_seen(*seen(Robot("sim-gt", ["sim"], {}, True)))
    assert engine.create_campaign(spec(objective="sse")).campaign.objective == "sse"
    lo = engine.create_campaign(spec(system="lo", model=None, context="Clutter"))
    assert lo.campaign.context == "clutter"
    assert engine.list_campaigns()[-1].campaign.id == lo.campaign.id


def test_tuner_failure_marks_the_campaign_failed(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(self: tuner.campaign.Campaign, n: int = 1) -> list[np.ndarray]:
        raise RuntimeError("surrogate exploded")

    monkeypatch.setattr(tuner.campaign.Campaign, "ask", boom)
    cid = engine.create_campaign(spec()).campaign.id
    engine.step()
    c = engine.get_campaign(cid).campaign
    assert c.status == "failed" and c.error == "RuntimeError: surrogate exploded"


def test_cancel_stops_handing_out_jobs(engine: Engine, sim_agent: Robot) -> None:
    cid = engine.create_campaign(spec()).campaign.id
    engine.step()
    assert engine.cancel_campaign(cid).campaign.status == "cancelled"
    engine.step()
    assert engine.pull_job(sim_agent.request) is None
    assert {t.state for t in engine.list_trials(cid)} == {"cancelled"}


def test_gp_bo_campaign_runs(tmp_path, sim_agent: Robot, run_execution: RunExecution) -> None:
    # Only the strategy differs from the loop test above, so one backend is enough.
    engine = Engine(SqlStore(f"sqlite:///{tmp_path / 'gp.db'}"), Settings())
    cid = engine.create_campaign(
        spec(strategy="gp-bo", budget=3, executions_per_trial=1, parallel_trials=1)
    ).campaign.id
    drive(engine, sim_agent, run_execution, cid)
    assert engine.get_campaign(cid).campaign.status == "completed"


def test_job_seeds_are_distinct_and_stable() -> None:
    seeds = {job_seed(0, seq, i) for seq in range(1, 30) for i in range(10)}
    assert len(seeds) == 290
    assert job_seed(5, 2, 1) == job_seed(5, 2, 1) != job_seed(6, 2, 1)


def test_system_contexts_match_perception() -> None:
    from perception.lo.rooms import CONTEXTS as LO
    from perception.vo.textures import CONTEXTS as VO
    from tuner.registry import SYSTEMS

    assert SYSTEMS.get("vo").contexts == tuple(VO)
    assert SYSTEMS.get("lo").contexts == tuple(LO)


def test_polling_agents_are_refreshed_without_a_write_per_poll(
    engine: Engine, clock: FakeClock, sim_agent: Robot
) -> None:
    assert engine.pull_job(sim_agent.request) is None
    first = clock()
    clock.advance(1)
    engine.pull_job(sim_agent.request)
    assert engine.list_agents()[0].last_seen == first  # within the refresh interval
    clock.advance(5)
    engine.pull_job(sim_agent.request)
    assert engine.list_agents()[0].last_seen == clock()
    narrower = Robot(sim_agent.name, ["sim"], {"sim": ["DN"]}, True)
    engine.pull_job(narrower.request)  # new capabilities are stored at once
    assert engine.list_agents()[0].capabilities.contexts == {"sim": ["DN"]}
    engine.agent_lost(sim_agent.name)
    assert not engine.list_agents()[0].online
    clock.advance(1)
    engine.pull_job(narrower.request)  # a request is written at once, but proves no token
    agent = engine.list_agents()[0]
    assert agent.last_seen == clock() and not agent.online


class GatedStrategy(RandomStrategy):
    """A deliberately slow strategy: each proposal waits until the test opens ``gate`` (a GP
    fit of a large campaign, without the waiting for real seconds)."""

    name = "gated"
    gate = threading.Event()
    lock = threading.Lock()
    waiting = 0
    most_waiting = 0

    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
        cls = GatedStrategy
        with cls.lock:
            cls.waiting += 1
            cls.most_waiting = max(cls.most_waiting, cls.waiting)
        try:
            if not cls.gate.wait(30):
                raise TimeoutError("the test never opened the gate")
        finally:
            with cls.lock:
                cls.waiting -= 1
        return super()._propose(told_x, told_y, pending)


def test_a_slow_campaign_does_not_delay_a_fast_one(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution,
    make_campaign: Callable[..., NewCampaign], monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(STRATEGIES, "gated", f"{__name__}:GatedStrategy")
    GatedStrategy.gate = threading.Event()
    GatedStrategy.waiting = GatedStrategy.most_waiting = 0
    # The slow campaign comes first: a worker that asks every campaign in turn is stuck on it.
    slow = engine.store.create_campaign(make_campaign(strategy="gated", budget=3,
                                                     parallel_trials=2, seed=11))
    fast = engine.create_campaign(spec(budget=4, executions_per_trial=1, parallel_trials=1))
    cid = fast.campaign.id
    engine.start()
    try:
        def fast_done() -> bool:
            job = engine.pull_job(sim_agent.request)
            if job is not None:
                run_job(engine, job, sim_agent.name, run_execution)
            return engine.get_campaign(cid).campaign.status == "completed"

        assert wait_for(fast_done, timeout=30, step=0.01)
        # All the while the slow campaign's one proposal was still being computed.
        assert GatedStrategy.waiting == 1
        assert engine.list_trials(slow.id) == []
        GatedStrategy.gate.set()
        assert wait_for(lambda: len(engine.list_trials(slow.id)) == 2, timeout=15)
    finally:
        GatedStrategy.gate.set()
        engine.stop()
    # One proposal in flight per campaign: the worker's many wake-ups while it waited did not
    # start a second (which would have seen the same rows and proposed the same θ).
    assert GatedStrategy.most_waiting == 1
    trials = engine.list_trials(slow.id)
    assert [t.seq for t in trials] == [1, 2] and all(t.state == "queued" for t in trials)
    # The same rows give the same θ as an inline proposal on a fresh database would.
    reference = tuner.campaign.Campaign.from_rows("ape", "random", 11, 3, rows=[], pending=[],
                                                  dim=len(trials[0].theta))
    assert [t.theta for t in trials] == [list(map(float, th)) for th in reference.ask(2)]


def test_the_worker_stops_with_a_proposal_in_flight(
    engine: Engine, make_campaign: Callable[..., NewCampaign], monkeypatch: pytest.MonkeyPatch,
) -> None:
    """stop() waits for the ask in progress and stores its trials; nothing is half-written."""
    monkeypatch.setitem(STRATEGIES, "gated", f"{__name__}:GatedStrategy")
    GatedStrategy.gate = threading.Event()
    GatedStrategy.waiting = GatedStrategy.most_waiting = 0
    slow = engine.store.create_campaign(make_campaign(strategy="gated", budget=2,
                                                     parallel_trials=1))
    engine.start()
    assert wait_for(lambda: GatedStrategy.waiting == 1, timeout=15)
    threading.Timer(0.2, GatedStrategy.gate.set).start()
    engine.stop()
    assert not engine.running
    assert [t.seq for t in engine.list_trials(slow.id)] == [1]


def test_baseline_runs_first_on_top_of_the_budget(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    view = engine.create_campaign(spec(budget=3, parallel_trials=1,
                                       baseline={"theta_1": 0.6, "theta_2": -0.6}))
    cid = view.campaign.id
    assert view.campaign.baseline == pytest.approx([0.6, -0.6, 0, 0, 0, 0])
    drive(engine, sim_agent, run_execution, cid)
    final = engine.get_campaign(cid)
    assert final.campaign.status == "completed"
    trials = engine.list_trials(cid)
    assert len(trials) == 4 and trials[0].theta == pytest.approx(final.campaign.baseline)
    assert final.progress.executions_recorded == final.progress.executions_total == 4 * 2
    assert final.baseline is not None and final.baseline.trial_id == trials[0].id
    assert final.improvement["ape"] == pytest.approx(
        trials[0].metrics["ape"] / final.best.metrics["ape"])


def test_warm_start_opens_the_design_with_earlier_best_thetas(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    first = engine.create_campaign(spec(budget=4, parallel_trials=1)).campaign.id
    drive(engine, sim_agent, run_execution, first)
    done = sorted(engine.list_trials(first), key=lambda t: t.metrics["ape"])
    second = engine.create_campaign(spec(model="DNR", budget=3, parallel_trials=1,
                                         warm_start=[first]))
    assert second.campaign.options["warm_from"] == [first]
    drive(engine, sim_agent, run_execution, second.campaign.id)
    trials = engine.list_trials(second.campaign.id)
    assert len(trials) == 3  # the earlier campaign's trials are not this one's
    assert np.allclose([t.theta for t in trials], [t.theta for t in done[:3]])


def test_campaign_options_are_refused_clearly(engine: Engine) -> None:
    cases = [
        ("baseline", dict(baseline={"theta_9": 0.1})),
        ("baseline", dict(baseline={"theta_1": 3.0})),
        ("warm_start", dict(warm_start=[999])),
        ("executions", dict(executions={"policy": "adaptive", "min": 2, "max": 10})),
        ("executions", dict(executions={"policy": "adaptive", "min": 0, "max": 2})),
        ("executions", dict(executions={"policy": "adaptive", "min": 1, "max": 2,
                                        "race": "maybe"})),
        ("executions", dict(executions={"policy": "fixed", "n": 7})),
        ("executions", dict(executions={"policy": "sometimes"})),
        ("stop", dict(stop={"ei_fraction": 0.01, "patience": 5})),  # random has no EI
        ("stop", dict(strategy="gp-bo", stop={"ei_fraction": 2, "patience": 5})),
        ("stop", dict(strategy="gp-bo", stop={"ei_fraction": 0.1, "patience": 0})),
        ("stop", dict(strategy="gp-bo", stop={"ei_fraction": 0.1, "k": 3})),
    ]
    for field, overrides in cases:
        with pytest.raises(SpecError) as info:
            engine.create_campaign(spec(**overrides))
        assert info.value.field == field, (field, info.value)
    lo = engine.create_campaign(spec(system="lo", model=None, context="clear")).campaign.id
    with pytest.raises(SpecError) as info:
        engine.create_campaign(spec(warm_start=[lo]))
    assert info.value.field == "warm_start" and "not a sim tuning campaign" in info.value.message
    with pytest.raises(SpecError) as info:  # no completed trial to start from
        engine.create_campaign(spec(warm_start=[engine.create_campaign(spec()).campaign.id]))
    assert info.value.field == "warm_start"
    with pytest.raises(ValueError):  # shape errors are the model's (REST: 422)
        spec(baseline="yesterday")
    with pytest.raises(ValueError):
        spec(warm_start=["1"])
    assert len(engine.list_campaigns()) == 2  # nothing else was stored


def test_adaptive_executions_race_trials_through_the_engine(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    view = engine.create_campaign(spec(
        budget=8, executions_per_trial=6, parallel_trials=2,
        executions={"policy": "adaptive", "min": 2, "max": 6}))
    cid = view.campaign.id
    jobs = drive(engine, sim_agent, run_execution, cid)
    final = engine.get_campaign(cid)
    assert final.campaign.status == "completed"
    trials = engine.list_trials(cid)
    assert len(trials) == 8 and all(t.state == "completed" and not t.racing for t in trials)
    counts = [t.executions_recorded for t in trials]
    assert set(counts) <= {2, 4, 6} and 6 in counts
    assert final.progress.executions_recorded == sum(counts)
    # An extension is a new job for the missing indices only, with the same seed rule.
    by_trial: dict[str, list[int]] = {}
    for job in jobs:
        assert not set(job.executions) & set(by_trial.get(job.trial_id, []))
        by_trial.setdefault(job.trial_id, []).extend(job.executions)
        seq = next(t.seq for t in trials if str(t.id) == job.trial_id)
        assert job.seeds == [job_seed(3, seq, i) for i in job.executions]
    assert any(len(ix) > 2 and min(ix) == 0 for ix in by_trial.values())
    assert all(sorted(ix) == list(range(len(ix))) for ix in by_trial.values())
    # Replaying an old job's report is a duplicate; the means stay those of every execution.
    old = jobs[0]
    metrics = run_execution(old.context, old.theta, old.seeds[0])
    ack = engine.report_execution(execution_result(old.job_id, old.trial_id, old.executions[0],
                                                   metrics, sim_agent.name))
    assert ack.status == "duplicate"
    best = final.best
    assert best is not None and next(t for t in trials if t.id == best.trial_id
                                     ).executions_recorded == 6


def test_one_execution_trials_race_decided_through_the_engine(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    """min 1 (no sample variance: the campaign's median stands in) and race 'decided'."""
    cid = engine.create_campaign(spec(
        budget=8, executions_per_trial=8, parallel_trials=1,
        executions={"policy": "adaptive", "min": 1, "max": 8, "race": "decided"})).campaign.id
    drive(engine, sim_agent, run_execution, cid)
    final = engine.get_campaign(cid)
    assert final.campaign.status == "completed"
    assert final.campaign.options["executions"]["race"] == "decided"
    trials = sorted(engine.list_trials(cid), key=lambda t: t.seq)
    counts = [t.executions_recorded for t in trials]
    assert len(trials) == 8 and set(counts) <= {1, 2, 4, 8}
    assert counts[0] == 8 and 1 in counts  # the first has no incumbent; hopeless ones stop at 1
    assert final.progress.executions_recorded == sum(counts) < 8 * 8


def test_extend_trial_refuses_a_shrink_and_ignores_a_repeat(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    engine.create_campaign(spec(
        budget=1, executions_per_trial=4, parallel_trials=1,
        executions={"policy": "adaptive", "min": 2, "max": 4}))
    engine.step()
    job = engine.pull_job(sim_agent.request)
    run_job(engine, job, sim_agent.name, run_execution)
    trial = engine.store.get_trial(int(job.trial_id))
    assert trial.state == "completed" and trial.racing
    with pytest.raises(InvalidReport):
        engine.store.extend_trial(trial.id, 2)
    again = engine.store.extend_trial(trial.id, 4)
    assert again.state == "queued" and again.executions_target == 4
    assert engine.store.extend_trial(trial.id, None).state == "queued"  # not racing: unchanged
    nxt = engine.pull_job(sim_agent.request)
    assert nxt.trial_id == job.trial_id and nxt.executions == [2, 3]


def test_stop_rule_completes_a_campaign_early_and_says_why(
    engine: Engine, sim_agent: Robot, run_execution: RunExecution
) -> None:
    cid = engine.create_campaign(spec(
        strategy="gp-bo", budget=30, executions_per_trial=1, parallel_trials=1,
        stop={"ei_fraction": 0.9, "patience": 1})).campaign.id
    drive(engine, sim_agent, run_execution, cid)
    final = engine.get_campaign(cid)
    assert final.campaign.status == "completed"
    assert final.campaign.stop_reason is not None
    assert "expected improvement stayed below 0.9" in final.campaign.stop_reason
    trials = engine.list_trials(cid)
    assert len(trials) < 30 and all(t.state == "completed" for t in trials)
    assert any(t.proposal_ei is not None for t in trials)
    # Restarting the engine on the same store does not reopen it.
    engine.step()
    assert engine.pull_job(sim_agent.request) is None


def _worker_drive(engine: Engine, agent: Robot, run_execution: RunExecution,
                  campaign_id: int, timeout: float = 120) -> None:
    """An agent loop against an engine whose worker runs (proposals off this thread)."""
    def done() -> bool:
        job = engine.pull_job(agent.request)
        if job is not None:
            run_job(engine, job, agent.name, run_execution)
        return engine.get_campaign(campaign_id).campaign.status in ("completed", "failed")

    assert wait_for(done, timeout=timeout, step=0.02)


def test_gp_bo_proposals_in_worker_processes_are_the_threads_proposals(
    tmp_path, sim_agent: Robot, run_execution: RunExecution,
) -> None:
    """The same campaign asked in a worker process and on the proposal threads: the same θ,
    trial for trial (the ask is a function of the stored rows only)."""
    thetas = {}
    for processes in (0, 1):
        engine = Engine(SqlStore(f"sqlite:///{tmp_path / f'p{processes}.db'}"),
                        Settings(engine_tick_seconds=0.05, engine_proposal_processes=processes))
        cid = engine.create_campaign(spec(strategy="gp-bo", budget=7, executions_per_trial=1,
                                          parallel_trials=1)).campaign.id
        engine.start()
        try:
            assert (engine._processes is None) == (processes == 0)
            _worker_drive(engine, sim_agent, run_execution, cid)
        finally:
            engine.stop()
        assert engine.get_campaign(cid).campaign.status == "completed"
        thetas[processes] = [t.theta for t in engine.list_trials(cid)]
    assert len(thetas[1]) == 7 and thetas[1] == thetas[0]


def test_a_proposal_process_that_dies_does_not_fail_the_campaign(
    tmp_path, sim_agent: Robot, run_execution: RunExecution,
) -> None:
    """A worker killed (here with SIGKILL, as the kernel's OOM killer would) breaks the pool;
    the engine starts a new one and the campaign goes on from the same rows."""
    import os
    import signal

    engine = Engine(SqlStore(f"sqlite:///{tmp_path / 'kill.db'}"),
                    Settings(engine_tick_seconds=0.05, engine_proposal_processes=1))
    cid = engine.create_campaign(spec(strategy="gp-bo", budget=7, executions_per_trial=1,
                                      parallel_trials=1)).campaign.id
    engine.start()
    try:
        assert wait_for(lambda: len(engine.list_trials(cid)) == 1, timeout=60)
        first = engine._processes
        assert first is not None
        for pid in list(first._processes):  # the pool's worker processes
            os.kill(pid, signal.SIGKILL)
        _worker_drive(engine, sim_agent, run_execution, cid)
        assert engine._processes is not first  # a new pool serves the campaign
    finally:
        engine.stop()
    view = engine.get_campaign(cid).campaign
    assert view.status == "completed", view
    assert len(engine.list_trials(cid)) == 7
