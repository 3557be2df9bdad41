"""The agent's configuration: one typed object, read from ``APETUNE_*`` environment variables.

The same names as the server's settings where they mean the same thing, so one environment
configures a machine that runs both: ``APETUNE_ZENOH_KEY_PREFIX``,
``APETUNE_AGENT_BACKOFF_MIN_SECONDS``, ``APETUNE_AGENT_BACKOFF_MAX_SECONDS``. Command-line
options override them. ``APETUNE_AGENT_TOKEN`` is the agent's credential (``--credential-file``
overrides it); it is a secret, never printed.
"""

from __future__ import annotations

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from robot_agent.contract.messages import DEFAULT_KEY_PREFIX

#: Cap of an agent's backoff unless configured: an idle agent notices a new campaign within it.
DEFAULT_BACKOFF_MAX_SECONDS = 5.0


class AgentSettings(BaseSettings):
    """Agent settings (env prefix ``APETUNE_``); unknown variables are the server's, ignored."""

    model_config = SettingsConfigDict(env_prefix="APETUNE_", extra="ignore")

    zenoh_key_prefix: str = Field(default=DEFAULT_KEY_PREFIX, min_length=1)
    agent_backoff_min_seconds: float = Field(default=0.5, gt=0)
    #: an agent started by hand should pick up a new campaign within seconds
    agent_backoff_max_seconds: float = Field(default=DEFAULT_BACKOFF_MAX_SECONDS, gt=0)
    #: the credential the server's admin issued for this agent's name (PROTOCOL.md §4.8)
    agent_token: SecretStr | None = None

    @model_validator(mode="after")
    def _check_backoff(self) -> AgentSettings:
        if self.agent_backoff_min_seconds > self.agent_backoff_max_seconds:
            raise ValueError("agent_backoff_min_seconds must not exceed agent_backoff_max_seconds")
        return self
