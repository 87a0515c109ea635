"""Streaming one plan through a controller: ring-buffer flow control, samples back, heartbeat.

The protocol (docs/ads-interface.md): write records, then ``nCmdWriteIndex``; never more than
the ring's capacity ahead of ``nCmdReadIndex``; START once the ring is primed; read samples from
``nSampleWriteIndex`` on and acknowledge them; change ``nHeartbeat`` every poll; the run ends
when the state is DONE and every sample has arrived. Cancelling issues STOP (a controlled stop).

What comes back goes to a :class:`StreamSink` (the job service's, or a test's). Nothing here
touches storage: the sink must only queue what it receives (the controller's watchdog holds the
axes if a poll is late). A controller left in HOLDING, DONE or FAULT by an earlier run is RESET
first, which also empties its command ring; the figures of the :class:`StreamResult`
(overruns, underruns, samples lost), which the job report carries, are this run's: the status
counters at the end minus those at START. Gaps in the samples are the sink's to find from the
blocks it received (every block carries its cycle numbers).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from shared.ads_contract import (
    COMMAND_CAPACITY,
    SAMPLE_CAPACITY,
    SYM_CMD_READ_INDEX,
    SYM_CMD_WRITE_INDEX,
    SYM_SAMPLE_WRITE_INDEX,
    ControlCommand,
    StatusFlag,
    TwinState,
)
from shared.errors import ContourTwinError
from shared.feedback import DU_MAX_PAPER
from twin_server.controller.link import ControllerLink, LinkError

T = TypeVar("T")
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
    reset_timeout_s : float
        How long a RESET may take to reach IDLE (the axes of an interrupted run brake first).
    """

    k_ce: float = 0.0
    du_max: tuple[float, ...] = DU_MAX_PAPER
    feedback: bool = False
    watchdog_s: float = 1.0
    fill_target_cycles: int = 1500
    block_cycles: int = 512
    poll_s: float = 0.02
    start_timeout_s: float = 2.0
    link_timeout_s: float = 0.3
    reset_timeout_s: float = 10.0


class StreamSink(Protocol):
    """Where :func:`stream_run` puts what the run produces, in this order: the sample base,
    running, then samples and progress each poll; it asks :meth:`should_cancel` each poll.

    Every method is called from the streaming thread and must return quickly (queue, never
    store): the controller holds the axes when a poll is late.
    """

    def on_sample_base(self, index: int) -> None:
        """The controller's sample index (``nSampleWriteIndex``) of run cycle 0, before START."""

    def on_running(self) -> None:
        """START was acknowledged: the controller runs the records."""

    def on_samples(self, first_cycle: int, block: NDArray[Any]) -> None:
        """The next block of ``SAMPLE_DTYPE`` records, run cycles ``first_cycle`` on, in
        order (a copy: the sink may keep it)."""

    def on_progress(self, received: int, total: int) -> None:
        """Samples received so far of ``total`` run cycles (once per poll)."""

    def should_cancel(self) -> bool:
        """True to stop the run in a controlled way (STOP; then RunCancelledError)."""


@dataclass
class StreamResult:
    """The run's figures, filled as the run goes; the counters are this run's (end minus
    START). The job report carries overruns, underruns, samples lost and the duration."""

    cycles_sent: int = 0
    cycles_received: int = 0
    overruns: int = 0
    underruns: int = 0
    samples_lost: int = 0
    duration_s: float = 0.0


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


def _retrying(call: Callable[[], T], timeout_s: float) -> T:
    """``call()``, repeated on :class:`LinkError` for up to ``timeout_s`` (for idempotent steps
    before START: an ADS request can time out on a loaded host without the link being lost)."""
    t0 = time.monotonic()
    while True:
        try:
            return call()
        except LinkError:
            if time.monotonic() - t0 > timeout_s:
                raise
            time.sleep(0.01)


def _wait_idle(link: ControllerLink, timeout_s: float) -> Any:
    """The status once the controller is IDLE (after a RESET its axes may still be braking)."""
    t0 = time.monotonic()
    while True:
        status = link.read_status()
        if int(status["eState"]) == TwinState.IDLE:
            return status
        if time.monotonic() - t0 > timeout_s:
            state = TwinState(int(status["eState"])).name
            raise RunError(f"controller did not reach IDLE within {timeout_s} s ({state})")
        time.sleep(0.01)


