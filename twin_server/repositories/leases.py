"""Machine leases and replica heartbeats of a fleet, each operation one SQL statement that
uses the database clock (``now()``), so replicas with skewed clocks agree on who owns what.

A lease is ``(machine_id, owner, epoch, acquired_at, expires_at)``. :meth:`LeaseRepository.acquire`
takes a machine whose lease is missing or expired and increments its ``epoch``: the epoch is the
fencing token the owner writes under (``... WHERE epoch = :mine``), so a replica that lost a
machine can no longer change its rows. PostgreSQL only (fleet mode requires it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Engine, text


@dataclass(frozen=True, slots=True)
class Lease:
    """A lease as the database returned it (times from the database clock, UTC)."""

    machine_id: str
    owner: str
    epoch: int
    acquired_at: datetime
    expires_at: datetime
    db_now: datetime


@dataclass(frozen=True, slots=True)
class ReplicaView:
    """One replica for the fleet view; ``alive`` while its heartbeat is younger than the TTL."""

    id: str
    alive: bool
    heartbeat_age_ms: float
    workers: int
    workers_busy: int
    machines_owned: int


@dataclass(frozen=True, slots=True)
class MachineView:
    """One machine for the fleet view: its valid lease (if any) and the status its owner wrote."""

    machine_id: str
    owner_replica: str | None
    lease_expires_in_ms: float | None
    state: str | None
    link_ok: bool
    status_age_ms: float | None
    job_id: str | None


_ACQUIRE = text(
    """
    WITH lease AS (
        INSERT INTO machine_leases AS l (machine_id, owner, epoch, acquired_at, expires_at)
        VALUES (:machine_id, :replica, 1, now(), now() + make_interval(secs => :ttl_s))
        ON CONFLICT (machine_id) DO UPDATE
            SET owner = excluded.owner, epoch = l.epoch + 1, acquired_at = excluded.acquired_at,
                expires_at = excluded.expires_at
            WHERE l.expires_at <= now()
        RETURNING l.machine_id, l.owner, l.epoch, l.acquired_at, l.expires_at
    ), status AS (
        INSERT INTO machine_status AS s
            (machine_id, owner, epoch, status, link_ok, error, job_id, updated_at)
        SELECT machine_id, owner, epoch, NULL, false, NULL, NULL, now() FROM lease
        ON CONFLICT (machine_id) DO UPDATE SET owner = excluded.owner, epoch = excluded.epoch
    )
    SELECT machine_id, owner, epoch, acquired_at, expires_at, now() AS db_now FROM lease
    """
)
# The status row changes owner and epoch in the same statement, so the old owner's next status
# write (fenced by its epoch) matches nothing from the moment the machine changes hands.

_RENEW = text(
    """
    UPDATE machine_leases AS l SET expires_at = now() + make_interval(secs => :ttl_s)
    FROM unnest(CAST(:ids AS text[]), CAST(:epochs AS bigint[])) AS mine(machine_id, epoch)
    WHERE l.machine_id = mine.machine_id AND l.epoch = mine.epoch AND l.owner = :replica
        AND l.expires_at > now()
    RETURNING l.machine_id, l.owner, l.epoch, l.acquired_at, l.expires_at, now() AS db_now
    """
)
# An expired lease is never renewed (expires_at > now()): its owner must acquire it again, with
# a new epoch, so every interval [acquired_at, expires_at) of one epoch is contiguous.

_RELEASE = text(
    """
    UPDATE machine_leases AS l SET expires_at = now()
    FROM unnest(CAST(:ids AS text[]), CAST(:epochs AS bigint[])) AS mine(machine_id, epoch)
    WHERE l.machine_id = mine.machine_id AND l.epoch = mine.epoch AND l.owner = :replica
        AND l.expires_at > now()
    """
)

_FREE = text(
    """
    SELECT m FROM unnest(CAST(:ids AS text[])) AS m
    WHERE NOT EXISTS (
        SELECT 1 FROM machine_leases l WHERE l.machine_id = m AND l.expires_at > now()
    )
    """
)

_HEARTBEAT = text(
    """
    INSERT INTO replicas AS r (id, started_at, heartbeat_at, workers, workers_busy)
    VALUES (:replica, now(), now(), :workers, :busy)
    ON CONFLICT (id) DO UPDATE
        SET heartbeat_at = now(), workers = excluded.workers, workers_busy = excluded.workers_busy
    RETURNING (SELECT count(*) FROM replicas
               WHERE heartbeat_at > now() - make_interval(secs => :ttl_s) AND id <> :replica) + 1
    """
)
# RETURNING counts the other live replicas from the snapshot before this statement, plus this
# one: the fair share of machines follows from one round trip.

_REPLICAS = text(
    """
    SELECT r.id, r.heartbeat_at > now() - make_interval(secs => :ttl_s),
        extract(epoch FROM now() - r.heartbeat_at) * 1000.0, r.workers, r.workers_busy,
        (SELECT count(*) FROM machine_leases l WHERE l.owner = r.id AND l.expires_at > now())
    FROM replicas r ORDER BY r.id
    """
)

_MACHINES = text(
    """
    SELECT m, CASE WHEN l.expires_at > now() THEN l.owner END,
        CASE WHEN l.expires_at > now() THEN extract(epoch FROM l.expires_at - now()) * 1000.0 END,
        s.status ->> 'state', coalesce(s.link_ok AND l.expires_at > now(), false),
        extract(epoch FROM now() - s.updated_at) * 1000.0, s.job_id
    FROM unnest(CAST(:ids AS text[])) WITH ORDINALITY AS c(m, n)
    LEFT JOIN machine_leases l ON l.machine_id = c.m
    LEFT JOIN machine_status s ON s.machine_id = c.m
    ORDER BY c.n
    """
)


def _lease(row: Any) -> Lease:
    return Lease(str(row[0]), str(row[1]), int(row[2]), row[3], row[4], row[5])


class LeaseRepository:
    """Leases of machines (see the module docstring); every method is one statement."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def acquire(self, machine_id: str, replica: str, ttl_s: float) -> Lease | None:
        """Take ``machine_id`` if its lease is missing or expired (epoch + 1); None if another
        replica holds a valid lease (or this one does: renew it instead)."""
        with self._engine.begin() as conn:
            row = conn.execute(
                _ACQUIRE, {"machine_id": machine_id, "replica": replica, "ttl_s": ttl_s}
            ).first()
        return None if row is None else _lease(row)

    def renew(self, replica: str, held: Mapping[str, int], ttl_s: float) -> dict[str, Lease]:
        """Extend the leases ``held`` (machine id -> epoch) that are still valid and this
        replica's; returns those renewed (a machine missing from the result is lost)."""
        if not held:
            return {}
        params = {"ids": list(held), "epochs": list(held.values()), "replica": replica}
        with self._engine.begin() as conn:
            rows = conn.execute(_RENEW, {**params, "ttl_s": ttl_s}).all()
        return {str(r[0]): _lease(r) for r in rows}

    def release(self, replica: str, held: Mapping[str, int]) -> None:
        """End the leases ``held`` now, so another replica can take the machines at once."""
        if held:
            params = {"ids": list(held), "epochs": list(held.values()), "replica": replica}
            with self._engine.begin() as conn:
                conn.execute(_RELEASE, params)

    def free(self, machine_ids: Sequence[str]) -> list[str]:
        """Those of ``machine_ids`` that no valid lease holds."""
        with self._engine.connect() as conn:
            return [str(r[0]) for r in conn.execute(_FREE, {"ids": list(machine_ids)})]

    def machines(self, machine_ids: Sequence[str]) -> list[MachineView]:
        """The fleet view of ``machine_ids`` (in that order), one query."""
        with self._engine.connect() as conn:
            rows = conn.execute(_MACHINES, {"ids": list(machine_ids)}).all()
        return [
            MachineView(
                machine_id=str(r[0]),
                owner_replica=r[1],
                lease_expires_in_ms=None if r[2] is None else float(r[2]),
                state=r[3],
                link_ok=bool(r[4]),
                status_age_ms=None if r[5] is None else float(r[5]),
                job_id=r[6],
            )
            for r in rows
        ]


