"""``Store.campaign_page`` on SQLite and PostgreSQL: keyset pages in both orders, the same
counts and best trial as ``trial_counts`` / ``best_trial``, the latest validation, and a fixed
number of statements however many campaigns are stored."""

from __future__ import annotations

from collections.abc import Callable
from datetime import timedelta

import pytest

from robot_agent.contract.messages import Capabilities
from service.storage import WILDCARD, NewCampaign, SqlStore
from service.storage.tables import utcnow
from tests.support import sql_statements

ANY_SIM = Capabilities(systems=["sim"], contexts={"sim": (WILDCARD,)}, has_ground_truth=True)


def _metrics(ape: float, n_obs: int = 100) -> dict[str, float]:
    aol = 2.0 - ape
    return {"sse": 2 * ape, "ape": ape, "aol": aol, "sol": aol * n_obs, "n_obs": n_obs}


def _run(store: SqlStore, cid: int, apes: list[list[float]], *, n_obs: int = 100,
         start: float = 0.0) -> None:
    """Queue one trial per entry of ``apes`` and report its executions' APE values, the k-th
    trial completing ``start + k`` seconds from now (so ties have a known order)."""
    t0 = utcnow() + timedelta(seconds=start)
    store.add_trials(cid, [([0.1 * k + 0.01 * cid] * 6, {"k": k}) for k in range(len(apes))],
                     now=t0)
    for k, values in enumerate(apes):
        now = t0 + timedelta(seconds=k + 1)
        lease = store.take_lease(f"agent-{cid}", ANY_SIM, now=now)
        assert lease is not None
        for i, ape in zip(lease.executions, values, strict=True):
            store.record_execution(lease.job_id, lease.trial_id, i, _metrics(ape, n_obs),
                                   f"agent-{cid}", now=now)


@pytest.fixture
def campaign(store: SqlStore, make_campaign: Callable[..., NewCampaign]) -> Callable[..., int]:
    def make(**kw: object) -> int:
        kw.setdefault("parallel_trials", 10)
        kw.setdefault("budget", 10)
        return store.create_campaign(make_campaign(**kw)).id

    return make


def _validate(store: SqlStore, cid: int, executions: int, sses: list[float]) -> int:
    best = store.best_trial(cid)
    assert best is not None
    v, _ = store.create_validation(cid, best.id, executions, seed=1)
    for sse in sses:
        lease = store.take_lease("gt", ANY_SIM)
        assert lease is not None and lease.campaign.id == v.id
        store.record_execution(lease.job_id, lease.trial_id, lease.executions[0],
                               {**_metrics(0.5), "sse": sse}, "gt")
    return v.id


def test_pages_walk_every_campaign_once_in_both_orders(
    store: SqlStore, campaign: Callable[..., int]
) -> None:
    ids = [campaign(name=f"c{k}") for k in range(7)]
    _run(store, ids[0], [[0.1, 0.2]])
    _validate(store, ids[0], 2, [])  # a validation is a campaign of another kind
    for newest_first, expect in ((False, ids), (True, ids[::-1])):
        seen, after, pages = [], None, 0
        while True:
            page = store.campaign_page(3, after=after, newest_first=newest_first)
            assert page.total == 7
            seen += [s.campaign.id for s in page.items]
            pages += 1
            if not page.more:
                break
            after = page.items[-1].campaign.id
        assert seen == expect and pages == 3
    # A campaign created between two pages lands where its id says, never shifting a page.
    first = store.campaign_page(3)
    late = campaign(name="late")
    rest = store.campaign_page(10, after=first.items[-1].campaign.id)
    assert [s.campaign.id for s in rest.items] == ids[3:] + [late] and not rest.more
    assert store.campaign_page(3, after=late).items == []
    assert store.campaign_page(3, after=ids[0], newest_first=True).items == []
    for bad in (0, -1, 1.5, True, "3"):
        with pytest.raises(ValueError):
            store.campaign_page(bad)  # type: ignore[arg-type]


