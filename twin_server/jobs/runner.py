"""Streaming one plan through a controller: ring-buffer flow control, samples back, heartbeat.

The protocol (docs/ads-interface.md): write records, then ``nCmdWriteIndex``; never more than
the ring's capacity ahead of ``nCmdReadIndex``; START once the ring is primed; read samples from
``nSampleWriteIndex`` on and acknowledge them; change ``nHeartbeat`` every poll; the run ends
when the state is DONE and every sample has arrived. Cancelling issues STOP (a controlled stop).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.ads_contract import (
    COMMAND_CAPACITY,
    SAMPLE_CAPACITY,
    ControlCommand,
    StatusFlag,
    TwinState,
)
from shared.errors import ContourTwinError
from twin_server.controller.link import ControllerLink, LinkError

RecordSource = Callable[[int, int], NDArray[Any]]
"""``records(start, stop)`` -> COMMAND_DTYPE records of run cycles start .. stop - 1."""


class RunError(ContourTwinError, RuntimeError):
    """The run could not complete (controller fault, busy, link lost)."""


class RunCancelledError(ContourTwinError, RuntimeError):
    """The run was cancelled on request (the controller stopped in a controlled way)."""


@dataclass(frozen=True, slots=True)
class StreamOptions:
    """Flow control and run parameters.

    Attributes
    ----------
    k_ce, du_max, feedback : online feedback parameters written to stParams before START.
    watchdog_s : float
        The controller holds when the heartbeat stops this long.
    fill_target_cycles : int
        Keep about this many records queued ahead (default 3 s, well below the 8.2 s ring).
    block_cycles : int
        Records written, and samples read, per ADS call at most.
    poll_s : float
        Period of the streaming loop.
    start_timeout_s, link_timeout_s : float
        How long to wait for START to be acknowledged; how long the link may fail before the
        run is declared lost.
    """

    k_ce: float = 0.0
    du_max: tuple[float, ...] = (2e-5, 2e-5, 2e-5, 0.02, 0.02)
    feedback: bool = False
    watchdog_s: float = 1.0
    fill_target_cycles: int = 1500
    block_cycles: int = 512
    poll_s: float = 0.02
    start_timeout_s: float = 2.0
    link_timeout_s: float = 0.3


@dataclass
class StreamResult:
    """What came back from the run."""

    cycles_sent: int = 0
    cycles_received: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)
    overruns: int = 0
    underruns: int = 0
    samples_lost: int = 0
    duration_s: float = 0.0
    flags: int = 0
    final_state: int = -1


def error_text(status: Any) -> str:
    """``sLastError`` of a status record as text."""
    return bytes(status["sLastError"]).split(b"\0")[0].decode("latin-1")


def _wait_ack(link: ControllerLink, seq: int, timeout_s: float) -> Any:
    t0 = time.monotonic()
    while True:
        status = link.read_status()
        if int(status["nCommandAck"]) == seq:
            return status
        if time.monotonic() - t0 > timeout_s:
            raise RunError(
                f"controller did not acknowledge control command {seq} within {timeout_s} s"
            )
        time.sleep(0.005)


def stream_run(
    link: ControllerLink,
    records: RecordSource,
    n_cycles: int,
    options: StreamOptions,
    on_samples: Callable[[int, NDArray[Any]], None],
    *,
    should_cancel: Callable[[], bool] = lambda: False,
    on_progress: Callable[[int, int], None] | None = None,
    on_running: Callable[[], None] | None = None,
    on_sample_base: Callable[[int], None] | None = None,
) -> StreamResult:
    """Run ``n_cycles`` records through the controller behind ``link`` (open).

    ``on_samples(first_cycle, records)`` receives every block of samples in order;
    ``on_sample_base(index)`` the controller's sample index of run cycle 0, before START. Raises
    :class:`RunCancelledError` after a requested stop, :class:`RunError` on faults or a lost link;
    in both cases every sample received until then has been passed to ``on_samples``.
    """
    if n_cycles <= 0:
        raise RunError("nothing to run: the plan has no cycles")
    result = StreamResult()
    status = link.read_status()
    state = int(status["eState"])
    if state in (TwinState.DONE, TwinState.HOLDING, TwinState.FAULT):
        status = _wait_ack(link, link.control(ControlCommand.RESET), options.start_timeout_s)
        state = int(status["eState"])
    if state != TwinState.IDLE:
        raise RunError(f"controller is busy (state {TwinState(state).name})")
    link.write_params(options.k_ce, options.du_max, options.watchdog_s, options.feedback)
    cmd_base = link.read_u64("GVL_Twin.nCmdReadIndex")
    written_index = link.read_u64("GVL_Twin.nCmdWriteIndex")
    if written_index != cmd_base:
        raise RunError(f"command ring not empty ({written_index - cmd_base} records) while IDLE")
    sample_cursor = link.read_u64("GVL_Twin.nSampleWriteIndex")
    link.ack_samples(sample_cursor)
    if on_sample_base:
        on_sample_base(sample_cursor)
    sent = 0
    heartbeat = 0

    def feed(read_index: int) -> None:
        nonlocal sent
        queued = cmd_base + sent - read_index
        room = min(options.fill_target_cycles, COMMAND_CAPACITY - 1) - queued
        while room > 0 and sent < n_cycles:
            k = min(room, options.block_cycles, n_cycles - sent)
            link.write_commands(cmd_base + sent, records(sent, sent + k))
            sent += k
            room -= k

    feed(cmd_base)
    t_start = time.monotonic()
    seq = link.control(ControlCommand.START)
    status = _wait_ack(link, seq, options.start_timeout_s)
    if int(status["eState"]) != TwinState.RUNNING and int(status["nJobCycle"]) == 0:
        raise RunError(f"START refused: {error_text(status)}")
    if on_running:
        on_running()
    expected_cycle = 0
    cancel_sent = False
    last_ok = time.monotonic()
    while True:
        try:
            status, read_index, _, sample_write = link.read_indices()
            heartbeat = (heartbeat + 1) & 0xFFFFFFFF
            link.heartbeat(heartbeat)
            last_ok = time.monotonic()
        except ContourTwinError as exc:
            if time.monotonic() - last_ok > options.link_timeout_s:
                raise RunError(f"link to the controller lost: {exc}") from exc
            time.sleep(options.poll_s / 2)
            continue
        try:
            # Samples first, so nothing received is lost if a later step fails.
            available = sample_write - sample_cursor
            if available > SAMPLE_CAPACITY:
                lost = available - SAMPLE_CAPACITY
                result.gaps.append((expected_cycle, expected_cycle + lost))
                sample_cursor += lost
                expected_cycle += lost
                available = SAMPLE_CAPACITY
            while available > 0:
                k = min(available, options.block_cycles)
                block = link.read_samples(sample_cursor, k).copy()
                first = int(block["nCycle"][0])
                if first != expected_cycle:
                    result.gaps.append((expected_cycle, first))
                cyc = block["nCycle"].astype(np.int64)
                if k > 1 and np.any(np.diff(cyc) != 1):
                    raise RunError(
                        f"samples from cycle {first}: non-contiguous cycle indices in one block"
                    )
                on_samples(first, block)
                expected_cycle = int(cyc[-1]) + 1
                result.cycles_received += k
                sample_cursor += k
                available -= k
                link.ack_samples(sample_cursor)
        except LinkError:
            # The controller stopped answering between two calls: the next poll decides
            # whether the link is lost (after link_timeout_s) or was a hiccup.
            time.sleep(options.poll_s / 2)
            continue
        state = int(status["eState"])
        result.overruns = int(status["nOverruns"])
        result.underruns = int(status["nUnderruns"])
        result.samples_lost = int(status["nSamplesLost"])
        result.flags = int(status["nFlags"])
        if on_progress:
            on_progress(result.cycles_received, n_cycles)
        if state == TwinState.FAULT:
            raise RunError(f"controller fault {int(status['nLastError'])}: {error_text(status)}")
        if cancel_sent:
            if state in (TwinState.IDLE, TwinState.DONE) and sample_write == sample_cursor:
                result.final_state = state
                result.duration_s = time.monotonic() - t_start
                result.cycles_sent = sent
                raise RunCancelledError(f"cancelled after {result.cycles_received} cycles")
        elif should_cancel():
            link.control(ControlCommand.STOP)
            cancel_sent = True
        elif state == TwinState.DONE and sent == n_cycles and sample_write == sample_cursor:
            break
        elif state == TwinState.HOLDING and not cancel_sent:
            why = StatusFlag(result.flags & (StatusFlag.UNDERRUN | StatusFlag.WATCHDOG))
            raise RunError(f"controller went into a controlled hold ({why!r}) mid-run")
        else:
            try:
                feed(read_index)
            except LinkError:
                time.sleep(options.poll_s / 2)
                continue
        time.sleep(options.poll_s)
    result.final_state = state
    result.cycles_sent = sent
    result.duration_s = time.monotonic() - t_start
    return result
