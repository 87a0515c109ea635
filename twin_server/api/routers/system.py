"""``/health``: whether the server can work (database answers), for healthchecks and monitors."""

from __future__ import annotations

from fastapi import APIRouter

from twin_server.api.deps import HealthDep
from twin_server.api.schemas import HealthBody

router = APIRouter(tags=["system"])


@router.get("/health", summary="Liveness and readiness: the database answers")
def health(service: HealthDep) -> HealthBody:
    h = service.check()
    return HealthBody(status="ok", version=h.version, machines=h.machines, links_up=h.links_up)
