"""Response body of ``GET /fleet``: the replicas and who owns each machine (docs/fleet.md).

Built from the fleet service's view (frozen dataclasses with the same field names) with
``model_validate(view, from_attributes=True)``; ages and lease times in ms, rounded here.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, PlainSerializer

Ms = Annotated[float, PlainSerializer(lambda v: round(v, 1), return_type=float)]
"""A duration in ms, shown to 0.1 ms (the database clock's ages are finer than that means)."""


class FleetReplica(BaseModel):
    """One twin-server replica sharing the database."""

    model_config = ConfigDict(from_attributes=True, frozen=True)

    id: str = Field(description="replica id (setting TWIN_REPLICA_ID)")
    alive: bool = Field(description="its heartbeat is younger than the lease TTL")
    heartbeat_age_ms: Ms = Field(description="age of its last heartbeat (database clock), ms")
    workers: int = Field(description="CPU work items it runs at once (setting TWIN_WORKERS)")
    workers_busy: int = Field(description="work items it is running")
    machines_owned: int = Field(description="machines whose valid lease it holds")


class FleetMachine(BaseModel):
    """One configured machine: its owner (lease) and the status its owner last polled."""

    model_config = ConfigDict(from_attributes=True, frozen=True)

    machine_id: str
    owner_replica: str | None = Field(description="replica holding a valid lease, null if none")
    lease_expires_in_ms: Ms | None = Field(description="time left on the lease, ms")
    state: str | None = Field(description="the controller's state (eState), null before data")
    link_ok: bool = Field(description="the owner reached the controller at its last poll")
    status_age_ms: Ms | None = Field(description="age of the latest status, ms")
    job_id: str | None = Field(description="the machine's active job")


class FleetBody(BaseModel):
    """Every replica and every machine; in single mode this server is the one replica and owns
    every machine. Fleet mode answers from the database, so every replica shows the same."""

    model_config = ConfigDict(from_attributes=True, frozen=True)

    mode: Literal["fleet", "single"]
    replica_id: str = Field(description="the replica that answered")
    replicas: list[FleetReplica]
    machines: list[FleetMachine]
