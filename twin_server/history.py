"""Per-cycle history in blocks: append measured samples (or planned commands), query ranges,
and keep the sample history's partitions and retention (:class:`HistoryMaintenance`).

A block is one row holding consecutive cycles as raw contract records (``SAMPLE_DTYPE``,
``COMMAND_DTYPE``). Reading validates every row at the boundary: the byte length must match
``n_cycles`` records and the records' own cycle indices must run from ``first_cycle`` on.
Sample blocks also carry their job's creation time, the partition key on PostgreSQL.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Engine, delete, func, insert, select, text, update
from sqlalchemy.dialects import postgresql, sqlite

from shared.ads_contract import COMMAND_DTYPE, SAMPLE_DTYPE
from shared.errors import ContourTwinError
from twin_server.db.models import HistoryRetentionRow, JobRow, PlanBlockRow, SampleBlockRow
from twin_server.services.errors import NotFoundError

log = logging.getLogger(__name__)

MAX_BLOCK_CYCLES = 8192
"""Largest block accepted; range queries look this far back for overlapping blocks."""


OWNER_TIME_CACHE = 4096
"""Owners (jobs) whose creation time a store keeps in memory (it never changes)."""


class HistoryError(ContourTwinError, ValueError):
    """A block that breaks the storage rules (wrong size, non-contiguous cycles)."""


class SamplesExpiredError(NotFoundError):
    """The samples of a job were removed by the history retention (HTTP 404, saying so)."""


@dataclass(frozen=True, slots=True)
class OwnerTime:
    """Blocks that carry their owner's creation time in ``column`` (the partition key), read
    from ``created_at`` of the owner row whose key is ``owner_key``."""

    column: str
    owner_key: Any
    created_at: Any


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
    """Blocks of one kind (samples of jobs, or commands of plans) in one table.

    With ``owner_time`` every block also holds its owner's creation time and every statement
    names it, so PostgreSQL prunes to the owner's partition; the times are looked up once per
    owner (one query for all new owners of a batch) and kept (``OWNER_TIME_CACHE`` owners).
    Such a store also answers for owners whose blocks the retention removed
    (:class:`SamplesExpiredError` instead of an empty range).
    """

    def __init__(
        self,
        engine: Engine,
        row_type: Any,
        owner_column: str,
        dtype: np.dtype[Any],
        owner_time: OwnerTime | None = None,
    ) -> None:
        self._engine = engine
        self._row = row_type
        self._owner = getattr(row_type, owner_column)
        self._owner_name = owner_column
        self.dtype = dtype
        self._owner_time = owner_time
        self._times: dict[str, datetime] = {}
        self._times_lock = threading.Lock()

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
        # Unsigned differences: a step back wraps to a huge value, so "all equal 1" suffices.
        if int(cycles[0]) != first_cycle or (n > 1 and not (np.diff(cycles) == 1).all()):
            raise HistoryError(f"block at cycle {first_cycle}: cycle indices are not contiguous")

    # -- owner times (the partition key)
    def _times_of(self, conn: Connection, owner_ids: Iterable[str]) -> dict[str, datetime]:
        """Creation times of the stored owners among ``owner_ids`` (unknown ones left out)."""
        ot = self._owner_time
        assert ot is not None
        wanted = set(owner_ids)
        with self._times_lock:
            found = {o: self._times[o] for o in wanted if o in self._times}
        missing = wanted - found.keys()
        if missing:
            rows = conn.execute(
                select(ot.owner_key, ot.created_at).where(ot.owner_key.in_(sorted(missing)))
            ).all()
            with self._times_lock:
                for owner, created in rows:
                    found[owner] = created
                    self._times[owner] = created
                while len(self._times) > OWNER_TIME_CACHE:
                    del self._times[next(iter(self._times))]
        return found

    def _time_of(self, conn: Connection, owner_id: str) -> datetime | None:
        return self._times_of(conn, (owner_id,)).get(owner_id)

    def _where(self, owner_id: str, created: datetime | None) -> list[Any]:
        clauses = [self._owner == owner_id]
        if self._owner_time is not None:
            clauses.append(getattr(self._row, self._owner_time.column) == created)
        return clauses

    # -- writes
    def append_many(self, owner_id: str, blocks: Sequence[tuple[int, NDArray[Any]]]) -> None:
        """Insert blocks ``(first_cycle, records)`` in one transaction (all or nothing)."""
        self.append_grouped({owner_id: list(blocks)})

    def append_grouped(self, blocks: dict[str, list[tuple[int, NDArray[Any]]]]) -> None:
        """Insert blocks of several owners in one transaction (all or nothing).

        A block whose (owner, first cycle) is already stored is skipped: a batch retried after
        its commit succeeded but the reply was lost (the database went away) is not an error.
        """
        rows: dict[str, list[tuple[int, int, bytes]]] = {}
        for owner_id, owner_blocks in blocks.items():
            for first, rec in owner_blocks:
                self._check(first, rec)
            rows[owner_id] = [(int(f), int(r.shape[0]), r.tobytes()) for f, r in owner_blocks]
        self.append_rows(rows)

    def append_rows(self, blocks: dict[str, list[tuple[int, int, bytes]]]) -> None:
        """Insert rows ``(first_cycle, n_cycles, raw records)`` of blocks already checked (by
        :meth:`check`), in one transaction, skipping those already stored."""
        if not any(blocks.values()):
            return
        postgres = self._engine.dialect.name == "postgresql"
        with self._engine.connect() as conn:
            if postgres:
                # One statement is atomic by itself: no BEGIN and COMMIT round trips.
                conn = conn.execution_options(isolation_level="AUTOCOMMIT")
            times: dict[str, datetime] = {}
            if self._owner_time is not None:
                times = self._times_of(conn, blocks)
                unknown = sorted(set(blocks) - times.keys())
                if unknown:
                    raise HistoryError(f"blocks for {self._owner_name} {unknown[0]!r}, not stored")
            owners: list[str] = []
            created: list[datetime] = []
            firsts: list[int] = []
            counts: list[int] = []
            data: list[bytes] = []
            for owner_id, owner_blocks in blocks.items():
                for first, n, raw in owner_blocks:
                    owners.append(owner_id)
                    firsts.append(first)
                    counts.append(n)
                    data.append(raw)
                    if self._owner_time is not None:
                        created.append(times[owner_id])
            if postgres:
                self._insert_arrays(conn, owners, created, firsts, counts, data)
                return
            key = self._owner_time.column if self._owner_time is not None else None
            rows = [
                {self._owner_name: o, "first_cycle": f, "n_cycles": n, "data": d}
                for o, f, n, d in zip(owners, firsts, counts, data, strict=True)
            ]
            if key is not None:
                for row, t in zip(rows, created, strict=True):
                    row[key] = t
            conn.execute(self._insert_skipping_stored(), rows)
            conn.commit()

    def _insert_arrays(
        self,
        conn: Connection,
        owners: list[str],
        created: list[datetime],
        firsts: list[int],
        counts: list[int],
        data: list[bytes],
    ) -> None:
        """PostgreSQL: all rows in one statement from arrays (one parse, one round trip; bytea
        sent in binary), instead of one INSERT per row."""
        columns = [self._owner_name]
        arrays = ["%s::varchar[]"]
        params: list[Any] = [owners]
        if self._owner_time is not None:
            columns.append(self._owner_time.column)
            arrays.append("%s::timestamptz[]")
            params.append(created)
        columns += ["first_cycle", "n_cycles", "data"]
        arrays += ["%s::int4[]", "%s::int4[]", "%b::bytea[]"]
        params += [firsts, counts, data]
        sql = (
            f"INSERT INTO {self._row.__tablename__} ({', '.join(columns)}) "
            f"SELECT * FROM unnest({', '.join(arrays)}) ON CONFLICT DO NOTHING"
        )
        dbapi: Any = conn.connection.dbapi_connection  # a psycopg 3 connection
        with dbapi.cursor() as cur:
            cur.execute(sql, params)

    def _insert_skipping_stored(self) -> Any:
        dialect = self._engine.dialect.name
        if dialect == "postgresql":
            return postgresql.insert(self._row).on_conflict_do_nothing()
        if dialect == "sqlite":
            return sqlite.insert(self._row).on_conflict_do_nothing()
        return insert(self._row)  # pragma: no cover - the two supported back-ends are above

    # -- reads
    def count(self, owner_id: str) -> int:
        """Cycles stored for ``owner_id``."""
        with self._engine.connect() as conn:
            created = self._time_of(conn, owner_id) if self._owner_time else None
            total = conn.execute(
                select(func.coalesce(func.sum(self._row.n_cycles), 0)).where(
                    *self._where(owner_id, created)
                )
            ).scalar_one()
        return int(total)

    def query(
        self, owner_id: str, from_cycle: int = 0, to_cycle: int | None = None
    ) -> NDArray[Any]:
        """Records with ``from_cycle <= nCycle < to_cycle`` (no upper end if None), sorted.

        Raises
        ------
        SamplesExpiredError
            The owner's blocks were removed by the retention (see :class:`HistoryMaintenance`).
        """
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
        # The primary key (owner[, its time], first_cycle) serves the range; a block starting up
        # to MAX_BLOCK_CYCLES before lo may still overlap it.
        with self._engine.connect() as conn:
            created = None
            if self._owner_time is not None:
                created = self._time_of(conn, owner_id)
                if created is None:
                    return []
            if self._engine.dialect.name == "postgresql":
                rows = self._fetch_binary(conn, owner_id, created, lo, hi)
            else:
                row = self._row
                stmt = (
                    select(row.first_cycle, row.n_cycles, row.data)
                    .where(
                        *self._where(owner_id, created),
                        row.first_cycle > lo - MAX_BLOCK_CYCLES,
                        row.first_cycle < hi,
                        row.first_cycle + row.n_cycles > lo,
                    )
                    .order_by(row.first_cycle)
                )
                rows = [(int(a), int(b), bytes(c)) for a, b, c in conn.execute(stmt)]
            if created is not None:
                # Read after the rows: a retention that removed them has committed its mark by
                # then (it marks before or with the removal), so a short answer is never silent.
                cutoff = conn.execute(select(HistoryRetentionRow.expired_before)).scalar()
                if cutoff is not None and created < cutoff:
                    raise SamplesExpiredError(
                        f"the samples of {self._owner_name} {owner_id!r} were removed by the "
                        f"history retention (setting TWIN_HISTORY_RETENTION_DAYS): jobs created "
                        f"before {cutoff.isoformat()} keep their document and report only"
                    )
        return rows

    def _fetch_binary(
        self, conn: Connection, owner_id: str, created: datetime | None, lo: int, hi: int
    ) -> list[tuple[int, int, bytes]]:
        # bytea in binary format: 2.4x faster than psycopg's default hex text for MB-sized
        # ranges (measured 17 vs 40 ms for 7 MB).
        table = self._row.__tablename__
        where = f"{self._owner_name} = %s"
        params: list[Any] = [owner_id]
        if self._owner_time is not None:
            where += f" AND {self._owner_time.column} = %s"
            params.append(created)
        sql = (
            f"SELECT first_cycle, n_cycles, data FROM {table} WHERE {where} "
            "AND first_cycle > %s AND first_cycle < %s AND first_cycle + n_cycles > %s "
            "ORDER BY first_cycle"
        )
        dbapi: Any = conn.connection.dbapi_connection  # a psycopg 3 connection
        cur = dbapi.cursor(binary=True)
        try:
            cur.execute(sql, (*params, lo - MAX_BLOCK_CYCLES, hi, lo))
            return [(int(a), int(b), bytes(c)) for a, b, c in cur.fetchall()]
        finally:
            cur.close()

    def expired_before(self) -> datetime | None:
        """The retention's cut: blocks of owners created before it are removed (None: none)."""
        if self._owner_time is None:
            return None
        with self._engine.connect() as conn:
            cutoff: datetime | None = conn.execute(
                select(HistoryRetentionRow.expired_before)
            ).scalar()
        return cutoff

    def expired(self, created_at: datetime) -> bool:
        """Whether the retention has removed the blocks of owners created at ``created_at``."""
        cutoff = self.expired_before()
        return cutoff is not None and created_at < cutoff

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
        with self._engine.connect() as conn:
            created = self._time_of(conn, owner_id) if self._owner_time else None
            stmt = (
                select(self._row.first_cycle, self._row.n_cycles)
                .where(*self._where(owner_id, created))
                .order_by(self._row.first_cycle)
            )
            rows = [(int(first), int(n)) for first, n in conn.execute(stmt)]
        return block_gaps(rows, expected_cycles)

    def delete(self, owner_id: str) -> None:
        with self._engine.begin() as conn:
            created = self._time_of(conn, owner_id) if self._owner_time else None
            conn.execute(delete(self._row).where(*self._where(owner_id, created)))


