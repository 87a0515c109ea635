"""HTTP security of the twin's server: write access for costly requests, token handling, Host
and Origin checks (DNS rebinding, cross-site requests), security headers on every response."""

from __future__ import annotations

import json
import logging
import stat
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from twin_server.api.guard import allowed_host_names, split_host
from twin_server.app import create_app
from twin_server.settings import load_settings
from twin_server.toolpath.schema import _EXAMPLE

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

API = "/api/v1"
MACHINES = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]
GCODE = "G90 G21\nG01 X0 Y0 Z0 F600\nX10\nX20 Y5\n"
TEXT = {"content-type": "text/plain"}


def make_client(tmp_path: Path, **settings: Any) -> TestClient:
    s = load_settings(
        database_path=tmp_path / "twin.sqlite",
        machines=MACHINES,
        token_file=tmp_path / "api-token",
        status_poll_s=10,
        **settings,
    )
    return TestClient(create_app(s, migrate=True))


@pytest.fixture()
def client(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path) as c:
        yield c


def upload_line(client: TestClient, **headers: str) -> Any:
    return client.post(f"{API}/toolpaths", json=_EXAMPLE, headers=headers)


def stored(client: TestClient) -> int:
    return len(client.get(f"{API}/toolpaths").json())


# ------------------------------------------------------------------------------- write access
def test_interpolation_needs_the_token(tmp_path: Path) -> None:
    with make_client(tmp_path, api_token="s3cret") as c:
        toolpath = upload_line(c, authorization="Bearer s3cret").json()["id"]
        refused = c.post(f"{API}/toolpaths/{toolpath}/interpolation")
        assert refused.status_code == 401 and refused.headers["www-authenticate"] == "Bearer"
        assert "Authorization: Bearer" in refused.json()["detail"]
        ok = c.post(
            f"{API}/toolpaths/{toolpath}/interpolation", headers={"authorization": "Bearer s3cret"}
        )
        assert ok.status_code == 200 and ok.json()["summary"]["cycles"] > 0
        assert c.get(f"{API}/toolpaths/{toolpath}").status_code == 200  # reading stays open


def test_every_post_of_the_schema_needs_write_access(tmp_path: Path) -> None:
    with make_client(tmp_path, api_token="s3cret") as c:
        paths = c.get("/openapi.json").json()["paths"]
        posts = [p for p, ops in paths.items() if "post" in ops]
        assert len(posts) == 9
        for path in posts:
            url = path.replace("{machine_id}", "m1").replace("{version}", "0")
            url = url.replace("{toolpath_id}", "t1").replace("{job_id}", "j1")
            assert c.post(url, json={}).status_code == 401, path


@pytest.mark.parametrize(
    "value",
    [
        "Bearer tök".encode(),  # UTF-8
        "Bearer tök".encode("latin-1"),
        "Bearer s3cret\u00a0".encode("latin-1"),
        b"Bearer \xff\xfe",
    ],
)
def test_a_token_beyond_ascii_is_refused_not_an_error(tmp_path: Path, value: bytes) -> None:
    with make_client(tmp_path, api_token="s3cret") as c:
        r = c.post(f"{API}/toolpaths", json=_EXAMPLE, headers={"authorization": value})
        assert r.status_code == 401, r.text
        assert stored(c) == 0


def test_a_non_ascii_token_setting_works(tmp_path: Path) -> None:
    with make_client(tmp_path, api_token="grüße") as c:
        header = {"authorization": "Bearer grüße".encode()}
        assert c.post(f"{API}/toolpaths", json=_EXAMPLE, headers=header).status_code == 201


def test_generated_token_is_never_logged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    token_file = tmp_path / "api-token"
    with caplog.at_level(logging.INFO), make_client(tmp_path, host="0.0.0.0") as c:
        token = token_file.read_text().strip()
        assert len(token) >= 40
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        out = capsys.readouterr()
        assert token not in out.err + out.out + caplog.text
        assert str(token_file) in caplog.text  # the operator learns where to read it
        assert upload_line(c).status_code == 401
        assert upload_line(c, authorization=f"Bearer {token}").status_code == 201


# ------------------------------------------------------------------------------------ Host
@pytest.mark.parametrize(
    "host", ["127.0.0.1:8000", "localhost", "LOCALHOST.:8000", "[::1]:8000", "testserver"]
)
def test_loopback_hosts_are_answered(client: TestClient, host: str) -> None:
    assert client.get(f"{API}/toolpaths", headers={"host": host}).status_code == 200


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8000", "10.0.0.5", "[::2]:80"])
def test_unknown_hosts_are_refused(client: TestClient, host: str) -> None:
    """DNS rebinding: a page of evil.example whose name now resolves to 127.0.0.1."""
    for method, url in (("GET", f"{API}/toolpaths"), ("GET", "/"), ("POST", f"{API}/toolpaths")):
        r = client.request(method, url, headers={"host": host, **TEXT}, content=GCODE)
        assert r.status_code == 400, (method, url, r.text)
        assert r.json()["where"] == "header.host" and "TWIN_ALLOWED_HOSTS" in r.json()["detail"]
    assert stored(client) == 0


