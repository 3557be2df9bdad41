"""The service's configuration: one typed object, read from ``APETUNE_*`` environment variables.

Every knob of the server (database, HTTP, Zenoh, leases, limits) lives here so that the API,
the engine, the Zenoh layer and the CLI agree on one source. Values come from, in order of
precedence: keyword arguments, environment variables (``APETUNE_DATABASE_URL``, ...), an
optional ``.env`` file named by ``APETUNE_ENV_FILE``, and the defaults below.

List values (``zenoh_listen``, ``zenoh_connect``) accept JSON (``'["tcp/0.0.0.0:7447"]'``) or a
comma-separated string (``tcp/a:7447,tcp/b:7447``); an empty string means an empty list.
"""

from __future__ import annotations

import json
import os
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

EndpointList = Annotated[list[str], NoDecode]
"""A list of Zenoh endpoints; ``NoDecode`` lets our validator accept comma-separated env values."""


class Settings(BaseSettings):
    """APE Tuner server settings (env prefix ``APETUNE_``)."""

    model_config = SettingsConfigDict(
        env_prefix="APETUNE_",
        env_file=os.environ.get("APETUNE_ENV_FILE"),
        extra="ignore",
        validate_default=True,
    )

    # -- storage ---------------------------------------------------------------------------
    database_url: str = Field(
        default="sqlite:///./data/apetune.db",
        description="SQLAlchemy URL: sqlite:///path.db or postgresql+psycopg://user@host/db",
    )
    sqlite_busy_timeout_ms: int = Field(
        default=30_000, ge=0, description="SQLite busy_timeout for writers of other processes"
    )

    # -- HTTP ------------------------------------------------------------------------------
    # SecretStr keeps the token out of reprs, logs and validation errors that print settings.
    api_token: SecretStr | None = Field(
        default=None,
        description="When set, mutating REST calls need 'Authorization: Bearer <token>'",
    )
    api_protect_reads: bool = Field(
        default=False,
        description="With api_token set, GET requests need the token too (pages and the API; "
        "/api/health and /static stay open)",
    )
    allowed_hosts: EndpointList = Field(
        default_factory=lambda: ["127.0.0.1", "localhost", "::1"],
        description="Host header values (without port) served when no api_token is set, "
        "against DNS rebinding; http_host is added when it is a specific address; '*' = any",
    )
    max_body_bytes: int = Field(
        default=1 << 20, ge=1024, description="larger request bodies are refused with 413"
    )
    http_host: str = "127.0.0.1"
    http_port: int = Field(default=8000, ge=1, le=65535)

    # -- Zenoh (used by the Zenoh layer; the engine does not read these) ---------------------
    zenoh_mode: Literal["router", "peer", "client"] = "router"
    zenoh_listen: EndpointList = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_connect: EndpointList = Field(default_factory=list)
    zenoh_config_file: Path | None = Field(
        default=None, description="JSON5 Zenoh config merged first (auth, TLS, ...)"
    )
    zenoh_key_prefix: str = Field(default="apetune", min_length=1)

    # -- leases and agents -------------------------------------------------------------------
    lease_seconds: float = Field(
        default=30.0, gt=0, description="a job not reported within this is handed out again"
    )
    require_agent_credentials: bool = Field(
        default=False,
        description="refuse Zenoh requests without a valid per-agent credential (issued with "
        "POST /api/agents/{name}/credentials); off: only names that have one need it",
    )
    agent_max_leases: int = Field(
        default=8, ge=1, le=64,
        description="most leases one agent holds at once, whatever its max_leases capability",
    )
    agent_backoff_min_seconds: float = Field(default=0.5, gt=0)
    agent_backoff_max_seconds: float = Field(default=30.0, gt=0)

    # -- engine ----------------------------------------------------------------------------
    engine_tick_seconds: float = Field(
        default=0.2, gt=0, le=60, description="period of the engine's background worker"
    )
    dispatch_workers: int | None = Field(
        default=None, ge=1, le=256,
        description="threads serving Zenoh pulls and reports (default 64): the requests that "
        "wait while one transaction commits are committed together in the next one",
    )
    dispatch_group_commit: int = Field(
        default=32, ge=1, le=256,
        description="pulls and reports committed in one transaction at most (1: each in its "
        "own); an agent is answered only after the commit of its request",
    )
    dispatch_group_batches: int | None = Field(
        default=None, ge=1, le=64,
        description="group commits in flight at once; default 1 on SQLite (one writer at a "
        "time) and 4 on PostgreSQL (a request waiting for a row lock holds up only its batch)",
    )
    engine_proposal_workers: int = Field(
        default=4, ge=1, le=64,
        description="threads computing campaigns' next trials (one campaign per thread at a "
        "time, so a slow GP fit delays no other campaign while threads are free)",
    )
    engine_proposal_processes: int | None = Field(
        default=None, ge=0, le=64,
        description="worker processes for gp-bo proposals, whose fits hold the GIL (0: on the "
        "proposal threads; default: one per CPU up to engine_proposal_workers, 0 on one CPU)",
    )
    engine_process: bool | None = Field(
        default=None,
        description="run `apetune server`'s engine worker (lease expiry, campaign completion, "
        "refills, proposals) in a process of its own beside the one serving agents and REST; "
        "default: on with two CPUs or more, off for an in-memory SQLite database",
    )

    # -- limits on campaign specs ------------------------------------------------------------
    max_budget: int = Field(default=1000, ge=1)
    max_executions_per_trial: int = Field(default=100, ge=1)
    max_parallel_trials: int = Field(default=32, ge=1)

    @field_validator("api_token", mode="after")
    @classmethod
    def _token_not_empty(cls, value: SecretStr | None) -> SecretStr | None:
        # An empty token would be a secret that an empty "Bearer " matches; unset it instead.
        if value is not None and not value.get_secret_value().strip():
            raise ValueError("APETUNE_API_TOKEN is set but empty; unset it or set a secret")
        return value

    @field_validator("zenoh_listen", "zenoh_connect", "allowed_hosts", mode="before")
    @classmethod
    def _split_endpoints(cls, value: Any) -> Any:
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return []
            if text.startswith("["):
                return json.loads(text)
            return [part.strip() for part in text.split(",") if part.strip()]
        return value

    @model_validator(mode="after")
    def _check_backoff(self) -> Settings:
        if self.agent_backoff_min_seconds > self.agent_backoff_max_seconds:
            raise ValueError(
                "agent_backoff_min_seconds must not exceed agent_backoff_max_seconds "
                f"({self.agent_backoff_min_seconds} > {self.agent_backoff_max_seconds})"
            )
        return self

    @model_validator(mode="after")
    def _credentials_need_an_admin(self) -> Settings:
        # Credentials are issued with the admin token; without one no agent could ever pull.
        if self.require_agent_credentials and self.api_token is None:
            raise ValueError("APETUNE_REQUIRE_AGENT_CREDENTIALS needs APETUNE_API_TOKEN: agent "
                             "credentials are issued with the admin token")
        return self

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    def proposal_processes(self) -> int:
        """``engine_proposal_processes``, its default resolved on this machine."""
        if self.engine_proposal_processes is not None:
            return self.engine_proposal_processes
        cpus = _cpus()
        return 0 if cpus < 2 else min(cpus, self.engine_proposal_workers)

    def uses_engine_process(self) -> bool:
        """``engine_process``, its default resolved on this machine. An in-memory SQLite
        database exists in one process only, so its engine always runs on a thread."""
        if self._in_memory_sqlite:
            return False
        return self.engine_process if self.engine_process is not None else _cpus() >= 2

    @property
    def _in_memory_sqlite(self) -> bool:
        from service.storage.tables import is_memory_sqlite  # SQLAlchemy only when asked

        return is_memory_sqlite(self.database_url)


def _cpus() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment.

    Tests and tools that need other values build ``Settings(...)`` directly; call
    ``get_settings.cache_clear()`` after changing the environment.
    """
    return Settings()
