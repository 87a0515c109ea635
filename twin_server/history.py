"""Per-cycle history in blocks: append measured samples (or planned commands), query ranges.

A block is one row holding consecutive cycles as raw contract records (``SAMPLE_DTYPE``,
``COMMAND_DTYPE``). Reading validates every row at the boundary: the byte length must match
``n_cycles`` records and the records' own cycle indices must run from ``first_cycle`` on.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine, delete, func, insert, select
from sqlalchemy.dialects import postgresql, sqlite

from shared.ads_contract import COMMAND_DTYPE, SAMPLE_DTYPE
from shared.errors import ContourTwinError
from twin_server.db.models import PlanBlockRow, SampleBlockRow

MAX_BLOCK_CYCLES = 8192
"""Largest block accepted; range queries look this far back for overlapping blocks."""


class HistoryError(ContourTwinError, ValueError):
    """A block that breaks the storage rules (wrong size, non-contiguous cycles)."""


def block_gaps(
    blocks: Iterable[tuple[int, int]], expected_cycles: int | None = None
) -> list[tuple[int, int]]:
    """Missing cycle ranges ``[from, to)`` between blocks ``(first_cycle, n_cycles)`` sorted by
    first cycle (and up to ``expected_cycles``)."""
    out = []
    nxt = 0
    for first, n in blocks:
        if first > nxt:
            out.append((nxt, int(first)))
        nxt = max(nxt, int(first) + int(n))
    if expected_cycles is not None and nxt < expected_cycles:
        out.append((nxt, expected_cycles))
    return out


class BlockStore:
    """Blocks of one kind (samples of jobs, or commands of plans) in one table."""

    def __init__(
        self, engine: Engine, row_type: Any, owner_column: str, dtype: np.dtype[Any]
    ) -> None:
        self._engine = engine
        self._row = row_type
        self._owner = getattr(row_type, owner_column)
        self._owner_name = owner_column
        self.dtype = dtype

    def check(self, first_cycle: int, records: NDArray[Any]) -> None:
        """Raise :class:`HistoryError` unless ``records`` form a storable block."""
        self._check(first_cycle, records)

    def _check(self, first_cycle: int, records: NDArray[Any]) -> None:
        if records.dtype != self.dtype:
            raise HistoryError(f"records have dtype {records.dtype}, expected the contract's")
        n = records.shape[0]
        if not 0 < n <= MAX_BLOCK_CYCLES:
            raise HistoryError(f"a block holds 1..{MAX_BLOCK_CYCLES} cycles, got {n}")
        cycles = records["nCycle"]
        if cycles[0] != first_cycle or (n > 1 and np.any(np.diff(cycles.astype(np.int64)) != 1)):
            raise HistoryError(f"block at cycle {first_cycle}: cycle indices are not contiguous")

    def append_many(self, owner_id: str, blocks: Sequence[tuple[int, NDArray[Any]]]) -> None:
        """Insert blocks ``(first_cycle, records)`` in one transaction (all or nothing)."""
        self.append_grouped({owner_id: list(blocks)})

    def append_grouped(self, blocks: dict[str, list[tuple[int, NDArray[Any]]]]) -> None:
        """Insert blocks of several owners in one transaction (all or nothing).

        A block whose (owner, first cycle) is already stored is skipped: a batch retried after
        its commit succeeded but the reply was lost (the database went away) is not an error.
        """
        rows = []
        for owner_id, owner_blocks in blocks.items():
            for first, rec in owner_blocks:
                self._check(first, rec)
                rows.append(
                    {
                        self._owner_name: owner_id,
                        "first_cycle": int(first),
                        "n_cycles": int(rec.shape[0]),
                        "data": rec.tobytes(),
                    }
                )
        if rows:
            with self._engine.begin() as conn:
                conn.execute(self._insert_skipping_stored(), rows)

    def _insert_skipping_stored(self) -> Any:
        dialect = self._engine.dialect.name
        if dialect == "postgresql":
            return postgresql.insert(self._row).on_conflict_do_nothing()
        if dialect == "sqlite":
            return sqlite.insert(self._row).on_conflict_do_nothing()
        return insert(self._row)  # pragma: no cover - the two supported back-ends are above

    def count(self, owner_id: str) -> int:
        """Cycles stored for ``owner_id``."""
        with self._engine.connect() as conn:
            total = conn.execute(
                select(func.coalesce(func.sum(self._row.n_cycles), 0)).where(
                    self._owner == owner_id
                )
            ).scalar_one()
        return int(total)

    def query(
        self, owner_id: str, from_cycle: int = 0, to_cycle: int | None = None
    ) -> NDArray[Any]:
        """Records with ``from_cycle <= nCycle < to_cycle`` (no upper end if None), sorted."""
        upper = to_cycle if to_cycle is not None else 2**62
        parts = []
        for first, n, data in self._fetch(owner_id, from_cycle, upper):
            rec = self._decode(first, n, data)
            lo = max(from_cycle - first, 0)
            hi = min(upper - first, n)
            if hi > lo:
                parts.append(rec[lo:hi])
        if not parts:
            return np.empty(0, dtype=self.dtype)
        return np.concatenate(parts)

    def _fetch(self, owner_id: str, lo: int, hi: int) -> list[tuple[int, int, bytes]]:
        """Rows of blocks overlapping ``[lo, hi)``, ordered by first cycle."""
        # The primary key (owner, first_cycle) serves the range; a block starting up to
        # MAX_BLOCK_CYCLES before lo may still overlap it.
        if self._engine.dialect.name == "postgresql":
            # bytea in binary format: 2.4x faster than psycopg's default hex text for MB-sized
            # ranges (measured 17 vs 40 ms for 7 MB).
            table = self._row.__tablename__
            sql = (
                f"SELECT first_cycle, n_cycles, data FROM {table} WHERE {self._owner_name} = %s "
                "AND first_cycle > %s AND first_cycle < %s AND first_cycle + n_cycles > %s "
                "ORDER BY first_cycle"
            )
            with self._engine.connect() as conn:
                dbapi: Any = conn.connection.dbapi_connection  # a psycopg 3 connection
                cur = dbapi.cursor(binary=True)
                try:
                    cur.execute(sql, (owner_id, lo - MAX_BLOCK_CYCLES, hi, lo))
                    return [(int(a), int(b), bytes(c)) for a, b, c in cur.fetchall()]
                finally:
                    cur.close()
        row = self._row
        stmt = (
            select(row.first_cycle, row.n_cycles, row.data)
            .where(
                self._owner == owner_id,
                row.first_cycle > lo - MAX_BLOCK_CYCLES,
                row.first_cycle < hi,
                row.first_cycle + row.n_cycles > lo,
            )
            .order_by(row.first_cycle)
        )
        with self._engine.connect() as conn:
            return [(int(a), int(b), bytes(c)) for a, b, c in conn.execute(stmt)]

    def _decode(self, first: int, n: int, data: bytes) -> NDArray[Any]:
        if len(data) != n * self.dtype.itemsize:
            raise HistoryError(
                f"stored block at cycle {first}: {len(data)} bytes, expected {n} records "
                f"of {self.dtype.itemsize} bytes"
            )
        rec = np.frombuffer(data, dtype=self.dtype)
        if rec["nCycle"][0] != first or (
            n > 1 and np.any(np.diff(rec["nCycle"].astype(np.int64)) != 1)
        ):
            raise HistoryError(f"stored block at cycle {first}: cycle indices are not contiguous")
        return rec

    def gaps(self, owner_id: str, expected_cycles: int | None = None) -> list[tuple[int, int]]:
        """Missing cycle ranges ``[from, to)`` between stored blocks (and up to ``expected``)."""
        stmt = (
            select(self._row.first_cycle, self._row.n_cycles)
            .where(self._owner == owner_id)
            .order_by(self._row.first_cycle)
        )
        with self._engine.connect() as conn:
            rows = [(int(first), int(n)) for first, n in conn.execute(stmt)]
        return block_gaps(rows, expected_cycles)

    def delete(self, owner_id: str) -> None:
        with self._engine.begin() as conn:
            conn.execute(delete(self._row).where(self._owner == owner_id))


class HistoryWriter:
    """Write-behind buffer: blocks are queued and stored by :meth:`flush`, all pending blocks of
    all jobs in one transaction (group commit). When the database is unavailable the blocks stay
    queued, nothing is lost, and the next flush retries; past ``max_pending_cycles`` (queued plus
    the batch a flush is writing) the writer reports overflow so the caller can fail the job
    cleanly instead of growing without bound. :meth:`add` never waits on the database (a flush
    holds the queue's lock only to take the batch). Thread-safe.
    """

    def __init__(self, store: BlockStore, max_pending_cycles: int = 2_000_000) -> None:
        self._store = store
        self._lock = threading.Lock()
        # Held for a whole flush: when flush() returns, everything queued before the call is
        # committed, including a batch another thread's flush had already taken.
        self._flush_lock = threading.Lock()
        self._pending: list[tuple[str, int, NDArray[Any]]] = []
        self._pending_cycles = 0
        self._inflight_cycles = 0
        self._owners: dict[str, int] = {}
        """Blocks not yet committed (queued or in a flush) per owner."""
        self.max_pending_cycles = max_pending_cycles
        self.last_error: str | None = None
        self.written_cycles = 0

    @property
    def pending_cycles(self) -> int:
        """Cycles not yet committed: queued plus those of a flush in progress."""
        return self._pending_cycles + self._inflight_cycles

    @property
    def overflowing(self) -> bool:
        return self.pending_cycles > self.max_pending_cycles

    def has_pending(self, owner_id: str) -> bool:
        """Whether blocks of ``owner_id`` are still to be committed."""
        with self._lock:
            return owner_id in self._owners

    def add(self, owner_id: str, first_cycle: int, records: NDArray[Any]) -> None:
        """Queue one block (validated now, so a bad block never reaches the queue)."""
        self._store.check(first_cycle, records)
        with self._lock:
            self._pending.append((owner_id, first_cycle, records))
            self._pending_cycles += records.shape[0]
            self._owners[owner_id] = self._owners.get(owner_id, 0) + 1

    def flush(self) -> int:
        """Store everything queued in one transaction; returns cycles written (0 on failure)."""
        with self._flush_lock:
            return self._flush()

    def _flush(self) -> int:
        with self._lock:
            batch = self._pending
            self._pending = []
            n = self._pending_cycles
            self._pending_cycles = 0
            self._inflight_cycles = n
        if not batch:
            return 0
        by_owner: dict[str, list[tuple[int, NDArray[Any]]]] = {}
        for owner, first, rec in batch:
            by_owner.setdefault(owner, []).append((first, rec))
        try:
            self._store.append_grouped(by_owner)
        except Exception as exc:  # the database may be down: keep everything for the retry
            with self._lock:
                self._pending = batch + self._pending
                self._pending_cycles += n
                self._inflight_cycles = 0
            self.last_error = f"{type(exc).__name__}: {exc}"
            return 0
        with self._lock:
            self._inflight_cycles = 0
            for owner, blocks in by_owner.items():
                left = self._owners[owner] - len(blocks)
                if left:
                    self._owners[owner] = left
                else:
                    del self._owners[owner]
        self.last_error = None
        self.written_cycles += n
        return n


def sample_store(engine: Engine) -> BlockStore:
    """Measured samples of jobs."""
    return BlockStore(engine, SampleBlockRow, "job_id", SAMPLE_DTYPE)


def plan_store(engine: Engine) -> BlockStore:
    """Planned command records of plans."""
    return BlockStore(engine, PlanBlockRow, "plan_id", COMMAND_DTYPE)
