"""docker-compose.yml, the Dockerfile and .dockerignore cannot be run here (no Docker daemon):
check them against the settings classes and each other instead. tests/test_wheel.py runs the
image's commands from the wheel the Dockerfile builds."""

from __future__ import annotations

import fnmatch
import json
import re
from pathlib import Path
from typing import Any

import pytest

from rt_controller.settings import RtSettings
from shared.resources import shipped_file
from twin_server.settings import MachineConfig, TwinSettings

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
