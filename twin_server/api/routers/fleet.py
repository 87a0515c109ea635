"""``/fleet``: the replicas sharing the database and which one owns each machine."""

from __future__ import annotations

from fastapi import APIRouter

from twin_server.api.deps import FleetDep
from twin_server.api.schemas.fleet import FleetBody

router = APIRouter(tags=["fleet"])


@router.get(
    "/fleet",
    summary="Every replica and every machine with its owner, state and link health",
    description=(
        "Fleet mode: read from the database (the leases, the replicas' heartbeats and the "
        "status each owner writes), so every replica answers the same; no controller I/O. "
        "Single mode: this server is the one replica and owns every machine. Ages and lease "
        "times in ms; a dashboard polls this every 100 ms (`#/fleet`)."
    ),
)
def get_fleet(fleet: FleetDep) -> FleetBody:
    return FleetBody.model_validate(fleet.view(), from_attributes=True)
