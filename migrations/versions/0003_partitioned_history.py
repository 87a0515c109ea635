"""partitioned history: sample blocks keyed by their job's creation time, retention marks

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-18 18:00:00

``sample_blocks`` gains ``job_created_at`` (the job's ``created_at``, copied onto every block)
and the primary key (job_id, job_created_at, first_cycle). On PostgreSQL the new table is
partitioned by range of ``job_created_at``: one partition per UTC day that holds existing jobs,
one for today and the next days, and a default partition; the server's history maintenance
makes further days ahead (twin_server.history). SQLite gets the same columns in one plain table.
Existing rows are copied in the migration's transaction (blocks of jobs that no longer exist
cannot be kept: they had no job to belong to). The partition SQL is spelled here, not imported,
so this revision stays what it was when the code changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

DAYS_AHEAD = 3
PARTITION_PREFIX = "sample_blocks_p"
DEFAULT_PARTITION = "sample_blocks_default"
OLD_TABLE = "sample_blocks_0001"


def _sample_blocks(name: str, *, partitioned: bool) -> None:
    kwargs: dict[str, Any] = (
        {"postgresql_partition_by": "RANGE (job_created_at)"} if partitioned else {}
    )
    op.create_table(
        name,
        sa.Column("job_id", sa.String(length=36), nullable=False),
        sa.Column("job_created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("first_cycle", sa.Integer(), nullable=False),
        sa.Column("n_cycles", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_sample_blocks_job_id_jobs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint(
            "job_id", "job_created_at", "first_cycle", name=op.f("pk_sample_blocks")
        ),
        **kwargs,
    )


def _day_partition(day: datetime) -> str:
    hi = day + timedelta(days=1)
    return (
        f"CREATE TABLE IF NOT EXISTS {PARTITION_PREFIX}{day:%Y%m%d} PARTITION OF sample_blocks "
        f"FOR VALUES FROM ('{day:%Y-%m-%d} 00:00:00+00') TO ('{hi:%Y-%m-%d} 00:00:00+00')"
    )


def upgrade() -> None:
    postgres = op.get_bind().dialect.name == "postgresql"
    op.rename_table("sample_blocks", OLD_TABLE)
    if postgres:
        # The old primary key's index name is taken schema-wide; the new table needs it.
        op.execute(f"ALTER INDEX pk_sample_blocks RENAME TO pk_{OLD_TABLE}")
    _sample_blocks("sample_blocks", partitioned=postgres)
    if postgres:
        # Samples barely compress (lz4 saves ~10 %, pglz nothing) and a failed pglz attempt on
        # every 23-kB row costs more than the insert: store them out of line, uncompressed.
        # Partitions made from here on inherit it.
        op.execute("ALTER TABLE sample_blocks ALTER COLUMN data SET STORAGE EXTERNAL")
        op.execute(f"CREATE TABLE {DEFAULT_PARTITION} PARTITION OF sample_blocks DEFAULT")
        days = op.get_bind().execute(
            sa.text(
                "SELECT DISTINCT date_trunc('day', j.created_at AT TIME ZONE 'UTC') FROM jobs j "
                f"WHERE EXISTS (SELECT 1 FROM {OLD_TABLE} s WHERE s.job_id = j.id)"
            )
        )
        today = datetime.now(UTC).replace(hour=0, minute=0, second=0, microsecond=0, tzinfo=None)
        wanted = {d for (d,) in days} | {today + timedelta(days=k) for k in range(DAYS_AHEAD + 1)}
        for day in sorted(wanted):
            op.execute(_day_partition(day))
    op.execute(
        "INSERT INTO sample_blocks (job_id, job_created_at, first_cycle, n_cycles, data) "
        "SELECT s.job_id, j.created_at, s.first_cycle, s.n_cycles, s.data "
        f"FROM {OLD_TABLE} s JOIN jobs j ON j.id = s.job_id"
    )
    op.drop_table(OLD_TABLE)
    op.create_table(
        "history_retention",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("expired_before", sa.DateTime(timezone=True), nullable=True),
        sa.Column("purged_before", sa.DateTime(timezone=True), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_history_retention")),
    )


def downgrade() -> None:
    postgres = op.get_bind().dialect.name == "postgresql"
    op.drop_table("history_retention")
    op.rename_table("sample_blocks", OLD_TABLE)
    if postgres:
        op.execute(f"ALTER INDEX pk_sample_blocks RENAME TO pk_{OLD_TABLE}")
    op.create_table(
        "sample_blocks",
        sa.Column("job_id", sa.String(length=36), nullable=False),
        sa.Column("first_cycle", sa.Integer(), nullable=False),
        sa.Column("n_cycles", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(
            ["job_id"], ["jobs.id"], name=op.f("fk_sample_blocks_job_id_jobs"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("job_id", "first_cycle", name=op.f("pk_sample_blocks")),
    )
    op.execute(
        "INSERT INTO sample_blocks (job_id, first_cycle, n_cycles, data) "
        f"SELECT job_id, first_cycle, n_cycles, data FROM {OLD_TABLE}"
    )
    op.drop_table(OLD_TABLE)  # on PostgreSQL its partitions go with it
