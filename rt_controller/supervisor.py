"""The ``rt-controller`` supervisor: one process image, two children, both or neither.

It creates the shared process image, starts the 2 ms loop process (``python -m
rt_controller.rt_process``, given the settings) and the ADS server process (``python -m
rt_controller.ads.server``, given their ADS part) as separate interpreters, waits until both
are up (the loop's heartbeat advances, the ADS port accepts connections), logs one ready line, and
then watches them. If either child ends or the loop's heartbeat stalls, or the supervisor gets
SIGTERM/SIGINT, both children get SIGTERM (SIGKILL after ``shutdown_timeout_s``) and the shared
memory is unlinked. Children are ended only by their own PIDs.

The children are plain ``subprocess`` interpreters, not ``multiprocessing`` ones: nothing is
inherited but the command line, each has its own resource tracker, and the loop process has
exactly one thread.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from types import FrameType

from rt_controller.image import LOOP_HEARTBEAT_OFFSET, ProcessImage
from rt_controller.settings import RtSettings
from shared.errors import ContourTwinError

log = logging.getLogger("rt_controller.supervisor")

POLL_S = 0.05
_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


class SupervisorError(ContourTwinError, RuntimeError):
    """A child did not come up, or ended, or the loop stalled."""


class Supervisor:
    """Owns the image and the two child processes.

    Parameters
    ----------
    settings : RtSettings
        As built by :func:`rt_controller.settings.build_settings`.
    ads_server : bool
        Start the ADS server child (False: the loop alone, for benchmarks of the loop that feed
        the image directly).
    """

    def __init__(self, settings: RtSettings, *, ads_server: bool = True) -> None:
        self.settings = settings
        self.ads_server = ads_server
        self.image: ProcessImage | None = None
        self.loop_proc: subprocess.Popen[bytes] | None = None
        self.server_proc: subprocess.Popen[bytes] | None = None
        self._stop_requested = False
        self.failure = ""

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        """Create the image and start the children (returns at once; see :meth:`wait_ready`)."""
        self.image = ProcessImage.create()
        image, parent = ["--image", self.image.name], ["--parent", str(os.getpid())]
        py = sys.executable
        # numpy/scipy are imported for loading only: no BLAS/OpenMP worker threads in children.
        env = dict(os.environ, **dict.fromkeys(_THREAD_ENV, "1"))
        # New sessions: a terminal's Ctrl-C reaches the supervisor only, which stops both.
        loop = [py, "-m", "rt_controller.rt_process", "--settings", self.settings.model_dump_json()]
        self.loop_proc = subprocess.Popen([*loop, *image, *parent], env=env, start_new_session=True)
        if self.ads_server:
            server = [py, "-m", "rt_controller.ads.server", "--settings"]
            server += [self.settings.ads.model_dump_json(), "--log-level", self.settings.log_level]
            self.server_proc = subprocess.Popen(
                [*server, *image, *parent], env=env, start_new_session=True
            )

    def _children(self) -> list[tuple[str, subprocess.Popen[bytes]]]:
        out = []
        if self.loop_proc is not None:
            out.append(("rt loop", self.loop_proc))
        if self.server_proc is not None:
            out.append(("ads server", self.server_proc))
        return out

    def loop_heartbeat_ns(self) -> int:
        """CLOCK_MONOTONIC ns of the loop's last cycle (0 before the first)."""
        assert self.image is not None
        return self.image.get_u64(LOOP_HEARTBEAT_OFFSET)

    def _port_open(self) -> bool:
        host = self.settings.bind_host
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"
        try:
            with socket.create_connection((host, self.settings.tcp_port), timeout=0.2):
                return True
        except OSError:
            return False

    def wait_ready(self) -> None:
        """Block until the loop cycles and the ADS port accepts connections.

        Raises
        ------
        SupervisorError
            A child ended first, or ``ready_timeout_s`` passed.
        """
        deadline = time.monotonic() + self.settings.ready_timeout_s
        first_beat = 0
        loop_ok = False
        server_ok = not self.ads_server
        while not (loop_ok and server_ok):
            reason = self._child_ended()
            if reason:
                raise SupervisorError(f"{reason} during start-up")
            if self._stop_requested:
                raise SupervisorError("stop requested during start-up")
            if time.monotonic() > deadline:
                missing = [
                    n for n, ok in (("rt loop", loop_ok), ("ads server", server_ok)) if not ok
                ]
                raise SupervisorError(
                    f"{' and '.join(missing)} not ready after {self.settings.ready_timeout_s} s"
                )
            if not loop_ok:
                beat = self.loop_heartbeat_ns()
                if beat and not first_beat:
                    first_beat = beat
                loop_ok = bool(first_beat) and beat != first_beat
            if not server_ok:
                server_ok = self._port_open()
            if not (loop_ok and server_ok):
                time.sleep(POLL_S)

    def ready_line(self) -> str:
        s = self.settings
        ads = f"ads {s.bind_host}:{s.tcp_port} net id {s.net_id}" if self.ads_server else "no ads"
        pids = ", ".join(f"{name} {proc.pid}" for name, proc in self._children())
        image = self.image.name if self.image is not None else "-"
        return (
            f"rt-controller ready: {ads}, loop {s.cycle_time_s * 1e3:g} ms, "
            f"pid {os.getpid()} ({pids}), image {image}"
        )

    # ------------------------------------------------------------------ watch
    def _child_ended(self) -> str:
        for name, proc in self._children():
            code = proc.poll()
            if code is not None:
                how = f"signal {-code}" if code < 0 else f"code {code}"
                return f"{name} (pid {proc.pid}) exited with {how}"
        return ""

    def check(self) -> str:
        """A reason to stop everything, or "" while both children are healthy."""
        reason = self._child_ended()
        if reason:
            return reason
        beat = self.loop_heartbeat_ns()
        age_s = (time.monotonic_ns() - beat) / 1e9
        if beat and age_s > self.settings.loop_stall_s:
            return f"rt loop heartbeat stalled for {age_s:.1f} s"
        return ""

    def request_stop(self, signum: int = 0, frame: FrameType | None = None) -> None:
        """Signal handler: end :meth:`run`'s watch loop."""
        self._stop_requested = True

    def watch(self) -> int:
        """Watch until a child fails (returns 1) or a stop is requested (returns 0)."""
        while not self._stop_requested:
            reason = self.check()
            if reason:
                self.failure = reason
                log.error("%s: stopping rt-controller", reason)
                return 1
            time.sleep(POLL_S)
        return 0

    # ------------------------------------------------------------------ stop
    def stop(self) -> bool:
        """SIGTERM both children (by PID), SIGKILL what is left after the timeout, unlink the
        image. Returns True if every child ended by itself with exit code 0."""
        clean = True
        children = self._children()
        for _, proc in children:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):  # ended meanwhile
                    proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.settings.shutdown_timeout_s
        for name, proc in children:
            try:
                code = proc.wait(timeout=max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                log.error("%s (pid %d) ignored SIGTERM: killing it", name, proc.pid)
                proc.kill()
                code = proc.wait()
            if code != 0:
                clean = False
        if self.image is not None:
            self.image.close()
            self.image = None
        return clean

    def run(self) -> int:
        """The whole life: start, ready line, watch, stop. Returns the process exit code.

        0 after a requested stop with both children ending cleanly, 1 if a child failed (or
        did not end by itself on SIGTERM).
        """
        previous = {
            sig: signal.signal(sig, self.request_stop) for sig in (signal.SIGTERM, signal.SIGINT)
        }
        code = 1
        during_start = False
        clean = False
        try:
            self.start()
            try:
                self.wait_ready()
            except SupervisorError as exc:
                if self._stop_requested:  # SIGTERM/Ctrl-C while starting: a normal stop
                    code = 0
                    during_start = True
                else:
                    self.failure = str(exc)
                    log.error("rt-controller: %s", exc)
            else:
                log.info("%s", self.ready_line())
                code = self.watch()
        finally:
            clean = self.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            log.info("rt-controller stopped%s", f" ({self.failure})" if self.failure else "")
        if code == 0 and not clean and not during_start:
            code = 1
        return code
