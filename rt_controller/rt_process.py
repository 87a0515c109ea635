"""The real-time process: one Python thread that runs :class:`TwinLoop` on absolute deadlines.

What makes a 2 ms Python loop hold on a stock Linux VM (measured, see docs/rt-controller.md):
its own OS process (no GIL shared with the ADS server), exactly one thread, SCHED_FIFO and one
pinned core where permitted (quiet fallback otherwise), ``mlockall``, ``gc.freeze()`` after
start-up and the collector off, and waiting with ``clock_nanosleep(CLOCK_MONOTONIC,
TIMER_ABSTIME)`` on absolute deadlines plus a short final spin.

Catch-up rule: deadline k is ``t0 + k T`` whatever happens. A cycle that wakes late runs at once
and so do the cycles behind it, until the loop is back on its grid; simulated time advances
exactly one cycle per cycle, so a host stall costs lateness (counted as overruns), never a
skipped cycle or a different result.

Started by the supervisor as ``python -m rt_controller.rt_process --image NAME --settings JSON``;
ends cleanly on SIGTERM (SIGINT is left to the supervisor).
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import gc
import json
import logging
import os
import signal
import sys
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rt_controller.image import ProcessImage
from rt_controller.loop import TwinLoop
from rt_controller.settings import RtSettings, settings_from_json
from shared.errors import ContourTwinError
from shared.logs import configure_logging
from shared.machine_file import load_machine, load_plant
from shared.process import c_library, die_with_parent

log = logging.getLogger("rt_controller.rt_process")

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
NS_PER_S = 1_000_000_000


class RtProcessError(ContourTwinError, OSError):
    """The real-time process cannot run (no clock_nanosleep in libc, ...)."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class AbsoluteSleeper:
    """``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes, on one timespec."""

    __slots__ = ("_call", "_ts", "_ts_ref")

    def __init__(self) -> None:
        libc = c_library()
        try:
            fn = libc.clock_nanosleep
        except AttributeError as exc:  # pragma: no cover - every glibc/musl has it
            raise RtProcessError("libc has no clock_nanosleep") from exc
        fn.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Timespec),
            ctypes.POINTER(_Timespec),
        ]
        fn.restype = ctypes.c_int
        self._call = fn
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)

    def sleep_until(self, deadline_ns: int) -> int:
        """Sleep until CLOCK_MONOTONIC reaches ``deadline_ns``; 0, or EINTR on a signal."""
        ts = self._ts
        ts.tv_sec = deadline_ns // NS_PER_S
        ts.tv_nsec = deadline_ns % NS_PER_S
        return int(self._call(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None))


@dataclass(frozen=True)
class RealtimeSetup:
    """What the process got: each item is what was asked for, or None where it was refused."""

    cpu: int | None
    sched_priority: int | None
    memory_locked: bool

    def describe(self) -> str:
        cpu = f"cpu {self.cpu}" if self.cpu is not None else "cpu unpinned"
        sched = (
            f"SCHED_FIFO {self.sched_priority}"
            if self.sched_priority is not None
            else "SCHED_OTHER"
        )
        return f"{cpu}, {sched}, memory {'locked' if self.memory_locked else 'unlocked'}"


def configure_realtime(cpu: int | None, sched_priority: int, lock_memory: bool) -> RealtimeSetup:
    """Pin, raise to SCHED_FIFO and lock memory where permitted; never raise for a refusal."""
    libc = c_library()
    got_cpu: int | None = None
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got_cpu = cpu
        except (OSError, ValueError) as exc:
            log.debug("sched_setaffinity(%s) refused: %s", cpu, exc)
    got_prio: int | None = None
    if sched_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sched_priority))
            got_prio = sched_priority
        except (OSError, AttributeError) as exc:
            log.debug("SCHED_FIFO %d refused: %s", sched_priority, exc)
    locked = False
    if lock_memory:
        locked = libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0
    # Timer slack only matters under SCHED_OTHER (real-time tasks have none): 1 ns.
    libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    return RealtimeSetup(cpu=got_cpu, sched_priority=got_prio, memory_locked=locked)


class LatenessRecord:
    """Every cycle's lateness (ns) in a preallocated ring, for benchmarks."""

    __slots__ = ("count", "data", "size")

    def __init__(self, cycles: int) -> None:
        self.size = cycles
        self.data = array("q", bytes(8 * cycles))
        self.count = 0

    def add(self, late_ns: int) -> None:
        self.data[self.count % self.size] = late_ns
        self.count += 1

    def ordered(self) -> array[int]:
        """The recorded values, oldest first."""
        n = min(self.count, self.size)
        start = self.count % self.size if self.count > self.size else 0
        return self.data[start:n] + self.data[:start] if start else self.data[:n]


