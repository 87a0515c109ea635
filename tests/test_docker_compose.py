"""docker-compose.yml, the Dockerfile and .dockerignore cannot be run here (no Docker daemon):
check them against the settings classes and each other instead. tests/test_wheel.py runs the
image's commands from the wheel the Dockerfile builds."""

from __future__ import annotations

import fnmatch
import json
import os
import re
from pathlib import Path
from typing import Any

import pytest

from rt_controller.settings import RtSettings
from shared.resources import shipped_file
from twin_server.settings import MachineConfig, TwinSettings, load_settings

ROOT = Path(__file__).resolve().parent.parent
yaml = pytest.importorskip("yaml")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return dict(yaml.safe_load((ROOT / "docker-compose.yml").read_text()))


def env_names(settings_cls: type, prefix: str) -> set[str]:
    return {prefix + name.upper() for name in settings_cls.model_fields}  # type: ignore[attr-defined]


def test_services_and_ports(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert set(services) == {"postgres", "twin-server", "rt-controller"}
    # Published on the host's loopback only; the ADS port is not published at all.
    assert services["twin-server"]["ports"] == ["127.0.0.1:8000:8000"]
    assert "ports" not in services["rt-controller"]
    assert services["twin-server"]["command"][0] == "twin-server"
    assert services["rt-controller"]["command"] == ["rt-controller"]


def test_every_process_has_a_healthcheck(compose: dict[str, Any]) -> None:
    services = compose["services"]
    for name in ("postgres", "twin-server", "rt-controller"):
        assert services[name]["healthcheck"]["test"], name
    twin_check = " ".join(services["twin-server"]["healthcheck"]["test"])
    assert "/api/v1/health" in twin_check
    assert services["twin-server"]["depends_on"]["rt-controller"]["condition"] == (
        "service_healthy"
    )


def test_environment_names_are_settings(compose: dict[str, Any]) -> None:
    twin_env = compose["services"]["twin-server"]["environment"]
    rt_env = compose["services"]["rt-controller"]["environment"]
    assert set(twin_env) <= env_names(TwinSettings, "TWIN_"), set(twin_env) - env_names(
        TwinSettings, "TWIN_"
    )
    assert set(rt_env) <= env_names(RtSettings, "RT_"), set(rt_env) - env_names(RtSettings, "RT_")


def test_values_validate_and_agree(compose: dict[str, Any]) -> None:
    services = compose["services"]
    twin_env = services["twin-server"]["environment"]
    rt_env = services["rt-controller"]["environment"]
    machines = [MachineConfig.model_validate(m) for m in json.loads(twin_env["TWIN_MACHINES"])]
    rt_ip = services["rt-controller"]["networks"]["twin"]["ipv4_address"]
    twin_ip = services["twin-server"]["networks"]["twin"]["ipv4_address"]
    # The twin reaches the controller at its fixed address, port and net id ...
    assert machines[0].host == rt_ip
    assert machines[0].tcp_port == int(rt_env["RT_TCP_PORT"])
    assert machines[0].ams_net_id == rt_env["RT_AMS_NET_ID"]
    # ... and the controller admits exactly the twin (it binds beyond loopback).
    assert json.loads(rt_env["RT_ALLOWED_HOSTS"]) == [twin_ip]
    assert twin_env["TWIN_PORT"] == "8000" and twin_env["TWIN_HOST"] == "0.0.0.0"
    assert re.match(
        r"postgresql\+psycopg://[^@]+@postgres:5432/contour_twin", twin_env["TWIN_DATABASE_URL"]
    )
    for kind, ref in (("machines", rt_env["RT_MACHINE_FILE"]), ("plants", rt_env["RT_PLANT_FILE"])):
        assert shipped_file(kind, ref).is_file(), ref
    # Beyond loopback the API needs a token: compose refuses to start without one.
    assert "TWIN_API_TOKEN" in twin_env and ":?" in twin_env["TWIN_API_TOKEN"]


def test_realtime_priority_is_permitted(compose: dict[str, Any]) -> None:
    rt = compose["services"]["rt-controller"]
    priority = int(rt["environment"]["RT_SCHED_PRIORITY"])
    assert 0 < priority <= int(rt["ulimits"]["rtprio"])


def test_dockerfile_builds_the_dashboard_and_installs_the_wheel() -> None:
    text = (ROOT / "Dockerfile").read_text()
    stages = re.findall(r"^FROM (\S+)(?: AS (\w+))?", text, flags=re.M)
    assert [s[1] for s in stages] == ["dashboard", "wheel", ""]
    assert stages[0][0].startswith("node:")
    assert "scripts/build-dashboard" in text
    assert "pip wheel" in text and "pip install --no-cache-dir /dist/*.whl" in text
    assert re.search(r"^USER (?!root)\w+", text, flags=re.M)
    # Every COPY source of the Dockerfile exists and is let through by .dockerignore.
    sources = [
        src
        for line in re.findall(r"^COPY (?!--from)(.+)$", text, flags=re.M)
        for src in line.split()[:-1]
    ]
    for src in sources:
        assert (ROOT / src).exists(), src
        assert _sent_to_docker(src), src


def _sent_to_docker(path: str) -> bool:
    """Whether ``path`` is in the build context after .dockerignore (last matching rule wins)."""
    keep = True
    for raw in (ROOT / ".dockerignore").read_text().splitlines():
        rule = raw.strip()
        if not rule or rule.startswith("#"):
            continue
        negate = rule.startswith("!")
        pattern = rule.lstrip("!").rstrip("/")
        if pattern == "**" or fnmatch.fnmatch(path, pattern) or path.startswith(pattern + "/"):
            keep = negate
    return keep


def test_dockerignore_keeps_the_context_small() -> None:
    for heavy in (".venv/bin/python", "twin_server/dashboard/node_modules/uplot", ".git/HEAD"):
        assert not _sent_to_docker(heavy), heavy
    assert _sent_to_docker("twin_server/app.py")


# ---------------------------------------------------------------------------- the fleet file
FLEET_CONTROLLERS = [f"rt-controller-{i}" for i in range(1, 5)]
FLEET_REPLICAS = ["twin-server-a", "twin-server-b"]
_SUBSTITUTION = re.compile(r"\$\{(\w+)(?::[-?]([^}]*))?\}")


@pytest.fixture(scope="module")
def fleet() -> dict[str, Any]:
    return dict(yaml.safe_load((ROOT / "docker-compose.fleet.yml").read_text()))


def _interpolate(value: str, given: dict[str, str]) -> str:
    """Compose's ``${VAR}``, ``${VAR:-default}`` and ``${VAR:?message}`` with ``given``."""
    return _SUBSTITUTION.sub(lambda m: given.get(m.group(1), m.group(2) or ""), value)


def _use_environment(
    monkeypatch: pytest.MonkeyPatch, prefix: str, service: dict[str, Any], given: dict[str, str]
) -> dict[str, str]:
    """The service's environment (interpolated) as this process' only ``prefix`` variables."""
    env = {k: _interpolate(str(v), given) for k, v in service["environment"].items()}
    for key in [k for k in os.environ if k.startswith(prefix)]:
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return env


def test_fleet_services_ports_and_healthchecks(fleet: dict[str, Any]) -> None:
    services = fleet["services"]
    assert set(services) == {"postgres", *FLEET_REPLICAS, *FLEET_CONTROLLERS}
    for name, service in services.items():
        assert service["healthcheck"]["test"], name
    # Each replica published on the host's loopback only, on its own port; ADS not at all.
    ports = [services[r]["ports"] for r in FLEET_REPLICAS]
    assert ports == [["127.0.0.1:8000:8000"], ["127.0.0.1:8001:8000"]]
    for name in ("postgres", *FLEET_CONTROLLERS):
        assert "ports" not in services[name], name
    for name in FLEET_REPLICAS:
        assert "/api/v1/health" in " ".join(services[name]["healthcheck"]["test"])
        assert services[name]["command"][0] == "twin-server"
    for name in FLEET_CONTROLLERS:
        assert services[name]["command"] == ["rt-controller"]


def test_fleet_migrates_once_then_starts_the_second_replica(fleet: dict[str, Any]) -> None:
    a, b = (fleet["services"][r] for r in FLEET_REPLICAS)
    assert "--migrate" in a["command"] and "--migrate" not in b["command"]
    assert b["depends_on"] == {"twin-server-a": {"condition": "service_healthy"}}
    assert a["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in FLEET_CONTROLLERS:
        assert a["depends_on"][name]["condition"] == "service_healthy", name


def test_fleet_environment_names_are_settings(fleet: dict[str, Any]) -> None:
    services = fleet["services"]
    for name in FLEET_REPLICAS:
        env = set(services[name]["environment"])
        assert env <= env_names(TwinSettings, "TWIN_"), (
            name,
            env - env_names(TwinSettings, "TWIN_"),
        )
    for name in FLEET_CONTROLLERS:
        env = set(services[name]["environment"])
        assert env <= env_names(RtSettings, "RT_"), (name, env - env_names(RtSettings, "RT_"))


def test_fleet_replicas_validate_and_share_one_machine_list(
    fleet: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    services = fleet["services"]
    given = {"TWIN_API_TOKEN": "0" * 48}
    loaded = []
    for name in FLEET_REPLICAS:
        _use_environment(monkeypatch, "TWIN_", services[name], given)
        settings = load_settings()
        assert settings.fleet is True, name
        assert re.match(
            r"postgresql\+psycopg://[^@]+@postgres:5432/contour_twin",
            settings.effective_database_url,
        ), name
        assert settings.lease_renew_s < settings.lease_ttl_s / 2, name
        # Beyond loopback the API needs a token: compose refuses to start without one.
        assert ":?" in services[name]["environment"]["TWIN_API_TOKEN"], name
        loaded.append(settings)
    a, b = loaded
    assert a.machines == b.machines and len(a.machines) == len(FLEET_CONTROLLERS)
    assert a.replica_id != b.replica_id


def test_fleet_machines_are_the_controllers_and_admit_only_the_replicas(
    fleet: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    services = fleet["services"]
    raw = json.loads(services["twin-server-a"]["environment"]["TWIN_MACHINES"])
    machines = {m.host: m for m in (MachineConfig.model_validate(m) for m in raw)}
    replica_ips = [services[r]["networks"]["fleet"]["ipv4_address"] for r in FLEET_REPLICAS]
    for name in FLEET_CONTROLLERS:
        rt = services[name]
        env = rt["environment"]
        ip = rt["networks"]["fleet"]["ipv4_address"]
        machine = machines.pop(ip)  # exactly one configured machine per controller
        assert machine.ams_net_id == env["RT_AMS_NET_ID"], name
        assert machine.tcp_port == int(env["RT_TCP_PORT"]), name
        assert json.loads(env["RT_ALLOWED_HOSTS"]) == replica_ips, name
        # Without real-time spin, unpinned: the controllers share the host's cores.
        assert env["RT_SCHED_PRIORITY"] == "0" and env["RT_SPIN_US"] == "0", name
        assert env["RT_PIN_CPU"] == "false" and "ulimits" not in rt, name
        # The controller's own settings accept it (binding beyond loopback needs the allow-list).
        _use_environment(monkeypatch, "RT_", rt, {})
        settings = RtSettings()  # type: ignore[call-arg]  # the files come from RT_*
        assert settings.net_id == env["RT_AMS_NET_ID"] and settings.allowed_hosts == tuple(
            replica_ips
        ), name
        assert settings.machine_file.is_file() and settings.plant_file.is_file(), name
    assert machines == {}, f"machines without a controller: {sorted(machines)}"
