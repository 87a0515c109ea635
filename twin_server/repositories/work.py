"""The fleet's work queue (``work_items``): enqueue, claim once, finish, re-queue the items of
replicas that stopped. PostgreSQL only: a claim is ``SELECT ... FOR UPDATE SKIP LOCKED``, so
claimers never wait on each other and no item is claimed twice.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import Engine, text


@dataclass(frozen=True, slots=True)
class WorkClaim:
    """A claimed item: its queue id, kind and the id of the stored thing to work on."""

    id: str
    kind: str
    item_id: str
    attempts: int


_CLAIM = text(
    """
    UPDATE work_items SET state = 'claimed', claimed_by = :replica, claimed_at = now(),
        heartbeat_at = now(), attempts = attempts + 1
    WHERE id = (
        SELECT id FROM work_items WHERE state = 'queued' AND kind = ANY(CAST(:kinds AS text[]))
        ORDER BY created_at FOR UPDATE SKIP LOCKED LIMIT 1
    )
    RETURNING id, kind, item_id, attempts
    """
)

_REQUEUE = text(
    """
    UPDATE work_items SET
        state = CASE WHEN attempts >= :max_attempts THEN 'failed' ELSE 'queued' END,
        error = CASE WHEN attempts >= :max_attempts
            THEN 'claimed ' || attempts || ' times by replicas that stopped' ELSE error END,
        claimed_by = NULL, claimed_at = NULL, heartbeat_at = NULL
    WHERE state = 'claimed' AND heartbeat_at < now() - make_interval(secs => :ttl_s)
    RETURNING id, state
    """
)


class WorkRepository:
    """Rows of ``work_items``; every method is one statement."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def enqueue(self, kind: str, item_id: str) -> str:
        """Queue ``item_id`` of ``kind``; returns the queue id."""
        work_id = uuid.uuid4().hex
        with self._engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO work_items (id, kind, item_id, state, attempts, created_at) "
                    "VALUES (:id, :kind, :item_id, 'queued', 0, now())"
                ),
                {"id": work_id, "kind": kind, "item_id": item_id},
            )
        return work_id

    def claim(self, replica: str, kinds: Sequence[str]) -> WorkClaim | None:
        """The oldest queued item of ``kinds``, now claimed by ``replica``; None if none."""
        with self._engine.begin() as conn:
            row = conn.execute(_CLAIM, {"replica": replica, "kinds": list(kinds)}).first()
        return None if row is None else WorkClaim(str(row[0]), str(row[1]), str(row[2]), row[3])

    def finish(self, work_id: str, replica: str, error: str | None) -> bool:
        """Mark a claimed item done (``error`` None) or failed; False if ``replica`` no longer
        holds the claim (it was re-queued meanwhile)."""
        with self._engine.begin() as conn:
            result = conn.execute(
                text(
                    "UPDATE work_items SET state = :state, error = :error, heartbeat_at = now() "
                    "WHERE id = :id AND claimed_by = :replica AND state = 'claimed'"
                ),
                {
                    "id": work_id, "replica": replica, "error": error,
                    "state": "done" if error is None else "failed",
                },
            )  # fmt: skip
        return bool(result.rowcount)

    def touch(self, replica: str) -> None:
        """Refresh the heartbeat of every item ``replica`` holds."""
        with self._engine.begin() as conn:
            conn.execute(
                text(
                    "UPDATE work_items SET heartbeat_at = now() "
                    "WHERE claimed_by = :replica AND state = 'claimed'"
                ),
                {"replica": replica},
            )

    def requeue_stale(self, ttl_s: float, max_attempts: int) -> tuple[int, int]:
        """Items whose claimer has not touched them for ``ttl_s``: queued again, or failed after
        ``max_attempts`` claims; returns (re-queued, failed)."""
        with self._engine.begin() as conn:
            rows = conn.execute(_REQUEUE, {"ttl_s": ttl_s, "max_attempts": max_attempts}).all()
        failed = sum(1 for r in rows if r[1] == "failed")
        return len(rows) - failed, failed

    def state(self, work_id: str) -> tuple[str, str | None, int] | None:
        """``(state, claimed_by, attempts)`` of an item, None if unknown."""
        with self._engine.connect() as conn:
            row = conn.execute(
                text("SELECT state, claimed_by, attempts FROM work_items WHERE id = :id"),
                {"id": work_id},
            ).first()
        return None if row is None else (str(row[0]), row[1], int(row[2]))
