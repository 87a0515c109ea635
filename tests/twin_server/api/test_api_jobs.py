"""REST layer of plans, jobs and access control, in-process (no controller needed)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from shared.axes import Axis
from shared.errors import ContourTwinError
from twin_server.api.deps import field_names
from twin_server.api.schemas import TRACE_UNITS, TraceBody
from twin_server.app import create_app
from twin_server.services.jobs import JobTrace, TracePoints
from twin_server.settings import load_settings

ROOT = Path(__file__).resolve().parents[3]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
# A controller that is never started: planning needs only the machine file.
MACHINES = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]


def make_client(tmp_path: Path, **settings: Any) -> TestClient:
    s = load_settings(database_path=tmp_path / "twin.sqlite", machines=MACHINES, **settings)
    return TestClient(create_app(s, migrate=True))


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path) as c:
        yield c


def upload(client: TestClient, headers: dict[str, str] | None = None) -> Any:
    return client.post(
        "/api/v1/toolpaths",
        content=S_CURVE,
        headers={"content-type": "application/json", **(headers or {})},
    )


def test_plan_in_background_with_predictions(client: TestClient) -> None:
    toolpath = upload(client).json()["id"]
    r = client.post(f"/api/v1/toolpaths/{toolpath}/plans", json={"machine_id": "m1", "k_ce": 4.0})
    assert r.status_code == 202 and r.json()["state"] in ("queued", "planning", "done")
    plan_id = r.json()["id"]
    deadline = time.monotonic() + 60
    while (plan := client.get(f"/api/v1/plans/{plan_id}").json())["state"] not in (
        "done",
        "failed",
    ):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert plan["state"] == "done", plan["error"]
    # The typed body answers the document the plan service keeps, member for member.
    assert plan == client.app.state.plans.get(plan_id)  # type: ignore[attr-defined]
    assert plan["progress_pct"] == 100.0 and plan["cycles_done"] == plan["cycles_total"] > 1000
    res = plan["result"]
    none, mpcc = res["predicted"]["none"], res["predicted"]["mpcc"]
    assert mpcc["ttp_contour_max_um"] < 0.05 * none["ttp_contour_max_um"]
    assert set(res["critical_k_ce"]) == set("XYZAC")
    assert res["warnings"] and "critical gain" in res["warnings"][0]  # 4.0 > 0.5 * 4.55 (Y)


def test_job_requests_validated(client: TestClient) -> None:
    toolpath = upload(client).json()["id"]
    r = client.post("/api/v1/jobs", json={"machine_id": "nope", "toolpath_id": toolpath})
    assert r.status_code == 404 and "no machine 'nope'" in r.json()["detail"]
    r = client.post("/api/v1/jobs", json={"machine_id": "m1", "toolpath_id": "missing"})
    assert r.status_code == 404
    r = client.post("/api/v1/jobs", json={"machine_id": "m1"})
    assert r.status_code == 400 and "exactly one of toolpath_id and plan_id" in r.json()["detail"]
    r = client.post(
        "/api/v1/jobs", json={"machine_id": "m1", "toolpath_id": toolpath, "mode": "fast"}
    )
    assert r.status_code == 422 and r.json()["where"] == "body.mode"
    assert client.get("/api/v1/jobs").json() == []  # nothing stored by the refused requests
    assert client.get("/api/v1/jobs/none").status_code == 404


def test_status_of_an_unreachable_controller_is_stale(client: TestClient) -> None:
    time.sleep(0.5)
    doc = client.get("/api/v1/machines/m1/status").json()
    assert doc["link"]["ok"] is False and doc["link"]["stale"] is True and doc["link"]["error"]
    assert client.get("/api/v1/machines").json()[0]["ams_net_id"] == "127.0.0.9.1.1"


def test_token_required_when_configured(tmp_path: Path) -> None:
    with make_client(tmp_path, api_token="s3cret") as c:
        assert upload(c).status_code == 401
        assert upload(c, {"authorization": "Bearer wrong"}).status_code == 401
        assert upload(c, {"authorization": "Bearer s3cret"}).status_code == 201
        assert c.get("/api/v1/toolpaths").status_code == 200  # reading stays open


def test_token_generated_beyond_loopback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    token_file = tmp_path / "api-token"
    with make_client(tmp_path, host="0.0.0.0", token_file=token_file) as c:
        token = token_file.read_text().strip()
        assert token not in capsys.readouterr().err  # the log names the file only
        assert upload(c).status_code == 401
        assert upload(c, {"authorization": f"Bearer {token}"}).status_code == 201
    # The same token on the next start, and no new message.
    with make_client(tmp_path, host="0.0.0.0", token_file=token_file):
        assert token not in capsys.readouterr().err
        assert token_file.read_text().strip() == token


def test_open_on_loopback_without_token(client: TestClient) -> None:
    assert upload(client).status_code == 201


def wait_plan(client: TestClient, plan_id: str) -> Any:
    deadline = time.monotonic() + 60
    while (plan := client.get(f"/api/v1/plans/{plan_id}").json())["state"] not in (
        "done",
        "failed",
    ):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert plan["state"] == "done", plan["error"]
    return plan


def test_plans_report_command_limits_and_jobs_refuse_an_excess(client: TestClient) -> None:
    toolpath = upload(client).json()["id"]
    url = f"/api/v1/toolpaths/{toolpath}/plans"
    default = wait_plan(client, client.post(url, json={"machine_id": "m1"}).json()["id"])
    usage = default["result"]["command_limits"]
    assert default["result"]["recipe"]["compensation"] == "constrained"
    assert usage["within"] and usage["max_ratio"] <= 1.0 + 1e-6 and usage["cycles_over"] == 0
    assert default["result"]["lead_in_cycles"] > 0 and default["result"]["lead_out_cycles"] > 0

    body = {"machine_id": "m1", "compensation": "mpcc", "friction": False}
    closed_form = wait_plan(client, client.post(url, json=body).json()["id"])
    excess = closed_form["result"]["command_limits"]
    assert not excess["within"] and excess["jerk"]["A"] > 10.0
    assert any("exceed the command limits" in w for w in closed_form["result"]["warnings"])
    job = {"machine_id": "m1", "plan_id": closed_form["id"], "mode": "mpcc"}
    refused = client.post("/api/v1/jobs", json=job)
    assert refused.status_code == 400
    assert "exceeds the command limits" in refused.json()["detail"]
    assert "jerk A" in refused.json()["detail"]
    allowed = client.post("/api/v1/jobs", json={**job, "allow_limit_excess": True})
    assert allowed.status_code == 201


def test_field_lists_of_samples_and_commands_parse_alike() -> None:
    known = ("nCycle", "fAxisAct", "fTtpError")
    assert field_names(None, known, "sample") == list(known)
    assert field_names("", known, "sample") == list(known)  # empty: every member
    assert field_names(" fTtpError, ,nCycle,", known, "sample") == ["fTtpError", "nCycle"]
    assert field_names(" , ", known, "sample") == []  # only separators: no member
    with pytest.raises(ContourTwinError) as exc:
        field_names("nCycle,fNope,x", known, "command")
    assert str(exc.value) == (
        "unknown command fields ['fNope', 'x']; known: nCycle, fAxisAct, fTtpError"
    )


def test_trace_of_a_job_without_samples_is_empty(client: TestClient) -> None:
    toolpath = upload(client).json()["id"]
    r = client.post("/api/v1/jobs", json={"machine_id": "m1", "toolpath_id": toolpath})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    deadline = time.monotonic() + 60
    while (job := client.get(f"/api/v1/jobs/{job_id}").json())["state"] not in (
        "done",
        "failed",
        "cancelled",
    ):
        assert time.monotonic() < deadline, job
        time.sleep(0.1)
    assert job["state"] == "failed" and job["plan_id"] is not None  # no controller: no samples
    assert job == client.app.state.jobs.get(job_id)  # type: ignore[attr-defined]
    assert client.get("/api/v1/jobs").json() == [job]
    r = client.get(f"/api/v1/jobs/{job_id}/trace", params={"max_points": 2})
    assert r.status_code == 200, r.text
    assert r.json() == {
        "job_id": job_id,
        "plan_id": job["plan_id"],
        "state": "failed",
        "units": TRACE_UNITS,
        "cycles_planned": job["cycles_planned"],
        "count": 0,
        "every": 1,
    }
    assert client.get("/api/v1/jobs/nope/trace").status_code == 404


def test_trace_body_converts_and_rounds_at_the_edge() -> None:
    m = 3
    rng = np.random.default_rng(14)
    axes = rng.normal(0.0, 0.1, (4, m, 5))
    points = TracePoints(
        samples=7, every=3, cycle=np.array([0, 3, 6]), t_s=np.array([0.0, 0.006, 0.012]),
        tip_ref_m=rng.normal(0, 0.1, (m, 3)), tip_act_m=rng.normal(0, 0.1, (m, 3)),
        tip_foot_m=rng.normal(0, 0.1, (m, 3)), ttp_contour_m=np.array([1.23456e-6, 2e-6, 0.0]),
        tori_contour_rad=np.array([1.234567e-4, 0.0, 1e-3]),
        command=axes[0], precomp=axes[1], applied=axes[2], actual=axes[3],
    )  # fmt: skip
    job = {"plan_id": "p1", "state": "done", "cycles_planned": 9}
    doc = TraceBody.of("j1", JobTrace(job, points)).model_dump(mode="json", exclude_unset=True)
    assert doc["count"] == 3 and doc["every"] == 3 and doc["samples"] == 7
    assert doc["units"] == TRACE_UNITS and doc["cycle"] == [0, 3, 6]
    assert doc["ttp_contour_um"] == [1.235, 2.0, 0.0]  # µm, 3 decimals
    assert doc["tori_contour_mrad"] == [0.12346, 0.0, 1.0]  # mrad, 5 decimals
    assert doc["tip_ref_mm"][1] == np.round(points.tip_ref_m[:, 1] * 1e3, 6).tolist()
    x, a = doc["axes"][Axis.X], doc["axes"][Axis.A]
    assert (x["name"], x["unit"], a["name"], a["unit"]) == ("X", "mm", "A", "deg")
    assert x["applied"] == np.round(axes[2][:, Axis.X] * 1e3, 6).tolist()
    assert a["actual"] == np.round(np.degrees(axes[3][:, Axis.A]), 7).tolist()
    assert list(x) == ["name", "unit", "command", "precomp", "applied", "actual"]
