"""REST /api/v1/toolpaths: uploads (JSON, G-code, multipart), errors, limits, list, interpolate."""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from starlette.exceptions import StarletteDeprecationWarning

from twin_server.app import create_app
from twin_server.settings import load_settings
from twin_server.toolpath import load_toolpath, toolpath_to_json, write_g06_2

with warnings.catch_warnings():
    # Starlette asks for httpx2; the project's test extra pins httpx, which still works.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

URL = "/api/v1/toolpaths"
CIRCLE_JSON = toolpath_to_json(load_toolpath("circle"))
G01_PROGRAM = "N10 G90 G21\nN20 G01 X0 Y0 Z0 F3000. (start)\nN30 X10.\nN40 X20. Y5.\nN50 X30. Y5.\n"


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    settings = load_settings(max_upload_bytes=20_000, database_path=tmp_path / "twin.sqlite")
    with TestClient(create_app(settings, migrate=True)) as test_client:
        yield test_client


def stored(client: TestClient) -> list[dict[str, Any]]:
    response = client.get(URL)
    assert response.status_code == 200
    items: list[dict[str, Any]] = response.json()
    return items


def test_upload_json_then_list_and_get(client: TestClient) -> None:
    response = client.post(URL, content=CIRCLE_JSON, headers={"content-type": "application/json"})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["name"] == "circle"
    assert body["source_format"] == "json"
    assert body["fit"] is None
    summary = body["summary"]
    assert summary["length_mm"] == pytest.approx(2 * np.pi * 20.0, rel=1e-12)
    assert summary["machining_time_s"] == pytest.approx(2 * np.pi * 20.0 / 50.0, rel=1e-12)
    assert_allclose(summary["bounds_min_mm"], [-20, -20, 0], atol=1e-6)
    assert_allclose(summary["bounds_max_mm"], [20, 20, 0], atol=1e-6)
    assert response.headers["location"].endswith(f"{URL}/{body['id']}")
    assert [item["id"] for item in stored(client)] == [body["id"]]
    detail = client.get(f"{URL}/{body['id']}").json()
    assert detail["summary"] == summary
    assert detail["toolpath"]["degree"] == 2
    assert_allclose(detail["toolpath"]["tip_mm"], json.loads(CIRCLE_JSON)["tip_mm"], atol=1e-9)


def test_upload_gcode_as_text_and_as_multipart(client: TestClient) -> None:
    text = client.post(
        f"{URL}?name=steps", content=G01_PROGRAM, headers={"content-type": "text/plain"}
    )
    assert text.status_code == 201, text.text
    assert text.json()["source_format"] == "g01"
    assert text.json()["name"] == "steps"
    fit = text.json()["fit"]
    assert fit["n_points"] == 4
    assert fit["tip_error_max_mm"] <= fit["tip_tolerance_mm"] == pytest.approx(1e-3)
    program = write_g06_2(load_toolpath("cone-frustum"))
    upload = client.post(URL, files={"file": ("cone.nc", program.encode(), "text/plain")})
    assert upload.status_code == 201, upload.text
    assert upload.json()["source_format"] == "g06.2"
    assert upload.json()["summary"]["length_mm"] == pytest.approx(2 * np.pi * 40.0, rel=1e-9)
    json_file = client.post(URL, files={"file": ("c.json", CIRCLE_JSON.encode(), "text/plain")})
    assert json_file.status_code == 201, json_file.text
    assert json_file.json()["source_format"] == "json"
    assert len(stored(client)) == 3


def test_format_selector_and_tolerance(client: TestClient) -> None:
    forced = client.post(
        f"{URL}?format=g01&tolerance_mm=0.01",
        content=G01_PROGRAM,
        headers={"content-type": "text/plain"},
    )
    assert forced.status_code == 201, forced.text
    assert forced.json()["fit"]["tip_tolerance_mm"] == pytest.approx(0.01)
    wrong = client.post(
        f"{URL}?format=g06.2", content=G01_PROGRAM, headers={"content-type": "text/plain"}
    )
    assert wrong.status_code == 422
    assert "no G06.2 NURBS curve" in wrong.json()["detail"]
    unknown = client.post(f"{URL}?format=iso", content=G01_PROGRAM)
    assert unknown.status_code == 422
    assert unknown.json()["where"] == "query.format"
    assert len(stored(client)) == 1


@pytest.mark.parametrize(
    ("content", "content_type", "where", "phrase"),
    [
        (
            CIRCLE_JSON.replace('"feed_mm_per_s": 50.0', '"feed_mm_per_s": -1'),
            "application/json",
            "feed_mm_per_s",
            "greater than or equal to 0.001",
        ),
        (CIRCLE_JSON.replace("[20.0, 20.0, 0.0]", "[20.0, 20.0]", 1), None, "tip_mm.1.2", None),
        ('{"name": "x"', "application/json", None, "Invalid JSON"),
        (G01_PROGRAM + "N60 G91 X1.\n", "text/plain", "line 6", "G91"),
        (G01_PROGRAM + "N60 G12 X1.\n", "text/plain", "line 6", "unknown or unsupported G-code"),
        (
            "G06.2 P4 K0 X0 Y0 Z0 F600\nK0 X1\nK0 X2\nK-1 X3\n",
            "text/plain",
            "line 4",
            "non-decreasing",
        ),
        (b"G01 X0 Y0 Z0 F600\nX1 \xff\n", "text/plain", None, "not UTF-8"),
    ],
)
def test_invalid_uploads_get_422_with_where_and_store_nothing(
    client: TestClient,
    content: str | bytes,
    content_type: str | None,
    where: str | None,
    phrase: str | None,
) -> None:
    headers = {"content-type": content_type} if content_type else {"content-type": "text/plain"}
    response = client.post(URL, content=content, headers=headers)
    assert response.status_code == 422, response.text
    body = response.json()
    assert set(body) == {"detail", "where"}
    assert body["where"] == where
    if phrase:
        assert phrase in body["detail"]
    assert stored(client) == []


