"""Real processes for the fault tests: an rt-controller and a twin-server on fixed ports, each
of which a test can kill (SIGKILL, a crash) and start again, plus the HTTP steps of a job.

The controller keeps its TCP port across restarts, so the twin's configuration stays valid;
the twin keeps its database. :meth:`FaultStack.close` stops whatever is still running (by PID).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from conftest import free_port

from shared.ads_contract import StatusFlag
from twin_server.demo import Child, DemoError

ROOT = Path(__file__).resolve().parents[3]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
TERMINAL = ("done", "failed", "cancelled")


def poll(what: str, check: Callable[[], Any], timeout_s: float, every_s: float = 0.05) -> Any:
    """``check()`` until it returns something truthy; AssertionError naming ``what`` after
    ``timeout_s`` (a deadline for a loaded machine, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not reached after {timeout_s} s")
        time.sleep(every_s)


class FaultStack:
    """One controller and one twin server (see the module docstring)."""

    def __init__(self, workdir: Path, database_url: str | None = None, **twin_env: str) -> None:
        self.workdir = workdir
        self.database_url = database_url
        self.twin_env = twin_env
        self.rt_port = free_port()
        self.twin_port = free_port()
        self.rt: Child | None = None
        self.twin: Child | None = None
        self._runs = 0

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.twin_port}/api/v1"

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=30)

    def _log(self, name: str) -> Path:
        self._runs += 1
        return self.workdir / f"{name}-{self._runs}.log"

    def start_rt(self, timeout_s: float = 60) -> None:
        """Start the controller on its port; retried while the killed one's port is still
        held by its exiting children."""
        argv = [
            sys.executable, "-m", "rt_controller.main", "--machine", str(MACHINE),
            "--plant", str(PLANT), "--bind", "127.0.0.1", "--port", str(self.rt_port),
        ]  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while True:
            child = Child("rt-controller", argv, dict(os.environ), self._log("rt"))
            try:
                child.wait_ready("rt-controller ready", max(deadline - time.monotonic(), 1.0))
            except DemoError:
                child.stop()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
                continue
            self.rt = child
            return

    def start_twin(self) -> None:
        machines = [
            {
                "id": "m1",
                "machine_file": str(MACHINE),
                "ams_net_id": "127.0.0.1.1.1",
                "host": "127.0.0.1",
                "tcp_port": self.rt_port,
            }
        ]
        env = {k: v for k, v in os.environ.items() if not k.startswith("TWIN_")}
        env["TWIN_MACHINES"] = json.dumps(machines)
        env["TWIN_DATABASE_PATH"] = str(self.workdir / "twin.sqlite")
        if self.database_url:
            env["TWIN_DATABASE_URL"] = self.database_url
        env.update(self.twin_env)
        argv = [sys.executable, "-m", "twin_server.main", "--port", str(self.twin_port)]
        child = Child("twin-server", [*argv, "--migrate"], env, self._log("twin"))
        self.twin = child
        child.wait_ready("twin-server ready", 60)

    @staticmethod
    def _kill(child: Child | None) -> None:
        if child is not None and child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait()

    def kill_rt(self) -> None:
        self._kill(self.rt)
        self.rt = None

    def kill_twin(self) -> None:
        self._kill(self.twin)
        self.twin = None

    def close(self) -> None:
        for child in (self.twin, self.rt):
            if child is not None:
                child.stop()
        self.twin = self.rt = None

    # ------------------------------------------------------------------ job steps
    @staticmethod
    def upload(client: httpx.Client) -> str:
        r = client.post("/toolpaths", content=S_CURVE, headers={"content-type": "application/json"})
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    @staticmethod
    def plan(client: httpx.Client, toolpath: str) -> str:
        """A plan of the default recipe for m1, built once and run by several jobs."""
        r = client.post(f"/toolpaths/{toolpath}/plans", json={"machine_id": "m1"})
        assert r.status_code in (200, 201, 202), r.text
        plan_id = str(r.json()["id"])
        doc = poll(
            "plan done",
            lambda: (
                (d := client.get(f"/plans/{plan_id}").json())["state"] in ("done", "failed") and d
            ),
            120,
            0.2,
        )
        assert doc["state"] == "done", doc["error"]
        return plan_id

    @staticmethod
    def start_job(client: httpx.Client, plan_id: str, mode: str = "mpcc+feedback") -> str:
        r = client.post(
            "/jobs", json={"machine_id": "m1", "plan_id": plan_id, "mode": mode, "k_ce": 0.25}
        )
        assert r.status_code == 201, r.text
        return str(r.json()["id"])

    @staticmethod
    def job(client: httpx.Client, job_id: str) -> dict[str, Any]:
        r = client.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        doc: dict[str, Any] = r.json()
        return doc

    @classmethod
    def wait_state(
        cls, client: httpx.Client, job_id: str, states: tuple[str, ...], timeout_s: float = 60
    ) -> dict[str, Any]:
        return dict(
            poll(
                f"job {job_id} in {states}",
                lambda: (d := cls.job(client, job_id))["state"] in states and d,
                timeout_s,
            )
        )

    @classmethod
    def wait_progress(cls, client: httpx.Client, job_id: str, pct: float) -> dict[str, Any]:
        """The job's document once it reports at least ``pct`` % (or has ended)."""
        return dict(
            poll(
                f"job {job_id} at {pct} %",
                lambda: (
                    (
                        (d := cls.job(client, job_id))["progress_pct"] >= pct
                        or d["state"] in TERMINAL
                    )
                    and d
                ),
                60,
                0.02,
            )
        )

    @staticmethod
    def samples(client: httpx.Client, job_id: str, fields: str = "nCycle,nFlags") -> Any:
        r = client.get(f"/jobs/{job_id}/samples", params={"fields": fields})
        assert r.status_code == 200, r.text
        return {k: np.asarray(v) for k, v in r.json()["data"].items()}

    @classmethod
    def check_complete(cls, client: httpx.Client, job_id: str) -> dict[str, Any]:
        """Done, every planned cycle stored once and in order, a report, no hold in the run."""
        doc = cls.wait_state(client, job_id, TERMINAL)
        assert doc["state"] == "done", doc["error"]
        data = cls.samples(client, job_id)
        assert data["nCycle"].tolist() == list(range(doc["cycles_planned"]))
        assert doc["cycles_received"] == doc["cycles_planned"] and doc["gaps"] == []
        assert not np.any(data["nFlags"] & (StatusFlag.WATCHDOG | StatusFlag.HOLD_GENERATED))
        assert doc["report"]["measured"]["ttp_contour_max_um"] > 0
        assert doc["report"]["cycles"] == doc["cycles_planned"]
        return doc

    @staticmethod
    def status(client: httpx.Client) -> dict[str, Any]:
        """The controller's latest status as the twin polls it."""
        doc: dict[str, Any] = client.get("/machines/m1/status").json()["status"]
        return doc
