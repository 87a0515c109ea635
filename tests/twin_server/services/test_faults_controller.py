"""Recovery from process faults with real processes (SQLite): the twin server killed mid-job,
the controller killed mid-job, a job cancelled before it streams; after each the next job
completes without restarting anything else."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fault_stack import TERMINAL, FaultStack, poll

from shared.ads_contract import SYM_CMD_READ_INDEX, SYM_CMD_WRITE_INDEX, StatusFlag, TwinState
from twin_server.controller.link import ControllerLink, LinkAddress

pytestmark = pytest.mark.e2e


@pytest.fixture()
def stack(tmp_path: Path) -> Iterator[FaultStack]:
    s = FaultStack(tmp_path)
    try:
        s.start_rt()
        s.start_twin()
        yield s
    finally:
        s.close()


def test_twin_killed_mid_job_then_the_next_job_runs(stack: FaultStack) -> None:
    with stack.client() as client:
        plan = stack.plan(client, stack.upload(client))
        job = stack.start_job(client, plan)
        stack.wait_progress(client, job, 30.0)
    stack.kill_twin()
    # The controller's watchdog holds the axes; the records the twin had queued stay behind.
    with ControllerLink(LinkAddress("127.0.0.1.1.1", "127.0.0.1", stack.rt_port)) as link:
        status = poll(
            "watchdog hold",
            lambda: (s := link.read_status())["eState"] == TwinState.HOLDING and s,
            10,
        )
        assert int(status["nFlags"]) & StatusFlag.WATCHDOG
        queued = link.read_u64(SYM_CMD_WRITE_INDEX) - link.read_u64(SYM_CMD_READ_INDEX)
        assert queued > 0  # what used to refuse every later job
    stack.start_twin()
    with stack.client() as client:
        doc = stack.job(client, job)
        assert doc["state"] == "failed" and "stopped during the job" in doc["error"]
        stored = stack.samples(client, job)["nCycle"]
        assert stored.size > 400 and stored.tolist() == list(range(stored.size))
        assert doc["cycles_received"] == stored.size
        # The report of what ran, from the stored samples.
        assert doc["report"]["cycles"] == min(stored.size, doc["cycles_planned"])
        before = stack.status(client)["overruns"]
        nxt = stack.check_complete(client, stack.start_job(client, plan))
        after = stack.status(client)["overruns"]
        # Per job: the controller's counter at the end minus at START, not since start-up.
        assert 0 <= nxt["report"]["overruns"] <= after - before
        assert nxt["report"]["underruns"] == 0 and nxt["report"]["samples_lost"] == 0


def test_controller_killed_mid_job_then_the_next_job_runs(stack: FaultStack) -> None:
    with stack.client() as client:
        plan = stack.plan(client, stack.upload(client))
        job = stack.start_job(client, plan)
        stack.wait_progress(client, job, 30.0)
        stack.kill_rt()
        doc = stack.wait_state(client, job, TERMINAL, timeout_s=10)
        assert doc["state"] == "failed" and "lost" in doc["error"]
        stored = stack.samples(client, job)["nCycle"]
        assert stored.size > 200 and stored.tolist() == list(range(stored.size))
        assert doc["cycles_received"] == stored.size
        assert doc["report"]["cycles"] == stored.size
        # A new controller on the same address; the twin server is not restarted.
        stack.start_rt()
        poll("status link up", lambda: client.get("/machines/m1/status").json()["link"]["ok"], 20)
        stack.check_complete(client, stack.start_job(client, plan))


def test_cancel_before_streaming_then_the_next_job_runs(stack: FaultStack) -> None:
    with stack.client() as client:
        toolpath = stack.upload(client)
        r = client.post("/jobs", json={"machine_id": "m1", "toolpath_id": toolpath, "mode": "mpcc"})
        assert r.status_code == 201, r.text
        job = r.json()["id"]
        cancel = client.post(f"/jobs/{job}/cancel")
        assert cancel.status_code == 200, cancel.text
        doc = stack.wait_state(client, job, TERMINAL, timeout_s=60)
        assert doc["state"] == "cancelled", doc
        again = client.post(f"/jobs/{job}/cancel")
        assert again.status_code == 409 and "already cancelled" in again.json()["detail"]
        # The machine is free at once; the job's own planning may still run meanwhile.
        plan = stack.plan(client, toolpath)
        stack.check_complete(client, stack.start_job(client, plan, mode="mpcc"))
