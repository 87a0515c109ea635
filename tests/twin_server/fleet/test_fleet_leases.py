"""The lease SQL of a fleet against a real PostgreSQL server: acquire, renew, expiry, release,
the epoch as fencing token of status and job writes, and two processes hammering the same
leases without ever owning a machine at once."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from collections import defaultdict
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from conftest import fresh_postgres_database
from fault_stack import poll
from sqlalchemy import Engine

from twin_server.db.engine import make_engine, upgrade
from twin_server.db.models import utc_now
from twin_server.repositories.jobs import JobRepository
from twin_server.repositories.leases import LeaseRepository, ReplicaRepository
from twin_server.repositories.machines import MachineRepository, MachineStatusRepository
from twin_server.settings import MachineConfig

pytestmark = pytest.mark.e2e  # a PostgreSQL server

HERE = Path(__file__).resolve().parent
MACHINES = ("m0", "m1", "m2")


@pytest.fixture(scope="module")
def fleet_db(postgres_url: str) -> str:
    """A fresh database at the migrations' head with machines m0..m2."""
    url = fresh_postgres_database(postgres_url)
    upgrade(url)
    engine = make_engine(url)
    MachineRepository(engine).sync(
        [MachineConfig(id=m, ams_net_id="127.0.0.2.1.1") for m in MACHINES]
    )
    engine.dispose()
    return url


@pytest.fixture()
def engine(fleet_db: str) -> Any:
    engine = make_engine(fleet_db)
    with engine.begin() as conn:  # each test starts without leases, statuses, jobs
        for table in ("machine_status", "machine_leases", "jobs", "replicas"):
            conn.exec_driver_sql(f"DELETE FROM {table}")
    yield engine
    engine.dispose()


def test_acquire_renew_expire_and_take_over(engine: Engine) -> None:
    leases = LeaseRepository(engine)
    first = leases.acquire("m0", "a", 0.3)
    assert first is not None and first.owner == "a" and first.epoch == 1
    assert first.expires_at > first.acquired_at == first.db_now
    assert leases.acquire("m0", "b", 0.3) is None  # held
    assert leases.acquire("m0", "a", 0.3) is None  # held by a itself: renew, not acquire
    assert leases.renew("b", {"m0": 1}, 0.3) == {}  # not b's
    assert leases.renew("a", {"m0": 2}, 0.3) == {}  # not that epoch
    renewed = leases.renew("a", {"m0": 1}, 0.3)["m0"]
    assert renewed.epoch == 1 and renewed.expires_at > first.expires_at
    assert leases.free(MACHINES) == ["m1", "m2"]
    poll("m0's lease expires", lambda: leases.free(["m0"]) == ["m0"], 10, every_s=0.02)
    assert leases.renew("a", {"m0": 1}, 0.3) == {}  # an expired lease is never renewed
    second = leases.acquire("m0", "b", 0.3)
    assert second is not None and (second.owner, second.epoch) == ("b", 2)
    assert second.acquired_at >= renewed.expires_at  # the two owners' intervals do not overlap


def test_release_frees_at_once_and_the_epoch_still_grows(engine: Engine) -> None:
    leases = LeaseRepository(engine)
    lease = leases.acquire("m1", "a", 30.0)
    assert lease is not None
    leases.release("b", {"m1": lease.epoch})  # not b's: nothing happens
    assert leases.free(["m1"]) == []
    leases.release("a", {"m1": lease.epoch})
    assert leases.free(["m1"]) == ["m1"]
    again = leases.acquire("m1", "a", 30.0)
    assert again is not None and again.epoch == lease.epoch + 1


def test_status_writes_are_fenced_by_the_epoch(engine: Engine) -> None:
    leases, statuses = LeaseRepository(engine), MachineStatusRepository(engine)
    old = leases.acquire("m2", "a", 0.2)
    assert old is not None
    assert statuses.write("m2", "a", old.epoch, {"state": "idle"}, True, None, None)
    poll("the lease expires", lambda: leases.free(["m2"]) == ["m2"], 10, every_s=0.02)
    new = leases.acquire("m2", "b", 30.0)
    assert new is not None
    # The takeover moved the status row in the same statement: a's writes match nothing.
    assert not statuses.write("m2", "a", old.epoch, {"state": "running"}, True, None, "j")
    assert statuses.write("m2", "b", new.epoch, None, False, "link down", None)
    (rec,) = [r for r in statuses.read_all() if r.machine_id == "m2"]
    assert (rec.owner, rec.epoch, rec.link_ok, rec.error) == ("b", new.epoch, False, "link down")
    assert rec.status == {"state": "idle"}  # a status of None keeps the last document
    view = {m.machine_id: m for m in leases.machines(MACHINES)}
    assert view["m2"].owner_replica == "b" and view["m2"].state == "idle"
    assert view["m2"].lease_expires_in_ms is not None and view["m2"].lease_expires_in_ms > 0
    assert view["m0"].owner_replica is None and view["m0"].state is None


def _job(job_id: str, machine: str, **extra: Any) -> dict[str, Any]:
    return {
        "id": job_id, "machine_id": machine, "toolpath_id": None, "mode": "none",
        "state": "queued", "created_at": utc_now(), **extra,
    }  # fmt: skip


@pytest.fixture()
def toolpath(engine: Engine) -> str:
    with engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO toolpaths (id, name, format, document, summary, created_at) "
            "VALUES ('tp', 'tp', 'json', '{}', '{}', now()) ON CONFLICT DO NOTHING"
        )
    return "tp"


