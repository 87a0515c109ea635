"""Fixtures shared by the whole suite, named by what they are."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings as hypothesis_settings

from shared.machine import Machine, PlantSpec
from shared.machine_file import load_machine, load_plant

# CI runs the property tests on the same examples every time (a red build says what changed,
# not what the dice found); locally they explore, and failures are replayed from the database.
hypothesis_settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CI") == "true":
    hypothesis_settings.load_profile("ci")

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def paper_machine() -> Machine:
    """Table 1 of the paper, as printed (X barely stable)."""
    return load_machine(ROOT / "machines" / "paper_ac_head.toml")


@pytest.fixture(scope="session")
def damped_machine() -> Machine:
    """The documented well-damped variant."""
    return load_machine(ROOT / "machines" / "well_damped_ac_head.toml")


@pytest.fixture(scope="session")
def mismatch_plant(damped_machine: Machine) -> PlantSpec:
    return load_plant(ROOT / "plants" / "mismatch.toml", damped_machine)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A real PostgreSQL server: ``TWIN_TEST_POSTGRES_URL`` if set, else a throwaway cluster
    started here with scripts/pg-throwaway (needs the server binaries and root or postgres).
    Skipped where neither is possible, except in CI (``CI=true``), where that is a failure."""
    url = os.environ.get("TWIN_TEST_POSTGRES_URL")
    if url:
        yield url
        return
    tmp = tempfile.mkdtemp(prefix="ct-pg-")
    env = dict(os.environ, PG_THROWAWAY_FAST="1")
    proc = subprocess.run(
        [str(ROOT / "scripts" / "pg-throwaway"), "start", tmp, str(free_port())],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        msg = f"no PostgreSQL server available: {proc.stderr.strip()[-300:]}"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    try:
        yield proc.stdout.strip().splitlines()[-1]
    finally:
        subprocess.run([str(ROOT / "scripts" / "pg-throwaway"), "stop", tmp], check=False)


# ---------------------------------------------------------------------------- real processes
class Proc:
    """A started service process (rt-controller or twin-server) with its log."""

    def __init__(self, child: Any, **info: Any) -> None:
        self.child = child
        self.__dict__.update(info)

    @property
    def pid(self) -> int:
        return int(self.child.proc.pid)

    def kill(self) -> None:
        """SIGKILL, no clean-up: a crash."""
        self.child.proc.kill()
        self.child.proc.wait()

    def stop(self) -> None:
        self.child.stop()


@pytest.fixture()
def start_rt_controller(tmp_path: Path) -> Iterator[Callable[..., Proc]]:
    """Factory: a real ``rt-controller`` process; stopped (by PID) at teardown."""
    from twin_server.demo import Child

    started: list[Proc] = []

    def start(
        *,
        bind: str = "127.0.0.1",
        machine: str = "well_damped_ac_head.toml",
        plant: str = "mismatch.toml",
        extra: tuple[str, ...] = (),
    ) -> Proc:
        port = free_port(bind)
        argv = [
            sys.executable,
            "-m",
            "rt_controller.main",
            "--machine",
            str(ROOT / "machines" / machine),
        ]
        argv += [
            "--plant",
            str(ROOT / "plants" / plant),
            "--bind",
            bind,
            "--port",
            str(port),
            *extra,
        ]
        child = Child("rt-controller", argv, dict(os.environ), tmp_path / f"rt-{bind}-{port}.log")
        proc = Proc(
            child, host=bind, port=port, net_id=f"{bind}.1.1", machine=ROOT / "machines" / machine
        )
        started.append(proc)
        child.wait_ready("rt-controller ready", 60)
        return proc

    yield start
    for p in reversed(started):
        p.stop()


@pytest.fixture()
def start_twin_server(tmp_path: Path) -> Iterator[Callable[..., Proc]]:
    """Factory: a real ``twin-server`` process for the given controllers and database."""
    from twin_server.demo import Child

    started: list[Proc] = []

    def start(controllers: list[Proc], database_url: str | None = None, **env: str) -> Proc:
        port = free_port()
        machines = [
            {
                "id": f"m{i + 1}",
                "machine_file": str(c.machine),
                "ams_net_id": c.net_id,
                "host": c.host,
                "tcp_port": c.port,
            }
            for i, c in enumerate(controllers)
        ]
        child_env = {k: v for k, v in os.environ.items() if not k.startswith("TWIN_")}
        child_env["TWIN_MACHINES"] = json.dumps(machines)
        child_env["TWIN_DATABASE_PATH"] = str(tmp_path / "twin.sqlite")
        if database_url:
            child_env["TWIN_DATABASE_URL"] = database_url
        child_env.update(env)
        argv = [sys.executable, "-m", "twin_server.main", "--port", str(port), "--migrate"]
        child = Child("twin-server", argv, child_env, tmp_path / f"twin-{port}.log")
        proc = Proc(child, base=f"http://127.0.0.1:{port}/api/v1", port=port)
        started.append(proc)
        child.wait_ready("twin-server ready", 60)
        return proc

    yield start
    for p in reversed(started):
        p.stop()


def fresh_postgres_database(url: str) -> str:
    """A new empty database on the server of ``url``; returns its URL."""
    import uuid

    import sqlalchemy as sa

    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return url.rsplit("/", 1)[0] + "/" + name
