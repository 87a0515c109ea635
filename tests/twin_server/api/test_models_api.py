"""REST /machines/{id}/models, /identify and promotion, in-process: samples of a plant run are
stored as a finished job, identified into versions that are never overwritten; the promoted
version is what new plans use and what the next start-up loads."""

from __future__ import annotations

import time
import uuid
import warnings
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy.orm import Session
from starlette.exceptions import StarletteDeprecationWarning

from shared.ads_contract import SAMPLE_DTYPE
from shared.machine import Machine
from shared.machine_file import load_plant
from twin_server.app import create_app
from twin_server.db.models import JobRow
from twin_server.history import sample_store
from twin_server.interpolation import interpolate
from twin_server.settings import TwinSettings, load_settings
from twin_server.simulation import run_online
from twin_server.toolpath import load_toolpath

with warnings.catch_warnings():
    # Starlette asks for httpx2; the project's test extra pins httpx, which still works.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[3]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
# Controllers that are never started: identification needs only stored samples.
MACHINES = [
    {"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9},
    {"id": "m2", "ams_net_id": "127.0.0.9.1.2", "host": "127.0.0.9", "tcp_port": 9},
]
API = "/api/v1"


@pytest.fixture(scope="module")
def s_curve_samples(damped_machine: Machine) -> np.ndarray:
    """SAMPLE_DTYPE records of the S-shaped path on the noisy mismatch plant (plant code)."""
    plant = load_plant(ROOT / "plants" / "mismatch_noisy.toml", damped_machine)
    interp = interpolate(load_toolpath("s-curve").path, damped_machine)
    pose = np.hstack([interp.tip, interp.orientation])
    tr = run_online(damped_machine, plant.build(0.002), interp.axes, pose)
    rec = np.zeros(interp.cycles, dtype=SAMPLE_DTYPE)
    rec["nCycle"] = np.arange(interp.cycles)
    rec["fAxisAct"] = tr.position
    rec["fAxisVel"] = tr.velocity
    rec["fMotorCurrent"] = tr.current
    rec["fAxisApplied"] = tr.applied
    return rec


def settings_for(tmp_path: Path) -> TwinSettings:
    return load_settings(database_path=tmp_path / "twin.sqlite", machines=MACHINES)


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(settings_for(tmp_path), migrate=True)) as c:
        yield c


def store_job(client: TestClient, samples: np.ndarray, machine_id: str = "m1") -> str:
    """A finished job with ``samples``, as the job service leaves one."""
    r = client.post(
        f"{API}/toolpaths", content=S_CURVE, headers={"content-type": "application/json"}
    )
    toolpath_id = r.json()["id"]
    job_id = uuid.uuid4().hex
    engine = client.app.state.engine  # type: ignore[attr-defined]
    now = datetime.now(UTC)
    with Session(engine) as s, s.begin():
        s.add(
            JobRow(
                id=job_id, machine_id=machine_id, toolpath_id=toolpath_id, mode="none",
                state="done", gaps=[], started_at=now - timedelta(seconds=4), finished_at=now,
            )
        )  # fmt: skip
    sample_store(engine).append_many(job_id, [(0, samples)])
    return job_id


def wait_plan(client: TestClient, plan_id: str) -> dict[str, Any]:
    deadline = time.monotonic() + 60
    while (plan := client.get(f"{API}/plans/{plan_id}").json())["state"] not in (
        "done",
        "failed",
    ):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    return dict(plan)


