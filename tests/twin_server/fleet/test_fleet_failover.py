"""A fleet with real processes: two twin-server replicas (uvicorn) on one PostgreSQL, two
rt-controllers. The replicas split the machines; a job posted on the replica that does not own
its machine runs on the owner, and a cancel made there stops it; a replica killed mid-job loses
its machine to the other within the target time, and its job ends failed with every sample the
controller still held.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import fresh_postgres_database
from fault_stack import poll
from test_e2e_jobs import TERMINAL, stored_cycles, upload, wait_received, wait_state

pytestmark = pytest.mark.e2e  # starts rt-controllers, twin-servers and PostgreSQL

TTL_S, RENEW_S = 2.0, 0.5
FAILOVER_TARGET_S = 5.0
"""Issue 16: a killed replica's machines are taken over within 5 s (kill to new owner)."""


def fleet(client: httpx.Client) -> dict[str, Any]:
    r = client.get("/fleet")
    assert r.status_code == 200, r.text
    doc: dict[str, Any] = r.json()
    return doc


def owners(client: httpx.Client) -> dict[str, str | None]:
    return {m["machine_id"]: m["owner_replica"] for m in fleet(client)["machines"]}


def split_between(client: httpx.Client, replicas: list[str]) -> dict[str, str | None] | None:
    """The owners when each of ``replicas`` owns one machine, else None."""
    now = owners(client)
    return now if sorted(str(o) for o in now.values()) == replicas else None


def wait_running(client: httpx.Client, job: str) -> None:
    doc = wait_state(client, job, ("running", *TERMINAL))
    assert doc["state"] == "running", doc


def post_job(
    client: httpx.Client, toolpath: str, machine: str, mode: str = "mpcc+feedback"
) -> dict[str, Any]:
    body = {"machine_id": machine, "toolpath_id": toolpath, "mode": mode, "k_ce": 0.25}
    r = client.post("/jobs", json=body)
    assert r.status_code == 201, r.text
    doc: dict[str, Any] = r.json()
    return doc


def test_fleet_hand_over_cancel_and_failover(  # type: ignore[no-untyped-def]
    start_rt_controller, start_twin_server, postgres_url: str
) -> None:
    url = fresh_postgres_database(postgres_url)
    # One loopback address each: AdsLib routes by AMS NetId, which follows the address.
    controllers = [start_rt_controller(bind="127.0.0.2"), start_rt_controller(bind="127.0.0.3")]
    env = {"TWIN_FLEET": "true", "TWIN_LEASE_TTL_S": str(TTL_S), "TWIN_LEASE_RENEW_S": str(RENEW_S)}
    a = start_twin_server(controllers, url, TWIN_REPLICA_ID="a", **env)
    with httpx.Client(base_url=a.base, timeout=30) as ca:
        # Alone, replica a owns both machines; a second replica gets its fair share of them.
        poll("a owns both machines", lambda: set(owners(ca).values()) == {"a"}, 30)
        b = start_twin_server(controllers, url, TWIN_REPLICA_ID="b", **env)
        with httpx.Client(base_url=b.base, timeout=30) as cb:
            split = poll("the machines split", lambda: split_between(cb, ["a", "b"]), 30)
            owned = {owner: machine for machine, owner in split.items()}
            view = fleet(cb)
            assert view["mode"] == "fleet" and view["replica_id"] == "b"
            assert {r["id"]: r["machines_owned"] for r in view["replicas"]} == {"a": 1, "b": 1}
            assert owners(ca) == owners(cb)  # any replica answers from the same rows
            toolpath = upload(cb)

            # A plan goes through the shared work queue; any replica answers for it.
            body = {"machine_id": owned["b"], "mpcc": False}
            r = ca.post(f"/toolpaths/{toolpath}/plans", json=body)
            assert r.status_code == 202, r.text
            plan_url = f"/plans/{r.json()['id']}"

            def plan_state() -> str | None:
                state = str(cb.get(plan_url).json()["state"])
                return state if state in ("done", "failed") else None

            assert poll("the plan is built", plan_state, 60) == "done"

            # A cancel made on the replica that does not run the job stops it on the owner.
            first = post_job(ca, toolpath, owned["b"], mode="none")
            assert first["state"] == "queued"  # stored; b starts it (hand-over)
            wait_running(cb, first["id"])
            assert ca.post(f"/jobs/{first['id']}/cancel").status_code == 200
            assert wait_state(ca, first["id"], TERMINAL)["state"] == "cancelled"

            # A job posted on b for a's machine runs on a; b answers its status from the row.
            job = post_job(cb, toolpath, owned["a"])["id"]
            wait_running(cb, job)
            wait_received(ca, job, 400)
            poll(
                "b mirrors a's machine with its job",
                lambda: cb.get(f"/machines/{owned['a']}/status").json()["job_id"] == job,
                10,
            )
            received = ca.get(f"/jobs/{job}").json()["cycles_received"]

            a.kill()  # SIGKILL mid-job: no lease released, nothing flushed
            killed = time.monotonic()
            poll("b owns a's machine", lambda: owners(cb)[owned["a"]] == "b", 20, every_s=0.02)
            failover_s = time.monotonic() - killed
            print(f"failover {failover_s:.2f} s (TTL {TTL_S} s, renew {RENEW_S} s)")
            assert failover_s <= FAILOVER_TARGET_S

            doc = wait_state(cb, job, TERMINAL, timeout_s=30)
            print(f"job finalised by b {time.monotonic() - killed:.2f} s after the kill")
            assert doc["state"] == "failed" and "taken over" in doc["error"], doc
            cycles = stored_cycles(cb, job)
            # Every sample a had received is stored (the ring's tail fetched again by b).
            assert cycles.size >= received
            assert np.array_equal(cycles, np.arange(cycles.size))
            assert doc["cycles_received"] == cycles.size and doc["report"] is not None
            view = fleet(cb)
            alive = {r["id"]: r["alive"] for r in view["replicas"]}
            assert alive == {"a": False, "b": True}
            # The machine taken over runs the next job to the end.
            after = post_job(cb, toolpath, owned["a"], mode="none")["id"]
            assert wait_state(cb, after, TERMINAL)["state"] == "done"
