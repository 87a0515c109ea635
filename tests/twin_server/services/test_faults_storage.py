"""The write-behind path while the database fails (SQLite, no processes): samples and job states
stay queued, nothing is stored twice on a retry, a final state waits for its job's samples."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy import Engine

from shared.ads_contract import SAMPLE_DTYPE
from twin_server.db.engine import make_engine, upgrade
from twin_server.db.models import JobRow, MachineRow, ToolpathRow
from twin_server.history import HistoryWriter, block_gaps, sample_store
from twin_server.repositories.jobs import JobRepository
from twin_server.services.jobs import JobRowWriter


def samples(first: int, n: int) -> np.ndarray:
    rec = np.zeros(n, dtype=SAMPLE_DTYPE)
    rec["nCycle"] = np.arange(first, first + n)
    return rec


@pytest.fixture()
def engine(tmp_path: Path) -> Iterator[Engine]:
    url = f"sqlite:///{tmp_path / 'faults.sqlite'}"
    upgrade(url)
    eng = make_engine(url)
    machine = {"id": "m1", "name": "m", "machine_file": "x.toml", "ams_net_id": "127.0.0.1.1.1"}
    with eng.begin() as conn:
        conn.execute(sa.insert(MachineRow).values(**machine, host="127.0.0.1", tcp_port=48898))
        conn.execute(
            sa.insert(ToolpathRow).values(id="t1", name="s", format="json", document={}, summary={})
        )
        for job in ("j1", "j2"):
            conn.execute(
                sa.insert(JobRow).values(
                    id=job, machine_id="m1", toolpath_id="t1", mode="none", state="running", gaps=[]
                )
            )
    yield eng
    eng.dispose()


class Outage:
    """Makes the store's inserts fail while ``down`` (the database gone)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, store: Any) -> None:
        self.down = True
        original = store.append_rows  # every insert of the store goes through it

        def append_rows(blocks: Any) -> None:
            if self.down:
                raise sa.exc.OperationalError(
                    "INSERT", {}, Exception("server closed the connection")
                )
            original(blocks)

        monkeypatch.setattr(store, "append_rows", append_rows)


def test_a_retried_batch_is_not_stored_twice(engine: Engine) -> None:
    store = sample_store(engine)
    store.append_many("j1", [(0, samples(0, 100))])
    # The commit went through but its reply was lost: the writer sends the batch again.
    store.append_many("j1", [(0, samples(0, 100)), (100, samples(100, 50))])
    assert store.count("j1") == 150
    assert store.query("j1")["nCycle"].tolist() == list(range(150))


def test_samples_stay_queued_through_an_outage(
    engine: Engine, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = sample_store(engine)
    writer = HistoryWriter(store, max_pending_cycles=250)
    outage = Outage(monkeypatch, store)
    writer.add("j1", 0, samples(0, 200))
    assert writer.flush() == 0 and writer.last_error is not None
    assert writer.pending_cycles == 200 and writer.has_pending("j1") and not writer.overflowing
    writer.add("j1", 200, samples(200, 100))
    assert writer.overflowing  # past the bound: the job is stopped and fails cleanly
    outage.down = False
    assert writer.flush() == 300 and writer.last_error is None
    assert not writer.has_pending("j1") and writer.pending_cycles == 0
    assert store.query("j1")["nCycle"].tolist() == list(range(300))


def test_a_final_state_waits_for_its_samples(engine: Engine) -> None:
    rows = JobRowWriter(JobRepository(engine))
    rows.put("j1", {"progress_pct": 40.0})
    rows.put("j1", {"state": "done", "progress_pct": 100.0}, final=True)
    rows.put("j2", {"progress_pct": 10.0})
    # j1's samples are still queued: only j2's progress is written.
    assert rows.flush(lambda job: job == "j1") == []
    assert rows.pending == 1

    def state(job: str) -> tuple[str, float]:
        with engine.connect() as conn:
            r = conn.execute(sa.select(JobRow.state, JobRow.progress_pct).where(JobRow.id == job))
            state, pct = r.one()
        return str(state), float(pct)

    assert state("j1") == ("running", 0.0) and state("j2") == ("running", 10.0)
    assert rows.flush(lambda job: False) == ["j1"]
    assert state("j1") == ("done", 100.0) and rows.pending == 0


def test_gaps_of_received_blocks() -> None:
    assert block_gaps([(0, 100), (150, 50)], 300) == [(100, 150), (200, 300)]
    assert block_gaps([], 10) == [(0, 10)]
    assert block_gaps([(0, 10)], 10) == []