def test_identify_stores_versions_and_promotion_steers_plans(
    tmp_path: Path, s_curve_samples: np.ndarray, damped_machine: Machine
) -> None:
    with TestClient(create_app(settings_for(tmp_path), migrate=True)) as client:
        job_id = store_job(client, s_curve_samples)
        models = client.get(f"{API}/machines/m1/models").json()
        assert [m["version"] for m in models] == [0]
        assert models[0]["source"] == "machine_file" and models[0]["in_use"]

        r = client.post(f"{API}/machines/m1/identify", json={"job_ids": [job_id]})
        assert r.status_code == 201, r.text
        v1 = r.json()
        assert v1["version"] == 1 and not v1["promoted"] and not v1["in_use"]
        fit = v1["fit"]
        assert fit["job_ids"] == [job_id] and fit["previous_version"] == 0
        x = fit["axes"]["X"]
        assert x["status"] == "identified"
        jm = x["parameters"]["jm"]
        assert jm["ci95"][0] < jm["value"] < jm["ci95"][1]
        assert v1["servo"]["X"]["jm"] == pytest.approx(jm["value"])
        assert v1["servo"]["X"]["kv"] == damped_machine.servo[0].kv  # drive gains: the file's
        assert x["drive_gains"]["kv"]["status"] == "agrees"
        assert fit["axes"]["Z"]["parameters"]["jm"]["status"] == "not identifiable"
        assert fit["axes"]["Z"]["parameters"]["jm"]["value"] is None

        # A time range finds the same job; a second identification is a new version.
        start = (datetime.now(UTC) - timedelta(minutes=5)).isoformat()
        r = client.post(f"{API}/machines/m1/identify", json={"from": start})
        assert r.status_code == 201, r.text
        assert r.json()["version"] == 2
        assert client.get(f"{API}/machines/m1/models/1").json() == v1  # never overwritten

        r = client.post(f"{API}/machines/m1/models/1/promote")
        assert r.status_code == 200 and r.json()["promoted"] and r.json()["in_use"]
        listed = client.get(f"{API}/machines/m1/models").json()
        assert [(m["version"], m["in_use"]) for m in listed] == [(0, False), (1, True), (2, False)]
        assert listed[1]["fit"]["status"]["X"] == "identified"

        # The next plan uses version 1 and records it.
        toolpath = client.get(f"{API}/toolpaths").json()[0]["id"]
        r = client.post(f"{API}/toolpaths/{toolpath}/plans", json={"machine_id": "m1"})
        plan = wait_plan(client, r.json()["id"])
        assert plan["state"] == "done" and plan["model_version_id"] == v1["id"]
        registry = client.app.state.machines  # type: ignore[attr-defined]
        assert registry.get("m1").current_model.servo[0].jm == pytest.approx(jm["value"])
        assert registry.get("m2").model_version_id is None  # other machines untouched

    # A restart loads the promoted version.
    with TestClient(create_app(settings_for(tmp_path), migrate=True)) as client:
        registry = client.app.state.machines  # type: ignore[attr-defined]
        assert registry.get("m1").model_version_id == v1["id"]
        assert registry.get("m1").current_model.servo[0].jm == pytest.approx(jm["value"])
        # Promoting version 0 returns to the machine file.
        r = client.post(f"{API}/machines/m1/models/0/promote")
        assert r.status_code == 200 and r.json()["in_use"]
        assert registry.get("m1").model_version_id is None
        assert registry.get("m1").current_model.servo == damped_machine.servo
        assert not any(m["promoted"] for m in client.get(f"{API}/machines/m1/models").json()[1:])


def test_identify_requests_validated(client: TestClient, s_curve_samples: np.ndarray) -> None:
    job_id = store_job(client, s_curve_samples)
    url = f"{API}/machines/m1/identify"
    r = client.post(url, json={})
    assert r.status_code == 422 and "job_ids or a time range" in r.json()["detail"]
    r = client.post(url, json={"job_ids": [job_id], "from": "2026-01-01T00:00:00Z"})
    assert r.status_code == 422
    assert client.post(url, json={"job_ids": ["nope"]}).status_code == 404
    r = client.post(f"{API}/machines/m2/identify", json={"job_ids": [job_id]})
    assert r.status_code == 400 and "ran on machine m1" in r.json()["detail"]
    r = client.post(url, json={"from": "2001-01-01T00:00:00Z", "to": "2001-01-02T00:00:00Z"})
    assert r.status_code == 400 and "no finished job" in r.json()["detail"]
    assert (
        client.post(f"{API}/machines/nope/identify", json={"job_ids": [job_id]}).status_code == 404
    )
    assert client.get(f"{API}/machines/m1/models/7").status_code == 404
    assert client.post(f"{API}/machines/m1/models/7/promote").status_code == 404
    r = client.post(url, json={"job_ids": [job_id], "promote": True})
    assert r.status_code == 201 and r.json()["in_use"]
    r = client.get(f"{API}/machines/m1/improve/nope")
    assert r.status_code == 404
    r = client.post(f"{API}/machines/m1/improve", json={"toolpath_id": "nope"})
    assert r.status_code == 404
