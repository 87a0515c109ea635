"""Stored model versions (``model_versions``: never overwritten, at most one promoted per
machine) and the read of stored runs that identification needs (finished jobs of a machine in
a time range). Every SQL statement on these is here.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from twin_server.db.models import JobRow, ModelVersionRow


@dataclass(frozen=True, slots=True)
class ModelVersionRecord:
    """One stored model version.

    ``id`` is the row id plans and jobs refer to; ``version`` the per-machine number (1, 2, ...;
    0 is the machine file, never stored); ``servo`` the per-axis servo parameters as stored
    (``servo_to_json``); ``fit`` the identification's report (JSON-able) or None.
    """

    id: int
    machine_id: str
    version: int
    servo: list[dict[str, Any]]
    source: str
    fit: dict[str, Any] | None
    promoted: bool
    created_at: datetime


def _record(row: ModelVersionRow) -> ModelVersionRecord:
    return ModelVersionRecord(
        id=row.id,
        machine_id=row.machine_id,
        version=row.version,
        servo=list(row.servo),
        source=row.source,
        fit=row.fit,
        promoted=bool(row.promoted),
        created_at=row.created_at,
    )


class ModelRepository:
    """Model versions and the finished jobs identification reads, in the history store."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine
        self._lock = threading.Lock()  # numbering: one new version at a time per process

    # -- model versions
    def promoted(self) -> list[ModelVersionRecord]:
        """The promoted version of every machine that has one."""
        with Session(self._engine) as s:
            rows = s.scalars(select(ModelVersionRow).where(ModelVersionRow.promoted)).all()
            return [_record(r) for r in rows]

    def versions(self, machine_id: str) -> list[ModelVersionRecord]:
        """Every stored version of the machine, by version number."""
        with Session(self._engine) as s:
            rows = s.scalars(
                select(ModelVersionRow)
                .where(ModelVersionRow.machine_id == machine_id)
                .order_by(ModelVersionRow.version)
            ).all()
            return [_record(r) for r in rows]

    def version(self, machine_id: str, version: int) -> ModelVersionRecord | None:
        with Session(self._engine) as s:
            row = s.scalars(
                select(ModelVersionRow).where(
                    ModelVersionRow.machine_id == machine_id, ModelVersionRow.version == version
                )
            ).one_or_none()
            return None if row is None else _record(row)

    def by_id(self, row_id: int) -> ModelVersionRecord | None:
        with Session(self._engine) as s:
            row = s.get(ModelVersionRow, row_id)
            return None if row is None else _record(row)

    def add(
        self,
        machine_id: str,
        *,
        servo: list[dict[str, Any]],
        source: str,
        fit: dict[str, Any] | None,
    ) -> ModelVersionRecord:
        """Store a new, unpromoted version numbered one above the machine's latest."""
        with self._lock, Session(self._engine) as s, s.begin():
            latest = s.scalar(
                select(func.max(ModelVersionRow.version)).where(
                    ModelVersionRow.machine_id == machine_id
                )
            )
            row = ModelVersionRow(
                machine_id=machine_id,
                version=int(latest or 0) + 1,
                servo=servo,
                source=source,
                fit=fit,
                promoted=False,
            )
            s.add(row)
            s.flush()
            return _record(row)

    def promote(self, machine_id: str, row_id: int | None) -> None:
        """Make ``row_id`` the machine's only promoted version (None: none, the machine file),
        in one transaction."""
        with Session(self._engine) as s, s.begin():
            s.execute(
                update(ModelVersionRow)
                .where(ModelVersionRow.machine_id == machine_id)
                .values(promoted=False)
            )
            if row_id is not None:
                s.execute(
                    update(ModelVersionRow)
                    .where(ModelVersionRow.id == row_id)
                    .values(promoted=True)
                )

    # -- stored runs
    def finished_job_ids(
        self,
        machine_id: str,
        states: Sequence[str],
        time_from: datetime | None = None,
        time_to: datetime | None = None,
    ) -> list[str]:
        """Jobs of the machine in one of ``states`` that overlap ``[time_from, time_to]``
        (started by its end, finished after its start; an open end is no bound), oldest
        first."""
        stmt = select(JobRow.id).where(JobRow.machine_id == machine_id, JobRow.state.in_(states))
        if time_to is not None:
            stmt = stmt.where(JobRow.started_at <= time_to)
        if time_from is not None:
            stmt = stmt.where(JobRow.finished_at >= time_from)
        with Session(self._engine) as s:
            return list(s.scalars(stmt.order_by(JobRow.created_at)).all())
