"""Storage of the service, split by concept (in the manner of Optuna's ``storages``).

* :mod:`service.storage.records` — the records every store returns and takes, states, errors;
* :mod:`service.storage.base` — :class:`Store`, the small abstract contract;
* :mod:`service.storage.sql` — :class:`SqlStore`, its SQLAlchemy implementation;
* :mod:`service.storage.tables` — the tables and the database connections;
* :mod:`service.storage.schema` — creating the schema and upgrading older databases.

One shared test suite (``tests/service/storage/``) runs against every implementation on
SQLite and PostgreSQL.
"""

from service.storage.base import Store
from service.storage.records import (
    ACTIVE_STATUSES,
    CAMPAIGN_KINDS,
    CAMPAIGN_STATUSES,
    CONFLICT_POLICIES,
    DEFAULT_CONFLICT_POLICY,
    DEFAULT_FAILURE_RETRIES,
    FIXED_STRATEGY,
    MAX_FAILURE_RETRIES,
    TERMINAL_STATUSES,
    TRIAL_STATES,
    TUNING,
    VALIDATION,
    WILDCARD,
    AgentRow,
    CampaignRow,
    Conflict,
    ConflictRow,
    ExecutionRow,
    FailureRow,
    InvalidReport,
    Lease,
    NewCampaign,
    NotFound,
    RecordResult,
    StoreError,
    TrialCounts,
    TrialHistory,
    TrialRow,
    UnknownJob,
)
from service.storage.sql import SqlStore, trial_means

__all__ = [
    "ACTIVE_STATUSES",
    "CAMPAIGN_KINDS",
    "CAMPAIGN_STATUSES",
    "CONFLICT_POLICIES",
    "DEFAULT_CONFLICT_POLICY",
    "DEFAULT_FAILURE_RETRIES",
    "FIXED_STRATEGY",
    "MAX_FAILURE_RETRIES",
    "TERMINAL_STATUSES",
    "TRIAL_STATES",
    "TUNING",
    "VALIDATION",
    "WILDCARD",
    "AgentRow",
    "CampaignRow",
    "Conflict",
    "ConflictRow",
    "ExecutionRow",
    "FailureRow",
    "InvalidReport",
    "Lease",
    "NewCampaign",
    "NotFound",
    "RecordResult",
    "SqlStore",
    "Store",
    "StoreError",
    "TrialCounts",
    "TrialHistory",
    "TrialRow",
    "UnknownJob",
    "trial_means",
]
