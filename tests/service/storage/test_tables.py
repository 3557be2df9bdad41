"""The database plumbing of ``service.storage.tables``: which URLs are in-memory SQLite."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from service.settings import Settings
from service.storage import NewCampaign, SqlStore
from service.storage.tables import is_memory_sqlite

MEMORY = ("sqlite://", "sqlite:///:memory:", "sqlite:///file::memory:?uri=true",
          "sqlite:///file:x?mode=memory&uri=true")


@pytest.mark.parametrize("url", MEMORY)
def test_every_spelling_of_an_in_memory_database_is_one(
    url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    make_campaign: Callable[..., NewCampaign],
) -> None:
    monkeypatch.chdir(tmp_path)  # where a file named like the URL would appear
    assert is_memory_sqlite(url)
    # The store and the settings agree: one connection (the database lives on it), the engine
    # on a thread (it lives in one process).
    store = SqlStore(url)
    try:
        assert store.db.is_memory
        c = store.create_campaign(make_campaign())
        assert store.get_campaign(c.id).name == c.name  # another session, the same database
    finally:
        store.close()
    assert not Settings(database_url=url, engine_process=True).uses_engine_process()
    assert not list(tmp_path.iterdir())  # no file, no lock file


@pytest.mark.parametrize("url", ["sqlite:///a.db", "sqlite:////tmp/memory.db",
                                 "sqlite:///file:memory.db?uri=true",
                                 "postgresql+psycopg://u@127.0.0.1/test"])
def test_files_and_servers_are_not_in_memory(url: str) -> None:
    assert not is_memory_sqlite(url)
