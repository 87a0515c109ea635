"""A real PostgreSQL cluster a fault test can stop, start again and freeze.

``PgCluster.create(port)`` runs scripts/pg-throwaway (initdb, start, a ``contour_twin``
database, fsync off); :meth:`stop` and :meth:`start` use ``pg_ctl`` on the same data directory
and port, so the URL stays valid; :meth:`freeze` sends SIGSTOP to the postmaster and every one of
its children, by PID (connections stay open, nothing answers), :meth:`thaw` SIGCONT to exactly
those. :meth:`close` thaws, stops and removes the cluster; use it in a ``finally``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "pg-throwaway"
FAST_OPTIONS = "-c fsync=off -c synchronous_commit=off -c full_page_writes=off"


class PgClusterError(RuntimeError):
    """The cluster could not be created or controlled (the message has pg_ctl's output)."""


def _children(pid: int) -> list[int]:
    """PIDs whose parent is ``pid`` (from /proc)."""
    out = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces, so split after the last ')'.
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid:
            out.append(int(entry.name))
    return out


class PgCluster:
    """One throwaway cluster on 127.0.0.1:``port`` (see the module docstring)."""

    def __init__(self, directory: Path, port: int, url: str) -> None:
        self.directory = directory
        self.port = port
        self.url = url
        self._frozen: list[int] = []
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=lambda p: p.parent.name)
        self._pg_ctl = str(bins[-1] / "pg_ctl")

    @classmethod
    def create(cls, port: int) -> PgCluster:
        """Initialise and start a cluster; raises :class:`PgClusterError` when impossible."""
        directory = Path(tempfile.mkdtemp(prefix="ct-pg-fault-"))
        env = dict(os.environ, PG_THROWAWAY_FAST="1")
        proc = subprocess.run(
            [str(SCRIPT), "start", str(directory), str(port)],
            capture_output=True,
            text=True,
            env=env,
            check=False,
        )
        if proc.returncode != 0:
            shutil.rmtree(directory, ignore_errors=True)
            raise PgClusterError(proc.stderr.strip()[-300:])
        return cls(directory, port, proc.stdout.strip().splitlines()[-1])

    def _pg_ctl_run(self, *args: str) -> None:
        argv = ["runuser", "-u", "postgres", "--", self._pg_ctl, "-D", f"{self.directory}/data"]
        proc = subprocess.run([*argv, *args], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise PgClusterError(f"pg_ctl {' '.join(args)}: {proc.stderr.strip()[-300:]}")

    @property
    def postmaster_pid(self) -> int | None:
        """The running postmaster's PID (first line of postmaster.pid), None when stopped."""
        try:
            text = Path(self.directory, "data", "postmaster.pid").read_text()
        except OSError:
            return None
        return int(text.split("\n", 1)[0])

    def stop(self, mode: str = "fast") -> None:
        """``pg_ctl stop -m mode``: ``fast`` ends the sessions, ``immediate`` is a crash."""
        self._pg_ctl_run("-w", "-m", mode, "stop")

    def start(self) -> None:
        """``pg_ctl start`` on the same port and socket directory (waits until it accepts)."""
        opts = f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.directory} {FAST_OPTIONS}"
        self._pg_ctl_run(
            "-w", "-t", "60", "-l", f"{self.directory}/server.log", "-o", opts, "start"
        )

    def freeze(self) -> int:
        """SIGSTOP the postmaster, then each of its children; returns how many were stopped."""
        pid = self.postmaster_pid
        if pid is None:
            raise PgClusterError("cannot freeze a stopped cluster")
        os.kill(pid, signal.SIGSTOP)
        self._frozen = [pid]
        for child in _children(pid):
            try:
                os.kill(child, signal.SIGSTOP)
            except ProcessLookupError:
                continue
            self._frozen.append(child)
        return len(self._frozen)

    def thaw(self) -> None:
        """SIGCONT exactly the processes :meth:`freeze` stopped (children first)."""
        for pid in reversed(self._frozen):
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                continue
        self._frozen = []

    def close(self) -> None:
        """Thaw, stop and delete the cluster (safe to call in any state)."""
        self.thaw()
        subprocess.run([str(SCRIPT), "stop", str(self.directory)], check=False)
        shutil.rmtree(self.directory, ignore_errors=True)
