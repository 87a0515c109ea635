"""Partitioned sample history (PostgreSQL) and its retention, against SQLite's plain table:
where inserts land, the default partition, range queries, retention, the 0003 migration, and the
writer's merged rows under a lost commit reply."""

from __future__ import annotations

import json
import random
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from conftest import fresh_postgres_database
from sqlalchemy import Engine

from shared.ads_contract import SAMPLE_DTYPE
from twin_server.db.engine import make_engine, upgrade
from twin_server.db.models import JobRow, MachineRow, ToolpathRow
from twin_server.history import (
    DEFAULT_PARTITION,
    BlockStore,
    HistoryMaintenance,
    HistoryWriter,
    SamplesExpiredError,
    day_of,
    sample_store,
)
from twin_server.services.jobs import stored_job_document

NOW = datetime.now(UTC)


def samples(first: int, n: int) -> np.ndarray:
    rec = np.zeros(n, dtype=SAMPLE_DTYPE)
    rec["nCycle"] = np.arange(first, first + n)
    rec["fTtpError"] = np.arange(first, first + n) * 1e-9
    rec["fAxisAct"][:, 0] = np.sin(np.arange(first, first + n) * 1e-3)
    return rec


def seed(eng: Engine) -> None:
    machine = {"id": "m1", "name": "m", "machine_file": "x.toml", "ams_net_id": "127.0.0.1.1.1"}
    with eng.begin() as conn:
        conn.execute(sa.insert(MachineRow).values(**machine, host="127.0.0.1", tcp_port=48898))
        conn.execute(
            sa.insert(ToolpathRow).values(id="t1", name="s", format="json", document={}, summary={})
        )


def add_job(eng: Engine, job_id: str, created: datetime, *, finished: bool = True) -> None:
    with eng.begin() as conn:
        conn.execute(
            sa.insert(JobRow).values(
                id=job_id, machine_id="m1", toolpath_id="t1", mode="none",
                state="done" if finished else "running", gaps=[], created_at=created,
                finished_at=created + timedelta(minutes=5) if finished else None,
            )
        )  # fmt: skip


def partition_of(eng: Engine, job_id: str) -> set[str]:
    with eng.connect() as conn:
        rows = conn.execute(
            sa.text(
                "SELECT DISTINCT tableoid::regclass::text FROM sample_blocks WHERE job_id = :j"
            ),
            {"j": job_id},
        )
        return {r[0] for r in rows}


@pytest.fixture()
def pg_url(postgres_url: str) -> str:
    return fresh_postgres_database(postgres_url)


@pytest.fixture()
def pg(pg_url: str) -> Iterator[Engine]:
    upgrade(pg_url)
    eng = make_engine(pg_url)
    seed(eng)
    yield eng
    eng.dispose()


@pytest.fixture()
def lite(tmp_path: Path) -> Iterator[Engine]:
    url = f"sqlite:///{tmp_path / 'history.sqlite'}"
    upgrade(url)
    eng = make_engine(url)
    seed(eng)
    yield eng
    eng.dispose()


# ---------------------------------------------------------------------------- partitions
@pytest.mark.e2e
def test_inserts_land_in_their_jobs_day_partition(pg: Engine) -> None:
    HistoryMaintenance(pg, None, days_ahead=2).run_once()
    today, tomorrow = day_of(NOW), day_of(NOW) + timedelta(days=1)
    add_job(pg, "today", today + timedelta(hours=1))
    add_job(pg, "tomorrow", tomorrow + timedelta(hours=23, minutes=59))
    store = sample_store(pg)
    # One job's blocks always share a partition, however long it runs.
    store.append_many("today", [(0, samples(0, 100)), (100, samples(100, 50))])
    store.append_many("tomorrow", [(0, samples(0, 10))])
    assert partition_of(pg, "today") == {f"sample_blocks_p{today:%Y%m%d}"}
    assert partition_of(pg, "tomorrow") == {f"sample_blocks_p{tomorrow:%Y%m%d}"}


