"""The real processes: the 2 ms loop process on its deadlines (a host stall is caught up with
identical results), and the ``rt-controller`` command end to end over pyads, its clean SIGTERM
shutdown, and a crashing child stopping the other.

Every process started here is ended by its PID (fixtures and ``finally`` blocks).
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyads
import pytest
from rt_loop_helpers import (
    ImageClient,
    Params,
    assert_bit_equal,
    offline_run,
    sample_fields,
    smooth_circle_records,
)

from rt_controller.image import LOOP_HEARTBEAT_OFFSET, ProcessImage
from rt_controller.settings import build_settings
from shared.ads_contract import (
    COMMAND_CAPACITY,
    COMMAND_DTYPE,
    INDEXGROUP_DATA,
    SAMPLE_CAPACITY,
    SAMPLE_DTYPE,
    ControlCommand,
    StatusFlag,
    TwinState,
    symbol,
)
from shared.machine import Machine, PlantSpec

pytestmark = pytest.mark.e2e  # starts processes (rt-controller, twin-server)

ROOT = Path(__file__).resolve().parents[2]
_NET_IDS = itertools.count(1)
MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
READY = re.compile(
    r"rt-controller ready: ads (?P<host>[\d.]+):(?P<port>\d+) net id (?P<net>[\d.]+), "
    r"loop 2 ms, pid (?P<pid>\d+) \(rt loop (?P<loop>\d+), ads server (?P<server>\d+)\), "
    r"image (?P<image>\S+)"
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # Still there; a zombie counts as gone (it has exited, only its parent has not reaped it).
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1].startswith("Z")
    return True


def end_by_pid(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


# ============================================================================ the loop process
def test_loop_process_catches_up_after_a_host_stall(
    damped_machine: Machine, mismatch_plant: PlantSpec
) -> None:
    """SIGSTOP freezes the loop process for 150 ms mid-run, as a host stall does. The cycles
    behind it are caught up back to back: overruns counted, no cycle lost, and every sample
    equal bit for bit to an unloaded offline run of the same records."""
    records = smooth_circle_records(damped_machine, 1500)
    params = Params(feedback=True)
    settings = build_settings(machine_file=MACHINE, plant_file=PLANT)
    image = ProcessImage.create()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rt_controller.rt_process",
            "--image",
            image.name,
            "--settings",
            settings.model_dump_json(),
            "--parent",
            str(os.getpid()),
        ],
        cwd=ROOT,
        env=dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1"),
    )
    try:
        wait_for(lambda: image.get_u64(LOOP_HEARTBEAT_OFFSET) != 0, 30.0, "the loop to cycle")
        client = ImageClient(image)
        client.set_params(params)
        client.write_records(records)
        client.control(ControlCommand.START)
        chunks = []
        t0 = time.monotonic()
        stalled = False
        while client.status()["eState"] != TwinState.DONE:
            assert time.monotonic() - t0 < 20.0, "run did not finish"
            client.beat()
            chunks.append(client.read_samples())
            if not stalled and time.monotonic() - t0 > 1.0:
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(0.15)
                os.kill(proc.pid, signal.SIGCONT)
                stalled = True
            time.sleep(0.02)
        chunks.append(client.read_samples())
        status = client.status()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        end_by_pid(proc)
        image.close()
    samples = np.concatenate(chunks)
    assert np.array_equal(samples["nCycle"], np.arange(len(records)))
    assert_bit_equal(
        sample_fields(samples), offline_run(damped_machine, mismatch_plant, records, params)
    )
    assert status["nOverruns"] >= 40  # ~75 cycles started more than a period late
    assert status["nLostCycles"] == 0
    assert status["fLateMax_us"] >= 100_000.0
    assert status["nSamplesLost"] == 0 and status["nUnderruns"] == 0


# ============================================================================ rt-controller
@dataclass
class RtController:
    proc: subprocess.Popen[bytes]
    log: Path
    host: str
    port: int
    net_id: str
    loop_pid: int
    server_pid: int
    image: str

    def log_text(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")


def start_rt_controller(tmp_path: Path, net_id: str) -> RtController:
    port = free_port()
    log = tmp_path / "rt-controller.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rt_controller.main",
                "--machine",
                str(MACHINE),
                "--plant",
                str(PLANT),
                "--port",
                str(port),
                "--net-id",
                net_id,
            ],
            cwd=ROOT,
            stdout=fh,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    match: list[re.Match[str]] = []

    def ready() -> bool:
        m = READY.search(log.read_text(encoding="utf-8", errors="replace"))
        if m:
            match.append(m)
        if proc.poll() is not None:
            raise AssertionError(f"rt-controller exited early:\n{log.read_text()}")
        return m is not None

    try:
        wait_for(ready, 40.0, "the rt-controller ready line")
    except BaseException:
        end_by_pid(proc)
        raise
    m = match[0]
    return RtController(
        proc, log, m["host"], int(m["port"]), m["net"], int(m["loop"]), int(m["server"]), m["image"]
    )


@pytest.fixture
def controller(tmp_path: Path) -> Iterator[RtController]:
    # pyads keeps one route per NetId per process: a NetId of its own for each test.
    net_id = f"10.53.{next(_NET_IDS)}.1.1.1"
    rt = start_rt_controller(tmp_path, net_id)
    yield rt
    end_by_pid(rt.proc)
    for pid in (rt.loop_pid, rt.server_pid):  # normally already gone with the supervisor
        if not gone(pid):
            os.kill(pid, signal.SIGKILL)


class AdsTwin:
    """The twin's side of the ring protocol over pyads (what the next issue's client does)."""

    def __init__(self, plc: pyads.Connection) -> None:
        self.plc = plc
        self.written = self.u64("GVL_Twin.nCmdWriteIndex")
        self.read = self.u64("GVL_Twin.nSampleWriteIndex")
        self.plc.write_by_name("GVL_Twin.nSampleReadIndex", self.read, pyads.PLCTYPE_ULINT)
        self.beats = 0

    def u64(self, name: str) -> int:
        return int(self.plc.read_by_name(name, pyads.PLCTYPE_ULINT))

    def u32(self, name: str) -> int:
        return int(self.plc.read_by_name(name, pyads.PLCTYPE_UDINT))

    def params(self, p: Params) -> None:
        w = self.plc.write_by_name
        w("GVL_Twin.stParams.fKce", p.k_ce, pyads.PLCTYPE_LREAL)
        w("GVL_Twin.stParams.fDuMax", list(p.du_max), pyads.PLCTYPE_LREAL * 5)
        w("GVL_Twin.stParams.fWatchdog_s", p.watchdog_s, pyads.PLCTYPE_LREAL)
        w("GVL_Twin.stParams.bFeedback", p.feedback, pyads.PLCTYPE_BOOL)

    def send(self, batch: np.ndarray) -> None:
        """Records into their slots (one block write per contiguous part), then the index."""
        base = symbol("GVL_Twin.aCommands").offset
        done = 0
        while done < len(batch):
            slot = (self.written + done) % COMMAND_CAPACITY
            n = min(len(batch) - done, COMMAND_CAPACITY - slot)
            raw = batch[done : done + n].tobytes()
            t = ctypes.c_ubyte * len(raw)
            offset = base + slot * COMMAND_DTYPE.itemsize
            self.plc.write(INDEXGROUP_DATA, offset, t.from_buffer_copy(raw), t)
            done += n
        self.written += len(batch)
        self.plc.write_by_name("GVL_Twin.nCmdWriteIndex", self.written, pyads.PLCTYPE_ULINT)

    def fill(self) -> int:
        return self.written - self.u64("GVL_Twin.nCmdReadIndex")

    def control(self, command: ControlCommand) -> int:
        seq = self.u32("GVL_Twin.stControl.nSequence") + 1
        self.plc.write_by_name("GVL_Twin.stControl.nCommand", int(command), pyads.PLCTYPE_UDINT)
        self.plc.write_by_name("GVL_Twin.stControl.nSequence", seq, pyads.PLCTYPE_UDINT)
        wait_for(lambda: self.u32("GVL_Twin.stStatus.nCommandAck") == seq, 2.0, "the ack")
        return seq

    def beat(self) -> None:
        self.beats += 1
        self.plc.write_by_name("GVL_Twin.nHeartbeat", self.beats, pyads.PLCTYPE_UDINT)

    def samples(self) -> np.ndarray:
        """New samples (block reads), then acknowledge them."""
        base = symbol("GVL_Twin.aSamples").offset
        head = self.u64("GVL_Twin.nSampleWriteIndex")
        out = []
        while self.read < head:
            slot = self.read % SAMPLE_CAPACITY
            n = min(head - self.read, SAMPLE_CAPACITY - slot)
            t = ctypes.c_ubyte * (n * SAMPLE_DTYPE.itemsize)
            offset = base + slot * SAMPLE_DTYPE.itemsize
            raw = self.plc.read(INDEXGROUP_DATA, offset, t, return_ctypes=True)
            out.append(np.frombuffer(bytes(raw), SAMPLE_DTYPE).copy())
            self.read += n
        self.plc.write_by_name("GVL_Twin.nSampleReadIndex", self.read, pyads.PLCTYPE_ULINT)
        return np.concatenate(out) if out else np.empty(0, SAMPLE_DTYPE)

    def state(self) -> int:
        return self.u32("GVL_Twin.stStatus.eState")


def run_until(
    twin: AdsTwin,
    done: Callable[[], bool],
    *,
    feed: np.ndarray | None = None,
    beat: bool = True,
    timeout_s: float = 30.0,
) -> np.ndarray:
    """Poll every 50 ms like the twin: beat, read samples, keep ~1 s of records queued."""
    chunks = []
    sent = 0
    t0 = time.monotonic()
    while True:
        assert time.monotonic() - t0 < timeout_s, "timed out"
        if beat:
            twin.beat()
        chunks.append(twin.samples())
        if feed is not None and sent < len(feed) and twin.fill() < 600:
            twin.send(feed[sent : sent + 500])
            sent += 500
        if done() and twin.u64("GVL_Twin.nSampleWriteIndex") == twin.read:
            break
        time.sleep(0.05)
    return np.concatenate(chunks)


def samples_quiet(twin: AdsTwin, cycles: int) -> Callable[[], bool]:
    """A ``done`` for :func:`run_until`: true once the loop has run ``cycles`` cycles (its
    ``nCycle``) since the last change of ``nSampleWriteIndex``."""
    last = [-1, -1]  # sample write index, loop cycle when it was seen

    def quiet() -> bool:
        written = twin.u64("GVL_Twin.nSampleWriteIndex")
        cycle = twin.u64("GVL_Twin.stStatus.nCycle")
        if written != last[0]:
            last[:] = [written, cycle]
        return cycle - last[1] >= cycles

    return quiet


def test_rt_controller_end_to_end_over_pyads_then_sigterm(
    controller: RtController, damped_machine: Machine, mismatch_plant: PlantSpec
) -> None:
    rt = controller
    assert rt.net_id.endswith(".1.1") and rt.host == "127.0.0.1"
    records = smooth_circle_records(damped_machine, 2000)
    params = Params(k_ce=0.25, du_max=(2e-5,) * 5, watchdog_s=1.0, feedback=True)
    plc = pyads.Connection(rt.net_id, pyads.PORT_TC3PLC1, f"{rt.host}:{rt.port}")
    plc.open()
    try:
        plc.set_timeout(3000)
        twin = AdsTwin(plc)
        # 1. A whole path, streamed 1 s ahead: every sample, bit for bit the offline run.
        twin.params(params)
        twin.send(records[:1000])
        seq = twin.control(ControlCommand.START)
        samples = run_until(twin, lambda: twin.state() == TwinState.DONE, feed=records[1000:])
        assert twin.u32("GVL_Twin.stStatus.nCommandAck") == seq
        assert twin.u64("GVL_Twin.stStatus.nSamplesLost") == 0
        assert twin.u64("GVL_Twin.stStatus.nLostCycles") == 0
        assert twin.u32("GVL_Twin.stStatus.nUnderruns") == 0
        assert np.array_equal(samples["nCycle"], np.arange(len(records)))
        offline = offline_run(damped_machine, mismatch_plant, records, params)
        assert_bit_equal(sample_fields(samples), offline)

        # 2. Underrun: 400 records at full feed and no LAST: a smooth stop, then HOLDING.
        short = smooth_circle_records(damped_machine, 400, stop_at_end=False, last=False)
        twin.params(Params(feedback=False))
        twin.send(short)
        twin.control(ControlCommand.START)
        held = run_until(twin, lambda: twin.state() == TwinState.HOLDING)
        # The stop's samples end with it (~0.1 s): collect until the loop has run 50 cycles
        # (its own clock) without a new sample.
        held = np.concatenate([held, run_until(twin, samples_quiet(twin, 50))])
        assert twin.u32("GVL_Twin.stStatus.nFlags") & StatusFlag.UNDERRUN
        assert np.array_equal(held["nCycle"], np.arange(len(held)))
        assert np.all(held["nFlags"][400:] & StatusFlag.HOLD_GENERATED)
        jerk = np.diff(held["fAxisApplied"], 3, axis=0) / damped_machine.cycle_time_s**3
        assert np.all(np.abs(jerk[397:]) <= damped_machine.limit_array("jerk_max") * (1 + 1e-6))
        assert np.all(held["fAxisApplied"][-1] == held["fAxisApplied"][-2])
        twin.control(ControlCommand.STOP)
        twin.control(ControlCommand.RESET)

        # 3. Watchdog: the ring holds 3 s of records but the client stops beating.
        long = smooth_circle_records(damped_machine, 1500, stop_at_end=False, last=False)
        twin.params(Params(feedback=False, watchdog_s=0.3))
        twin.send(long)
        twin.control(ControlCommand.START)
        run_until(twin, lambda: twin.state() == TwinState.HOLDING, beat=False, timeout_s=5.0)
        flags = twin.u32("GVL_Twin.stStatus.nFlags")
        assert flags & StatusFlag.WATCHDOG and not flags & StatusFlag.UNDERRUN
        assert twin.fill() > 1000  # stopped by the watchdog, not by an empty ring
    finally:
        plc.close()

    # SIGTERM: both children end, the shared memory is unlinked, exit code 0.
    assert Path("/dev/shm", rt.image).exists()
    rt.proc.send_signal(signal.SIGTERM)
    assert rt.proc.wait(timeout=15) == 0
    wait_for(lambda: gone(rt.loop_pid) and gone(rt.server_pid), 5.0, "both children to end")
    assert not Path("/dev/shm", rt.image).exists()
    text = rt.log_text()
    assert "rt loop stopped" in text and "ads server stopped" in text
    assert "Traceback" not in text and "leaked" not in text


@pytest.mark.parametrize("victim", ["loop", "server"])
def test_a_crashing_child_stops_the_other(controller: RtController, victim: str) -> None:
    rt = controller
    dead, other = (rt.loop_pid, rt.server_pid) if victim == "loop" else (rt.server_pid, rt.loop_pid)
    os.kill(dead, signal.SIGKILL)
    assert rt.proc.wait(timeout=15) == 1
    wait_for(lambda: gone(other), 5.0, "the other child to end")
    assert not Path("/dev/shm", rt.image).exists()
    text = rt.log_text()
    assert "exited with signal 9: stopping rt-controller" in text
    assert "Traceback" not in text
