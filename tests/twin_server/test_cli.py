"""``contour-twin``: arguments are checked before any work, errors are one line, never a
traceback, and the demo leaves no process behind on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import free_port  # the suite's process fixtures

from twin_server.cli import main, package_version

CLI = [sys.executable, "-m", "twin_server.cli"]


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run the CLI expecting exit code 2; its stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"contour-twin {package_version()}"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["interpolate", "circle", "--out", "/nonexistent/dir/x.npz"],
            "directory /nonexistent/dir",
        ),
        (["improve", "s-curve", "--runs", "0"], "--runs: '0': need an integer > 0"),
        (["optimize-feed", "s-curve", "--tolerance-um", "-3"], "need a number > 0"),
        (["optimize-feed", "s-curve", "--identify-runs", "x"], "'x' is not a number"),
        (["interpolate", "circle", "--feed-override", "3"], "a factor in (0, 2]"),
        (["cases", "s-curve", "--k-ce", "nan"], "need a number >= 0"),
        (["demo", "--machine", "nothere.toml"], "no machine file 'nothere.toml'"),
        (["improve", "s-curve", "--machine", "demo"], "machine id on a twin server goes in"),
        (["demo", "--plant", "nothere.toml"], "no plant file 'nothere.toml'"),
    ],
)
def test_bad_arguments_are_refused_before_any_work(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    err = _error(capsys, argv)
    assert message in err
    # Refused by the parser (its usage line), so before any emulator or identification run.
    assert err.startswith("usage: contour-twin ")


def test_shipped_machine_by_name(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["interpolate", "circle", "--machine", "paper_ac_head", "--json"]) == 0
    assert '"machine": "paper_ac_head"' in capsys.readouterr().out


def test_unreachable_server_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    code = main(["improve", "s-curve", "--machine-id", "m1", "--url", url, "--runs", "1"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith(f"contour-twin: error: cannot reach the twin server at {url}/")
    assert len(err.strip().splitlines()) == 1


def test_output_that_is_a_directory_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "x.npz"
    target.mkdir()  # a directory where the file should go
    assert "is a directory" in _error(capsys, ["interpolate", "circle", "--out", str(target)])


def test_closed_pipe_is_quiet() -> None:
    shell = f"{' '.join(CLI)} interpolate s-curve | head -c 20"
    proc = subprocess.run(
        ["bash", "-o", "pipefail", "-c", shell], capture_output=True, text=True, timeout=120
    )
    assert proc.stdout.startswith("toolpath s-curve")
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr
    assert proc.returncode == 0


def _children(pid: int) -> set[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    try:
        return {int(p) for p in path.read_text().split()}
    except FileNotFoundError:
        return set()


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.e2e
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_demo_stops_its_processes_on_signal(tmp_path: Path, sig: signal.Signals) -> None:
    proc = subprocess.Popen(
        [*CLI, "demo", "--dir", str(tmp_path), "--no-realtime"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    children: set[int] = set()
    try:
        assert proc.stdout is not None
        seen = ""
        deadline = time.monotonic() + 120
        while "twin-server ready" not in seen and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            seen += line
        assert "twin-server ready" in seen, seen
        children = _children(proc.pid)
        assert len(children) == 2, children  # rt-controller and twin-server
        proc.send_signal(sig)
        proc.wait(timeout=60)
        assert proc.returncode == 128 + sig
        deadline = time.monotonic() + 30
        while any(_alive(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [c for c in children if _alive(c)]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for c in children:
            if _alive(c):
                os.kill(c, signal.SIGKILL)