@pytest.mark.e2e
def test_a_missing_partition_loses_no_insert_and_is_filled_when_made(pg: Engine) -> None:
    later = day_of(NOW) + timedelta(days=40)  # far beyond the partitions made ahead
    add_job(pg, "later", later + timedelta(hours=2))
    store = sample_store(pg)
    store.append_many("later", [(0, samples(0, 300)), (300, samples(300, 200))])
    assert partition_of(pg, "later") == {DEFAULT_PARTITION}
    assert store.query("later", 250, 420)["nCycle"].tolist() == list(range(250, 420))

    report = HistoryMaintenance(pg, None, days_ahead=0).run_once(now=later + timedelta(hours=3))
    name = f"sample_blocks_p{later:%Y%m%d}"
    assert report.created == (name,) and report.moved_rows == 2
    assert partition_of(pg, "later") == {name}
    assert np.array_equal(store.query("later"), samples(0, 500))
    assert HistoryMaintenance(pg, None, days_ahead=0).run_once(now=later).created == ()


@pytest.mark.e2e
def test_range_query_prunes_to_the_jobs_partition_and_seeks_the_key(pg: Engine) -> None:
    HistoryMaintenance(pg, None, days_ahead=3).run_once()
    created = day_of(NOW) + timedelta(hours=5)
    store = sample_store(pg)
    block = [(k, samples(k, 10)) for k in range(0, 1000, 10)]
    for j in range(20):  # enough rows in the partition for an index to beat a scan
        add_job(pg, f"j{j}", created + timedelta(seconds=j))
    store.append_grouped({f"j{j}": block for j in range(20)})
    with pg.connect() as conn:
        conn.execute(sa.text("ANALYZE sample_blocks"))
        plan = conn.execute(
            sa.text(
                "EXPLAIN (FORMAT JSON) SELECT first_cycle, n_cycles, data FROM sample_blocks "
                "WHERE job_id = :j AND job_created_at = :t AND first_cycle > :lo - 8192 "
                "AND first_cycle < :hi AND first_cycle + n_cycles > :lo ORDER BY first_cycle"
            ),
            {"j": "j1", "t": created + timedelta(seconds=1), "lo": 200, "hi": 300},
        ).scalar_one()
    nodes: list[dict[str, Any]] = []

    def walk(node: dict[str, Any]) -> None:
        nodes.append(node)
        for child in node.get("Plans", []):
            walk(child)

    walk((plan if isinstance(plan, list) else json.loads(plan))[0]["Plan"])
    scanned = [n for n in nodes if "Relation Name" in n]
    assert [n["Relation Name"] for n in scanned] == [f"sample_blocks_p{created:%Y%m%d}"]
    assert scanned[0]["Node Type"] in ("Index Scan", "Bitmap Heap Scan")
    cond = json.dumps(nodes)
    assert "job_id" in cond and "first_cycle" in cond


def blocks_for_comparison() -> list[tuple[int, np.ndarray]]:
    """Blocks of mixed sizes with two holes, as the runner and the writer make them."""
    rng = random.Random(16)
    out, first = [], 0
    while first < 20_000:
        n = rng.choice((1, 7, 10, 100, 512, 4096))
        if rng.random() < 0.02:
            first += rng.randint(1, 300)  # a gap: cycles the controller lost
        out.append((first, samples(first, n)))
        first += n
    return out


@pytest.mark.e2e
def test_range_queries_match_sqlite(pg: Engine, lite: Engine) -> None:
    blocks = blocks_for_comparison()
    stores: list[BlockStore] = []
    for eng in (pg, lite):
        add_job(eng, "j1", NOW)
        store = sample_store(eng)
        writer = HistoryWriter(store)
        for k, (first, rec) in enumerate(blocks):
            writer.add("j1", first, rec)
            if k % 17 == 0:
                writer.flush()  # rows of merged blocks, as the server stores them
        writer.flush()
        stores.append(store)
    rng = random.Random(3)
    ranges = [(0, None), (0, 1), (19_990, 30_000), (5_000, 5_000)]
    ranges += [(lo, lo + rng.randint(1, 3000)) for lo in rng.sample(range(21_000), 40)]
    for lo, hi in ranges:
        a, b = (s.query("j1", lo, hi) for s in stores)
        assert np.array_equal(a, b), (lo, hi)
    for s in stores:
        assert s.count("j1") == stores[1].count("j1")
        assert s.gaps("j1", 21_000) == stores[1].gaps("j1", 21_000)


