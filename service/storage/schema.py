"""Creating the schema, and upgrading a database written by an older release in place.

``create_schema(db)`` creates missing tables and indexes (``create_all`` leaves existing tables
alone), then applies every upgrade step whose mark is missing. Each step is idempotent and
loses nothing:

1. ``campaigns.kind`` and ``campaigns.parent_id`` (validations);
2. metrics as JSON maps (``executions.metrics``, ``trials.metrics``): the columns ``sse, ape,
   sol, aol, n_obs`` of the first release are copied into the map, row by row in one UPDATE,
   then dropped, so a new metric never needs a schema change again;
3. PostgreSQL: ``campaigns.system`` widened to 32 characters (declared systems' names);
4. ``campaigns.options`` (baseline, warm start, executions policy; NULL reads as none),
   ``campaigns.stop_reason``, ``trials.executions_target`` and ``trials.racing`` (adaptive
   executions), ``trials.proposal_ei`` (the stop rule's evidence);
5. failed executions: ``trials.failed`` (a trial dropped by the failure rule),
   ``leases.failed`` (indices that failed under a job); the table
   ``execution_failures`` itself is new, so ``create_all`` makes it on an old database.
6. the ``execution_conflicts`` table (conflicting second results), a table of its own so that
   no existing table changes: ``create_all`` makes it, the step only checks it is there.
7. ``agents.presence_at`` (liveliness confirmations, ``service.identity``); the
   ``agent_credentials`` table is new, so ``create_all`` makes it.
8. the index ``ix_campaigns_kind_target`` (the paged campaign list, ``Store.campaign_page``).

Two servers starting on one PostgreSQL database serialise the upgrade on an advisory lock;
SQLite writers of one process share the file's lock, and each step's ``ALTER`` is checked
against the columns present right before it.
"""

from __future__ import annotations

from sqlalchemy import inspect, text
from sqlalchemy.engine import Connection

from service.storage.tables import Base, ConflictModel, Database

#: The per-metric columns of the first release (schema 0), in that order.
LEGACY_METRIC_COLUMNS: tuple[str, ...] = ("sse", "ape", "sol", "aol", "n_obs")
_ADVISORY_LOCK = 0x41504554  # "APET"


def _columns(conn: Connection, table: str) -> set[str]:
    return {c["name"] for c in inspect(conn).get_columns(table)}


def _add_validation_columns(conn: Connection, sqlite: bool) -> None:
    have = _columns(conn, "campaigns")
    if "kind" not in have:
        conn.exec_driver_sql(
            "ALTER TABLE campaigns ADD COLUMN kind VARCHAR(16) NOT NULL DEFAULT 'tuning'")
    if "parent_id" not in have:
        conn.exec_driver_sql("ALTER TABLE campaigns ADD COLUMN parent_id INTEGER "
                             "REFERENCES campaigns(id) ON DELETE CASCADE")
    conn.exec_driver_sql(
        "CREATE INDEX IF NOT EXISTS ix_campaigns_parent_id ON campaigns (parent_id)")


def _metrics_as_json(conn: Connection, sqlite: bool) -> None:
    build = "json_object" if sqlite else "json_build_object"
    for table in ("executions", "trials"):
        have = _columns(conn, table)
        legacy = [c for c in LEGACY_METRIC_COLUMNS if c in have]
        if "metrics" not in have:
            conn.exec_driver_sql(f"ALTER TABLE {table} ADD COLUMN metrics JSON")
        if not legacy:
            continue
        pairs = ", ".join(f"'{c}', {c}" for c in legacy)
        # Trials that never completed have no means: their map stays NULL, as for new ones.
        where = " WHERE state = 'completed'" if table == "trials" else ""
        conn.exec_driver_sql(f"UPDATE {table} SET metrics = {build}({pairs}){where}")
        for c in legacy:
            conn.exec_driver_sql(f"ALTER TABLE {table} DROP COLUMN {c}")


def _widen_system(conn: Connection, sqlite: bool) -> None:
    if sqlite:  # SQLite does not enforce VARCHAR lengths
        return
    column = next(c for c in inspect(conn).get_columns("campaigns") if c["name"] == "system")
    if (getattr(column["type"], "length", None) or 32) < 32:
        conn.exec_driver_sql("ALTER TABLE campaigns ALTER COLUMN system TYPE VARCHAR(32)")


def _add_campaign_options(conn: Connection, sqlite: bool) -> None:
    if "options" not in _columns(conn, "campaigns"):
        conn.exec_driver_sql("ALTER TABLE campaigns ADD COLUMN options JSON")
    if "stop_reason" not in _columns(conn, "campaigns"):
        conn.exec_driver_sql("ALTER TABLE campaigns ADD COLUMN stop_reason TEXT")
    have = _columns(conn, "trials")
    if "proposal_ei" not in have:
        conn.exec_driver_sql("ALTER TABLE trials ADD COLUMN proposal_ei "
                             + ("REAL" if sqlite else "DOUBLE PRECISION"))
    if "executions_target" not in have:
        conn.exec_driver_sql("ALTER TABLE trials ADD COLUMN executions_target INTEGER")
    if "racing" not in have:
        conn.exec_driver_sql("ALTER TABLE trials ADD COLUMN racing BOOLEAN NOT NULL DEFAULT "
                             + ("0" if sqlite else "false"))


def _add_failures(conn: Connection, sqlite: bool) -> None:
    if "failed" not in _columns(conn, "trials"):
        conn.exec_driver_sql("ALTER TABLE trials ADD COLUMN failed BOOLEAN NOT NULL DEFAULT "
                             + ("0" if sqlite else "false"))
    if "failed" not in _columns(conn, "leases"):
        conn.exec_driver_sql("ALTER TABLE leases ADD COLUMN failed JSON")


def _add_conflicts_table(conn: Connection, sqlite: bool) -> None:
    # create_all made it already; checkfirst keeps the step idempotent on its own.
    ConflictModel.__table__.create(conn, checkfirst=True)  # type: ignore[attr-defined]


def _add_agent_presence(conn: Connection, sqlite: bool) -> None:
    # Old rows have no liveliness evidence: NULL reads as offline until a token is seen.
    if "presence_at" not in _columns(conn, "agents"):
        conn.exec_driver_sql("ALTER TABLE agents ADD COLUMN presence_at "
                             + ("DATETIME" if sqlite else "TIMESTAMP WITH TIME ZONE"))


def _add_campaign_list_index(conn: Connection, sqlite: bool) -> None:
    conn.exec_driver_sql("CREATE INDEX IF NOT EXISTS ix_campaigns_kind_target "
                         "ON campaigns (kind, system, context, objective, id)")


STEPS = (_add_validation_columns, _metrics_as_json, _widen_system, _add_campaign_options,
         _add_failures, _add_conflicts_table, _add_agent_presence, _add_campaign_list_index)


def create_schema(db: Database) -> None:
    """Create missing tables, then bring an older database up to date (module docstring)."""
    with db.lock, db.engine.begin() as conn:
        if not db.is_sqlite:
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _ADVISORY_LOCK})
        existing = set(inspect(conn).get_table_names())
        Base.metadata.create_all(conn)
        if "campaigns" not in existing:
            return  # a new database: create_all made the current schema
        for step in STEPS:
            step(conn, db.is_sqlite)