class ReplicaRepository:
    """Replica heartbeats (the ``replicas`` table)."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def heartbeat(self, replica: str, workers: int, busy: int, ttl_s: float) -> int:
        """Record that ``replica`` is alive now; returns how many replicas are alive."""
        params = {"replica": replica, "workers": workers, "busy": busy, "ttl_s": ttl_s}
        with self._engine.begin() as conn:
            return int(conn.execute(_HEARTBEAT, params).scalar_one())

    def forget(self, replica: str) -> None:
        """Remove ``replica`` (a clean stop)."""
        with self._engine.begin() as conn:
            conn.execute(text("DELETE FROM replicas WHERE id = :replica"), {"replica": replica})

    def prune(self, older_than_s: float) -> int:
        """Remove replicas whose heartbeat is older than ``older_than_s``; returns how many."""
        with self._engine.begin() as conn:
            result = conn.execute(
                text(
                    "DELETE FROM replicas "
                    "WHERE heartbeat_at < now() - make_interval(secs => :age_s)"
                ),
                {"age_s": older_than_s},
            )
        return int(result.rowcount)

    def view(self, ttl_s: float) -> list[ReplicaView]:
        """Every known replica for the fleet view, one query."""
        with self._engine.connect() as conn:
            rows = conn.execute(_REPLICAS, {"ttl_s": ttl_s}).all()
        return [
            ReplicaView(
                id=str(r[0]),
                alive=bool(r[1]),
                heartbeat_age_ms=float(r[2]),
                workers=int(r[3]),
                workers_busy=int(r[4]),
                machines_owned=int(r[5]),
            )
            for r in rows
        ]