# ---------------------------------------------------------------------------- retention
def seed_ages(eng: Engine) -> dict[str, datetime]:
    """Jobs 10 and 5 days old (finished), one 9 days old still running, one of today."""
    jobs = {
        "old": NOW - timedelta(days=10),
        "older_open": NOW - timedelta(days=9),
        "mid": NOW - timedelta(days=5),
        "new": NOW,
    }
    for job_id, created in jobs.items():
        add_job(eng, job_id, created, finished=job_id != "older_open")
    return jobs


def fill(eng: Engine, jobs: dict[str, datetime]) -> None:
    store = sample_store(eng)
    for job_id in jobs:
        store.append_many(job_id, [(k, samples(k, 10)) for k in range(0, 70, 10)])


@pytest.mark.e2e
def test_retention_drops_old_partitions_and_keeps_new(pg: Engine) -> None:
    jobs = seed_ages(pg)
    for created in jobs.values():  # the day partitions the server had made at the time
        HistoryMaintenance(pg, None, days_ahead=0).run_once(now=created)
    fill(pg, jobs)
    store = sample_store(pg)

    maint = HistoryMaintenance(pg, 3.0)
    report = maint.run_once()
    # The running job of 9 days ago holds the cut at its day: nothing of it or after is removed.
    assert report.expired_before == day_of(jobs["older_open"])
    assert report.dropped == (f"sample_blocks_p{jobs['old']:%Y%m%d}",)
    with pytest.raises(SamplesExpiredError, match="history retention"):
        store.query("old")
    assert store.expired(jobs["old"]) and not store.expired(jobs["older_open"])
    for job_id in ("older_open", "mid", "new"):
        assert store.query(job_id)["nCycle"].tolist() == list(range(70))

    with pg.begin() as conn:
        conn.execute(sa.update(JobRow).where(JobRow.id == "older_open").values(finished_at=NOW))
    report = maint.run_once()
    assert report.expired_before == day_of(NOW - timedelta(days=3))
    assert set(report.dropped) == {
        f"sample_blocks_p{jobs[j]:%Y%m%d}" for j in ("older_open", "mid")
    }
    for job_id in ("old", "older_open", "mid"):
        with pytest.raises(SamplesExpiredError):
            store.query(job_id)
    assert store.query("new")["nCycle"].tolist() == list(range(70))
    assert f"sample_blocks_p{NOW:%Y%m%d}" in maint.partitions()


@pytest.mark.e2e
def test_retention_empties_the_default_partition_in_batches(pg: Engine) -> None:
    old = NOW - timedelta(days=20)  # no partition was made for that day: the default holds it
    add_job(pg, "old", old)
    add_job(pg, "new", NOW)
    fill(pg, {"old": old, "new": NOW})
    assert partition_of(pg, "old") == {DEFAULT_PARTITION}
    report = HistoryMaintenance(pg, 7.0, purge_batch_rows=3).run_once()
    assert report.purged_rows == 7 and report.dropped == ()
    assert partition_of(pg, "old") == set()
    assert sample_store(pg).query("new").shape[0] == 70


