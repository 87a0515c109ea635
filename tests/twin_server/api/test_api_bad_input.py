"""Bad input over REST gets a 4xx with a location, never a 5xx; reads during a database outage
get 503 with ``Retry-After``. The hand cases of the bad-input issue, on SQLite and PostgreSQL."""

from __future__ import annotations

import http.client
import json
import os
import subprocess
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port, fresh_postgres_database
from starlette.exceptions import StarletteDeprecationWarning

from twin_server.app import create_app
from twin_server.settings import load_settings
from twin_server.toolpath.schema import _EXAMPLE

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

API = "/api/v1"
MACHINES = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_text()
NUL = "%00"


def make_client(database_url: str | None, tmp_path: Path, **settings: Any) -> TestClient:
    s = load_settings(
        database_url=database_url,
        database_path=tmp_path / "twin.sqlite",
        machines=MACHINES,
        status_poll_s=10,
        **settings,
    )
    return TestClient(create_app(s, migrate=True))


@pytest.fixture(
    params=["sqlite", pytest.param("postgresql", marks=pytest.mark.e2e)],
)
def client(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TestClient]:
    """The API on SQLite, and on a real PostgreSQL (where a NUL in a text value is an error)."""
    url = None
    if request.param == "postgresql":
        url = fresh_postgres_database(request.getfixturevalue("postgres_url"))
    with make_client(url, tmp_path) as c:
        yield c


def assert_error(response: Any, status: int, where: str | None) -> dict[str, Any]:
    assert response.status_code == status, response.text
    body: dict[str, Any] = response.json()
    assert set(body) == {"detail", "where"} and isinstance(body["detail"], str)
    assert body["where"] == where, body
    return body


def assert_nothing_stored(client: TestClient) -> None:
    assert client.get(f"{API}/toolpaths").json() == []
    assert client.get(f"{API}/jobs").json() == []


def doc(**changes: Any) -> dict[str, Any]:
    return {**json.loads(json.dumps(_EXAMPLE)), **changes}


# -------------------------------------------------------------------------------- NUL characters
NUL_PATHS = [
    ("GET", f"/toolpaths/a{NUL}b"),
    ("POST", f"/toolpaths/a{NUL}b/interpolation"),
    ("POST", f"/toolpaths/a{NUL}b/plans"),
    ("GET", f"/plans/{NUL}"),
    ("GET", f"/plans/a{NUL}/commands"),
    ("GET", f"/jobs/a{NUL}"),
    ("POST", f"/jobs/a{NUL}/cancel"),
    ("GET", f"/jobs/a{NUL}/samples"),
    ("GET", f"/jobs/a{NUL}/trace"),
    ("GET", f"/machines/m{NUL}1"),
    ("GET", f"/machines/m1{NUL}/models"),
    ("GET", f"/machines/m1/improve/x{NUL}"),
]


@pytest.mark.parametrize(("method", "path"), NUL_PATHS)
def test_nul_in_a_path_id_is_422_at_the_edge(client: TestClient, method: str, path: str) -> None:
    assert_error(client.request(method, API + path, json={}), 422, "path")


def test_nul_in_query_values_and_static_paths(client: TestClient) -> None:
    body = assert_error(client.post(f"{API}/toolpaths?name=a{NUL}", json=doc()), 422, "query.name")
    assert "NUL" in body["detail"]
    assert_error(client.get(f"{API}/jobs/j1/samples?fields=x{NUL}"), 422, "query.fields")
    assert_error(client.get(f"/static/app.js{NUL}.json"), 422, "path")
    assert_error(client.get(f"/static/{NUL}"), 422, "path")
    assert_nothing_stored(client)


@pytest.mark.parametrize(
    ("path", "body", "where"),
    [
        ("/jobs", {"machine_id": "m1", "toolpath_id": "a\x00b"}, "body.toolpath_id"),
        ("/jobs", {"machine_id": "m\x001", "plan_id": "p"}, "body.machine_id"),
        ("/machines/m1/identify", {"job_ids": ["j\x00"]}, "body.job_ids.0"),
        ("/machines/m1/improve", {"toolpath_id": "\x00"}, "body.toolpath_id"),
        (
            "/machines/m1/optimize-feed",
            {"toolpath_id": "t\x00", "ttp_tolerance_um": 5},
            "body.toolpath_id",
        ),
        ("/toolpaths/t1/plans", {"machine_id": "m1\x00"}, "body.machine_id"),
        ("/toolpaths", doc(name="line\x00"), "name"),
        ("/toolpaths", doc(description="a\x00b"), "description"),
    ],
)
def test_nul_in_a_json_body_is_422_naming_the_field(
    client: TestClient, path: str, body: dict[str, Any], where: str
) -> None:
    response = client.post(API + path, json=body)
    assert_error(response, 422, where)
    assert_nothing_stored(client)


