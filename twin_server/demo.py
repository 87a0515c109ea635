"""``contour-twin demo``: the whole product on one machine, as a user would run it.

Starts an rt_controller (the mismatched plant) and a twin server (SQLite in a temporary or given
directory), uploads the S-shaped test path, runs it three times (no compensation, MPCC, MPCC +
online feedback at a stable K_ce), and prints the measured contour-error table computed from the
stored samples next to the twin's prediction. Then it leaves both processes running for the
browser until Ctrl-C, or stops them at once with ``--no-wait``.
"""

from __future__ import annotations

import functools
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import httpx

from shared.errors import ContourTwinError
from shared.process import die_with_parent

PROJECT_ROOT = Path(__file__).resolve().parent.parent
STANDARD = PROJECT_ROOT / "twin_server" / "toolpath" / "standard"
READY_TIMEOUT_S = 60.0
JOB_TIMEOUT_S = 300.0
RUNS: tuple[tuple[str, float | None], ...] = (
    ("none", None),
    ("mpcc", None),
    ("mpcc+feedback", 0.25),
)


class DemoError(ContourTwinError, RuntimeError):
    """A demo step failed (a process did not start, a job failed)."""


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class Child:
    """A child process whose output is echoed to a log file and scanned for a ready line."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        self._lines: queue.Queue[str] = queue.Queue()
        self.proc = subprocess.Popen(
            argv,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            # SIGTERM when this process dies, even by SIGKILL: no rt_controller (a SCHED_FIFO
            # loop) outlives the command that started it.
            preexec_fn=functools.partial(die_with_parent, os.getpid()),
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with self.log_path.open("w", encoding="utf-8") as log:
            for line in self.proc.stdout:
                log.write(line)
                log.flush()
                self._lines.put(line)

    def wait_ready(self, marker: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    raise DemoError(
                        f"{self.name} exited with {self.proc.returncode}; see {self.log_path}"
                    ) from None
                continue
            if marker in line:
                return line.strip()
        raise DemoError(f"{self.name} not ready after {timeout_s:.0f} s; see {self.log_path}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@dataclass
class Emulator:
    """A running rt_controller + twin server pair (see :func:`emulator`)."""

    base_url: str
    machine_id: str
    workdir: Path
    rt: Child
    twin: Child

    def alive(self) -> bool:
        return self.rt.proc.poll() is None and self.twin.proc.poll() is None


@contextmanager
def emulator(
    machine_file: Path,
    plant_file: Path,
    workdir: Path | None,
    out: TextIO,
    *,
    machine_id: str = "demo",
    prefix: str = "contour-twin-demo-",
    keep: bool = False,
    realtime: bool = True,
) -> Iterator[Emulator]:
    """An rt_controller on ``plant_file`` and a twin server (SQLite in ``workdir`` or a temporary
    directory) with that one machine, on free loopback ports; both stopped at exit, also on
    SIGTERM and SIGHUP; the temporary directory removed unless ``keep`` or a step failed (its
    logs are then kept for the error message). ``TWIN_DATABASE_URL`` and ``TWIN_API_TOKEN`` of
    the caller's environment are not passed on: the pair is self-contained. Without
    ``realtime`` the rt_controller's loop runs at normal priority without busy-waiting."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix)) if workdir is None else workdir
    tmp.mkdir(parents=True, exist_ok=True)
    ads_port, http_port = free_port(), free_port()
    env = dict(os.environ)
    if not realtime:
        env["RT_SCHED_PRIORITY"] = "0"
        env["RT_SPIN_US"] = "0"
    rt = twin = None
    failed = False
    restore = _stop_on_signals()
    try:
        argv = [sys.executable, "-m", "rt_controller.main", "--machine", str(machine_file)]
        argv += ["--plant", str(plant_file), "--bind", "127.0.0.1", "--port", str(ads_port)]
        rt = Child("rt-controller", argv, env, tmp / "rt-controller.log")
        print(rt.wait_ready("rt-controller ready", READY_TIMEOUT_S), file=out, flush=True)
        machines = [
            {
                "id": machine_id,
                "machine_file": str(machine_file),
                "ams_net_id": "127.0.0.1.1.1",
                "host": "127.0.0.1",
                "tcp_port": ads_port,
                "description": f"rt_controller emulator on {plant_file.name}",
            }
        ]
        dropped = ("TWIN_DATABASE_URL", "TWIN_API_TOKEN")
        twin_env = {k: v for k, v in env.items() if k not in dropped}
        twin_env["TWIN_DATABASE_PATH"] = str(tmp / "twin.sqlite")
        twin_env["TWIN_MACHINES"] = json.dumps(machines)
        argv = [sys.executable, "-m", "twin_server.main", "--host", "127.0.0.1"]
        argv += ["--port", str(http_port), "--migrate"]
        twin = Child("twin-server", argv, twin_env, tmp / "twin-server.log")
        print(twin.wait_ready("twin-server ready", READY_TIMEOUT_S), file=out, flush=True)
        yield Emulator(f"http://127.0.0.1:{http_port}", machine_id, tmp, rt, twin)
    except Exception:
        failed = True
        raise
    finally:
        for child in (twin, rt):
            if child is not None:
                child.stop()
        restore()
        if workdir is None and not keep and not failed:
            shutil.rmtree(tmp, ignore_errors=True)