def run_cycles(
    step: Callable[[int, int], None],
    cycle_ns: int,
    spin_ns: int,
    stopping: Callable[[], bool],
    record: LatenessRecord | None = None,
    clock_ns: Callable[[], int] = time.monotonic_ns,
    sleeper: AbsoluteSleeper | None = None,
) -> int:
    """Call ``step(now_ns, late_ns)`` on the deadlines ``t0 + k cycle_ns`` until ``stopping()``.

    Late cycles are caught up (run back to back), never skipped. Returns the cycles run.
    """
    sleep = (sleeper or AbsoluteSleeper()).sleep_until
    clock = clock_ns
    deadline = clock() + cycle_ns
    cycles = 0
    while not stopping():
        wake = deadline - spin_ns
        now = clock()
        while now < wake:
            rc = sleep(wake)
            if rc == errno.EINTR and stopping():
                return cycles
            now = clock()
        while now < deadline:
            now = clock()
        late = now - deadline
        step(now, late)
        if record is not None:
            record.add(late)
        cycles += 1
        deadline += cycle_ns
    return cycles


class _Stop:
    __slots__ = ("requested",)

    def __init__(self) -> None:
        self.requested = False

    def set(self, signum: int, frame: object) -> None:
        self.requested = True

    def __call__(self) -> bool:
        return self.requested


def run_rt_process(settings: RtSettings, image_name: str) -> int:
    """The loop process body: set up, run until SIGTERM, tear down. Returns the exit code."""
    stop = _Stop()
    signal.signal(signal.SIGTERM, stop.set)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        machine = load_machine(settings.machine_file)
        spec = load_plant(settings.plant_file, machine)
    except ContourTwinError as exc:
        log.error("rt loop: %s", exc)
        return 2
    image = ProcessImage.attach(image_name)
    loop = TwinLoop(
        image,
        machine,
        spec.build(machine.cycle_time_s),
        watchdog_default_s=settings.watchdog_s,
        lateness_window_s=settings.lateness_window_s,
    )
    record = LatenessRecord(settings.stats_cycles) if settings.stats_file else None
    sleeper = AbsoluteSleeper()
    setup = configure_realtime(settings.loop_cpu(), settings.sched_priority, settings.lock_memory)
    cycle_ns = round(machine.cycle_time_s * 1e9)
    spin_ns = min(round(settings.spin_us * 1e3), cycle_ns // 2)
    # Everything allocated so far lives for the whole run: freeze it out of the collector's
    # view, and never collect while cycling (the cycle creates no reference cycles).
    gc.collect()
    gc.freeze()
    gc.disable()
    log.info(
        "rt loop ready: pid %d, cycle %.3g ms, spin %d us, %s",
        os.getpid(),
        machine.cycle_time_s * 1e3,
        spin_ns // 1000,
        setup.describe(),
    )
    t_wall = time.monotonic()
    times0 = os.times()
    code = 0
    try:
        run_cycles(loop.step, cycle_ns, spin_ns, stop, record, sleeper=sleeper)
    except Exception:  # pragma: no cover - the timing code itself failed: let the supervisor act
        log.exception("rt loop failed")
        code = 1
    wall_s = time.monotonic() - t_wall
    times1 = os.times()
    gc.enable()
    cpu_s = (times1.user - times0.user) + (times1.system - times0.system)
    log.info(
        "rt loop stopped: %d cycles, %d overruns, late max %.0f us, cpu %.1f %%",
        loop.cycles,
        loop.overruns,
        loop.late_max_us,
        100.0 * cpu_s / wall_s if wall_s > 0 else 0.0,
    )
    if record is not None and settings.stats_file is not None:
        _write_stats(settings.stats_file, loop, record, wall_s, cpu_s, setup)
    loop.close()
    image.close()
    return code


def _write_stats(
    path: Path,
    loop: TwinLoop,
    record: LatenessRecord,
    wall_s: float,
    cpu_s: float,
    setup: RealtimeSetup,
) -> None:
    raw = path.with_suffix(path.suffix + ".lateness")
    with raw.open("wb") as fh:
        record.ordered().tofile(fh)
    summary = {
        "cycles": loop.cycles,
        "overruns": loop.overruns,
        "lost_cycles": 0,
        "recorded_cycles": min(record.count, record.size),
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "cpu_share": cpu_s / wall_s if wall_s > 0 else 0.0,
        "compute_mean_us": loop.compute_total_ns / max(loop.cycles, 1) / 1e3,
        "compute_max_us": loop.compute_max_us,
        "lateness_file": str(raw),
        "realtime": setup.describe(),
    }
    path.write_text(json.dumps(summary), encoding="utf-8")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rt_controller.rt_process --image NAME --settings JSON [--parent PID]``."""
    parser = argparse.ArgumentParser(prog="python -m rt_controller.rt_process")
    parser.add_argument("--image", required=True, help="process image (shared memory) name")
    parser.add_argument("--settings", required=True, help="RtSettings as JSON")
    parser.add_argument("--parent", type=int, default=0, help="die with this parent process")
    args = parser.parse_args(argv)
    settings = settings_from_json(args.settings)
    configure_logging(settings.log_level)
    if args.parent:
        die_with_parent(args.parent)
    return run_rt_process(settings, args.image)


if __name__ == "__main__":
    sys.exit(main())
