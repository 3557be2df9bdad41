"""REST routes of agent identity: credentials per agent name, and how leases ended.

``install_agent_routes(app, engine, ...)`` adds (``service.api.create_app`` calls it):

* ``POST /api/agents/{name}/credentials`` (admin token): issue a credential for agent ``name``;
  201 with its ``token``, shown this once (only its SHA-256 is stored). 403 when the server
  has no admin token (``APETUNE_API_TOKEN``): credentials minted by anyone would prove nothing.
* ``GET /api/agents/{name}/credentials``: its credentials, revoked ones too, never a secret.
* ``DELETE /api/agents/{name}/credentials/{id}`` (admin token): revoke (idempotent); 404 for
  an id that is not this agent's. A revoked token is refused at once by this server.
* ``GET /api/campaigns/{id}/lease-endings``: per trial, leases that ended without their work
  done (``expired``, ``released`` when a token went, ``superseded`` by a new pull), and totals;
* ``GET /agents``: the agents page (online from liveliness, last pull apart, credentials
  counted, never shown), server-rendered from the same records as ``/api/agents``.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime
from typing import Annotated, Any

from fastapi import FastAPI, HTTPException, Path, status
from fastapi.responses import HTMLResponse
from pydantic import BaseModel

from robot_agent.contract.messages import AGENT_NAME_PATTERN
from service import report
from service.engine import Engine
from service.storage.credentials import ID_HEX, CredentialRow
from service.storage.sql import LEASE_LOSSES

AgentName = Annotated[str, Path(pattern=AGENT_NAME_PATTERN, description="agent name")]
CredentialId = Annotated[str, Path(pattern=f"^[0-9a-f]{{{ID_HEX}}}$",
                                   description="credential id")]
MAX_ID = 2**31 - 1


class CredentialOut(BaseModel):
    """A credential without its secret."""

    id: str
    agent: str
    created_at: datetime
    revoked_at: datetime | None
    active: bool


class IssuedCredentialOut(CredentialOut):
    """A new credential with its token: give it to the agent (``--credential-file``); it is
    not shown again."""

    token: str


class LeaseEndingsOut(BaseModel):
    """Leases that ended without their work done, per trial id and in total."""

    campaign_id: int
    total: dict[str, int]
    trials: dict[int, dict[str, int]]


def _out(row: CredentialRow) -> CredentialOut:
    return CredentialOut(id=row.id, agent=row.agent, created_at=row.created_at,
                         revoked_at=row.revoked_at, active=row.active)


def install_agent_routes(
    app: FastAPI, eng: Engine, *, mutating: list[Any], reading: list[Any],
    errors: Callable[..., dict[int | str, dict[str, Any]]],
) -> None:
    """Add the routes above; ``mutating``/``reading`` are the app's dependencies, ``errors``
    its OpenAPI error-response builder."""
    read_errors = errors(400, 401, 500)
    write_errors = errors(400, 401, 403, 413, 415, 500)
    has_admin = eng.settings.api_token is not None

    def need_admin() -> None:
        if not has_admin:
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                "agent credentials are managed with the admin token; start the "
                                "server with APETUNE_API_TOKEN set")

    @app.post("/api/agents/{name}/credentials", status_code=status.HTTP_201_CREATED,
              dependencies=mutating, response_model=IssuedCredentialOut, tags=["agents"],
              responses=write_errors)
    def issue_credential(name: AgentName) -> IssuedCredentialOut:
        """Issue a credential for agent ``name`` (it need not have connected yet). The token
        is in this response only; from now on requests under this name must carry a valid
        one."""
        need_admin()
        row, token = eng.identity.issue(name)
        return IssuedCredentialOut(**_out(row).model_dump(), token=token)

    @app.get("/api/agents/{name}/credentials", dependencies=reading,
             response_model=list[CredentialOut], tags=["agents"], responses=read_errors)
    def list_credentials(name: AgentName) -> list[CredentialOut]:
        """The agent's credentials (revoked ones too), oldest first, without secrets."""
        return [_out(r) for r in eng.identity.list(name)]

    @app.delete("/api/agents/{name}/credentials/{credential_id}", dependencies=mutating,
                response_model=CredentialOut, tags=["agents"],
                responses={**write_errors, **errors(404)})
    def revoke_credential(name: AgentName, credential_id: CredentialId) -> CredentialOut:
        """Revoke one of the agent's credentials (idempotent); requests carrying it are
        refused from now on."""
        need_admin()
        return _out(eng.identity.revoke(name, credential_id))

    @app.get("/agents", response_class=HTMLResponse, include_in_schema=False,
             dependencies=reading)
    def agents_page() -> HTMLResponse:
        active: dict[str, int] = {}
        for c in eng.identity.list():
            active[c.agent] = active.get(c.agent, 0) + int(c.active)
        rows = [{
            "name": a.name, "online": a.online,
            "last_seen": a.last_seen.strftime("%Y-%m-%d %H:%M:%S"),
            "first_seen": a.first_seen.strftime("%Y-%m-%d %H:%M:%S"),
            "systems": "; ".join(f"{s}: {', '.join(a.capabilities.contexts.get(s, []))}"
                                 for s in a.capabilities.systems),
            "has_ground_truth": a.has_ground_truth, "max_leases": a.capabilities.max_leases,
            "credentials": f"{active[a.name]} active" if active.get(a.name) else "none",
        } for a in eng.list_agents()]
        html = report.render("agents.html", {"flags": {}, "display": {}}, status="Agents",
                             agents=rows)
        return HTMLResponse(html, headers={"Cache-Control": "no-store"})

    @app.get("/api/campaigns/{campaign_id}/lease-endings", dependencies=reading,
             response_model=LeaseEndingsOut, tags=["campaigns"],
             responses={**read_errors, **errors(404)})
    def lease_endings(
        campaign_id: Annotated[int, Path(ge=1, le=MAX_ID, description="campaign id")],
    ) -> LeaseEndingsOut:
        """How often each trial's lease ended undone: ``expired`` (its agent went quiet),
        ``released`` (its liveliness token went), ``superseded`` (it pulled again). Each one
        re-queued the trial's missing executions and is logged by the server."""
        per_trial = eng.lease_endings(campaign_id)
        total = {k: sum(t.get(k, 0) for t in per_trial.values()) for k in LEASE_LOSSES}
        return LeaseEndingsOut(campaign_id=campaign_id, total=total, trials=per_trial)