def test_nul_in_gcode_text_names_the_line(client: TestClient) -> None:
    program = "G90 G21\nG01 X0 Y0 Z0 F600 (a\x00b)\nX10\n"
    response = client.post(
        f"{API}/toolpaths", content=program, headers={"content-type": "text/plain"}
    )
    body = assert_error(response, 422, "line 2")
    assert "NUL" in body["detail"]
    assert_nothing_stored(client)


# ---------------------------------------------------------------------------- numbers and ranges
@pytest.mark.parametrize("version", [2**31, 2**63, 2**64, -1])
def test_model_versions_beyond_the_database_integer(client: TestClient, version: int) -> None:
    assert_error(client.get(f"{API}/machines/m1/models/{version}"), 422, "path.version")
    assert_error(client.post(f"{API}/machines/m1/models/{version}/promote"), 422, "path.version")


def test_cycle_ranges(client: TestClient) -> None:
    body = assert_error(client.get(f"{API}/jobs/j1/samples?from=100&to=10"), 422, "query.to")
    assert "comes before from = 100" in body["detail"]
    assert_error(client.get(f"{API}/plans/p1/commands?from=100&to=10"), 422, "query.to")
    assert_error(client.get(f"{API}/jobs/j1/samples?from={2**63}"), 422, "query.from")
    assert_error(client.get(f"{API}/jobs/j1/samples?from=0&to={2**31}"), 422, "query.to")
    over = client.get(f"{API}/jobs/j1/samples?from=0&to=600000")  # limit 500,000
    assert "TWIN_MAX_SAMPLE_QUERY_CYCLES" in assert_error(over, 422, "query.to")["detail"]
    assert client.get(f"{API}/jobs/j1/samples?from=10&to=10").status_code == 404  # empty: fine


# ----------------------------------------------------------------------------- degenerate paths
@pytest.mark.parametrize(
    ("tip_mm", "length"),
    [
        ([[5.0, 5.0, 5.0], [5.0, 5.0, 5.0]], "0 mm"),
        ([[0.0, 0.0, 0.0], [8e-15, 0.0, 0.0]], "8e-15 mm"),
        ([[0.0, 0.0, 0.0], [0.0009, 0.0, 0.0]], "0.0009 mm"),
    ],
)
def test_degenerate_toolpaths_are_refused_at_upload(
    client: TestClient, tip_mm: list[list[float]], length: str
) -> None:
    body = assert_error(client.post(f"{API}/toolpaths", json=doc(tip_mm=tip_mm)), 422, "tip_mm")
    assert f"is {length} long, shorter than the minimum 0.001 mm" in body["detail"]
    assert_nothing_stored(client)


def test_degenerate_gcode_program_is_refused(client: TestClient) -> None:
    program = "G90 G21\nG01 X1 Y2 Z3 F600\nX1 Y2 Z3\nX1 Y2 Z3\n"
    r = client.post(f"{API}/toolpaths", content=program, headers={"content-type": "text/plain"})
    assert 400 <= r.status_code < 500 and set(r.json()) == {"detail", "where"}, r.text
    assert_nothing_stored(client)


@pytest.mark.parametrize("feed", [1e-12, 0.0009, 10_001.0, 1e12])
def test_feeds_outside_the_physical_range(client: TestClient, feed: float) -> None:
    body = assert_error(
        client.post(f"{API}/toolpaths", json=doc(feed_mm_per_s=feed)), 422, "feed_mm_per_s"
    )
    assert "0.001" in body["detail"] or "10000" in body["detail"]
    program = f"G90 G21\nG01 X0 Y0 Z0 F{feed * 60:.12f}\nX10\nX20 Y5\n"  # F in mm/min
    r = client.post(f"{API}/toolpaths", content=program, headers={"content-type": "text/plain"})
    assert r.status_code == 422 and r.json()["where"] == "feed_mm_per_s", r.text
    assert_nothing_stored(client)


def test_feeds_at_the_bounds_are_accepted(client: TestClient) -> None:
    for feed in (0.001, 10_000.0):
        assert client.post(f"{API}/toolpaths", json=doc(feed_mm_per_s=feed)).status_code == 201


