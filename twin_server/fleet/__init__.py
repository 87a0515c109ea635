"""A fleet of twin-server replicas on one PostgreSQL database (docs/fleet-core.md).

:class:`Fleet` builds one replica's parts from its settings: the :class:`LeaseKeeper` (machine
ownership), the :class:`PgWorkDispatcher` (CPU work from the shared queue) and the
:class:`FleetSync` loop (job hand-over, cancel requests, status of the other replicas'
machines), and starts and stops them in the order that keeps every write fenced.
"""

from __future__ import annotations

from sqlalchemy import Engine

from twin_server.fleet.keeper import LeaseKeeper
from twin_server.fleet.queue import PgWorkDispatcher
from twin_server.fleet.sync import FleetSync
from twin_server.repositories.leases import LeaseRepository, ReplicaRepository
from twin_server.repositories.machines import MachineStatusRepository
from twin_server.repositories.work import WorkRepository
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry
from twin_server.settings import TwinSettings

__all__ = ["Fleet", "FleetSync", "LeaseKeeper", "PgWorkDispatcher"]


class Fleet:
    """One replica's fleet machinery; :meth:`bind` the job service before :meth:`start`."""

    def __init__(self, engine: Engine, settings: TwinSettings, registry: MachineRegistry) -> None:
        self.settings = settings
        self.leases = LeaseRepository(engine)
        self.replicas = ReplicaRepository(engine)
        self.statuses = MachineStatusRepository(engine)
        self.work = PgWorkDispatcher(
            WorkRepository(engine),
            settings.replica_id,
            settings.workers,
            max_attempts=settings.work_max_attempts,
        )
        self.keeper = LeaseKeeper(
            self.leases, self.replicas, self.statuses, registry,
            replica_id=settings.replica_id, ttl_s=settings.lease_ttl_s,
            renew_s=settings.lease_renew_s, workers=settings.workers,
            busy=lambda: self.work.busy, keepalive=self.work.keepalive,
        )  # fmt: skip
        self._registry = registry
        self._sync: FleetSync | None = None

    def bind(self, jobs: JobService) -> None:
        self.keeper.bind(jobs)
        self._sync = FleetSync(
            self.keeper, jobs, self._registry, self.statuses, self.settings.status_poll_s
        )

    def start(self) -> None:
        assert self._sync is not None, "bind the job service first"
        self.keeper.start()
        self._sync.start()
        self.work.start()

    def stop_intake(self) -> None:
        """Stop starting jobs and claiming work (first step of a stop; leases still held)."""
        if self._sync is not None:
            self._sync.stop()
        self.work.stop()

    def stop(self) -> None:
        """Release the leases and leave (after the job service has stopped its jobs)."""
        self.keeper.stop()
