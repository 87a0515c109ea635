"""Stored plans: the ``plans`` rows (recipe inputs, state, progress, result) and their command
records in ``plan_blocks`` (through :class:`~twin_server.history.BlockStore`).

Every SQL statement on plans is here; the plan service is the only caller that writes, so this
is the one module that inserts or updates plan rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from numpy.typing import NDArray
from sqlalchemy import Engine, update
from sqlalchemy.orm import Session

from twin_server.db.models import PlanRow
from twin_server.history import BlockStore, plan_store


class PlanState(StrEnum):
    """Where a plan is: queued -> planning -> done | failed."""

    QUEUED = "queued"
    PLANNING = "planning"
    DONE = "done"
    FAILED = "failed"


BUILDABLE = (PlanState.QUEUED, PlanState.PLANNING)
"""States in which a worker may (re)build a plan: a worker that died while planning leaves it
``planning``, and the next claim builds it again."""


def _iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.astimezone(UTC).isoformat()


@dataclass(frozen=True, slots=True)
class PlanRecord:
    """One stored plan (a ``plans`` row).

    ``options`` holds every input of the build besides the row's ids: the recipe
    (``options["recipe"]``, :meth:`~twin_server.planning.PlanRecipe.to_dict`), ``k_ce`` and
    flags shown to clients; ``model_version_id`` is the model version planned with (None: the
    machine file). ``result`` is the build's JSON result once ``state`` is done.
    """

    id: str
    toolpath_id: str
    machine_id: str
    options: dict[str, Any]
    model_version_id: int | None
    state: PlanState
    progress_pct: float
    cycles_done: int
    cycles_total: int
    result: dict[str, Any] | None
    error: str | None
    created_at: datetime
    finished_at: datetime | None

    def document(self) -> dict[str, Any]:
        """The record as a JSON-able dict (ISO 8601 UTC times), the job service's view."""
        return {
            "id": self.id,
            "toolpath_id": self.toolpath_id,
            "machine_id": self.machine_id,
            "options": self.options,
            "model_version_id": self.model_version_id,
            "state": self.state.value,
            "progress_pct": self.progress_pct,
            "cycles_done": self.cycles_done,
            "cycles_total": self.cycles_total,
            "result": self.result,
            "error": self.error,
            "created_at": _iso(self.created_at),
            "finished_at": _iso(self.finished_at),
        }


def _record(row: PlanRow) -> PlanRecord:
    return PlanRecord(
        id=row.id,
        toolpath_id=row.toolpath_id,
        machine_id=row.machine_id,
        options=dict(row.options),
        model_version_id=row.model_version_id,
        state=PlanState(row.state),
        progress_pct=float(row.progress_pct),
        cycles_done=int(row.cycles_done),
        cycles_total=int(row.cycles_total),
        result=row.result,
        error=row.error,
        created_at=row.created_at,
        finished_at=row.finished_at,
    )


class PlanRepository:
    """Plan rows and their command blocks in the history store (SQLite or PostgreSQL)."""

    def __init__(self, engine: Engine, blocks: BlockStore | None = None) -> None:
        self._engine = engine
        self._blocks = blocks if blocks is not None else plan_store(engine)

    def add(
        self,
        plan_id: str,
        *,
        toolpath_id: str,
        machine_id: str,
        model_version_id: int | None,
        options: dict[str, Any],
    ) -> None:
        """Insert a queued plan."""
        with Session(self._engine) as s, s.begin():
            s.add(
                PlanRow(
                    id=plan_id, toolpath_id=toolpath_id, machine_id=machine_id, options=options,
                    state=PlanState.QUEUED.value, model_version_id=model_version_id,
                )
            )  # fmt: skip

    def get(self, plan_id: str) -> PlanRecord | None:
        with Session(self._engine) as s:
            row = s.get(PlanRow, plan_id)
            return None if row is None else _record(row)

    def claim(self, plan_id: str) -> bool:
        """Mark a queued (or interrupted) plan as planning; False when it is done or failed
        already (a work item delivered twice is built once)."""
        with Session(self._engine) as s, s.begin():
            result = s.execute(
                update(PlanRow)
                .where(PlanRow.id == plan_id, PlanRow.state.in_([v.value for v in BUILDABLE]))
                .values(state=PlanState.PLANNING.value)
            )
            return bool(getattr(result, "rowcount", 0))

    def progress(self, plan_id: str, pct: float, cycles_done: int) -> None:
        self._set(plan_id, progress_pct=pct, cycles_done=cycles_done)

    def finish(
        self,
        plan_id: str,
        blocks: Sequence[tuple[int, NDArray[Any]]],
        *,
        cycles: int,
        result: dict[str, Any],
        finished_at: datetime,
    ) -> None:
        """Store the command blocks ``(first_cycle, records)``, then mark the plan done (a reader
        who sees it done finds every block stored)."""
        self._blocks.append_many(plan_id, blocks)
        self._set(
            plan_id,
            state=PlanState.DONE.value,
            progress_pct=100.0,
            cycles_done=cycles,
            cycles_total=cycles,
            result=result,
            finished_at=finished_at,
        )

    def fail(self, plan_id: str, error: str, *, finished_at: datetime) -> None:
        self._set(plan_id, state=PlanState.FAILED.value, error=error, finished_at=finished_at)

    def commands(self, plan_id: str) -> NDArray[Any]:
        """Every stored command record of the plan (``COMMAND_DTYPE``), in cycle order."""
        return self._blocks.query(plan_id)

    def _set(self, plan_id: str, **values: Any) -> None:
        with Session(self._engine) as s, s.begin():
            s.execute(update(PlanRow).where(PlanRow.id == plan_id).values(**values))