# -------------------------------------------------------------------------- cycles of plans/jobs
def test_plans_jobs_and_interpolations_honour_max_cycles(tmp_path: Path) -> None:
    with make_client(None, tmp_path, max_interpolation_cycles=1000) as client:
        upload = client.post(
            f"{API}/toolpaths", content=S_CURVE, headers={"content-type": "application/json"}
        )
        toolpath = upload.json()["id"]  # 1695 cycles planned, at least 1400 at 2 ms
        for method, path, body in [
            ("POST", f"/toolpaths/{toolpath}/plans", {"machine_id": "m1"}),
            ("POST", f"/toolpaths/{toolpath}/interpolation", None),
            (
                "POST",
                "/machines/m1/optimize-feed",
                {"toolpath_id": toolpath, "ttp_tolerance_um": 9},
            ),
        ]:
            r = client.request(method, API + path, json=body)
            detail = assert_error(r, 422, None)["detail"]
            assert "more than the limit of 1000 (setting TWIN_MAX_INTERPOLATION_CYCLES)" in detail
        # A job plans through the plan service: refused up front once services/jobs.py asks
        # PlanService.check_toolpath, until then failed before a single cycle is planned.
        job = client.post(f"{API}/jobs", json={"machine_id": "m1", "toolpath_id": toolpath})
        if job.status_code == 201:
            deadline = time.monotonic() + 30
            while (state := client.get(f"{API}/jobs/{job.json()['id']}").json())["state"] in (
                "queued",
                "planning",
            ):
                assert time.monotonic() < deadline
                time.sleep(0.05)
            assert state["state"] == "failed" and state["cycles_planned"] == 0
            assert "(setting TWIN_MAX_INTERPOLATION_CYCLES)" in state["error"]
        else:
            assert "TWIN_MAX_INTERPOLATION_CYCLES" in assert_error(job, 422, None)["detail"]
        # The bound is checked at the feed override of the request.
        r = client.post(f"{API}/toolpaths/{toolpath}/interpolation?feed_override=0.01")
        assert "mm at 0.5 mm/s), more than the limit" in assert_error(r, 422, None)["detail"]


# ------------------------------------------------------------------------ schema-shaped answers
def test_405_lists_every_method_of_the_path(client: TestClient) -> None:
    r = client.put(f"{API}/toolpaths")
    assert_error(r, 405, None)
    assert r.headers["allow"] == "GET, POST"
    assert client.delete(f"{API}/jobs/j1/cancel").headers["allow"] == "POST"


def test_openapi_documents_the_error_body_and_statuses(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    ref = {"$ref": "#/components/schemas/ErrorBody"}
    for path, operations in schema["paths"].items():
        for method, op in operations.items():
            codes = set(op["responses"])
            assert {"400", "422", "503"} <= codes, (method, path)
            assert "{" not in path or "404" in codes, (method, path)
            assert method == "get" or {"401", "403"} <= codes, (method, path)
            assert op["responses"]["422"]["content"]["application/json"]["schema"] == ref
            assert "Retry-After" in op["responses"]["503"]["headers"]
    machine = schema["paths"][API + "/machines/{machine_id}"]["get"]["parameters"][0]
    assert machine["schema"]["enum"] == ["m1"]


# ---------------------------------------------------------------------------- database outage
@pytest.mark.e2e
def test_reads_during_a_database_outage_get_503_and_keep_the_connection(
    start_twin_server: Callable[..., Any],
) -> None:
    directory = tempfile.mkdtemp(prefix="ct-pg-outage-")
    script = str(ROOT / "scripts" / "pg-throwaway")
    started = subprocess.run(
        [script, "start", directory, str(free_port())],
        capture_output=True,
        text=True,
        env=dict(os.environ, PG_THROWAWAY_FAST="1"),
        check=False,
    )
    if started.returncode != 0:
        pytest.skip(f"no PostgreSQL server: {started.stderr.strip()[-300:]}")
    try:
        server = start_twin_server([], database_url=started.stdout.strip().splitlines()[-1])
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
        conn.request("GET", f"{API}/toolpaths")
        assert conn.getresponse().read() == b"[]"
        subprocess.run([script, "stop", directory], check=True)  # the outage
        sock = conn.sock
        for path in (f"{API}/toolpaths", f"{API}/jobs", f"{API}/jobs/j1", f"{API}/plans/p1"):
            conn.request("GET", path)
            response = conn.getresponse()
            body = json.loads(response.read())
            assert response.status == 503, body
            assert response.getheader("retry-after") == "2"
            assert response.getheader("connection") != "close"
            assert set(body) == {"detail", "where"} and "database is unavailable" in body["detail"]
        for _ in range(10):  # the same keep-alive connection still answers what needs no database
            conn.request("GET", f"{API}/machines")
            response = conn.getresponse()
            assert response.status == 200 and response.read() == b"[]"
        assert conn.sock is sock  # never reconnected
        conn.close()
    finally:
        subprocess.run([script, "stop", directory], check=False)
