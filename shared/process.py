"""Process lifetime helpers both servers' launchers use (Linux)."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def c_library() -> ctypes.CDLL:
    """The C library, for the few system calls the standard library does not wrap."""
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:  # pragma: no cover - static interpreters
        name = ctypes.util.find_library("c") or "libc.so.6"
        return ctypes.CDLL(name, use_errno=True)


def die_with_parent(parent_pid: int) -> None:
    """SIGTERM this process when its parent dies, even by SIGKILL (Linux ``PR_SET_PDEATHSIG``),
    so that no child, a SCHED_FIFO loop least of all, outlives the process that started it.

    Call it in the child: first thing after start, or as ``preexec_fn`` before exec (the setting
    survives exec). ``parent_pid`` catches a parent that died before the call took effect.
    A no-op elsewhere than on Linux."""
    if not sys.platform.startswith("linux"):
        return
    c_library().prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)
