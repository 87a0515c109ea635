"""The lease keeper: one thread per replica that heartbeats, renews this replica's machine
leases, takes free or expired machines up to a fair share, and gives machines up.

Every ``renew_s`` (one round trip each): heartbeat (which also counts the live replicas), renew
the held leases (a lease not renewed is lost), then acquire free machines while this replica
holds fewer than ``ceil(machines / live replicas)``, or release idle ones while it holds more
(a replica that joins gets its share). A machine acquired is recovered first (the jobs its
previous owner left unfinished are finalised, :meth:`JobService.recover_machine`), then polled;
only then does :meth:`LeaseKeeper.epoch` name it as this replica's, so nothing is started on it
before. A machine lost is never written for again: its poller stops, its live job stops, and
every write it still had queued is fenced out by the epoch.

The local deadline: a replica that cannot reach the database stops acting for its machines
``ttl_s`` after it sent its last successful renewal, which is before the database lets anyone
else take them (the database's expiry is ``ttl_s`` after it *received* that renewal).
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable
from typing import Any

from twin_server.repositories.leases import Lease, LeaseRepository, ReplicaRepository
from twin_server.repositories.machines import MachineStatusRepository
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry

log = logging.getLogger(__name__)

FORGET_REPLICA_TTLS = 100
"""A replica whose heartbeat is this many TTLs old is removed from the fleet view."""
RECOVERY_RETRY_S = 0.5


class LeaseKeeper:
    """Owns this replica's machines (see the module docstring); implements
    :class:`~twin_server.services.machines.MachineOwnership`."""

    def __init__(
        self,
        leases: LeaseRepository,
        replicas: ReplicaRepository,
        statuses: MachineStatusRepository,
        registry: MachineRegistry,
        *,
        replica_id: str,
        ttl_s: float,
        renew_s: float,
        workers: int,
        busy: Callable[[], int] = lambda: 0,
        keepalive: Callable[[float], None] | None = None,
    ) -> None:
        self.replica_id = replica_id
        self._leases = leases
        self._replicas = replicas
        self._statuses = statuses
        self._registry = registry
        self._machine_ids = registry.ids()
        self._ttl_s = ttl_s
        self._renew_s = renew_s
        self._workers = workers
        self._busy = busy
        self._keepalive = keepalive
        self._jobs: JobService | None = None
        self._lock = threading.Lock()
        self._held: dict[str, int] = {}
        """Machines whose lease this replica holds -> epoch."""
        self._ready: dict[str, int] = {}
        """Held machines whose takeover is complete -> epoch (what :meth:`epoch` answers)."""
        self._deadline = 0.0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="lease-keeper")
        self._db_ok = True
        self.alive_replicas = 1

    # -- MachineOwnership
    def epoch(self, machine_id: str) -> int | None:
        with self._lock:
            return self._ready.get(machine_id)

    def held(self) -> dict[str, int]:
        """Machines whose lease this replica holds -> epoch."""
        with self._lock:
            return dict(self._held)

    def ready(self) -> list[str]:
        """Held machines whose takeover is complete."""
        with self._lock:
            return list(self._ready)

    # -- lifecycle
    def bind(self, jobs: JobService) -> None:
        self._jobs = jobs

    def start(self) -> None:
        self._registry.disown_all()
        self._thread.start()

    def stop(self) -> None:
        """Stop renewing, stop acting for the machines, release their leases (so the other
        replicas take them at their next renewal) and leave the fleet view."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self._ttl_s + 5.0)
        held = self.held()
        for machine_id, epoch in held.items():
            self._lose(machine_id, epoch, "stopping")
        try:
            self._leases.release(self.replica_id, held)
            self._replicas.forget(self.replica_id)
        except Exception as exc:  # the leases then expire by themselves
            log.warning("could not release the leases at stop: %s", exc)

    def report_lost(self, machine_id: str, epoch: int) -> None:
        """A fenced write for ``machine_id`` matched nothing: it changed hands."""
        self._lose(machine_id, epoch, "a fenced write matched no row")
        self._wake.set()

    # -- the loop
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.tick()
                if not self._db_ok:
                    log.warning("fleet: database reachable again")
                self._db_ok = True
            except Exception as exc:
                if self._db_ok:
                    log.warning("fleet: lease renewal failed: %s", exc)
                self._db_ok = False
                if time.monotonic() > self._deadline and self.held():
                    log.warning(
                        "fleet: leases not renewed within %.1f s; machines given up", self._ttl_s
                    )
                    for machine_id, epoch in self.held().items():
                        self._lose(machine_id, epoch, "leases could not be renewed")
            self._wake.wait(self._renew_s)
            self._wake.clear()

    def tick(self) -> None:
        """One round: heartbeat, renew, keepalive of work items, acquire or release."""
        sent = time.monotonic()
        alive = self._replicas.heartbeat(self.replica_id, self._workers, self._busy(), self._ttl_s)
        self.alive_replicas = alive
        held = self.held()
        renewed = self._leases.renew(self.replica_id, held, self._ttl_s)
        self._deadline = sent + self._ttl_s
        for machine_id, epoch in held.items():
            if machine_id not in renewed:
                self._lose(machine_id, epoch, "its lease was not renewed")
        if self._keepalive is not None:
            self._keepalive(self._ttl_s)
        self._replicas.prune(FORGET_REPLICA_TTLS * self._ttl_s)
        share = -(-len(self._machine_ids) // max(alive, 1))
        count = len(self.held())
        if count < share:
            free = self._leases.free(self._machine_ids)
            random.shuffle(free)  # replicas starting together do not all race for the first
            for machine_id in free:
                if len(self.held()) >= share or self._stop.is_set():
                    break
                lease = self._leases.acquire(machine_id, self.replica_id, self._ttl_s)
                if lease is not None:
                    self._gain(lease)
        elif count > share:
            self._shed(count - share)

    def _gain(self, lease: Lease) -> None:
        log.info("fleet: acquired machine %s (epoch %d)", lease.machine_id, lease.epoch)
        with self._lock:
            self._held[lease.machine_id] = lease.epoch
        threading.Thread(
            target=self._take_over, args=(lease.machine_id, lease.epoch), daemon=True,
            name=f"takeover-{lease.machine_id}",
        ).start()  # fmt: skip

    def _still_held(self, machine_id: str, epoch: int) -> bool:
        with self._lock:
            return self._held.get(machine_id) == epoch

    def _take_over(self, machine_id: str, epoch: int) -> None:
        """Finalise what the previous owner left unfinished, then poll and accept jobs."""
        while self._still_held(machine_id, epoch) and not self._stop.is_set():
            try:
                if self._jobs is not None:
                    recovered = self._jobs.recover_machine(machine_id, epoch)
                    if recovered:
                        log.warning(
                            "fleet: machine %s taken over; job(s) %s finalised",
                            machine_id,
                            ", ".join(recovered),
                        )
                break
            except Exception as exc:  # the database may be away: retry while the lease holds
                log.warning("fleet: recovery of machine %s failed, retried: %s", machine_id, exc)
                self._stop.wait(RECOVERY_RETRY_S)
        with self._lock:
            if self._held.get(machine_id) != epoch or self._stop.is_set():
                return
        self._registry.start_polling(machine_id, self._status_sink(machine_id, epoch))
        with self._lock:
            if self._held.get(machine_id) == epoch:
                self._ready[machine_id] = epoch
                return
        self._registry.stop_polling(machine_id)  # lost while the poller started

    def _status_sink(self, machine_id: str, epoch: int) -> Any:
        statuses, replica = self._statuses, self.replica_id

        def sink(m: str, doc: dict[str, Any] | None, error: str | None, job: str | None) -> bool:
            if statuses.write(m, replica, epoch, doc, doc is not None, error, job):
                return True
            self.report_lost(machine_id, epoch)
            return False

        return sink

    def _lose(self, machine_id: str, epoch: int, why: str) -> None:
        with self._lock:
            if self._held.get(machine_id) != epoch:
                return
            del self._held[machine_id]
            self._ready.pop(machine_id, None)
        log.warning("fleet: machine %s (epoch %d) given up: %s", machine_id, epoch, why)
        self._registry.stop_polling(machine_id)
        if self._jobs is not None:
            self._jobs.machine_lost(machine_id)

    def _shed(self, count: int) -> None:
        """Release ``count`` idle machines (no job active) for a replica that has fewer."""
        ready = self.ready()
        idle = [m for m in ready if self._registry.get(m).active_job is None][:count]
        held = self.held()
        released = {m: held[m] for m in idle if m in held}
        for machine_id, epoch in released.items():
            self._lose(machine_id, epoch, "released for another replica's share")
        self._leases.release(self.replica_id, released)
