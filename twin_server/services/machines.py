"""The controllers the twin manages: their models, a 100-ms status poll each, link health.

Each machine gets its own poller thread with its own ADS link (pyads shares one TCP connection
per host underneath); the latest status is kept as a JSON-able snapshot with its age, and
subscribers (the server-sent-events stream) are woken on every new snapshot. In a fleet only the
machines this replica owns are polled (each poll also goes to a status sink, the database); the
others' snapshots are mirrored from what their owners stored (:meth:`MachineRegistry.mirror`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from shared.ads_contract import StatusFlag, TwinState
from shared.axes import AXIS_NAMES, LINEAR_AXES, Axis
from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.machine_file import load_machine
from shared.units import DEG_PER_RAD, MM_PER_M, MRAD_PER_RAD, UM_PER_M
from twin_server.controller.link import ControllerLink, LinkAddress
from twin_server.jobs.runner import error_text
from twin_server.services.errors import NotFoundError
from twin_server.settings import MachineConfig

log = logging.getLogger(__name__)


def status_document(status: Any) -> dict[str, Any]:
    """A ``STATUS_DTYPE`` record in display units (mm, deg, µm, mrad), JSON-able."""
    act = [float(v) for v in status["fAxisAct"]]
    axes = {
        name: round(v * MM_PER_M, 6) if Axis(i) in LINEAR_AXES else round(v * DEG_PER_RAD, 6)
        for i, (name, v) in enumerate(zip(AXIS_NAMES, act, strict=True))
    }
    flags = int(status["nFlags"])
    return {
        "state": TwinState(int(status["eState"])).name.lower(),
        "cycle": int(status["nCycle"]),
        "job_cycle": int(status["nJobCycle"]),
        "buffer_fill_cycles": int(status["nCmdFill"]),
        "axes_mm_deg": axes,
        "ttp_contour_um": round(float(status["fTtpError"]) * UM_PER_M, 4),
        "tori_contour_mrad": round(float(status["fToriError"]) * MRAD_PER_RAD, 5),
        "overruns": int(status["nOverruns"]),
        "lost_cycles": int(status["nLostCycles"]),
        "samples_lost": int(status["nSamplesLost"]),
        "underruns": int(status["nUnderruns"]),
        "flags": [f.name.lower() for f in StatusFlag if f.value & flags and f.name],
        "late_last_us": round(float(status["fLateLast_us"]), 2),
        "late_max_us": round(float(status["fLateMax_us"]), 2),
        "late_p99_us": round(float(status["fLateP99_us"]), 2),
        "compute_last_us": round(float(status["fComputeLast_us"]), 2),
        "last_error": {"code": int(status["nLastError"]), "text": error_text(status)},
    }


class MachineOwnership(Protocol):
    """Which machines this replica may act for (a fleet's lease keeper)."""

    replica_id: str

    def epoch(self, machine_id: str) -> int | None:
        """The lease epoch under which this replica owns ``machine_id`` and may write for it
        (its jobs, its status), or None when it does not own it (or not yet: a takeover is
        still recovering the machine's jobs)."""
        ...


StatusSink = Callable[[str, dict[str, Any] | None, str | None, str | None], bool]
"""Called after each poll with ``(machine_id, document or None, link error, active job)``;
returns False once this replica no longer owns the machine (the poller then stops)."""


@dataclass
class StatusSnapshot:
    """The latest status of one machine and when it was read (monotonic clock)."""

    document: dict[str, Any] | None = None
    document_json: bytes = b"null"
    read_at: float = 0.0
    link_ok: bool = False
    link_error: str | None = None
    version: int = 0


@dataclass
class MachineEntry:
    """A configured machine: settings, its machine file, the model new plans use (the machine
    file's until a model version is promoted), its poller's snapshot, its active job."""

    config: MachineConfig
    machine: Machine
    snapshot: StatusSnapshot = field(default_factory=StatusSnapshot)
    active_job: str | None = None
    changed: threading.Condition = field(default_factory=threading.Condition)
    model: Machine | None = None
    model_version_id: int | None = None
    owned: bool = True
    """Polled by this process (always, on a single server); else mirrored from its owner."""
    remote_job: str | None = None
    """The owner's active job of a machine this replica does not own."""

    @property
    def shown_job(self) -> str | None:
        return self.active_job if self.owned else self.remote_job

    @property
    def current_model(self) -> Machine:
        """The twin's model for new plans."""
        return self.model if self.model is not None else self.machine

    @property
    def address(self) -> LinkAddress:
        c = self.config
        return LinkAddress(ams_net_id=c.ams_net_id, host=c.host, tcp_port=c.tcp_port)


class StatusPoller(threading.Thread):
    """Reads one machine's status every ``period_s``; reconnects after failures, the attempts
    spaced out from ``period_s`` doubling up to ``retry_max_s`` while the controller cannot be
    reached (each attempt costs AdsLib a connect and a line on stderr)."""

    def __init__(
        self,
        entry: MachineEntry,
        period_s: float,
        timeout_ms: int,
        retry_max_s: float = 5.0,
        sink: StatusSink | None = None,
    ) -> None:
        super().__init__(name=f"status-{entry.config.id}", daemon=True)
        self._entry = entry
        self._period_s = period_s
        self._timeout_ms = timeout_ms
        self._retry_max_s = max(retry_max_s, period_s)
        self._sink = sink
        self._stop_event = threading.Event()

    def stop(self) -> None:
        self._stop_event.set()

    def run(self) -> None:
        link: ControllerLink | None = None
        entry = self._entry
        next_t = time.monotonic()
        retry_s = self._period_s
        while not self._stop_event.is_set():
            step_s = self._period_s
            connecting = link is None
            try:
                if link is None:
                    link = ControllerLink(entry.address, self._timeout_ms)
                    link.open()
                doc: dict[str, Any] | None = status_document(link.read_status())
                error: str | None = None
                retry_s = self._period_s
            except ContourTwinError as exc:
                if link is not None:
                    link.close()
                    link = None
                doc, error = None, str(exc)
                if connecting:  # a failed reconnect: wait longer before the next one,
                    step_s = retry_s  # counted from now (a slow attempt must not shorten it)
                    retry_s = min(retry_s * 2.0, self._retry_max_s)
                    next_t = time.monotonic()
            self._publish(doc, error)
            if self._sink is not None and not self._sink_once(doc, error):
                break  # the machine changed hands: never write for it again
            next_t += step_s
            delay = next_t - time.monotonic()
            if delay < 0:  # fell behind (reconnect timeouts): re-anchor instead of bursting
                next_t = time.monotonic()
                delay = 0.0
            self._stop_event.wait(delay)
        if link is not None:
            link.close()

    def _sink_once(self, doc: dict[str, Any] | None, error: str | None) -> bool:
        assert self._sink is not None
        try:
            return self._sink(self._entry.config.id, doc, error, self._entry.active_job)
        except Exception as exc:  # the database may be away: the next poll writes again
            log.debug("status of %s not stored: %s", self._entry.config.id, exc)
            return True

    def _publish(self, doc: dict[str, Any] | None, error: str | None) -> None:
        entry = self._entry
        with entry.changed:
            snap = entry.snapshot
            if doc is not None:
                snap.document = doc
                snap.document_json = json.dumps(doc).encode()
                snap.read_at = time.monotonic()
            snap.link_ok = doc is not None
            snap.link_error = error
            snap.version += 1
            entry.changed.notify_all()


class MachineRegistry:
    """All configured machines, by id."""

    def __init__(
        self,
        configs: tuple[MachineConfig, ...],
        poll_s: float,
        stale_s: float,
        timeout_ms: int,
        retry_max_s: float = 5.0,
    ) -> None:
        self._entries: dict[str, MachineEntry] = {}
        for cfg in configs:
            self._entries[cfg.id] = MachineEntry(config=cfg, machine=load_machine(cfg.machine_file))
        self._poll_s = poll_s
        self.stale_s = stale_s
        self._timeout_ms = timeout_ms
        self._retry_max_s = retry_max_s
        self._pollers: dict[str, StatusPoller] = {}
        self._lock = threading.Lock()

    def start(self) -> None:
        """Poll every machine (the single server)."""
        for machine_id in self._entries:
            self.start_polling(machine_id)

    def stop(self) -> None:
        with self._lock:
            pollers = list(self._pollers.values())
            self._pollers.clear()
        for p in pollers:
            p.stop()
        for p in pollers:
            p.join(timeout=5)

    def start_polling(self, machine_id: str, sink: StatusSink | None = None) -> None:
        """Own and poll ``machine_id`` (a fleet replica that acquired it); each poll also goes
        to ``sink``."""
        entry = self.get(machine_id)
        with self._lock:
            if machine_id in self._pollers:
                return
            entry.owned = True
            entry.remote_job = None
            poller = StatusPoller(entry, self._poll_s, self._timeout_ms, self._retry_max_s, sink)
            self._pollers[machine_id] = poller
        poller.start()

    def stop_polling(self, machine_id: str) -> None:
        """Stop polling ``machine_id`` and mirror it from now on (it changed hands)."""
        entry = self.get(machine_id)
        with self._lock:
            poller = self._pollers.pop(machine_id, None)
            entry.owned = False
        if poller is not None:
            poller.stop()
            if poller is not threading.current_thread():
                poller.join(timeout=5)

    def disown_all(self) -> None:
        """Mark every machine as mirrored (a fleet replica before it owns any)."""
        with self._lock:
            for entry in self._entries.values():
                entry.owned = False

    def mirror(
        self,
        machine_id: str,
        document: dict[str, Any] | None,
        link_ok: bool,
        error: str | None,
        age_s: float,
        job_id: str | None,
    ) -> None:
        """The status of a machine another replica owns, as its owner stored it ``age_s`` ago;
        ignored while this replica owns the machine."""
        entry = self._entries.get(machine_id)
        if entry is None:
            return
        with self._lock:
            if entry.owned:
                return
            entry.remote_job = job_id
        with entry.changed:
            snap = entry.snapshot
            changed = snap.document != document or snap.link_ok != link_ok
            if document is not None:
                if snap.document != document:
                    snap.document = document
                    snap.document_json = json.dumps(document).encode()
                snap.read_at = time.monotonic() - age_s
            snap.link_ok = link_ok
            snap.link_error = error
            if changed:
                snap.version += 1
                entry.changed.notify_all()

    def ids(self) -> list[str]:
        return list(self._entries)

    def get(self, machine_id: str) -> MachineEntry:
        try:
            return self._entries[machine_id]
        except KeyError:
            raise NotFoundError(
                f"no machine {machine_id!r} (configured: {', '.join(self._entries) or 'none'})"
            ) from None

    def set_model(self, machine_id: str, model: Machine, version_id: int | None) -> None:
        """Make ``model`` (a promoted model version, or the machine file's with None) the one
        new plans of the machine use."""
        entry = self.get(machine_id)
        with self._lock:
            entry.model = model
            entry.model_version_id = version_id

    def claim(self, machine_id: str, job_id: str) -> bool:
        """Mark ``job_id`` as the machine's active job; False if another one is active."""
        entry = self.get(machine_id)
        with self._lock:
            if entry.active_job is not None:
                return False
            entry.active_job = job_id
            return True

    def release(self, machine_id: str, job_id: str) -> None:
        entry = self.get(machine_id)
        with self._lock:
            if entry.active_job == job_id:
                entry.active_job = None

    def describe(self, machine_id: str) -> dict[str, Any]:
        entry = self.get(machine_id)
        c = entry.config
        return {
            "id": c.id,
            "name": entry.machine.name,
            "description": c.description or entry.machine.description,
            "machine_file": str(c.machine_file),
            "ams_net_id": c.ams_net_id,
            "host": c.host,
            "tcp_port": c.tcp_port,
            "cycle_time_s": entry.machine.cycle_time_s,
        }

    def _read_snapshot(
        self, machine_id: str
    ) -> tuple[MachineEntry, StatusSnapshot, dict[str, Any]]:
        """The entry, a copy of its snapshot and the link health, read under its lock."""
        entry = self.get(machine_id)
        with entry.changed:
            snap = replace(entry.snapshot)
        age = None if snap.document is None else time.monotonic() - snap.read_at
        link = {
            "ok": snap.link_ok,
            "age_s": None if age is None else round(age, 4),
            "stale": age is None or age > self.stale_s,
            "error": snap.link_error,
        }
        return entry, snap, link

    def status(self, machine_id: str) -> dict[str, Any]:
        """The latest status with link health: ``link.ok``, ``link.age_s``, ``link.stale``."""
        entry, snap, link = self._read_snapshot(machine_id)
        return {
            "machine_id": machine_id,
            "job_id": entry.shown_job,
            "status": None if snap.document is None else dict(snap.document),
            "link": link,
            "version": snap.version,
        }

    def status_json(self, machine_id: str) -> bytes:
        """:meth:`status` as JSON bytes; the status document is serialised once per poll, not
        per request (50 clients at 10 Hz)."""
        entry, snap, link = self._read_snapshot(machine_id)
        head = json.dumps({"machine_id": machine_id, "job_id": entry.shown_job})[:-1]
        tail = json.dumps({"link": link, "version": snap.version})[1:]
        return b"".join((head.encode(), b', "status": ', snap.document_json, b", ", tail.encode()))

    def wait_change(self, machine_id: str, version: int, timeout_s: float) -> None:
        """Block until the snapshot's version differs from ``version`` or the timeout passes."""
        entry = self.get(machine_id)
        with entry.changed:
            entry.changed.wait_for(lambda: entry.snapshot.version != version, timeout=timeout_s)
