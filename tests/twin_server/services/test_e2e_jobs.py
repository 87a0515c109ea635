"""End to end with real processes: twin-server + rt-controller over loopback ADS.

Jobs on SQLite and on a real PostgreSQL server, and the faults of the issue: the twin server
killed mid-job, the controller killed mid-job, the database away for seconds, a busy machine.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import free_port, fresh_postgres_database  # the suite's process fixtures
from fault_stack import poll

from shared.ads_contract import SYM_SAMPLE_WRITE_INDEX, StatusFlag, TwinState

pytestmark = pytest.mark.e2e  # starts processes (rt-controller, twin-server)

ROOT = Path(__file__).resolve().parents[3]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
TERMINAL = ("done", "failed", "cancelled")


def upload(client: httpx.Client) -> str:
    r = client.post("/toolpaths", content=S_CURVE, headers={"content-type": "application/json"})
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def start_job(
    client: httpx.Client, toolpath: str, mode: str = "mpcc+feedback", machine: str = "m1"
) -> str:
    r = client.post(
        "/jobs", json={"machine_id": machine, "toolpath_id": toolpath, "mode": mode, "k_ce": 0.25}
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def wait_state(
    client: httpx.Client, job: str, states: tuple[str, ...], timeout_s: float = 60
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        doc: dict[str, Any] = client.get(f"/jobs/{job}").json()
        if doc["state"] in states:
            return doc
        time.sleep(0.05)
    raise AssertionError(f"job {job} not in {states} after {timeout_s} s: {doc}")


def wait_received(client: httpx.Client, job: str, cycles: int, timeout_s: float = 60) -> None:
    """Until the twin has received ``cycles`` samples of the running ``job``."""
    deadline = time.monotonic() + timeout_s
    while (doc := client.get(f"/jobs/{job}").json())["cycles_received"] < cycles:
        assert doc["state"] not in TERMINAL, doc
        assert time.monotonic() < deadline, f"job {job}: {doc['cycles_received']} < {cycles}"
        time.sleep(0.05)


def stored_cycles(client: httpx.Client, job: str) -> np.ndarray:
    r = client.get(f"/jobs/{job}/samples", params={"fields": "nCycle"})
    assert r.status_code == 200, r.text
    return np.asarray(r.json()["data"]["nCycle"])


def check_complete(client: httpx.Client, job: str) -> dict[str, Any]:
    doc = wait_state(client, job, TERMINAL)
    assert doc["state"] == "done", doc["error"]
    cycles = stored_cycles(client, job)
    assert doc["cycles_planned"] > 1000
    assert cycles.tolist() == list(range(doc["cycles_planned"]))  # contiguous, all of them
    assert doc["cycles_received"] == doc["cycles_planned"] and doc["gaps"] == []
    assert doc["report"]["measured"]["ttp_contour_max_um"] > 0
    return doc


def test_job_on_sqlite(start_rt_controller, start_twin_server) -> None:  # type: ignore[no-untyped-def]
    twin = start_twin_server([start_rt_controller()])
    with httpx.Client(base_url=twin.base, timeout=30) as client:
        toolpath = upload(client)
        job = start_job(client, toolpath)
        busy = client.post(
            "/jobs", json={"machine_id": "m1", "toolpath_id": toolpath, "mode": "none"}
        )
        assert busy.status_code == 409 and "busy" in busy.json()["detail"]
        doc = check_complete(client, job)
        csv = client.get(
            f"/jobs/{job}/samples",
            params={"from": 10, "to": 13, "fields": "nCycle,fAxisAct", "format": "csv"},
        )
        lines = csv.text.strip().splitlines()
        assert lines[0] == "nCycle,fAxisAct_X,fAxisAct_Y,fAxisAct_Z,fAxisAct_A,fAxisAct_C"
        assert [line.split(",")[0] for line in lines[1:]] == ["10", "11", "12"]
        bad = client.get(f"/jobs/{job}/samples", params={"fields": "nope"})
        assert bad.status_code == 400 and "unknown sample fields" in bad.json()["detail"]
        # A second job on the now idle machine is accepted.
        check_complete(client, start_job(client, toolpath, mode="mpcc"))
        assert doc["report"]["measured"]["ttp_contour_max_um"] < 500


def test_job_on_postgresql(start_rt_controller, start_twin_server, postgres_url: str) -> None:  # type: ignore[no-untyped-def]
    twin = start_twin_server(
        [start_rt_controller()], database_url=fresh_postgres_database(postgres_url)
    )
    with httpx.Client(base_url=twin.base, timeout=30) as client:
        check_complete(client, start_job(client, upload(client)))


def test_two_emulators_on_one_host(start_rt_controller, start_twin_server) -> None:  # type: ignore[no-untyped-def]
    first, second = start_rt_controller(bind="127.0.0.2"), start_rt_controller(bind="127.0.0.3")
    twin = start_twin_server([first, second])
    with httpx.Client(base_url=twin.base, timeout=30) as client:
        assert [m["ams_net_id"] for m in client.get("/machines").json()] == [
            "127.0.0.2.1.1",
            "127.0.0.3.1.1",
        ]
        toolpath = upload(client)
        jobs = [start_job(client, toolpath, machine=m) for m in ("m1", "m2")]
        for job in jobs:
            check_complete(client, job)
        for m in ("m1", "m2"):
            # The 100-ms poll may still hold the status read just before the run ended.
            deadline = time.monotonic() + 2.0
            while (status := client.get(f"/machines/{m}/status").json())["status"][
                "state"
            ] != "done":
                assert time.monotonic() < deadline, status
                time.sleep(0.05)
            assert status["link"]["ok"] and not status["link"]["stale"]


def test_twin_killed_mid_job_controller_holds_samples_kept(
    start_rt_controller, start_twin_server
) -> None:  # type: ignore[no-untyped-def]
    from twin_server.controller.link import ControllerLink, LinkAddress

    rt = start_rt_controller()
    twin = start_twin_server([rt])
    with httpx.Client(base_url=twin.base, timeout=30) as client:
        job = start_job(client, upload(client))
        wait_received(client, job, 500)
    twin.kill()
    # The controller's watchdog (1 s) brings the axes to a controlled stop on its own.
    with ControllerLink(LinkAddress(rt.net_id, rt.host, rt.port)) as link:
        status = poll(
            "watchdog hold",
            lambda: (s := link.read_status())["eState"] == TwinState.HOLDING and s,
            10.0,
        )
        assert int(status["nFlags"]) & StatusFlag.WATCHDOG
        # Smooth: the stop's commands (flagged HOLD_GENERATED) decelerate within the machine's
        # acceleration limits to zero velocity, and the axes follow without a jump. Once the
        # stop is over the controller publishes no more samples: wait for that.
        deadline = time.monotonic() + 10.0
        total = link.read_u64(SYM_SAMPLE_WRITE_INDEX)
        while True:
            time.sleep(0.1)  # the poll interval: a stopped index stays put for 50 cycles
            total, before = link.read_u64(SYM_SAMPLE_WRITE_INDEX), total
            if total == before:
                break
            assert time.monotonic() < deadline, "the stop did not end"
        tail = link.read_samples(total - 1000, 1000)
    from shared.machine_file import load_machine

    machine = load_machine(rt.machine)
    dt = machine.cycle_time_s
    hold = tail[(tail["nFlags"] & StatusFlag.HOLD_GENERATED) != 0]
    assert hold.shape[0] > 10
    cmd = np.asarray(hold["fAxisApplied"])
    v = np.diff(cmd, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.all(np.abs(a).max(axis=0) <= 1.05 * machine.limit_array("acceleration_max"))
    assert np.allclose(v[-1], 0.0, atol=1e-9)
    act_step = np.abs(np.diff(np.asarray(tail["fAxisAct"]), axis=0)).max(axis=0)
    assert np.all(act_step <= 1.2 * machine.limit_array("velocity_max") * dt)
    # Restart: the job is marked failed and keeps every sample of the run.
    twin2 = start_twin_server([rt])
    with httpx.Client(base_url=twin2.base, timeout=30) as client:
        doc = client.get(f"/jobs/{job}").json()
        assert doc["state"] == "failed" and "stopped during the job" in doc["error"]
        cycles = stored_cycles(client, job)
        assert cycles.size > 400 and cycles.tolist() == list(range(cycles.size))
        assert doc["cycles_received"] == cycles.size


def test_controller_killed_mid_job_fails_promptly(start_rt_controller, start_twin_server) -> None:  # type: ignore[no-untyped-def]
    rt = start_rt_controller()
    twin = start_twin_server([rt])
    with httpx.Client(base_url=twin.base, timeout=30) as client:
        job = start_job(client, upload(client))
        wait_received(client, job, 300)
        rt.kill()
        # How fast is measured by bench/faults.py (kill_to_final_s); here only that it ends.
        doc = wait_state(client, job, TERMINAL, timeout_s=10)
        assert doc["state"] == "failed" and "lost" in doc["error"]
        cycles = stored_cycles(client, job)
        assert cycles.size > 200 and cycles.tolist() == list(range(cycles.size))
        assert doc["cycles_received"] == cycles.size


def test_database_away_for_seconds_nothing_lost(
    start_rt_controller, start_twin_server, repo_root: Path
) -> None:  # type: ignore[no-untyped-def]
    import os
    import tempfile

    script = str(repo_root / "scripts" / "pg-throwaway")
    pg_dir = tempfile.mkdtemp(prefix="ct-pg-e2e-")
    port = free_port()
    started = subprocess.run([script, "start", pg_dir, str(port)], capture_output=True, text=True)
    if started.returncode != 0:
        if os.environ.get("CI") == "true":
            pytest.fail(started.stderr)
        pytest.skip(f"no PostgreSQL: {started.stderr[-200:]}")
    bin_dir = sorted(Path("/usr/lib/postgresql").glob("*/bin"))[-1]
    pg_ctl = [
        "runuser",
        "-u",
        "postgres",
        "--",
        str(bin_dir / "pg_ctl"),
        "-D",
        f"{pg_dir}/data",
        "-w",
    ]
    try:
        twin = start_twin_server(
            [start_rt_controller()], database_url=started.stdout.strip().splitlines()[-1]
        )
        with httpx.Client(base_url=twin.base, timeout=30) as client:
            job = start_job(client, upload(client))
            wait_state(client, job, ("running",))
            subprocess.run([*pg_ctl, "-m", "fast", "stop"], check=True, capture_output=True)
            # The run goes on without the database; samples queue in the twin.
            received = client.get(f"/jobs/{job}").json()["cycles_received"]
            wait_received(client, job, received + 1000)
            opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {pg_dir}"
            subprocess.run(
                [*pg_ctl, "-l", f"{pg_dir}/server.log", "-o", opts, "start"],
                check=True,
                capture_output=True,
            )
            doc = wait_state(client, job, TERMINAL, timeout_s=60)
            assert doc["state"] == "done", doc["error"]
            assert stored_cycles(client, job).tolist() == list(range(doc["cycles_planned"]))
    finally:
        subprocess.run([script, "stop", pg_dir], check=False)
