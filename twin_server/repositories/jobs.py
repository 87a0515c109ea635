"""Job rows: insert, read, the write-behind updates, and the fleet's hand-over and fencing.

A row's values come back as plain dicts of its columns. In a fleet a job is started by the
replica owning its machine, which stamps ``owner_replica`` and ``epoch`` (its lease epoch);
fenced updates (``fence=(replica, epoch)``) change the row only while those still match, so a
replica that lost the machine cannot overwrite what the new owner recorded.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import Engine, and_, exists, func, insert, select, update

from twin_server.db.models import JobRow, MachineLeaseRow, MachineRow

TERMINAL_STATES = ("done", "failed", "cancelled")
Fence = tuple[str, int]
"""``(owner_replica, epoch)`` a fenced write requires the row to still have."""

_COLUMNS = tuple(c.key for c in JobRow.__table__.columns)


def _values(row: Any) -> dict[str, Any]:
    return {name: getattr(row, name) for name in _COLUMNS}


def _lease_held(replica: str, epoch: int) -> Any:
    """The job's machine is leased to ``replica`` under ``epoch`` right now."""
    lease = MachineLeaseRow
    return exists().where(
        lease.machine_id == JobRow.machine_id,
        lease.owner == replica,
        lease.epoch == epoch,
        lease.expires_at > func.now(),
    )


class JobRepository:
    """The ``jobs`` table."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def insert(self, values: Mapping[str, Any]) -> None:
        with self._engine.begin() as conn:
            conn.execute(insert(JobRow).values(**values))

    def insert_if_idle(self, values: Mapping[str, Any]) -> str | None:
        """Insert the job unless its machine has an unfinished job (returned, nothing stored).

        The machine's row is locked for the transaction (PostgreSQL ``FOR UPDATE``), so two
        replicas creating a job for one machine at once are serialised: one gets the machine.
        """
        machine_id = values["machine_id"]
        with self._engine.begin() as conn:
            conn.execute(select(MachineRow.id).where(MachineRow.id == machine_id).with_for_update())
            busy = conn.execute(
                select(JobRow.id)
                .where(JobRow.machine_id == machine_id, JobRow.state.not_in(TERMINAL_STATES))
                .limit(1)
            ).scalar()
            if busy is not None:
                return str(busy)
            conn.execute(insert(JobRow).values(**values))
        return None

    def get(self, job_id: str) -> dict[str, Any] | None:
        with self._engine.connect() as conn:
            row = conn.execute(select(JobRow.__table__).where(JobRow.id == job_id)).first()
        return None if row is None else _values(row)

    def newest(self, limit: int) -> list[dict[str, Any]]:
        """The newest ``limit`` jobs, newest first."""
        stmt = select(JobRow.__table__).order_by(JobRow.created_at.desc()).limit(limit)
        with self._engine.connect() as conn:
            return [_values(r) for r in conn.execute(stmt)]

    def unfinished(self) -> list[dict[str, Any]]:
        """Every job not in a final state."""
        stmt = select(JobRow.__table__).where(JobRow.state.not_in(TERMINAL_STATES))
        with self._engine.connect() as conn:
            return [_values(r) for r in conn.execute(stmt)]

    def update(self, job_id: str, values: Mapping[str, Any], fence: Fence | None = None) -> bool:
        """Set ``values``; False when no row matched (unknown job, or the fence moved on)."""
        return bool(self.update_many({job_id: (values, fence)}))

    def update_many(self, batch: Mapping[str, tuple[Mapping[str, Any], Fence | None]]) -> set[str]:
        """Several jobs' updates in one transaction; returns the ids whose row matched."""
        matched = set()
        with self._engine.begin() as conn:
            for job_id, (values, fence) in batch.items():
                stmt = update(JobRow).where(JobRow.id == job_id)
                if fence is not None:
                    stmt = stmt.where(JobRow.owner_replica == fence[0], JobRow.epoch == fence[1])
                if conn.execute(stmt.values(**values)).rowcount:
                    matched.add(job_id)
        return matched

    # -- fleet hand-over
    def queued_for(self, machine_ids: Sequence[str]) -> list[str]:
        """Jobs of ``machine_ids`` waiting for their owner to start them, oldest first."""
        if not machine_ids:
            return []
        stmt = (
            select(JobRow.id)
            .where(
                JobRow.machine_id.in_(list(machine_ids)),
                JobRow.state == "queued",
                JobRow.owner_replica.is_(None),
            )
            .order_by(JobRow.created_at)
        )
        with self._engine.connect() as conn:
            return [str(r) for r in conn.execute(stmt).scalars()]

    def adopt(self, job_id: str, replica: str, epoch: int) -> dict[str, Any] | None:
        """Make ``replica`` the job's runner if it is queued, unclaimed, and its machine is
        leased to ``replica`` under ``epoch``; the row then, or None."""
        stmt = (
            update(JobRow)
            .where(
                JobRow.id == job_id,
                JobRow.state == "queued",
                JobRow.owner_replica.is_(None),
                _lease_held(replica, epoch),
            )
            .values(owner_replica=replica, epoch=epoch)
            .returning(*JobRow.__table__.columns)
        )
        with self._engine.begin() as conn:
            row = conn.execute(stmt).first()
        return None if row is None else _values(row)

    def take_over(self, machine_id: str, replica: str, epoch: int) -> list[dict[str, Any]]:
        """Fence every unfinished job of ``machine_id`` that a replica had started (now
        ``replica`` under ``epoch``, which must hold the lease); returns those rows."""
        stmt = (
            update(JobRow)
            .where(
                JobRow.machine_id == machine_id,
                JobRow.state.not_in(TERMINAL_STATES),
                JobRow.owner_replica.is_not(None),
                _lease_held(replica, epoch),
            )
            .values(owner_replica=replica, epoch=epoch)
            .returning(*JobRow.__table__.columns)
        )
        with self._engine.begin() as conn:
            return [_values(r) for r in conn.execute(stmt)]

    def cancel_unstarted(self, job_id: str, values: Mapping[str, Any]) -> bool:
        """Finalise a queued job no owner has started yet with ``values``; False otherwise."""
        stmt = (
            update(JobRow)
            .where(JobRow.id == job_id, JobRow.state == "queued", JobRow.owner_replica.is_(None))
            .values(**values)
        )
        with self._engine.begin() as conn:
            return bool(conn.execute(stmt).rowcount)

    def request_cancel(self, job_id: str) -> bool:
        """Flag an unfinished job for its owner to cancel; False if it is already final."""
        stmt = (
            update(JobRow)
            .where(JobRow.id == job_id, JobRow.state.not_in(TERMINAL_STATES))
            .values(cancel_requested=True)
        )
        with self._engine.begin() as conn:
            return bool(conn.execute(stmt).rowcount)

    def cancel_requested(self, replica: str) -> list[str]:
        """Unfinished jobs run by ``replica`` that a request asked to cancel."""
        stmt = select(JobRow.id).where(
            and_(
                JobRow.owner_replica == replica,
                JobRow.cancel_requested.is_(True),
                JobRow.state.not_in(TERMINAL_STATES),
            )
        )
        with self._engine.connect() as conn:
            return [str(r) for r in conn.execute(stmt).scalars()]