def test_allowed_hosts_setting(tmp_path: Path) -> None:
    with make_client(tmp_path, allowed_hosts=("twin.example", "10.0.0.5")) as c:
        assert c.get(f"{API}/machines", headers={"host": "twin.example:8000"}).status_code == 200
        assert c.get(f"{API}/machines", headers={"host": "10.0.0.5"}).status_code == 200
        assert c.get(f"{API}/machines", headers={"host": "localhost"}).status_code == 400
    with make_client(tmp_path, allowed_hosts=("*",)) as c:
        assert c.get(f"{API}/machines", headers={"host": "any.example"}).status_code == 200


def test_default_hosts_follow_the_bind_address() -> None:
    names = allowed_host_names(load_settings(host="192.168.1.20"))
    assert names is not None and {"192.168.1.20", "localhost", "::1"} <= names
    assert "evil.example" not in names
    assert allowed_host_names(load_settings(host="0.0.0.0", api_token="t")) is None
    assert split_host("[::1]:8000", "http") == ("::1", 8000)
    assert split_host("Example.ORG.", "https") == ("example.org", 443)


# ---------------------------------------------------------------------------------- Origin
@pytest.mark.parametrize(
    "origin", ["http://evil.example", "http://127.0.0.1:9999", "https://testserver", "null", "x"]
)
def test_cross_origin_writes_are_refused(client: TestClient, origin: str) -> None:
    """A page elsewhere posting G-code as text/plain (a CORS simple request, no preflight)."""
    r = client.post(f"{API}/toolpaths", content=GCODE, headers={"origin": origin, **TEXT})
    assert r.status_code == 403, r.text
    assert r.json()["where"] == "header.origin"
    assert stored(client) == 0
    # Reading with a foreign Origin is answered (the browser keeps it from the page: no CORS).
    read = client.get(f"{API}/toolpaths", headers={"origin": origin})
    assert read.status_code == 200 and "access-control-allow-origin" not in read.headers


def test_same_origin_and_allowed_origins_may_write(tmp_path: Path) -> None:
    with make_client(tmp_path, allowed_origins=("https://cam.example:8443",)) as c:
        own = c.post(
            f"{API}/toolpaths", content=GCODE, headers={"origin": "http://testserver", **TEXT}
        )
        assert own.status_code == 201, own.text
        cam = upload_line(c, origin="https://cam.example:8443")
        assert cam.status_code == 201, cam.text
        assert upload_line(c, origin="https://cam.example").status_code == 403  # other port
        assert stored(c) == 2


# --------------------------------------------------------------------------------- headers
def test_security_headers_on_every_response(client: TestClient) -> None:
    responses = {
        "api": client.get(f"{API}/machines"),
        "404": client.get(f"{API}/toolpaths/none"),
        "422": client.get(f"{API}/jobs/j1/samples?from=-1"),
        "405": client.put(f"{API}/jobs"),
        "refused": client.get(f"{API}/machines", headers={"host": "evil.example"}),
        "page": client.get("/"),
        "docs": client.get("/docs"),
        "schema": client.get("/openapi.json"),
    }
    for name, r in responses.items():
        assert r.headers["x-content-type-options"] == "nosniff", name
        assert r.headers["x-frame-options"] == "DENY", name
        assert r.headers["referrer-policy"] == "no-referrer", name
        assert r.headers["cross-origin-resource-policy"] == "same-origin", name
        assert "server" not in r.headers or "uvicorn" not in r.headers["server"], name
    assert responses["api"].headers["content-security-policy"].startswith("default-src 'none'")
    assert responses["api"].headers["cache-control"] == "no-store"
    # The dashboard keeps its own policy; /docs (Swagger UI from a CDN) gets none.
    assert "script-src 'self'" in responses["page"].headers["content-security-policy"]
    assert "content-security-policy" not in responses["docs"].headers


def test_stream_gets_the_headers_too(client: TestClient) -> None:
    with client.stream("GET", f"{API}/machines/m1/status/stream") as r:
        assert r.status_code == 200 and r.headers["x-content-type-options"] == "nosniff"
        first = next(r.iter_lines())
        assert first == "event: status"


def test_openapi_error_bodies_are_valid_json_schema(client: TestClient) -> None:
    body = client.get("/openapi.json").json()["components"]["schemas"]["ErrorBody"]
    assert body["required"] == ["detail"] and json.dumps(body)
