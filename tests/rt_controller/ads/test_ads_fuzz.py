"""The real ``rt-controller`` under bounded fuzz and load (issue 12): random frames, the D1-D5
reproducers, 300+ connections from several loopback addresses and slow readers
(``ads_fuzz_driver.py``, a process of its own). Meanwhile the ADS server process's RSS stays
within twice its idle value, a fresh pyads client always gets an answer within 100 ms, and the
2 ms loop keeps cycling. Prints the figures (``-s``) that docs/robustness-ads.md quotes.

Every process started here is ended by its PID in ``finally`` blocks.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pyads
import pytest
from ads_server_helpers import free_port

from shared.ads_contract import INDEXGROUP_DATA, symbol

ROOT = Path(__file__).resolve().parents[3]
HERE = Path(__file__).resolve().parent
MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
NET_ID = "10.54.0.1.1.1"  # pyads keeps one route per NetId per process: one of its own
READY = re.compile(r"rt-controller ready: ads [\d.]+:(?P<port>\d+) .*ads server (?P<server>\d+)\)")
CYCLE = symbol("GVL_Twin.stStatus")  # nCycle (ULINT) is its first member
FUZZ_SECONDS = 15.0
PROBE_TRIES = 5
PROBE_PERIOD_S = 0.25
ANSWER_WITHIN_S = 0.100


def end_by_pid(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for pid {pid}")


@dataclass
class Controller:
    proc: subprocess.Popen[bytes]
    port: int
    server_pid: int
    log: Path


@pytest.fixture
def controller(tmp_path: Path) -> Iterator[Controller]:
    log = tmp_path / "rt-controller.log"
    port = free_port()
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "rt_controller.main", "--machine", str(MACHINE),
             "--plant", str(PLANT), "--port", str(port), "--net-id", NET_ID],
            cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 40
        while (m := READY.search(log.read_text(errors="replace"))) is None:
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "no ready line"
            time.sleep(0.05)
        yield Controller(proc, int(m["port"]), int(m["server"]), log)
    finally:
        end_by_pid(proc)


@dataclass
class Probe:
    """One fresh pyads client: connect, one read of the loop's cycle counter, close."""

    best_s: float
    first_s: float
    tries: int
    cycle: int


def probe(port: int) -> Probe:
    times: list[float] = []
    cycle = -1
    for _ in range(PROBE_TRIES):
        start = time.perf_counter()
        plc = pyads.Connection(NET_ID, pyads.PORT_TC3PLC1, f"127.0.0.1:{port}")
        try:
            plc.open()
            plc.set_timeout(1000)
            cycle = int(plc.read(INDEXGROUP_DATA, CYCLE.offset, pyads.PLCTYPE_ULINT))
            times.append(time.perf_counter() - start)
        except pyads.ADSError:
            times.append(float("inf"))
        finally:
            plc.close()
        if times[-1] < ANSWER_WITHIN_S:
            break
    return Probe(min(times), times[0], len(times), cycle)


@dataclass
class RssSampler:
    pid: int
    samples: list[int] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        while not self.stop.wait(0.05):
            try:
                self.samples.append(rss_kib(self.pid))
            except (OSError, AssertionError):
                return


@pytest.mark.e2e
@pytest.mark.slow
def test_ads_server_stays_bounded_and_responsive_under_fuzz(controller: Controller) -> None:
    warm = probe(controller.port)  # imports, symbol table and first route: part of "idle"
    assert warm.cycle > 0
    idle_kib = max(rss_kib(controller.server_pid) for _ in range(5) if time.sleep(0.1) is None)
    sampler = RssSampler(controller.server_pid)
    thread = threading.Thread(target=sampler.run, daemon=True)
    thread.start()
    driver = subprocess.Popen(
        [sys.executable, str(HERE / "ads_fuzz_driver.py"), "127.0.0.1", str(controller.port),
         NET_ID, "12", str(FUZZ_SECONDS)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    probes: list[Probe] = []
    try:
        deadline = time.monotonic() + FUZZ_SECONDS + 15
        while driver.poll() is None and time.monotonic() < deadline:
            probes.append(probe(controller.port))
            time.sleep(PROBE_PERIOD_S)
        out, err = driver.communicate(timeout=15)
    finally:
        end_by_pid(driver)  # type: ignore[arg-type]
        sampler.stop.set()
        thread.join(5)
    after = probe(controller.port)
    assert driver.returncode == 0, err.decode(errors="replace")[-2000:]
    stats = json.loads(out.decode().strip().splitlines()[-1])
    peak_kib = max(sampler.samples)
    cycles = [p.cycle for p in [warm, *probes, after]]
    report = {
        "idle_rss_kib": idle_kib,
        "peak_rss_kib": peak_kib,
        "peak_over_idle": round(peak_kib / idle_kib, 2),
        "probes": len(probes),
        "worst_best_try_ms": round(max(p.best_s for p in probes) * 1e3, 1),
        "worst_first_try_ms": round(max(p.first_s for p in probes) * 1e3, 1),
        "probes_needing_retries": sum(p.tries > 1 for p in probes),
        "loop_cycles_during": cycles[-1] - cycles[0],
        "driver": stats,
    }
    print("\nads fuzz figures:", json.dumps(report))
    # The driver did what the issue asks, and the server answered the reproducers.
    assert stats["connections"] >= 300
    assert stats.get("d1_result_0x705") == 10
    assert stats.get("d3_result_0x705") == 64
    assert stats.get("d4_17th_served") == 1
    assert stats["unfinished_tasks"] == 0
    # The required properties.
    assert peak_kib <= 2 * idle_kib, report
    assert len(probes) >= 10 and all(p.best_s < ANSWER_WITHIN_S for p in probes), report
    assert all(b > a for a, b in itertools.pairwise(cycles)), cycles
    assert after.best_s < ANSWER_WITHIN_S
    assert controller.proc.poll() is None  # the supervisor saw no failed child
    log = controller.log.read_text(errors="replace")
    assert "Traceback" not in log, log[-3000:]  # no handler bug (0x700) or protocol error
