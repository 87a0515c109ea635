"""Machine rows (one per configured controller) and the status rows a fleet's owners write.

:meth:`MachineStatusRepository.write` is fenced by the lease epoch: it changes the row only while
the writer still owns the machine under that epoch (a takeover moves the row's epoch first).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, func, select, update
from sqlalchemy.dialects import postgresql, sqlite

from twin_server.db.models import MachineRow, MachineStatusRow, utc_now
from twin_server.settings import MachineConfig


@dataclass(frozen=True, slots=True)
class StatusRecord:
    """A machine's status as its owner last wrote it; ``age_s`` by the database clock."""

    machine_id: str
    owner: str
    epoch: int
    status: dict[str, Any] | None
    link_ok: bool
    error: str | None
    job_id: str | None
    age_s: float


class MachineRepository:
    """The ``machines`` table."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def sync(self, configs: Iterable[MachineConfig]) -> None:
        """Insert or update a row per configured machine (jobs refer to them), one upsert, so
        replicas starting at once do not collide on the primary key."""
        rows = [
            {
                "id": c.id, "name": c.id, "machine_file": str(c.machine_file),
                "ams_net_id": c.ams_net_id, "host": c.host, "tcp_port": c.tcp_port,
                "created_at": utc_now(),
            }
            for c in configs
        ]  # fmt: skip
        if not rows:
            return
        dialect = postgresql if self._engine.dialect.name == "postgresql" else sqlite
        stmt = dialect.insert(MachineRow)
        stmt = stmt.on_conflict_do_update(
            index_elements=[MachineRow.id],
            set_={
                name: getattr(stmt.excluded, name)
                for name in ("name", "machine_file", "ams_net_id", "host", "tcp_port")
            },
        )
        with self._engine.begin() as conn:
            # Sorted: two replicas upserting the same rows lock them in the same order.
            conn.execute(stmt, sorted(rows, key=lambda r: str(r["id"])))


class MachineStatusRepository:
    """The ``machine_status`` table (PostgreSQL: fleet mode)."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    def write(
        self,
        machine_id: str,
        replica: str,
        epoch: int,
        status: dict[str, Any] | None,
        link_ok: bool,
        error: str | None,
        job_id: str | None,
    ) -> bool:
        """Store the latest status of a machine ``replica`` owns under ``epoch`` (``status``
        None keeps the last document: the link is down); False if it no longer owns it."""
        values: dict[str, Any] = {
            "link_ok": link_ok, "error": error, "job_id": job_id,
            "updated_at": func.now(),
        }  # fmt: skip
        if status is not None:
            values["status"] = status
        stmt = (
            update(MachineStatusRow)
            .where(
                MachineStatusRow.machine_id == machine_id,
                MachineStatusRow.owner == replica,
                MachineStatusRow.epoch == epoch,
            )
            .values(**values)
        )
        with self._engine.begin() as conn:
            return bool(conn.execute(stmt).rowcount)

    def read_all(self) -> list[StatusRecord]:
        """Every machine's status row, one query."""
        row = MachineStatusRow
        age = func.extract("epoch", func.now() - row.updated_at)
        stmt = select(
            row.machine_id, row.owner, row.epoch, row.status, row.link_ok, row.error,
            row.job_id, age,
        )  # fmt: skip
        with self._engine.connect() as conn:
            return [
                StatusRecord(
                    machine_id=r[0], owner=r[1], epoch=int(r[2]), status=r[3],
                    link_ok=bool(r[4]), error=r[5], job_id=r[6], age_s=max(float(r[7]), 0.0),
                )
                for r in conn.execute(stmt)
            ]  # fmt: skip
