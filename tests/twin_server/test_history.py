"""History store on SQLite and on a real PostgreSQL server: schema, blocks, ranges, gaps."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from conftest import fresh_postgres_database
from sqlalchemy import Engine

from shared.ads_contract import SAMPLE_DTYPE
from twin_server.db.engine import SchemaError, check_schema, make_engine, upgrade
from twin_server.db.models import JobRow, MachineRow, SampleBlockRow, ToolpathRow
from twin_server.history import HistoryError, sample_store


def samples(first: int, n: int) -> np.ndarray:
    rec = np.zeros(n, dtype=SAMPLE_DTYPE)
    rec["nCycle"] = np.arange(first, first + n)
    rec["fTtpError"] = np.arange(first, first + n) * 1e-9
    return rec


def seed_job(eng: Engine) -> None:
    """The rows a job's samples refer to: machine m1, toolpath t1, job j1."""
    machine = {"id": "m1", "name": "m", "machine_file": "x.toml", "ams_net_id": "127.0.0.1.1.1"}
    with eng.begin() as conn:
        conn.execute(sa.insert(MachineRow).values(**machine, host="127.0.0.1", tcp_port=48898))
        conn.execute(
            sa.insert(ToolpathRow).values(id="t1", name="s", format="json", document={}, summary={})
        )
        conn.execute(
            sa.insert(JobRow).values(
                id="j1", machine_id="m1", toolpath_id="t1", mode="none", state="running", gaps=[]
            )
        )


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.e2e)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'history.sqlite'}"
    return fresh_postgres_database(request.getfixturevalue("postgres_url"))


@pytest.fixture()
def engine(db_url: str) -> Iterator[Engine]:
    upgrade(db_url)
    eng = make_engine(db_url)
    seed_job(eng)
    yield eng
    eng.dispose()


def test_schema_check_refuses_empty_then_accepts_head(db_url: str) -> None:
    eng = make_engine(db_url)
    with pytest.raises(SchemaError, match="alembic upgrade head"):
        check_schema(eng)
    upgrade(db_url)
    check_schema(eng)
    eng.dispose()


def test_blocks_round_trip_and_ranges(engine: Engine) -> None:
    store = sample_store(engine)
    store.append_many(
        "j1", [(0, samples(0, 500)), (500, samples(500, 500)), (1000, samples(1000, 37))]
    )
    assert store.count("j1") == 1037
    got = store.query("j1", 250, 760)
    assert got["nCycle"].tolist() == list(range(250, 760))
    assert np.array_equal(got, samples(250, 510))
    assert store.query("j1")["nCycle"].tolist() == list(range(1037))
    assert store.query("j1", 2000, 3000).size == 0
    assert store.gaps("j1", expected_cycles=1037) == []


def test_gaps_are_reported(engine: Engine) -> None:
    store = sample_store(engine)
    store.append_many("j1", [(0, samples(0, 100)), (250, samples(250, 50))])
    assert store.gaps("j1", expected_cycles=400) == [(100, 250), (300, 400)]


def test_bad_blocks_rejected_nothing_half_stored(engine: Engine) -> None:
    store = sample_store(engine)
    bad = samples(100, 10)
    bad["nCycle"][5] = 999
    with pytest.raises(HistoryError, match="not contiguous"):
        store.append_many("j1", [(0, samples(0, 100)), (100, bad)])
    assert store.count("j1") == 0  # the good block of the same call was not stored either
    with pytest.raises(HistoryError, match="dtype"):
        store.append_many("j1", [(0, np.zeros(3))])


def test_corrupt_row_detected_when_read(engine: Engine) -> None:
    store = sample_store(engine)
    store.append_many("j1", [(0, samples(0, 10))])
    with engine.begin() as conn:
        conn.execute(sa.update(SampleBlockRow).values(data=bytes(17)))
    with pytest.raises(HistoryError, match="17 bytes, expected 10 records"):
        store.query("j1")


@pytest.mark.e2e
def test_writer_buffers_while_postgres_is_down_and_loses_nothing(
    tmp_path: Path, repo_root: Path
) -> None:
    """A real outage: the server is stopped mid-ingest; blocks queue up and land after restart."""
    import socket
    import subprocess
    import tempfile

    from twin_server.history import HistoryWriter

    script = str(repo_root / "scripts" / "pg-throwaway")
    pg_dir = tempfile.mkdtemp(prefix="ct-pg-outage-")  # under /tmp: the postgres user can reach it
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    start = subprocess.run([script, "start", pg_dir, str(port)], capture_output=True, text=True)
    if start.returncode != 0:
        msg = f"cannot start PostgreSQL here: {start.stderr[-200:]}"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    url = start.stdout.strip().splitlines()[-1]
    bin_dir = sorted(Path("/usr/lib/postgresql").glob("*/bin"))[-1]
    pg_ctl = [str(bin_dir / "pg_ctl"), "-D", f"{pg_dir}/data", "-w"]
    as_pg = ["runuser", "-u", "postgres", "--"]
    try:
        upgrade(url)
        eng = make_engine(url)
        seed_job(eng)
        writer = HistoryWriter(sample_store(eng))
        writer.add("j1", 0, samples(0, 100))
        assert writer.flush() == 100
        subprocess.run([*as_pg, *pg_ctl, "-m", "fast", "stop"], check=True, capture_output=True)
        writer.add("j1", 100, samples(100, 100))
        writer.add("j1", 200, samples(200, 100))
        assert writer.flush() == 0  # the server is down: nothing written, nothing dropped
        assert writer.pending_cycles == 200 and writer.last_error
        subprocess.run(
            [
                *as_pg,
                *pg_ctl,
                "-l",
                f"{pg_dir}/server.log",
                "-o",
                f"-c listen_addresses=127.0.0.1 -p {port} -k {pg_dir}",
                "start",
            ],
            check=True,
            capture_output=True,
        )
        # No dispose: the engine's pool_pre_ping must replace the dead pooled connections.
        assert writer.flush() == 200
        store = sample_store(eng)
        assert store.query("j1")["nCycle"].tolist() == list(range(300))
        eng.dispose()
    finally:
        subprocess.run([script, "stop", pg_dir], check=False)