def test_counts_and_best_are_those_of_trial_counts_and_best_trial(
    store: SqlStore, campaign: Callable[..., int]
) -> None:
    ape = campaign(name="ape", objective="ape")
    _run(store, ape, [[0.3, 0.3], [0.1, 0.1], [0.1, 0.1], [0.05, 0.05]])  # a tie, then lower
    sol = campaign(name="sol: maximised", objective="sol")
    _run(store, sol, [[0.3, 0.3], [0.1, 0.1], [0.2, 0.2]])
    dropped = campaign(name="all dropped")
    _run(store, dropped, [[0.1, 0.1]], n_obs=0)
    tie = campaign(name="tie: first completed wins")
    _run(store, tie, [[0.2, 0.2], [0.2, 0.2]])
    busy = campaign(name="queued and leased")
    store.add_trials(busy, [([0.5] * 6, {}), ([0.6] * 6, {})])
    assert store.take_lease("busy", ANY_SIM) is not None
    empty = campaign(name="nothing yet")
    ids = [ape, sol, dropped, tie, busy, empty]

    page = store.campaign_page(10)
    counts = store.trial_counts(ids)
    assert [s.campaign for s in page.items] == [store.get_campaign(i) for i in ids]
    for s in page.items:
        cid = s.campaign.id
        assert s.counts == counts[cid]
        assert s.best == store.best_trial(cid), s.campaign.name
        assert s.validation is None and s.validation_trials == () == s.validation_executions
    best = {s.campaign.id: s.best for s in page.items}
    assert best[ape] is not None and best[ape].seq == 4
    assert best[sol] is not None and best[sol].seq == 2  # the highest SOL: the lowest APE here
    assert best[tie] is not None and best[tie].seq == 1
    assert best[dropped] is None and best[busy] is None and best[empty] is None
    assert page.items[4].counts.queued == 1 and page.items[4].counts.leased == 1


def test_overview_adds_the_latest_validation_and_the_newest_ids(
    store: SqlStore, campaign: Callable[..., int]
) -> None:
    a = campaign(name="a", objective="ape", context="DN")
    _run(store, a, [[0.2, 0.2], [0.1, 0.1]])
    _validate(store, a, 2, [0.3, 0.4])
    newer = _validate(store, a, 3, [0.5])  # a second one, three executions: the latest
    b = campaign(name="b", objective="sse", context="DN")
    _run(store, b, [[0.2, 0.2]])
    c = campaign(name="c", objective="ape", context="DNR")
    campaign(name="d: newer sse elsewhere", objective="sse", context="DNRC")

    page = store.campaign_page(3, overview=True)  # a, b, c: d is beyond the page
    items = {s.campaign.id: s for s in page.items}
    assert set(items) == {a, b, c}
    va = items[a]
    assert va.validation == store.get_campaign(newer)
    assert list(va.validation_trials) == store.list_trials(newer)
    assert list(va.validation_executions) == store.list_campaign_executions(newer)
    assert va.validation_trials[0].executions_recorded == 1
    assert items[b].validation is None and items[c].validation is None
    # Newest per (system, context, objective), for the page's systems and contexts only.
    assert page.newest == {("sim", "DN", "ape"): a, ("sim", "DN", "sse"): b,
                           ("sim", "DNR", "ape"): c}
    plain = store.campaign_page(3)
    assert plain.newest == {} and all(s.validation is None for s in plain.items)


def test_statements_do_not_grow_with_the_campaigns(
    store: SqlStore, campaign: Callable[..., int]
) -> None:
    """The overview's page costs as many statements at 6 campaigns as at 36 (not a timing)."""

    def add(n: int) -> None:
        for k in range(n):
            cid = campaign(name=f"c{k}", objective=("ape", "sse", "sol")[k % 3])
            _run(store, cid, [[0.1 + 0.01 * k, 0.2]])
            if k % 2 == 0:
                _validate(store, cid, 2, [0.3, 0.4])

    def cost(after_newest: bool) -> int:
        with sql_statements(store) as seen:
            page = store.campaign_page(5, newest_first=after_newest, overview=True)
        assert len(page.items) == 5 and any(s.validation for s in page.items)
        return len(seen)

    add(6)
    small = (cost(False), cost(True))
    add(30)
    large = (cost(False), cost(True))
    assert small == large
    assert max(large) <= 12


def test_an_upgraded_first_release_database_gets_the_list_index(db_url: str) -> None:
    from sqlalchemy import create_engine, inspect

    from tests.service.storage.schema_v0 import write_v0_database

    write_v0_database(db_url)
    store = SqlStore(db_url)
    try:
        engine = create_engine(db_url)
        try:
            names = {ix["name"] for ix in inspect(engine).get_indexes("campaigns")}
        finally:
            engine.dispose()
        assert "ix_campaigns_kind_target" in names
        page = store.campaign_page(10, newest_first=True, overview=True)
        (item,) = page.items
        assert item.campaign.name == "old" and item.best == store.best_trial(item.campaign.id)
        assert page.newest == {("sim", "DNRC", item.campaign.objective): item.campaign.id}
    finally:
        store.close()
    SqlStore(db_url).close()  # a second opening finds the index there and changes nothing


def test_trials_page_by_seq_after_a_key(store: SqlStore, campaign: Callable[..., int]) -> None:
    cid = campaign()
    store.add_trials(cid, [([0.1 * k] * 6, {}) for k in range(5)])
    assert [t.seq for t in store.list_trials(cid, after_seq=2, limit=2)] == [3, 4]
    assert [t.seq for t in store.list_trials(cid, after_seq=5)] == []
    assert [t.seq for t in store.list_trials(cid, after_seq=0)] == [1, 2, 3, 4, 5]