def test_job_hand_over_and_fencing(engine: Engine, toolpath: str) -> None:
    leases, jobs = LeaseRepository(engine), JobRepository(engine)
    lease = leases.acquire("m0", "a", 0.3)
    assert lease is not None
    assert jobs.insert_if_idle(_job("j1", "m0", toolpath_id=toolpath)) is None
    assert jobs.insert_if_idle(_job("j2", "m0", toolpath_id=toolpath)) == "j1"  # busy
    assert jobs.queued_for(["m0"]) == ["j1"]
    assert jobs.adopt("j1", "b", lease.epoch) is None  # b does not hold m0
    row = jobs.adopt("j1", "a", lease.epoch)
    assert row is not None and (row["owner_replica"], row["epoch"]) == ("a", lease.epoch)
    assert jobs.adopt("j1", "a", lease.epoch) is None  # adopted once
    fence = ("a", lease.epoch)
    assert jobs.update("j1", {"state": "running"}, fence)
    assert jobs.request_cancel("j1") and jobs.cancel_requested("a") == ["j1"]
    poll("the lease expires", lambda: leases.free(["m0"]) == ["m0"], 10, every_s=0.02)
    new = leases.acquire("m0", "b", 30.0)
    assert new is not None
    taken = jobs.take_over("m0", "b", new.epoch)
    assert [r["id"] for r in taken] == ["j1"] and taken[0]["state"] == "running"
    assert not jobs.update("j1", {"state": "done"}, fence)  # a lost it: fenced out
    assert jobs.update("j1", {"state": "failed"}, ("b", new.epoch))
    assert jobs.get("j1")["state"] == "failed"  # type: ignore[index]
    # A queued job nobody started yet is cancelled on the spot, once.
    assert jobs.insert_if_idle(_job("j3", "m0", toolpath_id=toolpath)) is None
    assert jobs.cancel_unstarted("j3", {"state": "cancelled"})
    assert not jobs.cancel_unstarted("j3", {"state": "cancelled"})


def test_heartbeats_count_the_live_replicas(engine: Engine) -> None:
    replicas = ReplicaRepository(engine)
    assert replicas.heartbeat("a", 2, 0, 0.3) == 1
    assert replicas.heartbeat("b", 2, 1, 0.3) == 2
    poll("b's heartbeat is too old", lambda: replicas.heartbeat("a", 2, 0, 0.3) == 1, 10, 0.02)
    view = {r.id: r for r in replicas.view(0.3)}
    assert view["a"].alive and not view["b"].alive and view["b"].workers_busy == 1
    assert replicas.prune(0.0) >= 1
    replicas.forget("a")
    assert replicas.view(0.3) == []


def _intervals(lines: list[dict[str, Any]]) -> dict[str, list[tuple[int, str, datetime, datetime]]]:
    """Per machine: (epoch, owner, acquired_at, last expires_at) of every epoch, in the order
    they were acquired (database clock)."""
    per: dict[tuple[str, int], dict[str, Any]] = {}
    acquires: dict[tuple[str, int], int] = defaultdict(int)
    for rec in lines:
        key = (rec["machine"], rec["epoch"])
        expires = datetime.fromisoformat(rec["expires_at"])
        if rec["op"] == "acquire":
            acquires[key] += 1
        entry = per.setdefault(
            key, {"owner": rec["owner"], "acquired": rec["acquired_at"], "end": expires}
        )
        assert entry["owner"] == rec["owner"], f"epoch {key} has two owners"
        entry["end"] = max(entry["end"], expires)
    assert all(n == 1 for n in acquires.values()), "an epoch was acquired twice"
    out: dict[str, list[tuple[int, str, datetime, datetime]]] = defaultdict(list)
    for (machine, epoch), e in per.items():
        out[machine].append((epoch, e["owner"], datetime.fromisoformat(e["acquired"]), e["end"]))
    return {m: sorted(h, key=lambda item: item[2]) for m, h in out.items()}  # by acquisition


def test_two_processes_never_own_a_machine_at_once(fleet_db: str, tmp_path: Path) -> None:
    engine = make_engine(fleet_db)
    with engine.begin() as conn:
        conn.exec_driver_sql("DELETE FROM machine_status; DELETE FROM machine_leases")
    engine.dispose()
    script = str(HERE / "fleet_procs.py")
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                script,
                "leases",
                fleet_db,
                name,
                str(tmp_path / f"{name}.jsonl"),
                "4",
                str(seed),
            ]
        )
        for seed, name in enumerate(("a", "b"))
    ]
    try:
        codes = [p.wait(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert codes == [0, 0]
    lines = [
        json.loads(line)
        for name in ("a", "b")
        for line in (tmp_path / f"{name}.jsonl").read_text().splitlines()
        if line
    ]
    changes = 0
    for machine, history in _intervals(lines).items():
        epochs = [h[0] for h in history]
        assert epochs == sorted(set(epochs)), f"{machine}: epochs not increasing in time"
        for (e1, o1, _, end1), (e2, o2, start2, _) in itertools.pairwise(history):
            # The next epoch begins no earlier than the previous one's last expiry.
            assert start2 >= end1, f"{machine}: epoch {e1} ({o1}) overlaps epoch {e2} ({o2})"
            changes += o1 != o2
    print(f"{len(lines)} acquires and renewals, {changes} changes of owner")
    assert changes >= 3  # the pauses past the TTL made the leases change hands
