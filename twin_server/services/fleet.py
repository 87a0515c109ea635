"""The fleet view: every replica and every machine with its owner, state and link health.

In fleet mode it is read from the database (two queries, no controller I/O), so every replica
answers the same; a single server is the one replica and owns every machine.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from twin_server.repositories.leases import (
    LeaseRepository,
    MachineView,
    ReplicaRepository,
    ReplicaView,
)
from twin_server.services.machines import MachineRegistry


@dataclass(frozen=True, slots=True)
class FleetView:
    """``GET /fleet``: the answering replica, every replica, every machine (configured order)."""

    mode: Literal["fleet", "single"]
    replica_id: str
    replicas: tuple[ReplicaView, ...]
    machines: tuple[MachineView, ...]


class FleetService:
    """Builds :class:`FleetView`; ``leases`` and ``replicas`` None on a single server."""

    def __init__(
        self,
        registry: MachineRegistry,
        replica_id: str,
        workers: int,
        *,
        ttl_s: float,
        leases: LeaseRepository | None = None,
        replicas: ReplicaRepository | None = None,
        busy: Callable[[], int] = lambda: 0,
    ) -> None:
        self._registry = registry
        self._replica_id = replica_id
        self._workers = workers
        self._ttl_s = ttl_s
        self._leases = leases
        self._replicas = replicas
        self._busy = busy

    def view(self) -> FleetView:
        ids = self._registry.ids()
        if self._leases is None or self._replicas is None:
            return self._single(ids)
        return FleetView(
            mode="fleet",
            replica_id=self._replica_id,
            replicas=tuple(self._replicas.view(self._ttl_s)),
            machines=tuple(self._leases.machines(ids)),
        )

    def _single(self, ids: list[str]) -> FleetView:
        machines = []
        for machine_id in ids:
            status = self._registry.status(machine_id)
            age_s = status["link"]["age_s"]
            machines.append(
                MachineView(
                    machine_id=machine_id,
                    owner_replica=self._replica_id,
                    lease_expires_in_ms=None,
                    state=None if status["status"] is None else status["status"]["state"],
                    link_ok=bool(status["link"]["ok"]),
                    status_age_ms=None if age_s is None else age_s * 1000.0,
                    job_id=status["job_id"],
                )
            )
        me = ReplicaView(
            id=self._replica_id, alive=True, heartbeat_age_ms=0.0, workers=self._workers,
            workers_busy=self._busy(), machines_owned=len(ids),
        )  # fmt: skip
        return FleetView("single", self._replica_id, (me,), tuple(machines))
