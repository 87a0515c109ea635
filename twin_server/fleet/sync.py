"""The fleet's sync loop: every status period, start the jobs posted on other replicas for the
machines this replica owns, honour cancel requests made anywhere, and mirror the status of the
machines other replicas own from the database (so every replica answers every status request
from memory)."""

from __future__ import annotations

import logging
import threading

from twin_server.fleet.keeper import LeaseKeeper
from twin_server.repositories.machines import MachineStatusRepository
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry

log = logging.getLogger(__name__)


class FleetSync:
    """The hand-over and status mirror thread of one replica."""

    def __init__(
        self,
        keeper: LeaseKeeper,
        jobs: JobService,
        registry: MachineRegistry,
        statuses: MachineStatusRepository,
        period_s: float,
    ) -> None:
        self._keeper = keeper
        self._jobs = jobs
        self._registry = registry
        self._statuses = statuses
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="fleet-sync")
        self._ok = True

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.once()
                self._ok = True
            except Exception as exc:  # the database may be away: the next period retries
                if self._ok:
                    log.warning("fleet: hand-over and status mirror failed: %s", exc)
                self._ok = False
            self._stop.wait(self._period_s)

    def once(self) -> None:
        owned = self._keeper.ready()
        if owned:
            self._jobs.adopt_queued(owned)
        self._jobs.honour_cancels()
        for rec in self._statuses.read_all():
            if rec.owner != self._keeper.replica_id or self._keeper.epoch(rec.machine_id) is None:
                self._registry.mirror(
                    rec.machine_id, rec.status, rec.link_ok, rec.error, rec.age_s, rec.job_id
                )