class HistoryWriter:
    """Write-behind buffer: blocks are queued and stored by :meth:`flush`, all pending blocks of
    all jobs in one transaction (group commit). When the database is unavailable the blocks stay
    queued, nothing is lost, and the next flush retries; past ``max_pending_cycles`` (queued plus
    the batch a flush is writing) the writer reports overflow so the caller can fail the job
    cleanly instead of growing without bound. :meth:`add` never waits on the database (a flush
    holds the queue's lock only to take the batch). Thread-safe.

    A flush stores each owner's consecutive queued blocks as one row (up to
    ``MAX_BLOCK_CYCLES``): the job runner hands over ~10 cycles per poll, and one row per flush
    instead of ten is what lets a fleet's ingest fit the database (bench/history_ingest.py).
    Rows of a failed flush are retried exactly as they were tried, so a retry after a commit
    whose reply was lost skips what was stored and adds nothing to it.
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
        self._sealed: dict[str, list[tuple[int, int, bytes]]] = {}
        """Rows of the last failed flush, stored as they are (under ``_flush_lock``)."""
        self._sealed_cycles = 0
        self._owners: dict[str, int] = {}
        """Cycles not yet committed (queued, sealed or in a flush) per owner."""
        self.max_pending_cycles = max_pending_cycles
        self.last_error: str | None = None
        self.written_cycles = 0

    @property
    def pending_cycles(self) -> int:
        """Cycles not yet committed: queued, kept from a failed flush, or in a flush."""
        return self._pending_cycles + self._inflight_cycles + self._sealed_cycles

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
        n = records.shape[0]
        with self._lock:
            self._pending.append((owner_id, first_cycle, records))
            self._pending_cycles += n
            self._owners[owner_id] = self._owners.get(owner_id, 0) + n

    def flush(self) -> int:
        """Store everything queued in one transaction; returns cycles written (0 on failure)."""
        with self._flush_lock:
            return self._flush()

    def _flush(self) -> int:
        with self._lock:
            batch = self._pending
            self._pending = []
            n = self._pending_cycles + self._sealed_cycles
            self._pending_cycles = 0
            self._sealed_cycles = 0
            self._inflight_cycles = n
        if not batch and not self._sealed:
            return 0
        rows = self._sealed
        self._sealed = {}
        for owner, merged in merge_blocks(batch).items():
            rows.setdefault(owner, []).extend(merged)
        try:
            self._store.append_rows(rows)
        except Exception as exc:  # the database may be down: keep everything for the retry
            self._sealed = rows
            with self._lock:
                self._sealed_cycles = n
                self._inflight_cycles = 0
            self.last_error = f"{type(exc).__name__}: {exc}"
            return 0
        with self._lock:
            self._inflight_cycles = 0
            for owner, blocks in rows.items():
                left = self._owners[owner] - sum(n for _, n, _ in blocks)
                if left:
                    self._owners[owner] = left
                else:
                    del self._owners[owner]
        self.last_error = None
        self.written_cycles += n
        return n


def merge_blocks(
    blocks: Iterable[tuple[str, int, NDArray[Any]]],
) -> dict[str, list[tuple[int, int, bytes]]]:
    """Checked blocks ``(owner, first_cycle, records)`` as rows ``(first_cycle, n_cycles, raw
    records)`` grouped by owner in order, each run of consecutive blocks joined into one row of
    at most ``MAX_BLOCK_CYCLES`` cycles (joined as bytes: concatenating structured arrays costs
    more than the whole insert)."""
    runs: dict[str, list[list[Any]]] = {}
    for owner, first, rec in blocks:
        owner_runs = runs.setdefault(owner, [])
        last = owner_runs[-1] if owner_runs else None
        n = rec.shape[0]
        if last is not None and last[0] + last[1] == first and last[1] + n <= MAX_BLOCK_CYCLES:
            last[1] += n
            last[2].append(rec.tobytes())
        else:
            owner_runs.append([first, n, [rec.tobytes()]])
    return {
        owner: [(int(first), int(n), b"".join(parts)) for first, n, parts in owner_runs]
        for owner, owner_runs in runs.items()
    }


def sample_store(engine: Engine) -> BlockStore:
    """Measured samples of jobs (each block carries its job's ``created_at``)."""
    owner_time = OwnerTime("job_created_at", JobRow.id, JobRow.created_at)
    return BlockStore(engine, SampleBlockRow, "job_id", SAMPLE_DTYPE, owner_time)


def plan_store(engine: Engine) -> BlockStore:
    """Planned command records of plans."""
    return BlockStore(engine, PlanBlockRow, "plan_id", COMMAND_DTYPE)


# ---------------------------------------------------------------------------- maintenance
PARTITION_PREFIX = "sample_blocks_p"
"""Day partitions are ``sample_blocks_pYYYYMMDD`` (UTC day of the jobs' creation)."""
DEFAULT_PARTITION = "sample_blocks_default"
PARTITION_NAME = re.compile(rf"^{PARTITION_PREFIX}(\d{{8}})$")
MAINTENANCE_LOCK = 0x7769_6E48_6973  # pg_advisory_lock key: one replica maintains at a time
DAYS_AHEAD = 3
MAINTENANCE_INTERVAL_S = 3600.0
PURGE_BATCH_ROWS = 500
"""Rows one purge transaction deletes (SQLite's writer lock and PostgreSQL's row locks stay
short; a block is at most MAX_BLOCK_CYCLES samples)."""
LOCK_TIMEOUT_S = 2.0
"""PostgreSQL: longest wait for the table locks of a partition change; a busy table makes the
change wait for the next run instead of stalling ingest behind the lock request."""


def day_of(t: datetime) -> datetime:
    """The start of ``t``'s UTC day."""
    return t.astimezone(UTC).replace(hour=0, minute=0, second=0, microsecond=0)


@dataclass(frozen=True, slots=True)
class MaintenanceReport:
    """What one maintenance run did. ``created``/``dropped``: day partitions made and removed
    (PostgreSQL); ``moved_rows``: rows taken out of the default partition into a new day's;
    ``purged_rows``: rows deleted in batches (SQLite, and PostgreSQL's default partition);
    ``expired_before``: jobs created before it have no samples any more (None: none removed);
    ``skipped``: another replica was running the maintenance."""

    created: tuple[str, ...] = ()
    dropped: tuple[str, ...] = ()
    moved_rows: int = 0
    purged_rows: int = 0
    expired_before: datetime | None = None
    skipped: bool = False


class HistoryMaintenance:
    """The sample history's partitions ahead and its retention, run at start and then every
    ``interval_s`` by a daemon thread (:meth:`start`, :meth:`stop`), or once (:meth:`run_once`).

    PostgreSQL: a partition per UTC day from today to ``days_ahead`` days ahead (rows of such a
    day that reached the default partition meanwhile are moved into it); with a retention,
    the day partitions wholly older than it are dropped and rows of such jobs left in the
    default partition are deleted in batches. SQLite: the retention deletes rows in batches.
    The retention cut is a UTC day boundary and never passes an unfinished job (one without
    ``finished_at``), and it is marked (``history_retention``) before or with the removal, so
    readers of a removed job get :class:`SamplesExpiredError`. Replicas of a fleet may all run
    it: a PostgreSQL advisory lock lets one at a time do the work.
    """

    def __init__(
        self,
        engine: Engine,
        retention_days: float | None,
        *,
        days_ahead: int = DAYS_AHEAD,
        interval_s: float = MAINTENANCE_INTERVAL_S,
        purge_batch_rows: int = PURGE_BATCH_ROWS,
        lock_timeout_s: float = LOCK_TIMEOUT_S,
    ) -> None:
        if retention_days is not None and not retention_days > 0:
            raise ValueError(f"retention_days must be > 0 or None, got {retention_days}")
        self._engine = engine
        self.retention = None if retention_days is None else timedelta(days=retention_days)
        self.days_ahead = days_ahead
        self.interval_s = interval_s
        self.purge_batch_rows = purge_batch_rows
        self._lock_timeout_ms = round(lock_timeout_s * 1000)
        self._postgres = engine.dialect.name == "postgresql"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_report: MaintenanceReport | None = None
        self.last_error: str | None = None

    # -- lifecycle
    def start(self) -> None:
        """Make today's and the next days' partitions now (so ingest lands in them), then run
        the whole maintenance in a thread, at once and every ``interval_s``."""
        try:
            self.run_once(retention=False)
        except Exception as exc:  # the default partition takes every insert meanwhile
            self.last_error = f"{type(exc).__name__}: {exc}"
            log.warning("history maintenance at start failed (retried): %s", self.last_error)
        self._thread = threading.Thread(target=self._loop, daemon=True, name="history-maint")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                report = self.run_once()
                self.last_error = None
                if report.created or report.dropped or report.purged_rows:
                    log.info("history maintenance: %s", report)
            except Exception as exc:  # the database may be down: the next run retries
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.warning("history maintenance failed (retried): %s", self.last_error)
            self._stop.wait(self.interval_s)

    # -- one run
    def run_once(self, now: datetime | None = None, *, retention: bool = True) -> MaintenanceReport:
        """Partitions ahead, then (``retention``) the retention, as of ``now`` (default: the
        database clock on PostgreSQL, this host's on SQLite)."""
        with self._engine.connect() as conn:
            if not self._postgres:
                now = now or datetime.now(UTC)
                report = MaintenanceReport()
                if retention and self.retention is not None:
                    report = self._retention(conn, now, ())
                self.last_report = report
                return report
            if not conn.execute(
                text("SELECT pg_try_advisory_lock(:k)"), {"k": MAINTENANCE_LOCK}
            ).scalar():
                conn.commit()
                return MaintenanceReport(skipped=True)
            conn.commit()
            try:
                if now is None:
                    now = conn.execute(text("SELECT now()")).scalar_one()
                    conn.commit()
                created, moved = self._partitions_ahead(conn, now)
                report = MaintenanceReport(created=created, moved_rows=moved)
                if retention and self.retention is not None:
                    report = self._retention(conn, now, created, moved)
                self.last_report = report
                return report
            finally:
                conn.rollback()
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": MAINTENANCE_LOCK})
                conn.commit()

    def partitions(self) -> dict[str, datetime | None]:
        """PostgreSQL: the sample partitions by name and the UTC day each holds (None: the
        default partition); empty on SQLite."""
        if not self._postgres:
            return {}
        with self._engine.connect() as conn:
            return self._partition_days(conn)

    @staticmethod
    def _partition_days(conn: Connection) -> dict[str, datetime | None]:
        names = conn.execute(
            text(
                "SELECT c.relname FROM pg_inherits i JOIN pg_class c ON c.oid = i.inhrelid "
                "WHERE i.inhparent = 'sample_blocks'::regclass"
            )
        ).scalars()
        out: dict[str, datetime | None] = {}
        for name in names:
            m = PARTITION_NAME.match(name)
            if m:
                out[name] = datetime.strptime(m.group(1), "%Y%m%d").replace(tzinfo=UTC)
            elif name == DEFAULT_PARTITION:
                out[name] = None
        return out

    def _partitions_ahead(self, conn: Connection, now: datetime) -> tuple[tuple[str, ...], int]:
        existing = self._partition_days(conn)
        conn.commit()
        today = day_of(now)
        created = []
        moved = 0
        for k in range(self.days_ahead + 1):
            day = today + timedelta(days=k)
            name = f"{PARTITION_PREFIX}{day:%Y%m%d}"
            if name in existing:
                continue
            moved += self._make_partition(conn, name, day)
            created.append(name)
        return tuple(created), moved

    def _make_partition(self, conn: Connection, name: str, day: datetime) -> int:
        """Create ``name`` for ``day``: made apart and attached, which locks the parent table
        only against other schema changes (ingest and queries go on); rows of that day in the
        default partition are moved into it first (the attach requires it). One transaction."""
        lo = f"'{day:%Y-%m-%d} 00:00:00+00'"
        hi = f"'{day + timedelta(days=1):%Y-%m-%d} 00:00:00+00'"
        conn.execute(text(f"SET LOCAL lock_timeout = {self._lock_timeout_ms}"))
        conn.execute(
            text(f"CREATE TABLE {name} (LIKE sample_blocks INCLUDING DEFAULTS INCLUDING STORAGE)")
        )
        conn.execute(
            text(
                f"ALTER TABLE {name} ADD CONSTRAINT ck_{name}_range CHECK "
                f"(job_created_at >= {lo} AND job_created_at < {hi})"
            )
        )
        # No insert may route a row of this day to the default partition until the attach.
        conn.execute(text(f"LOCK TABLE {DEFAULT_PARTITION} IN ACCESS EXCLUSIVE MODE"))
        moved = conn.execute(
            text(
                f"WITH moved AS (DELETE FROM {DEFAULT_PARTITION} WHERE job_created_at >= {lo} "
                f"AND job_created_at < {hi} RETURNING *) INSERT INTO {name} SELECT * FROM moved"
            )
        ).rowcount
        bounds = f"FOR VALUES FROM ({lo}) TO ({hi})"
        conn.execute(text(f"ALTER TABLE sample_blocks ATTACH PARTITION {name} {bounds}"))
        conn.execute(text(f"ALTER TABLE {name} DROP CONSTRAINT ck_{name}_range"))
        conn.commit()
        return int(moved)

    def _cutoff(self, conn: Connection, now: datetime) -> datetime:
        """The retention's cut: the UTC day boundary ``retention`` before ``now``, or the day of
        the oldest unfinished job if earlier (its samples are still being written)."""
        assert self.retention is not None
        cut = day_of(now - self.retention)
        oldest_open = conn.execute(
            select(func.min(JobRow.created_at)).where(JobRow.finished_at.is_(None))
        ).scalar()
        if oldest_open is not None:
            cut = min(cut, day_of(oldest_open))
        return cut

    def _retention(
        self, conn: Connection, now: datetime, created: tuple[str, ...], moved: int = 0
    ) -> MaintenanceReport:
        cut = self._cutoff(conn, now)
        marks = conn.execute(
            select(HistoryRetentionRow.expired_before, HistoryRetentionRow.purged_before)
        ).first()
        expired_before = cut if marks is None or marks[0] is None else max(marks[0], cut)
        purged_before = None if marks is None else marks[1]
        dropped = []
        if self._postgres:
            conn.execute(text(f"SET LOCAL lock_timeout = {self._lock_timeout_ms}"))
            for name, day in sorted(self._partition_days(conn).items()):
                if day is not None and day + timedelta(days=1) <= expired_before:
                    conn.execute(text(f"DROP TABLE {name}"))
                    dropped.append(name)
        self._mark(conn, expired_before=expired_before, exists=marks is not None)
        conn.commit()  # the mark with the drops: readers never see a silent hole
        purged = 0
        if purged_before is None or purged_before < expired_before:
            purged = self._purge(conn, purged_before, expired_before)
            self._mark(conn, purged_before=expired_before, exists=True)
            conn.commit()
        return MaintenanceReport(
            created=created,
            dropped=tuple(dropped),
            moved_rows=moved,
            purged_rows=purged,
            expired_before=expired_before,
        )

    @staticmethod
    def _mark(conn: Connection, *, exists: bool, **values: datetime) -> None:
        row = HistoryRetentionRow
        values_now: dict[str, Any] = {**values, "updated_at": datetime.now(UTC)}
        if exists:
            conn.execute(update(row).where(row.id == 1).values(**values_now))
        else:
            conn.execute(insert(row).values(id=1, **values_now))

    def _purge(self, conn: Connection, since: datetime | None, until: datetime) -> int:
        """Delete the blocks of jobs created in ``[since, until)``, ``purge_batch_rows`` per
        transaction (on PostgreSQL only the default partition still holds such rows)."""
        jobs = select(JobRow.id, JobRow.created_at).where(JobRow.created_at < until)
        if since is not None:
            jobs = jobs.where(JobRow.created_at >= since)
        todo = conn.execute(jobs).all()
        conn.commit()
        row = SampleBlockRow
        total = 0
        for job_id, created in todo:
            owner = (row.job_id == job_id, row.job_created_at == created)
            batch = select(row.first_cycle).where(*owner).limit(self.purge_batch_rows)
            while True:
                n = conn.execute(delete(row).where(*owner, row.first_cycle.in_(batch))).rowcount
                conn.commit()
                total += int(n)
                if n < self.purge_batch_rows:
                    break
        return total
