"""The fleet's :class:`~twin_server.work.WorkDispatcher`: items queued in PostgreSQL
(``work_items``) and claimed by whichever replica has a free worker.

``submit`` stores the item; each of the ``workers`` threads claims the oldest queued item it has
a runner for (``FOR UPDATE SKIP LOCKED``: once, without waiting on other claimers), runs it and
marks it done or failed. The lease keeper refreshes the claims of this replica every renewal
(:meth:`PgWorkDispatcher.keepalive`) and re-queues those of replicas that stopped. Chosen over a
queue library (procrastinate, pgqueuer) because the queue is one table and four statements
here, and the work itself already lives in the project's rows (a plan's inputs, progress and
result): a library would add its own schema, worker process model and migrations for that.
"""

from __future__ import annotations

import logging
import threading

from twin_server.repositories.work import WorkRepository
from twin_server.work import WorkKind, WorkRunner

log = logging.getLogger(__name__)

IDLE_POLL_S = 0.2
"""How often an idle worker looks for items submitted on other replicas (a local submit wakes
one at once)."""


class PgWorkDispatcher:
    """Work items in the database, run by ``workers`` threads of this replica."""

    def __init__(
        self,
        repository: WorkRepository,
        replica_id: str,
        workers: int,
        *,
        max_attempts: int = 3,
        idle_poll_s: float = IDLE_POLL_S,
    ) -> None:
        self._repository = repository
        self._replica_id = replica_id
        self._n_workers = workers
        self._max_attempts = max_attempts
        self._idle_poll_s = idle_poll_s
        self._runners: dict[str, WorkRunner] = {}
        self._wake = threading.Semaphore(0)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._busy_lock = threading.Lock()
        self._busy = 0
        self.runs = 0

    @property
    def workers(self) -> int:
        return self._n_workers

    @property
    def busy(self) -> int:
        """Items this replica is running now."""
        with self._busy_lock:
            return self._busy

    def register(self, kind: WorkKind, run: WorkRunner) -> None:
        self._runners[str(kind)] = run

    def submit(self, kind: WorkKind, item_id: str) -> None:
        """Queue ``item_id`` (any replica with a free worker runs it, once)."""
        self._repository.enqueue(str(kind), item_id)
        self._wake.release()

    def start(self) -> None:
        for i in range(self._n_workers):
            t = threading.Thread(target=self._work, daemon=True, name=f"work-{i}")
            t.start()
            self._threads.append(t)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop claiming; a running item gets ``timeout_s`` to end (else its claim lapses and
        another replica runs it again)."""
        self._stop.set()
        for _ in self._threads:
            self._wake.release()
        for t in self._threads:
            t.join(timeout=timeout_s)
        self._threads.clear()

    def keepalive(self, ttl_s: float) -> None:
        """Refresh this replica's claims; re-queue claims nobody refreshed for ``ttl_s``."""
        self._repository.touch(self._replica_id)
        requeued, failed = self._repository.requeue_stale(ttl_s, self._max_attempts)
        if requeued or failed:
            log.warning(
                "work queue: %d item(s) of stopped replicas queued again, %d failed",
                requeued,
                failed,
            )

    def _work(self) -> None:
        while not self._stop.is_set():
            try:
                claim = self._repository.claim(self._replica_id, list(self._runners))
            except Exception as exc:  # the database may be away: try again after a pause
                log.debug("work queue: claim failed: %s", exc)
                claim = None
            if claim is None:
                self._wake.acquire(timeout=self._idle_poll_s)
                continue
            with self._busy_lock:
                self._busy += 1
            error: str | None = None
            try:
                self._runners[claim.kind](claim.item_id)
            except Exception as exc:  # a runner reports in its row; this is the last defence
                log.exception("%s %s failed outside its runner", claim.kind, claim.item_id)
                error = f"{type(exc).__name__}: {exc}"
            finally:
                with self._busy_lock:
                    self._busy -= 1
                    self.runs += 1
            try:
                if not self._repository.finish(claim.id, self._replica_id, error):
                    log.warning("work item %s was re-queued while it ran here", claim.id)
            except Exception as exc:
                log.warning("work item %s: could not record its end: %s", claim.id, exc)