def _empty_ring(link: ControllerLink, options: StreamOptions) -> int:
    """Make sure no record of an earlier run is queued; returns nCmdReadIndex.

    RESET empties the ring (docs/ads-interface.md); a target that predates that rule still
    empties it on STOP, which every target implements, so one STOP is tried before giving up.
    """
    read_index = link.read_u64(SYM_CMD_READ_INDEX)
    written = link.read_u64(SYM_CMD_WRITE_INDEX)
    if written != read_index:
        _wait_ack(link, link.control(ControlCommand.STOP), options.start_timeout_s)
        _wait_idle(link, options.reset_timeout_s)
        read_index = link.read_u64(SYM_CMD_READ_INDEX)
        written = link.read_u64(SYM_CMD_WRITE_INDEX)
    if written != read_index:
        raise RunError(f"command ring not empty ({written - read_index} records) while IDLE")
    return read_index


def stream_run(
    link: ControllerLink,
    records: RecordSource,
    n_cycles: int,
    options: StreamOptions,
    sink: StreamSink,
    *,
    result: StreamResult | None = None,
) -> StreamResult:
    """Run ``n_cycles`` records through the controller behind ``link`` (open); returns the
    run's figures.

    Raises :class:`RunCancelledError` after a requested stop (``sink.should_cancel()``),
    :class:`RunError` on faults or a lost link; in both cases every sample received until then
    has been passed to ``sink.on_samples``, and ``result`` (when given: it is filled as the run
    goes, and is what is returned) holds the run's figures so far.
    """
    if n_cycles <= 0:
        raise RunError("nothing to run: the plan has no cycles")
    result = StreamResult() if result is None else result
    status = link.read_status()
    state = int(status["eState"])
    if state in (TwinState.DONE, TwinState.HOLDING, TwinState.FAULT):
        _wait_ack(link, link.control(ControlCommand.RESET), options.start_timeout_s)
        status = _wait_idle(link, options.reset_timeout_s)
        state = int(status["eState"])
    if state != TwinState.IDLE:
        raise RunError(f"controller is busy (state {TwinState(state).name})")
    patience = options.start_timeout_s
    _retrying(
        lambda: link.write_params(
            options.k_ce, options.du_max, options.watchdog_s, options.feedback
        ),
        patience,
    )
    cmd_base = _empty_ring(link, options)
    sample_cursor = _retrying(lambda: link.read_u64(SYM_SAMPLE_WRITE_INDEX), patience)
    _retrying(lambda: link.ack_samples(sample_cursor), patience)
    sink.on_sample_base(sample_cursor)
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

    _retrying(lambda: feed(cmd_base), patience)  # feed() resumes after the last block written
    t_start = time.monotonic()
    seq = link.control(ControlCommand.START)
    status = _wait_ack(link, seq, options.start_timeout_s)
    if int(status["eState"]) != TwinState.RUNNING and int(status["nJobCycle"]) == 0:
        raise RunError(f"START refused: {error_text(status)}")
    # The counters are the controller's since start-up: this run's figures are differences.
    overruns0 = int(status["nOverruns"])
    underruns0 = int(status["nUnderruns"])
    lost0 = int(status["nSamplesLost"])
    sink.on_running()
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
                # Overwritten before they were read: skipped (the sink sees the gap).
                sample_cursor += available - SAMPLE_CAPACITY
                available = SAMPLE_CAPACITY
            while available > 0:
                k = min(available, options.block_cycles)
                block = link.read_samples(sample_cursor, k).copy()
                first = int(block["nCycle"][0])
                cyc = block["nCycle"].astype(np.int64)
                if k > 1 and np.any(np.diff(cyc) != 1):
                    raise RunError(
                        f"samples from cycle {first}: non-contiguous cycle indices in one block"
                    )
                sink.on_samples(first, block)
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
        result.overruns = int(status["nOverruns"]) - overruns0
        result.underruns = int(status["nUnderruns"]) - underruns0
        result.samples_lost = int(status["nSamplesLost"]) - lost0
        sink.on_progress(result.cycles_received, n_cycles)
        if state == TwinState.FAULT:
            raise RunError(f"controller fault {int(status['nLastError'])}: {error_text(status)}")
        if cancel_sent:
            if state in (TwinState.IDLE, TwinState.DONE) and sample_write == sample_cursor:
                result.duration_s = time.monotonic() - t_start
                result.cycles_sent = sent
                raise RunCancelledError(f"cancelled after {result.cycles_received} cycles")
        elif sink.should_cancel():
            link.control(ControlCommand.STOP)
            cancel_sent = True
        elif state == TwinState.DONE and sent == n_cycles and sample_write == sample_cursor:
            break
        elif state == TwinState.HOLDING and not cancel_sent:
            why = StatusFlag(int(status["nFlags"]) & (StatusFlag.UNDERRUN | StatusFlag.WATCHDOG))
            raise RunError(f"controller went into a controlled hold ({why!r}) mid-run")
        else:
            try:
                feed(read_index)
            except LinkError:
                time.sleep(options.poll_s / 2)
                continue
        time.sleep(options.poll_s)
    result.cycles_sent = sent
    result.duration_s = time.monotonic() - t_start
    return result