def test_multipart_without_the_file_field(client: TestClient) -> None:
    response = client.post(URL, files={"program": ("p.nc", G01_PROGRAM.encode(), "text/plain")})
    assert response.status_code == 422
    assert response.json()["where"] == "file"


def test_unsupported_content_type(client: TestClient) -> None:
    response = client.post(URL, content=b"\x00", headers={"content-type": "image/png"})
    assert response.status_code == 415
    assert stored(client) == []


def test_uploads_over_the_limit_get_413(client: TestClient) -> None:
    big = "G01 X0 Y0 Z0 F600\n" + "".join(f"X{i}.\n" for i in range(1, 4000))
    assert len(big) > 20_000
    for response in (
        client.post(URL, content=big, headers={"content-type": "text/plain"}),
        client.post(URL, files={"file": ("big.nc", big.encode(), "text/plain")}),
    ):
        assert response.status_code == 413
        assert "TWIN_MAX_UPLOAD_BYTES" in response.json()["detail"]
        assert "20000 bytes" in response.json()["detail"]

    def chunks() -> Iterator[bytes]:  # no Content-Length: the limit holds while streaming
        for _ in range(30):
            yield b"X1.\n" * 250

    streamed = client.post(URL, content=chunks(), headers={"content-type": "text/plain"})
    assert streamed.status_code == 413
    assert stored(client) == []


def test_unknown_id_is_404(client: TestClient) -> None:
    for response in (client.get(f"{URL}/nope"), client.post(f"{URL}/nope/interpolation")):
        assert response.status_code == 404
        assert response.json() == {"detail": "no toolpath with id 'nope'", "where": None}


def test_storage_limit_is_a_setting(tmp_path: Path) -> None:
    settings = load_settings(max_stored_toolpaths=1, database_path=tmp_path / "twin.sqlite")
    with TestClient(create_app(settings, migrate=True)) as client:
        first = client.post(URL, content=G01_PROGRAM, headers={"content-type": "text/plain"})
        assert first.status_code == 201
        second = client.post(URL, content=G01_PROGRAM, headers={"content-type": "text/plain"})
        assert second.status_code == 507
        assert "TWIN_MAX_STORED_TOOLPATHS" in second.json()["detail"]
        assert len(stored(client)) == 1


def test_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TWIN_MAX_UPLOAD_BYTES", "123")
    assert load_settings().max_upload_bytes == 123
    assert load_settings(max_upload_bytes=7).max_upload_bytes == 7


def test_openapi_documents_the_upload_forms(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    body = spec["paths"][URL]["post"]["requestBody"]["content"]
    assert body["application/json"]["schema"]["$ref"] == "#/components/schemas/ToolpathDocument"
    assert {"text/plain", "multipart/form-data"} <= set(body)
    schemas = spec["components"]["schemas"]
    assert "tip_mm" in schemas["ToolpathDocument"]["properties"]
    assert {"422", "413"} <= set(spec["paths"][URL]["post"]["responses"])


def test_interpolation_summary_json_arrays_and_npz(client: TestClient) -> None:
    created = client.post(URL, content=CIRCLE_JSON, headers={"content-type": "application/json"})
    toolpath_id = created.json()["id"]
    plain = client.post(f"{URL}/{toolpath_id}/interpolation")
    assert plain.status_code == 200, plain.text
    result = plain.json()
    assert result["machine"] == "well_damped_ac_head"
    assert result["arrays"] is None
    summary = result["summary"]
    assert summary["path_length_mm"] == pytest.approx(2 * np.pi * 20.0, rel=1e-6)
    assert summary["limits_passed"] is True
    cycles = summary["cycles"]
    with_arrays = client.post(f"{URL}/{toolpath_id}/interpolation?arrays=json&every=10").json()
    arrays = with_arrays["arrays"]
    assert len(arrays["tip_mm"]) == len(range(0, cycles, 10))
    assert_allclose(np.hypot(*np.asarray(arrays["tip_mm"])[:, :2].T), 20.0, rtol=1e-6)
    npz = client.post(f"{URL}/{toolpath_id}/interpolation?arrays=npy")
    assert npz.status_code == 200
    assert npz.headers["content-type"] == "application/octet-stream"
    data = np.load(io.BytesIO(npz.content))
    assert data["axes_m_rad"].shape == (cycles, 5)
    assert data["tip_m"].shape == (cycles, 3)
    assert_allclose(np.hypot(data["tip_m"][:, 0], data["tip_m"][:, 1]), 0.02, rtol=1e-6)
    bad = client.post(f"{URL}/{toolpath_id}/interpolation?arrays=csv")
    assert bad.status_code == 422
    assert bad.json()["where"] == "query.arrays"
