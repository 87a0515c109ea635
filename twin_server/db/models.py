"""Typed SQLAlchemy models of the history store. Alembic migrations in ``migrations/`` create them.

Per-cycle data (planned commands, measured samples) is stored in blocks: one row holds a run of
consecutive cycles as the raw little-endian records of the ADS contract
(``shared.ads_contract.COMMAND_DTYPE`` / ``SAMPLE_DTYPE``), keyed by (owner, first cycle). That
sustains high ingest rates and still answers a cycle range with a few rows.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


class UtcDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC timestamps on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given; use timezone-aware UTC")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def utc_now() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dict[str, Any]: JSON,
        list[Any]: JSON,
        datetime: UtcDateTime,
    }


class MachineRow(Base):
    """A controller the twin manages: machine file + ADS address."""

    __tablename__ = "machines"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    machine_file: Mapped[str] = mapped_column(Text)
    ams_net_id: Mapped[str] = mapped_column(String(32))
    host: Mapped[str] = mapped_column(String(255))
    tcp_port: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class ModelVersionRow(Base):
    """One version of a machine's servo model (never overwritten; one may be promoted)."""

    __tablename__ = "model_versions"
    __table_args__ = (UniqueConstraint("machine_id", "version"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    machine_id: Mapped[str] = mapped_column(ForeignKey("machines.id"))
    version: Mapped[int] = mapped_column(Integer)
    servo: Mapped[list[Any]] = mapped_column()
    source: Mapped[str] = mapped_column(String(32))
    fit: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    promoted: Mapped[bool] = mapped_column(default=False)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class ToolpathRow(Base):
    """An uploaded toolpath: its normalised dual-NURBS document and the original text."""

    __tablename__ = "toolpaths"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    format: Mapped[str] = mapped_column(String(16))
    source_text: Mapped[str | None] = mapped_column(Text, nullable=True)
    document: Mapped[dict[str, Any]] = mapped_column()
    summary: Mapped[dict[str, Any]] = mapped_column()
    fit: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)


class PlanRow(Base):
    """Interpolation + MPCC of a toolpath for a machine (a background job with progress)."""

    __tablename__ = "plans"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    toolpath_id: Mapped[str] = mapped_column(ForeignKey("toolpaths.id"))
    machine_id: Mapped[str] = mapped_column(ForeignKey("machines.id"))
    model_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id"), nullable=True
    )
    options: Mapped[dict[str, Any]] = mapped_column()
    state: Mapped[str] = mapped_column(String(16))
    progress_pct: Mapped[float] = mapped_column(Float, default=0.0)
    cycles_done: Mapped[int] = mapped_column(Integer, default=0)
    cycles_total: Mapped[int] = mapped_column(Integer, default=0)
    result: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)