def test_retention_on_sqlite_deletes_in_batches(lite: Engine) -> None:
    jobs = seed_ages(lite)
    fill(lite, jobs)
    store = sample_store(lite)
    maint = HistoryMaintenance(lite, 3.0, purge_batch_rows=2)
    report = maint.run_once()
    assert report.expired_before == day_of(jobs["older_open"])
    assert report.purged_rows == 7 and report.dropped == ()
    with pytest.raises(SamplesExpiredError):
        store.query("old")
    assert store.count("old") == 0 and store.count("mid") == 70
    # The job documents say which samples the retention removed (not a loss).
    cut = store.expired_before()
    with lite.connect() as conn:
        rows = {r.id: dict(r._mapping) for r in conn.execute(sa.select(JobRow))}
    assert stored_job_document(rows["old"], cut)["samples_expired"] is True
    assert stored_job_document(rows["mid"], cut)["samples_expired"] is False
    with lite.begin() as conn:
        conn.execute(sa.update(JobRow).where(JobRow.id == "older_open").values(finished_at=NOW))
    assert maint.run_once().purged_rows == 14  # older_open and mid, from where the last stopped
    assert maint.run_once().purged_rows == 0
    assert store.query("new").shape[0] == 70 and not store.expired(jobs["new"])


def test_retention_setting_must_be_positive(lite: Engine) -> None:
    with pytest.raises(ValueError, match="retention_days"):
        HistoryMaintenance(lite, 0.0)


# ---------------------------------------------------------------------------- migration 0003
def old_schema_rows(url: str) -> Engine:
    """A database at 0002 with two jobs' blocks in the unpartitioned table."""
    upgrade(url, "0002")
    eng = make_engine(url)
    seed(eng)
    add_job(eng, "a", NOW - timedelta(days=2))
    add_job(eng, "b", NOW)
    with eng.begin() as conn:
        for job_id in ("a", "b"):
            for first in range(0, 300, 100):
                conn.execute(
                    sa.text(
                        "INSERT INTO sample_blocks (job_id, first_cycle, n_cycles, data) "
                        "VALUES (:j, :f, 100, :d)"
                    ),
                    {"j": job_id, "f": first, "d": samples(first, 100).tobytes()},
                )
    return eng


@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgresql", marks=pytest.mark.e2e)])
def test_migration_converts_existing_rows(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    else:
        url = fresh_postgres_database(request.getfixturevalue("postgres_url"))
    eng = old_schema_rows(url)
    upgrade(url)
    store = sample_store(eng)
    for job_id in ("a", "b"):
        assert np.array_equal(store.query(job_id), samples(0, 300))
    if backend == "postgresql":
        assert partition_of(eng, "a") == {f"sample_blocks_p{NOW - timedelta(days=2):%Y%m%d}"}
        assert partition_of(eng, "b") == {f"sample_blocks_p{NOW:%Y%m%d}"}
    from alembic import command

    from twin_server.db.engine import alembic_config

    command.downgrade(alembic_config(url), "0002")
    with eng.connect() as conn:
        n = conn.execute(sa.text("SELECT count(*), sum(n_cycles) FROM sample_blocks")).one()
    assert tuple(n) == (6, 600)
    eng.dispose()


# ---------------------------------------------------------------------------- the writer
class LostReply(BlockStore):
    """Commits the first batch, then raises as if the reply had been lost."""

    def __init__(self, inner: BlockStore) -> None:
        self.__dict__.update(inner.__dict__)
        self.lost = False

    def append_rows(self, blocks: dict[str, list[tuple[int, int, bytes]]]) -> None:
        super().append_rows(blocks)
        if not self.lost:
            self.lost = True
            raise ConnectionError("server closed the connection unexpectedly")


def test_writer_merges_blocks_and_a_lost_commit_reply_loses_nothing(lite: Engine) -> None:
    add_job(lite, "j1", NOW)
    store = LostReply(sample_store(lite))
    writer = HistoryWriter(store)
    for first in range(0, 100, 10):
        writer.add("j1", first, samples(first, 10))
    assert writer.flush() == 0 and writer.pending_cycles == 100  # stored, but not known to be
    for first in range(100, 150, 10):  # follow the stored ones: must not be merged into them
        writer.add("j1", first, samples(first, 10))
    assert writer.flush() == 150 and writer.pending_cycles == 0
    assert not writer.has_pending("j1")
    assert np.array_equal(store.query("j1"), samples(0, 150))
    with lite.connect() as conn:
        rows = conn.execute(sa.text("SELECT first_cycle, n_cycles FROM sample_blocks")).all()
    assert sorted(tuple(r) for r in rows) == [(0, 100), (100, 50)]
