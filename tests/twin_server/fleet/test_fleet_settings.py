"""Fleet settings at the boundary: fleet mode needs PostgreSQL, the renewal must fit the TTL
twice, replica ids are checked; the fleet view of a single server."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from shared.errors import ConfigError
from twin_server.app import create_app
from twin_server.settings import default_replica_id, load_settings


def test_fleet_mode_refuses_sqlite_and_says_why(tmp_path: Path) -> None:
    settings = load_settings(fleet=True, database_path=tmp_path / "twin.sqlite")
    with pytest.raises(ConfigError, match=r"TWIN_FLEET=true needs a PostgreSQL database"):
        create_app(settings)
    assert not (tmp_path / "twin.sqlite").exists()  # refused before anything is created


def test_renewal_must_be_less_than_half_the_ttl(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TWIN_LEASE_TTL_S", "2.0")
    monkeypatch.setenv("TWIN_LEASE_RENEW_S", "1.0")
    with pytest.raises(ConfigError, match=r"TWIN_LEASE_RENEW_S: must be less than half"):
        load_settings()
    monkeypatch.setenv("TWIN_LEASE_RENEW_S", "0.9")
    assert load_settings().lease_renew_s == 0.9


@pytest.mark.parametrize("bad", ["", "a b", "x" * 65, "é"])
def test_replica_ids_are_checked(bad: str) -> None:
    with pytest.raises(ConfigError, match=r"--replica-id: String should match pattern"):
        load_settings(replica_id=bad)


def test_the_default_replica_id_is_host_and_pid() -> None:
    rid = default_replica_id()
    assert load_settings().replica_id == rid and rid.rsplit("-", 1)[1].isdigit()


def test_a_single_server_is_the_one_replica_and_owns_every_machine(tmp_path: Path) -> None:
    machines = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]
    settings = load_settings(
        database_path=tmp_path / "twin.sqlite", machines=machines, replica_id="solo",
        status_poll_s=10,
    )  # fmt: skip
    with TestClient(create_app(settings)) as client:
        doc = client.get("/api/v1/fleet").json()
    assert doc["mode"] == "single" and doc["replica_id"] == "solo"
    assert [(r["id"], r["alive"], r["machines_owned"]) for r in doc["replicas"]] == [
        ("solo", True, 1)
    ]
    (m1,) = doc["machines"]
    assert (m1["machine_id"], m1["owner_replica"], m1["link_ok"]) == ("m1", "solo", False)
