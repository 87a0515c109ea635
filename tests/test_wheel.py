"""The wheel is self-contained: built from this checkout, installed (not editable) into a fresh
virtual environment outside it, its ``rt-controller`` and ``twin-server`` start from an empty
folder (SQLite default, schema made by itself, shipped machine and plant by name) and run a job.

This is what the Dockerfile's runtime stage does; there is no Docker daemon here. The wheel is
built as pip builds it (isolated build environment from the registry); the fresh environment
gets its third-party dependencies from this project's ``.venv`` through a ``.pth`` line (so no
dependency is downloaded again), but not contour-twin itself: the test checks that every module
and data file comes from the installed wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import free_port  # the suite's process fixtures

from twin_server.demo import Child

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A fresh venv with the wheel installed; yields its bin directory."""
    base = tmp_path_factory.mktemp("wheel")
    # Build from a copy of what the Dockerfile copies (pip builds in the source tree).
    src = base / "src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for name in ("shared", "twin_server", "rt_controller", "machines", "plants", "migrations"):
        shutil.copytree(
            ROOT / name, src / name,
            ignore=shutil.ignore_patterns("__pycache__", "node_modules", "*.sqlite"),
        )  # fmt: skip
    dist = base / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "--wheel-dir", str(dist), str(src)],
        capture_output=True, text=True, cwd=base, timeout=600, check=False,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = dist.glob("contour_twin-*.whl")
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    where = "import sysconfig; print(sysconfig.get_path('purelib'))"
    purelib = Path(
        subprocess.run(
            [str(venv / "bin" / "python"), "-c", where], capture_output=True, text=True, check=True
        ).stdout.strip()
    )
    # Third-party packages from this project's environment, after the venv's own.
    ours = [sysconfig.get_path("purelib"), *site.getsitepackages()]
    (purelib / "zz_contour_twin_deps.pth").write_text("\n".join(dict.fromkeys(ours)) + "\n")
    install = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps", "-q", str(wheel)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert install.returncode == 0, install.stderr[-2000:]
    yield venv / "bin"


def _run(bin_dir: Path, code: str, cwd: Path) -> str:
    proc = subprocess.run(
        [str(bin_dir / "python"), "-c", code],
        capture_output=True, text=True, cwd=cwd, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_modules_and_data_come_from_the_wheel(wheel_env: Path, tmp_path: Path) -> None:
    out = _run(
        wheel_env,
        "import json, twin_server, shared.resources as r, twin_server.db.engine as e;"
        "print(json.dumps([twin_server.__file__, str(r.data_dir('machines')),"
        " str(r.data_dir('plants')), str(e.migrations_dir())]))",
        tmp_path,
    )
    paths = json.loads(out)
    venv = wheel_env.parent
    for p in paths:
        assert Path(p).is_relative_to(venv), (p, venv)
        assert not Path(p).is_relative_to(ROOT), p
    vendor = Path(paths[0]).parent / "dashboard" / "static" / "vendor"
    assert {"plotly.min.js", "uPlot.iife.min.js", "swagger-ui-bundle.js"} <= {
        f.name for f in vendor.iterdir()
    }


def test_installed_servers_run_a_job_from_an_empty_folder(wheel_env: Path, tmp_path: Path) -> None:
    work = tmp_path / "empty"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TWIN_", "RT_", "PYTHON"))}
    ads_port, http_port = free_port(), free_port()
    rt_argv = [str(wheel_env / "rt-controller"), "--machine", "well_damped_ac_head"]
    rt_argv += ["--plant", "mismatch", "--port", str(ads_port)]
    machines = [{"id": "m1", "ams_net_id": "127.0.0.1.1.1", "host": "127.0.0.1",
                 "tcp_port": ads_port}]  # fmt: skip
    twin_env = dict(env, TWIN_MACHINES=json.dumps(machines))
    twin_argv = [str(wheel_env / "twin-server"), "--port", str(http_port)]  # no --migrate
    rt = twin = None
    cwd = Path.cwd()
    try:
        os.chdir(work)  # the children inherit the empty folder as their working directory
        rt = Child("rt-controller", rt_argv, dict(env, RT_SCHED_PRIORITY="0", RT_SPIN_US="0"),
                   tmp_path / "rt.log")  # fmt: skip
        rt.wait_ready("rt-controller ready", 60)
        twin = Child("twin-server", twin_argv, twin_env, tmp_path / "twin.log")
        twin.wait_ready("twin-server ready", 60)
    finally:
        os.chdir(cwd)
    try:
        assert (work / "var" / "contour-twin.sqlite").is_file()  # made, with its schema
        base = f"http://127.0.0.1:{http_port}"
        with httpx.Client(base_url=base, timeout=30) as client:
            assert client.get("/api/v1/health").status_code == 200
            assert "swagger-ui-bundle.js" in client.get("/docs").text
            body = _standard_path(wheel_env, tmp_path)
            r = client.post(
                "/api/v1/toolpaths", content=body, headers={"content-type": "application/json"}
            )
            assert r.status_code == 201, r.text
            r = client.post(
                "/api/v1/jobs",
                json={"machine_id": "m1", "toolpath_id": r.json()["id"], "mode": "mpcc"},
            )
            assert r.status_code == 201, r.text
            job_id = r.json()["id"]
            deadline = time.monotonic() + 180
            while (job := client.get(f"/api/v1/jobs/{job_id}").json())["state"] not in (
                "done", "failed", "cancelled",
            ):  # fmt: skip
                assert time.monotonic() < deadline, job
                time.sleep(0.2)
            assert job["state"] == "done", job["error"]
            assert job["cycles_received"] == job["cycles_planned"] > 1000
            assert job["report"]["measured"]["ttp_contour_max_um"] > 0
    finally:
        for child in (twin, rt):
            if child is not None:
                child.stop()


def _standard_path(bin_dir: Path, cwd: Path) -> bytes:
    """The S-shaped path's JSON as the installed package ships it."""
    out = _run(
        bin_dir,
        "import twin_server.toolpath as t, pathlib;"
        "print(pathlib.Path(t.__file__).parent / 'standard' / 's-curve.json')",
        cwd,
    )
    return Path(out.strip()).read_bytes()