def _terminate(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def _stop_on_signals() -> Callable[[], None]:
    """Turn SIGTERM and SIGHUP into SystemExit (so that the children are stopped as on
    Ctrl-C); returns the function that restores the previous handlers. Outside the main
    thread signals cannot be handled there, and nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.signal(sig, _terminate) for sig in (signal.SIGTERM, signal.SIGHUP)}

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def run_demo(
    machine_file: Path,
    plant_file: Path,
    workdir: Path | None,
    wait: bool,
    out: Any = sys.stdout,
    realtime: bool = True,
) -> list[dict[str, Any]]:
    """Run the demo; returns the table rows (also printed)."""
    with emulator(machine_file, plant_file, workdir, out, keep=wait, realtime=realtime) as emu:
        base = emu.base_url
        rows = _run_jobs(base, out)
        _print_table(rows, out)
        kept = (
            "" if workdir is not None or wait else " (temporary: removed at exit; --dir keeps it)"
        )
        print(f"\nhistory: {emu.workdir / 'twin.sqlite'}   logs: {emu.workdir}{kept}", file=out)
        print(
            f"dashboard: {base}/   status: {base}/api/v1/machines/demo/status   API: {base}/docs",
            file=out,
        )
        if wait:
            print("both processes keep running; Ctrl-C stops them", file=out, flush=True)
            try:
                while emu.alive():
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
        return rows


def _run_jobs(base: str, out: Any) -> list[dict[str, Any]]:
    with httpx.Client(base_url=f"{base}/api/v1", timeout=30) as client:
        body = (STANDARD / "s-curve.json").read_bytes()
        r = client.post("/toolpaths", content=body, headers={"content-type": "application/json"})
        r.raise_for_status()
        toolpath = r.json()
        length = toolpath["summary"]["length_mm"]
        print(f"uploaded s-curve: {length:.1f} mm, id {toolpath['id']}", file=out)
        rows = []
        for mode, k_ce in RUNS:
            request = {
                "machine_id": "demo",
                "toolpath_id": toolpath["id"],
                "mode": mode,
                "k_ce": k_ce,
            }
            r = client.post("/jobs", json=request)
            if r.status_code != 201:
                raise DemoError(f"job {mode}: HTTP {r.status_code} {r.text}")
            job = _wait_job(client, r.json()["id"], mode)
            stored = client.get(f"/jobs/{job['id']}/samples", params={"fields": "nCycle"}).json()
            rep = job["report"]
            print(
                f"job {mode:<14} done: {job['cycles_received']} cycles, {stored['count']} stored, "
                f"gaps {job['gaps']}, overruns {rep['overruns']}",
                file=out,
                flush=True,
            )
            row = {"mode": mode, "k_ce": k_ce, "cycles": stored["count"]}
            row.update({f"measured_{k}": v for k, v in rep["measured"].items()})
            row["predicted_ttp_contour_max_um"] = rep["predicted"]["ttp_contour_max_um"]
            rows.append(row)
        return rows


def _wait_job(client: httpx.Client, job_id: str, mode: str) -> dict[str, Any]:
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while True:
        job: dict[str, Any] = client.get(f"/jobs/{job_id}").json()
        if job["state"] in ("done", "failed", "cancelled"):
            break
        if time.monotonic() > deadline:
            raise DemoError(f"job {mode} still {job['state']} after {JOB_TIMEOUT_S:.0f} s")
        time.sleep(0.25)
    if job["state"] != "done":
        raise DemoError(f"job {mode} {job['state']}: {job['error']}")
    return job


COLUMNS = (
    ("case", "<16", "mode", "s"),
    ("K_ce", ">6", "k_ce", "s"),
    ("TTP max µm", ">12", "measured_ttp_contour_max_um", ".2f"),
    ("TTP mean µm", ">13", "measured_ttp_contour_mean_um", ".2f"),
    ("TORI max mrad", ">15", "measured_tori_contour_max_mrad", ".4f"),
    ("TORI mean mrad", ">16", "measured_tori_contour_mean_mrad", ".4f"),
    ("iter", ">7", "measured_mean_iterations", ".2f"),
    ("osc", ">5", "measured_oscillating", "s"),
    ("pred. TTP max µm", ">18", "predicted_ttp_contour_max_um", ".2f"),
)


def _cell(row: dict[str, Any], key: str, fmt: str) -> str:
    value = row[key]
    if key == "k_ce":
        return "-" if value is None else f"{value:g}"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, fmt)


def _print_table(rows: list[dict[str, Any]], out: Any) -> None:
    print("\nmeasured contour error on the S-shaped path, from the stored samples", file=out)
    print("".join(format(h, a) for h, a, _, _ in COLUMNS), file=out)
    for r in rows:
        print("".join(format(_cell(r, k, f), a) for _, a, k, f in COLUMNS), file=out)
    base = rows[0]
    for r in rows[1:]:
        red = 100 * (1 - r["measured_ttp_contour_max_um"] / base["measured_ttp_contour_max_um"])
        red_mean = 100 * (
            1 - r["measured_ttp_contour_mean_um"] / base["measured_ttp_contour_mean_um"]
        )
        print(
            f"{r['mode']}: TTP contour max -{red:.1f} %, mean -{red_mean:.1f} % vs. none",
            file=out,
        )
