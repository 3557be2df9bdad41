"""Who an agent is: per-agent credentials checked on every Zenoh request (PROTOCOL.md §4.8).

The admin issues a credential for an agent name through the REST API (with the admin token);
the agent sends its token in the optional ``credential`` field of every ``job_request`` and
``execution_result``. :meth:`AgentIdentity.check` decides, before anything is leased or stored:

* a request that carries a credential must carry an active one issued for the name it claims
  (unknown, revoked, another name's, empty, oversized or non-ASCII: refused);
* a request without one is refused when the server requires credentials
  (``APETUNE_REQUIRE_AGENT_CREDENTIALS``) or when its name has an active credential (issuing
  one protects the name); otherwise it is served as before credentials existed (protocol v1).

Refusals raise :class:`Unauthorized` (the wire's non-retryable ``unauthorized``). Lookups are
cached for :data:`CACHE_SECONDS`: a revocation through this server takes effect at once, on
another server sharing the database within that time.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

from service.storage.credentials import MAX_TOKEN_CHARS, CredentialRow, token_digest

if TYPE_CHECKING:
    from service.settings import Settings
    from service.storage.credentials import CredentialStore

log = logging.getLogger("apetune.identity")

#: Seconds a looked-up credential (or a name's protection) is trusted without a database read.
CACHE_SECONDS = 5.0
#: Cache entries kept at most (garbage tokens must not grow memory without bound).
CACHE_ENTRIES = 4096


class Unauthorized(Exception):
    """A request whose credential does not prove its agent name; the message never quotes it."""


class AgentIdentity:
    """The credential check of one server (module docstring)."""

    def __init__(self, credentials: CredentialStore, settings: Settings) -> None:
        self.credentials = credentials
        self.required = bool(settings.require_agent_credentials)
        self._tokens: dict[str, tuple[CredentialRow | None, float]] = {}
        self._protected: dict[str, tuple[bool, float]] = {}
        self._lock = threading.Lock()

    # -- the check (any thread) -------------------------------------------------------------

    def check(self, agent: str, credential: str | None) -> None:
        """Return if ``credential`` lets a request claim ``agent``, else raise Unauthorized."""
        if credential is None:
            if self.required:
                raise Unauthorized(f"agent {agent!r}: this server requires a credential "
                                   "(send the token the admin issued for this name)")
            if self._is_protected(agent):
                raise Unauthorized(f"agent {agent!r} has a credential; send it")
            return
        if not 0 < len(credential) <= MAX_TOKEN_CHARS or not credential.isascii():
            raise Unauthorized(f"agent {agent!r}: the credential is not one this server issued")
        row = self._lookup(credential)
        if row is None:
            raise Unauthorized(f"agent {agent!r}: the credential is not one this server issued")
        if not row.active:
            raise Unauthorized(f"agent {agent!r}: credential {row.id} was revoked")
        if row.agent != agent:
            raise Unauthorized(f"credential {row.id} was issued for another agent name, "
                               f"not {agent!r}")

    def _lookup(self, token: str) -> CredentialRow | None:
        digest = token_digest(token)
        now = time.monotonic()
        with self._lock:
            hit = self._tokens.get(digest)
        if hit is not None and now - hit[1] < CACHE_SECONDS:
            return hit[0]
        row = self.credentials.find(token)
        self._remember(self._tokens, digest, (row, now))
        return row

    def _is_protected(self, agent: str) -> bool:
        now = time.monotonic()
        with self._lock:
            hit = self._protected.get(agent)
        if hit is not None and now - hit[1] < CACHE_SECONDS:
            return hit[0]
        protected = self.credentials.has_active(agent)
        self._remember(self._protected, agent, (protected, now))
        return protected

    def _remember(self, cache: dict, key: str, value: tuple) -> None:
        with self._lock:
            if len(cache) >= CACHE_ENTRIES:
                cache.clear()
            cache[key] = value

    def _forget(self) -> None:
        with self._lock:
            self._tokens.clear()
            self._protected.clear()

    # -- administration (REST) --------------------------------------------------------------

    def issue(self, agent: str) -> tuple[CredentialRow, str]:
        """A new credential for ``agent``: its row and the token (shown once, never stored)."""
        row, token = self.credentials.issue(agent)
        self._forget()  # the name is protected from now on
        log.info("credential %s issued for agent %s", row.id, agent)
        return row, token

    def list(self, agent: str | None = None) -> list[CredentialRow]:
        return self.credentials.list(agent)

    def revoke(self, agent: str, credential_id: str) -> CredentialRow:
        """Revoke ``agent``'s credential ``credential_id`` (NotFound otherwise); at once here."""
        row = self.credentials.revoke(credential_id, agent=agent)
        self._forget()
        log.info("credential %s of agent %s revoked", row.id, agent)
        return row
