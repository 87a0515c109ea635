"""The fleet's work queue against a real PostgreSQL server: many claimers in several processes
claim every item exactly once; the items a killed claimer held are queued again after the TTL
and run once by a :class:`PgWorkDispatcher`; an item that keeps killing its claimers fails."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import fresh_postgres_database
from fault_stack import poll

from twin_server.db.engine import make_engine, upgrade
from twin_server.fleet.queue import PgWorkDispatcher
from twin_server.repositories.work import WorkRepository
from twin_server.work import WorkKind

pytestmark = pytest.mark.e2e  # a PostgreSQL server and claimer processes

HERE = Path(__file__).resolve().parent
ITEMS = 300


@pytest.fixture(scope="module")
def queue_db(postgres_url: str) -> str:
    url = fresh_postgres_database(postgres_url)
    upgrade(url)
    return url


@pytest.fixture(autouse=True)
def empty_queue(queue_db: str) -> Iterator[None]:
    """Every test starts and leaves the queue empty (a failed one must not feed the next)."""
    yield
    engine = make_engine(queue_db)
    with engine.begin() as conn:
        conn.exec_driver_sql("DELETE FROM work_items")
    engine.dispose()


def _procs(argvs: list[list[str]]) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, str(HERE / "fleet_procs.py"), *a]) for a in argvs]


def test_many_claimers_claim_each_item_once(queue_db: str, tmp_path: Path) -> None:
    engine = make_engine(queue_db)
    repo = WorkRepository(engine)
    queued = {repo.enqueue("plan", f"item-{i}") for i in range(ITEMS)}
    outs = [tmp_path / f"r{i}.txt" for i in range(3)]
    gate = tmp_path / "go"
    procs = _procs(
        [["claim", queue_db, f"r{i}", str(out), "4", str(gate)] for i, out in enumerate(outs)]
    )
    try:
        poll(
            "every claimer connected",
            lambda: all(Path(f"{out}.ready").exists() for out in outs),
            60,
        )
        gate.write_text("go\n")  # all start at once: the claims race for the same rows
        codes = [p.wait(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert codes == [0, 0, 0]
    claimed = [line for out in outs for line in out.read_text().split() if line]
    assert len(claimed) == ITEMS and set(claimed) == {f"item-{i}" for i in range(ITEMS)}
    assert {repo.state(w)[0] for w in queued} == {"claimed"}  # type: ignore[index]
    assert sum(1 for out in outs if out.read_text().split()) >= 2  # the claimers shared them
    engine.dispose()


def test_a_killed_claimer_s_items_run_elsewhere_once(queue_db: str, tmp_path: Path) -> None:
    engine = make_engine(queue_db)
    repo = WorkRepository(engine)
    ids = [repo.enqueue("plan", f"job-{i}") for i in range(5)]
    out = tmp_path / "held.txt"
    (proc,) = _procs([["hold", queue_db, "dead", str(out), "5"]])
    try:
        poll("the claimer holds 5 items", lambda: out.is_file() and out.read_text().split(), 60)
    finally:
        proc.kill()  # dies holding its claims
        proc.wait()
    ran: list[str] = []
    lock = threading.Lock()

    def run(item_id: str) -> None:
        with lock:
            ran.append(item_id)

    dispatcher = PgWorkDispatcher(repo, "alive", workers=2, max_attempts=3, idle_poll_s=0.05)
    dispatcher.register(WorkKind.PLAN, run)
    dispatcher.start()
    try:
        # The lease keeper calls keepalive every renewal; here with a 0.3 s TTL.
        def all_ran() -> bool:
            dispatcher.keepalive(0.3)
            return len(ran) == 5

        poll("the dead claimer's items ran", all_ran, 30, every_s=0.1)
        dispatcher.submit(WorkKind.PLAN, "fresh")
        poll("a submitted item ran", lambda: "fresh" in ran, 30)
    finally:
        dispatcher.stop()
    assert sorted(ran) == sorted([*(f"job-{i}" for i in range(5)), "fresh"])  # each once
    assert [repo.state(w) for w in ids] == [("done", "alive", 2)] * 5
    assert dispatcher.busy == 0 and dispatcher.runs == 6
    engine.dispose()


def test_an_item_that_keeps_losing_its_claimers_fails(queue_db: str) -> None:
    engine = make_engine(queue_db)
    repo = WorkRepository(engine)
    work_id = repo.enqueue("plan", "poison")
    assert repo.claim("dies-1", ["plan"]) is not None
    poll("queued again", lambda: repo.requeue_stale(0.05, 2) == (1, 0), 10, every_s=0.02)
    assert repo.claim("dies-2", ["plan"]) is not None
    poll("failed at the 2nd claim", lambda: repo.requeue_stale(0.05, 2) == (0, 1), 10, 0.02)
    assert repo.claim("any", ["plan"]) is None
    assert repo.state(work_id) == ("failed", None, 2)
    engine.dispose()
