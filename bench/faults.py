"""Recovery figures with real processes: each single fault once, then the next job.

Scenarios (one rt-controller, one twin-server, the S-shaped path's plan, 1970 cycles = 3.9 s):

- ``twin-kill``: the twin server is killed at 30 % of a job and started again;
- ``rt-kill``: the controller is killed at 30 % and started again on the same address;
- ``db-stop-S``: PostgreSQL is stopped (``pg_ctl stop -m fast``) at 85 % of a job, so the job
  ends during the outage, and started again S s later;
- ``db-freeze-S``: PostgreSQL's processes are SIGSTOPped at 85 % for S s, then SIGCONTed.

For each it prints how the job ended, whether its report and every sample were there, the
largest gap between two of the twin's heartbeats seen during the job (an ADS client of this
process polls ``nHeartbeat`` every ~2 ms; the watchdog trips at 1 s), how long the job took to
show a final state, how long after the database came back its final state was stored, and how
the next job ended. Figures, not assertions.

    python bench/faults.py [--outages 20 60] [--scenarios twin-kill rt-kill db-stop db-freeze]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "twin_server" / "services")]

from fault_stack import TERMINAL, FaultStack, poll  # noqa: E402
from pg_cluster import PgCluster  # noqa: E402

from shared.ads_contract import StatusFlag  # noqa: E402
from twin_server.controller.link import ControllerLink, LinkAddress  # noqa: E402


class HeartbeatWatch(threading.Thread):
    """Largest interval between changes of ``nHeartbeat`` while running (seconds)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self._port = port
        self._stop_event = threading.Event()
        self.max_gap_s = 0.0

    def run(self) -> None:
        with ControllerLink(LinkAddress("127.0.0.1.1.1", "127.0.0.1", self._port), 500) as link:
            last = link.read_raw("GVL_Twin.nHeartbeat")
            t_last = time.monotonic()
            while not self._stop_event.wait(0.002):
                try:
                    value = link.read_raw("GVL_Twin.nHeartbeat")
                except Exception:  # the controller was killed: the figure ends there
                    return
                now = time.monotonic()
                if value != last:
                    self.max_gap_s = max(self.max_gap_s, now - t_last)
                    last, t_last = value, now

    def stop(self) -> float:
        self._stop_event.set()
        self.join(timeout=5)
        return self.max_gap_s


def stored_state(url: str, job_id: str) -> str | None:
    engine = sa.create_engine(url, connect_args={"connect_timeout": 2})
    try:
        with engine.connect() as conn:
            state = conn.execute(
                sa.text("SELECT state FROM jobs WHERE id = :id"), {"id": job_id}
            ).scalar_one()
        return str(state)
    except sa.exc.OperationalError:
        return None
    finally:
        engine.dispose()


def job_figures(stack: FaultStack, client: Any, job: str) -> dict[str, Any]:
    doc = stack.job(client, job)
    data = stack.samples(client, job)
    planned = doc["cycles_planned"]
    cycles = data["nCycle"]
    return {
        "state": doc["state"],
        "error": doc["error"],
        "report": doc["report"] is not None,
        "samples_stored": int(cycles.size),
        "contiguous": cycles.tolist() == list(range(cycles.size)),
        "all_planned": int(np.sum(cycles < planned)) == planned,
        "watchdog_in_samples": bool(np.any(data["nFlags"] & int(StatusFlag.WATCHDOG))),
    }


def next_job(stack: FaultStack, client: Any, plan: str) -> str:
    job = stack.start_job(client, plan)
    doc = stack.wait_state(client, job, TERMINAL, 120)
    return str(doc["state"])


def scenario(name: str, outage_s: float, workdir: Path) -> dict[str, Any]:
    db = PgCluster.create(_free_port()) if name.startswith("db") else None
    stack = FaultStack(workdir / name, db.url if db else None)
    (workdir / name).mkdir(parents=True)
    out: dict[str, Any] = {"scenario": name if db is None else f"{name}-{outage_s:g}"}
    try:
        stack.start_rt()
        stack.start_twin()
        with stack.client() as client:
            plan = stack.plan(client, stack.upload(client))
            watch = HeartbeatWatch(stack.rt_port)
            watch.start()
            job = stack.start_job(client, plan)
            stack.wait_progress(client, job, 85.0 if db else 30.0)
            t_fault = time.monotonic()
            if name == "twin-kill":
                stack.kill_twin()
                with ControllerLink(LinkAddress("127.0.0.1.1.1", "127.0.0.1", stack.rt_port)) as lk:
                    poll("hold", lambda: int(lk.read_status()["eState"]) == 2, 10, 0.005)
                out["kill_to_hold_s"] = round(time.monotonic() - t_fault, 3)
                watch.stop()
                stack.start_twin()
            elif name == "rt-kill":
                stack.kill_rt()
                stack.wait_state(client, job, TERMINAL, 30)
                out["kill_to_final_s"] = round(time.monotonic() - t_fault, 3)
                watch.stop()
                stack.start_rt()
                poll("link", lambda: client.get("/machines/m1/status").json()["link"]["ok"], 30)
            else:
                assert db is not None
                db.stop() if name == "db-stop" else db.freeze()
                stack.wait_state(client, job, TERMINAL, outage_s + 60)
                out["fault_to_final_shown_s"] = round(time.monotonic() - t_fault, 3)
                time.sleep(max(outage_s - (time.monotonic() - t_fault), 0.0))
                out["heartbeat_max_gap_s"] = round(watch.stop(), 4)
                t_back = time.monotonic()
                db.start() if name == "db-stop" else db.thaw()
                poll("stored", lambda: stored_state(db.url, job) in TERMINAL, 120, 0.1)
                out["back_to_stored_s"] = round(time.monotonic() - t_back, 3)
        with stack.client() as client:
            out["job"] = job_figures(stack, client, job)
            out["next_job"] = next_job(stack, client, plan)
    finally:
        stack.close()
        if db is not None:
            db.close()
    return out


def _free_port() -> int:
    from conftest import free_port

    return free_port()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--outages", type=float, nargs="+", default=[20.0, 60.0])
    parser.add_argument(
        "--scenarios", nargs="+", default=["twin-kill", "rt-kill", "db-stop", "db-freeze"]
    )
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="ct-bench-faults-") as tmp:
        for name in args.scenarios:
            for outage in args.outages if name.startswith("db") else [0.0]:
                row = scenario(name, outage, Path(tmp) / f"{name}-{outage:g}")
                rows.append(row)
                job = row["job"]
                extra = {k: v for k, v in row.items() if k not in ("scenario", "job", "next_job")}
                print(
                    f"{row['scenario']:<16} job {job['state']:<9} report {job['report']!s:<5} "
                    f"samples {job['samples_stored']:>5} contiguous {job['contiguous']!s:<5} "
                    f"all {job['all_planned']!s:<5} watchdog {job['watchdog_in_samples']!s:<5} "
                    f"next {row['next_job']:<6} {json.dumps(extra)}",
                    flush=True,
                )
    print(json.dumps({"runs": rows}))


if __name__ == "__main__":
    main()
