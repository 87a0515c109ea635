"""First contact: settings errors that name the variable or file key, a missing config file, a
new SQLite database that gets its schema by itself, the health check, local API docs, quiet
access logs and spaced-out reconnects."""

from __future__ import annotations

import itertools
import logging
import threading
import warnings
from pathlib import Path
from typing import Any

import pytest
from starlette.exceptions import StarletteDeprecationWarning

from shared.errors import ConfigError, ContourTwinError
from twin_server.app import create_app
from twin_server.db.engine import SchemaError, is_new_sqlite, make_engine
from twin_server.main import _QuietPolls
from twin_server.services.machines import MachineEntry, StatusPoller
from twin_server.settings import MachineConfig, load_settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient


@pytest.fixture(autouse=True)
def _no_twin_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("TWIN_"):
            monkeypatch.delenv(name)


def test_a_bad_variable_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TWIN_PORT", "abc")
    with pytest.raises(ConfigError, match=r"^invalid settings: TWIN_PORT: Input should be"):
        load_settings()


def test_a_bad_option_is_named() -> None:
    with pytest.raises(ConfigError, match=r"--port: Input should be less than 65536"):
        load_settings(port=70000)


def test_a_missing_config_file_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TWIN_CONFIG_FILE", "nothere.toml")
    with pytest.raises(ConfigError, match=r"TWIN_CONFIG_FILE=nothere\.toml: no such file"):
        load_settings()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("prot = 8001\n", "key prot: unknown setting"),
        ('port = "x"\n', "key port: Input should be a valid integer"),
        ('[[machines]]\nid = "m 1"\nams_net_id = "1.2.3.4.1.1"\n', "key machines[0].id:"),
        ("port = [\n", "TWIN_CONFIG_FILE="),
    ],
)
def test_config_file_errors_name_file_and_key(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str, message: str
) -> None:
    config = tmp_path / "twin.toml"
    config.write_text(text)
    monkeypatch.setenv("TWIN_CONFIG_FILE", str(config))
    with pytest.raises(ConfigError) as exc:
        load_settings()
    assert message in str(exc.value)
    if "key" in message:
        assert str(config) in str(exc.value)


def test_machine_files_by_shipped_name() -> None:
    s = load_settings(machine_file="paper_ac_head")
    assert s.machine_file.name == "paper_ac_head.toml" and s.machine_file.is_file()
    with pytest.raises(ConfigError, match="not one of paper_ac_head, well_damped_ac_head"):
        load_settings(machine_file="nothere")


def test_defaults_live_in_the_working_directory() -> None:
    s = load_settings()
    assert s.database_path == Path("var/contour-twin.sqlite")
    assert s.token_file == Path("var/api-token")


def test_a_new_sqlite_database_gets_its_schema(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'new.sqlite'}"
    assert is_new_sqlite(url)
    settings = load_settings(database_path=tmp_path / "new.sqlite", status_poll_s=10)
    with TestClient(create_app(settings)) as client:  # no migrate: made by itself
        r = client.get("/api/v1/health")
        assert r.status_code == 200
        body = r.json()
        assert body["status"] == "ok" and body["machines"] == 0 and body["version"]
    assert not is_new_sqlite(url)
    assert not is_new_sqlite("postgresql+psycopg://nobody@127.0.0.1:1/none")


def test_an_existing_database_behind_is_not_migrated_silently(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite"
    engine = make_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE unrelated (x INTEGER)")
    engine.dispose()
    with pytest.raises(SchemaError) as exc:
        create_app(load_settings(database_path=path, status_poll_s=10))
    assert "twin-server --migrate" in str(exc.value) and "old.sqlite" in str(exc.value)


def test_api_docs_are_served_from_local_assets(tmp_path: Path) -> None:
    settings = load_settings(database_path=tmp_path / "t.sqlite", status_poll_s=10)
    with TestClient(create_app(settings)) as client:
        page = client.get("/docs")
        assert page.status_code == 200
        assert "/static/vendor/swagger-ui-bundle.js" in page.text
        assert "cdn." not in page.text and "https://" not in page.text.split("<body>")[0]
        assert client.get("/openapi.json").status_code == 200
        assert "/api/v1/health" in client.get("/openapi.json").json()["paths"]


def _access(method: str, path: str, status: int) -> logging.LogRecord:
    return logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", method, path, "1.1", status), None,
    )  # fmt: skip


def test_access_log_drops_only_successful_polls_and_assets() -> None:
    quiet = _QuietPolls()
    assert not quiet.filter(_access("GET", "/api/v1/machines/m1/status", 200))
    assert not quiet.filter(_access("GET", "/static/app.js", 304))
    assert quiet.filter(_access("GET", "/api/v1/machines/m1/status", 503))
    assert quiet.filter(_access("POST", "/api/v1/jobs", 201))
    assert quiet.filter(_access("GET", "/api/v1/jobs", 200))


def test_reconnects_are_spaced_out_while_the_controller_is_away(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from shared.machine_file import load_machine
    from twin_server.controller import link as link_module

    attempts: list[float] = []
    done = threading.Event()

    def refuse(self: Any) -> None:
        import time

        attempts.append(time.monotonic())
        if len(attempts) >= 6:
            done.set()
        raise link_module.LinkError("connect failed (test)")

    monkeypatch.setattr(link_module.ControllerLink, "open", refuse)
    config = MachineConfig(id="m1", ams_net_id="127.0.0.9.1.1", host="127.0.0.9", tcp_port=9)
    entry = MachineEntry(config=config, machine=load_machine(config.machine_file))
    poller = StatusPoller(entry, period_s=0.01, timeout_ms=100, retry_max_s=0.08)
    poller.start()
    try:
        assert done.wait(30), attempts
    finally:
        poller.stop()
        poller.join(5)
    gaps = [b - a for a, b in itertools.pairwise(attempts)]
    # 0.01, 0.02, 0.04, 0.08, 0.08 s: each gap at least the doubled period, capped.
    for gap, least in zip(gaps, (0.01, 0.02, 0.04, 0.08, 0.08), strict=False):
        assert gap >= least * 0.9, gaps
    assert entry.snapshot.link_ok is False and "connect failed" in str(entry.snapshot.link_error)
    assert isinstance(link_module.LinkError("x"), ContourTwinError)
