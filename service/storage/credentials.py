"""Agent credentials as stored: the ``agent_credentials`` table (``service.identity`` decides
what they mean; this module only keeps them).

A credential is issued for one agent name. Its token is ``<id>.<secret>``: ``id`` is public
(listed, used to revoke), ``secret`` 256 random bits. Only the SHA-256 of the whole token is
stored; a random 256-bit secret cannot be guessed from its hash, so a slow password hash would
buy nothing and cost every request. Revoking keeps the row (``revoked_at``) so that the list
shows what existed.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import func, select

from service.storage.records import NotFound
from service.storage.tables import AgentCredentialModel, Database, utcnow

#: Characters of a token's public id (hex) and bytes of its secret.
ID_HEX = 16
SECRET_BYTES = 32
#: Longest token this scheme issues (``id`` + "." + url-safe base64 of the secret).
MAX_TOKEN_CHARS = ID_HEX + 1 + 43


@dataclass(frozen=True)
class CredentialRow:
    """A credential without its secret: ``revoked_at`` None while valid."""

    id: str
    agent: str
    created_at: datetime
    revoked_at: datetime | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


def token_digest(token: str) -> str:
    """The stored form of a token: SHA-256 hex of its UTF-8 bytes."""
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def _row(m: AgentCredentialModel) -> CredentialRow:
    return CredentialRow(id=m.id, agent=m.agent, created_at=m.created_at, revoked_at=m.revoked_at)


class CredentialStore:
    """The credentials of one database (``SqlStore.credentials``)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def issue(self, agent: str, *, now: datetime | None = None) -> tuple[CredentialRow, str]:
        """A new credential for ``agent``: its row and the token, which is never stored."""
        now = now or utcnow()
        cid = secrets.token_hex(ID_HEX // 2)
        token = f"{cid}.{secrets.token_urlsafe(SECRET_BYTES)}"
        with self.db.write() as s:
            m = AgentCredentialModel(id=cid, agent=agent, secret_sha256=token_digest(token),
                                     created_at=now, revoked_at=None)
            s.add(m)
            s.flush()
            return _row(m), token

    def list(self, agent: str | None = None) -> list[CredentialRow]:
        """Credentials (revoked ones too), by agent then issue time."""
        q = select(AgentCredentialModel).order_by(
            AgentCredentialModel.agent, AgentCredentialModel.created_at, AgentCredentialModel.id)
        if agent is not None:
            q = q.where(AgentCredentialModel.agent == agent)
        with self.db.read() as s:
            return [_row(m) for m in s.scalars(q)]

    def revoke(self, credential_id: str, *, agent: str | None = None,
               now: datetime | None = None) -> CredentialRow:
        """Revoke (idempotent: a revoked one keeps its first ``revoked_at``); NotFound for an
        unknown id, or one of another agent when ``agent`` is given."""
        now = now or utcnow()
        with self.db.write() as s:
            m = s.get(AgentCredentialModel, credential_id, with_for_update=True)
            if m is None or (agent is not None and m.agent != agent):
                raise NotFound(f"credential {credential_id[:40]!r} not found"
                               + (f" for agent {agent!r}" if agent is not None else ""))
            if m.revoked_at is None:
                m.revoked_at = now
            s.flush()
            return _row(m)

    def has_active(self, agent: str) -> bool:
        """Whether ``agent`` has a credential that is not revoked."""
        with self.db.read() as s:
            return bool(s.scalar(
                select(func.count()).select_from(AgentCredentialModel)
                .where(AgentCredentialModel.agent == agent,
                       AgentCredentialModel.revoked_at.is_(None))))

    def find(self, token: str) -> CredentialRow | None:
        """The credential whose token this is (revoked or not), or None."""
        digest = token_digest(token)
        with self.db.read() as s:
            m = s.scalar(select(AgentCredentialModel)
                         .where(AgentCredentialModel.secret_sha256 == digest))
            return None if m is None else _row(m)
