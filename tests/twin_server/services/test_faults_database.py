"""Recovery from database faults with real processes: a PostgreSQL cluster of this module that
is stopped or frozen (SIGSTOP of its processes, connections left open) mid-job, as a job ends,
and across a job's end for longer than the controller's watchdog and the database timeouts.

After each fault the job reaches its final state with its report and every sample, and the next
job completes; the twin server and the controller run through the whole module. The outages are
3-5 s where the property does not depend on their length; one is 15 s.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
import sqlalchemy as sa
from conftest import free_port
from fault_stack import TERMINAL, FaultStack, poll
from pg_cluster import PgCluster, PgClusterError

pytestmark = pytest.mark.e2e

SHORT_OUTAGE_S = 3.0
LONG_OUTAGE_S = 15.0
TWIN_ENV = {
    # Short database timeouts, so that the long outage crosses each of them and the watchdog.
    "TWIN_DB_CONNECT_TIMEOUT_S": "2",
    "TWIN_DB_POOL_TIMEOUT_S": "2",
    "TWIN_DB_STATEMENT_TIMEOUT_S": "5",
    "TWIN_STORAGE_RETRY_MAX_S": "1",
    "TWIN_FINAL_STATE_WAIT_S": "1",
}


@pytest.fixture(scope="module")
def cluster() -> Iterator[PgCluster]:
    try:
        pg = PgCluster.create(free_port())
    except (PgClusterError, OSError) as exc:
        pytest.skip(f"no PostgreSQL cluster: {exc}")
    try:
        yield pg
    finally:
        pg.close()


@pytest.fixture(scope="module")
def stack(cluster: PgCluster, tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultStack]:
    s = FaultStack(tmp_path_factory.mktemp("faults-db"), cluster.url, **TWIN_ENV)
    try:
        s.start_rt()
        s.start_twin()
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def plan_id(stack: FaultStack) -> str:
    with stack.client() as client:
        return stack.plan(client, stack.upload(client))


@pytest.fixture()
def db(cluster: PgCluster) -> Iterator[PgCluster]:
    """The cluster, back up and thawed after the test whatever happened."""
    try:
        yield cluster
    finally:
        cluster.thaw()
        if cluster.postmaster_pid is None:
            cluster.start()


def stored_row(url: str, job_id: str) -> dict[str, Any]:
    """The job's row as stored (not the twin's memory)."""
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            row = conn.execute(
                sa.text("SELECT state, report, cycles_received FROM jobs WHERE id = :id"),
                {"id": job_id},
            ).one()
        return {"state": row[0], "report": row[1], "cycles_received": row[2]}
    finally:
        engine.dispose()


def wait_stored(url: str, job_id: str, timeout_s: float) -> dict[str, Any]:
    """The job's stored row once its final state is there."""
    return dict(
        poll(
            f"final state of {job_id} stored",
            lambda: (r := stored_row(url, job_id))["state"] in TERMINAL and r,
            timeout_s,
            0.2,
        )
    )


def test_database_stopped_mid_job(stack: FaultStack, plan_id: str, db: PgCluster) -> None:
    with stack.client() as client:
        job = stack.start_job(client, plan_id)
        stack.wait_progress(client, job, 20.0)
        db.stop()
        # Reads of the job are served from memory meanwhile.
        running = stack.job(client, job)
        assert running["state"] in ("running", "done")
        time.sleep(SHORT_OUTAGE_S)  # the outage itself, not a synchronisation
        db.start()
        assert wait_stored(db.url, job, 30)["state"] == "done"
        stack.check_complete(client, job)
        stack.check_complete(client, stack.start_job(client, plan_id))


def test_database_stopped_as_the_job_ends(stack: FaultStack, plan_id: str, db: PgCluster) -> None:
    with stack.client() as client:
        job = stack.start_job(client, plan_id)
        stack.wait_progress(client, job, 85.0)
        db.stop()
        # The job ends during the outage: final state and report from memory, not "running".
        doc = stack.wait_state(client, job, TERMINAL, timeout_s=30)
        assert doc["state"] == "done", doc["error"]
        assert doc["report"]["cycles"] == doc["cycles_planned"]
        assert client.post(f"/jobs/{job}/cancel").status_code == 409  # already done
        time.sleep(SHORT_OUTAGE_S)
        db.start()
        row = wait_stored(db.url, job, 30)
        assert row["state"] == "done" and row["report"] == doc["report"]
        stack.check_complete(client, job)
        stack.check_complete(client, stack.start_job(client, plan_id))


def test_database_frozen_mid_job(stack: FaultStack, plan_id: str, db: PgCluster) -> None:
    with stack.client() as client:
        job = stack.start_job(client, plan_id)
        stack.wait_progress(client, job, 20.0)
        assert db.freeze() >= 2  # the postmaster and its children (sessions, background)
        time.sleep(SHORT_OUTAGE_S)  # longer than the watchdog (1 s): no hold (check_complete)
        db.thaw()
        assert wait_stored(db.url, job, 30)["state"] == "done"
        stack.check_complete(client, job)
        stack.check_complete(client, stack.start_job(client, plan_id))


def test_cancel_while_the_database_is_stopped(
    stack: FaultStack, plan_id: str, db: PgCluster
) -> None:
    with stack.client() as client:
        job = stack.start_job(client, plan_id)
        stack.wait_progress(client, job, 20.0)
        db.stop()
        r = client.post(f"/jobs/{job}/cancel")
        assert r.status_code == 200, r.text
        doc = stack.wait_state(client, job, TERMINAL, timeout_s=30)
        assert doc["state"] == "cancelled" and doc["report"] is not None
        db.start()
        row = wait_stored(db.url, job, 30)
        assert row["state"] == "cancelled" and row["cycles_received"] == doc["cycles_received"]
        stored = stack.samples(client, job)["nCycle"]
        assert stored.size == doc["cycles_received"]
        assert stored.tolist() == list(range(stored.size))
        stack.check_complete(client, stack.start_job(client, plan_id))


def test_database_frozen_long_across_the_job_end(
    stack: FaultStack, plan_id: str, db: PgCluster
) -> None:
    with stack.client() as client:
        job = stack.start_job(client, plan_id)
        stack.wait_progress(client, job, 50.0)
        db.freeze()
        frozen_at = time.monotonic()
        # The run ends during the freeze: the job shows its final state from memory.
        doc = stack.wait_state(client, job, TERMINAL, timeout_s=30)
        assert doc["state"] == "done", doc["error"]
        time.sleep(max(LONG_OUTAGE_S - (time.monotonic() - frozen_at), 0.0))
        db.thaw()
        row = wait_stored(db.url, job, 60)
        assert row["state"] == "done"
        final = stack.check_complete(client, job)
        assert final["report"] == doc["report"]
        stack.check_complete(client, stack.start_job(client, plan_id))