class PlanBlockRow(Base):
    """Consecutive planned cycles as raw ``COMMAND_DTYPE`` records."""

    __tablename__ = "plan_blocks"
    plan_id: Mapped[str] = mapped_column(
        ForeignKey("plans.id", ondelete="CASCADE"), primary_key=True
    )
    first_cycle: Mapped[int] = mapped_column(Integer, primary_key=True)
    n_cycles: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class JobRow(Base):
    """A run of a plan on a machine: state machine, progress and the final report."""

    __tablename__ = "jobs"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    machine_id: Mapped[str] = mapped_column(ForeignKey("machines.id"))
    toolpath_id: Mapped[str] = mapped_column(ForeignKey("toolpaths.id"))
    plan_id: Mapped[str | None] = mapped_column(ForeignKey("plans.id"), nullable=True)
    model_version_id: Mapped[int | None] = mapped_column(
        ForeignKey("model_versions.id"), nullable=True
    )
    mode: Mapped[str] = mapped_column(String(16))
    k_ce: Mapped[float | None] = mapped_column(Float, nullable=True)
    state: Mapped[str] = mapped_column(String(16))
    progress_pct: Mapped[float] = mapped_column(Float, default=0.0)
    cycles_planned: Mapped[int] = mapped_column(Integer, default=0)
    cycles_received: Mapped[int] = mapped_column(Integer, default=0)
    sample_base_index: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The controller's nSampleWriteIndex when the run started (run cycle k is sample base + k):
    lets a restarted server fetch from the controller's ring what it had not stored yet."""
    gaps: Mapped[list[Any]] = mapped_column(default=list)
    report: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utc_now)
    started_at: Mapped[datetime | None] = mapped_column(nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(nullable=True)
    # Fleet hand-over (docs/fleet-core.md): a job posted on any replica is started by the
    # machine's owner, which stamps its replica id and lease epoch; every later write of the row
    # is fenced by that epoch, so a replica that lost the machine can no longer change it.
    allow_limit_excess: Mapped[bool] = mapped_column(Boolean, default=False)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    owner_replica: Mapped[str | None] = mapped_column(String(64), nullable=True)
    epoch: Mapped[int | None] = mapped_column(BigInteger, nullable=True)


class ReplicaRow(Base):
    """A twin-server process of a fleet and its heartbeat (times from the database clock)."""

    __tablename__ = "replicas"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    started_at: Mapped[datetime] = mapped_column()
    heartbeat_at: Mapped[datetime] = mapped_column()
    workers: Mapped[int] = mapped_column(Integer)
    workers_busy: Mapped[int] = mapped_column(Integer, default=0)


class MachineLeaseRow(Base):
    """Which replica owns a machine until when; ``epoch`` grows on every change of owner and is
    the fencing token of every write the owner makes for the machine."""

    __tablename__ = "machine_leases"
    machine_id: Mapped[str] = mapped_column(ForeignKey("machines.id"), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64))
    epoch: Mapped[int] = mapped_column(BigInteger)
    acquired_at: Mapped[datetime] = mapped_column()
    expires_at: Mapped[datetime] = mapped_column()


class MachineStatusRow(Base):
    """The latest status its owner polled from a machine, for the replicas that do not own it."""

    __tablename__ = "machine_status"
    machine_id: Mapped[str] = mapped_column(ForeignKey("machines.id"), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64))
    epoch: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[dict[str, Any] | None] = mapped_column(nullable=True)
    link_ok: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    job_id: Mapped[str | None] = mapped_column(String(36), nullable=True)
    updated_at: Mapped[datetime] = mapped_column()


class WorkItemRow(Base):
    """One unit of CPU work (a plan build, ...) in the fleet's queue: queued, claimed by one
    replica, then done or failed."""

    __tablename__ = "work_items"
    __table_args__ = (Index("ix_work_items_state_created_at", "state", "created_at"),)
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32))
    item_id: Mapped[str] = mapped_column(String(64))
    state: Mapped[str] = mapped_column(String(16))
    claimed_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    claimed_at: Mapped[datetime | None] = mapped_column(nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column()


class SampleBlockRow(Base):
    """Consecutive measured cycles of a job as raw ``SAMPLE_DTYPE`` records.

    ``job_created_at`` is the job's ``created_at`` on every block of the job: on PostgreSQL the
    table is partitioned by range of it (a partition per UTC day, made ahead by
    :class:`~twin_server.history.HistoryMaintenance`, plus a default partition), so all blocks
    of a job share one partition and a range query of a job prunes to it; the primary key
    (job, its creation time, first cycle) is what that query seeks. SQLite keeps one plain
    table with the same columns and key.
    """

    __tablename__ = "sample_blocks"
    __table_args__ = ({"postgresql_partition_by": "RANGE (job_created_at)"},)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), primary_key=True)
    job_created_at: Mapped[datetime] = mapped_column(primary_key=True)
    first_cycle: Mapped[int] = mapped_column(Integer, primary_key=True)
    n_cycles: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class HistoryRetentionRow(Base):
    """What the history retention has removed (one row, id 1): the samples of every job created
    before ``expired_before`` are gone (readers say so instead of returning nothing); the rows
    of jobs created before ``purged_before`` are known deleted (the next purge starts there)."""

    __tablename__ = "history_retention"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    expired_before: Mapped[datetime | None] = mapped_column(nullable=True)
    purged_before: Mapped[datetime | None] = mapped_column(nullable=True)
    updated_at: Mapped[datetime] = mapped_column(default=utc_now)
