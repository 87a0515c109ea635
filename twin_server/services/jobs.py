"""Plans and jobs: planning in the background, streaming a plan through a controller, the
persisted state machine, machining history and the final report.

Job states: queued -> planning -> streaming -> running -> done | failed | cancelled. A job lives
in memory (:class:`LiveJob`) from its creation until its final state is stored; the job thread
only touches that memory while the controller runs, and one storage thread writes the queued
samples and row updates with retries (backoff) while the database is unavailable. The report is
computed from the samples the job received, so a database outage at any moment costs no report
and no sample (within ``max_pending_cycles``). A job that was not finished when the server
stopped is finalised at the next start from what was stored (``recover``).

In a fleet (``ownership`` given) a job is started by the replica that owns its machine: one
posted elsewhere is stored queued and adopted by the owner (:meth:`JobService.adopt`); every
write of a started job is fenced by the owner's lease epoch, and a replica that takes a machine
over finalises the jobs its previous owner left unfinished (:meth:`JobService.recover_machine`).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine

from shared.ads_contract import COMMAND_DTYPE, SAMPLE_CAPACITY, SAMPLE_DTYPE, SYM_SAMPLE_WRITE_INDEX
from shared.command_limits import CommandLimitError, LimitUsage, limit_usage
from shared.errors import ContourTwinError
from shared.feedback import DU_MAX_PAPER
from shared.units import MRAD_PER_RAD, UM_PER_M
from twin_server.controller.link import ControllerLink
from twin_server.history import BlockStore, HistoryWriter, block_gaps
from twin_server.jobs.runner import (
    RunCancelledError,
    RunError,
    StreamOptions,
    StreamResult,
    stream_run,
)
from twin_server.planning import CompensationMode, Plan, PlanRecipe, PlanService
from twin_server.repositories.jobs import TERMINAL_STATES, Fence, JobRepository
from twin_server.services.errors import ConflictError, NotFoundError
from twin_server.services.machines import MachineOwnership, MachineRegistry
from twin_server.simulation import evaluate

log = logging.getLogger(__name__)

PROGRESS_WRITE_S = 0.5
RETRY_MIN_S = 0.5
"""First pause after a failed write (then doubled up to ``storage_retry_max_s``)."""
DEFAULT_K_CE = 0.25
STREAM_ADS_TIMEOUT_MS = 200
"""ADS timeout of the streaming link: local round trips take < 1 ms, and a dead controller must
fail its job within a second (the runner gives up after StreamOptions.link_timeout_s)."""
RECOVERED_ERROR = "the twin server stopped during the job; samples received until then are kept"
TAKEN_OVER_ERROR = (
    "the replica running the job stopped or lost the machine; it was taken over and the samples "
    "received until then are kept"
)
ROW_FIELDS = (
    "id", "machine_id", "toolpath_id", "plan_id", "mode", "k_ce", "model_version_id", "state",
    "progress_pct", "cycles_planned", "cycles_received", "gaps", "report", "error",
    "created_at", "started_at", "finished_at",
)  # fmt: skip
"""The columns of a job's document (``sample_base_index`` is stored but not shown)."""


def _now() -> datetime:
    return datetime.now(UTC)


def _iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.astimezone(UTC).isoformat()


# ---------------------------------------------------------------------------- jobs
@dataclass(frozen=True, slots=True)
class JobRequest:
    machine_id: str
    mode: CompensationMode
    toolpath_id: str | None = None
    plan_id: str | None = None
    k_ce: float | None = None
    du_max: tuple[float, ...] = DU_MAX_PAPER
    recipe: PlanRecipe | None = None
    """The recipe of a plan made for a job by toolpath (None: the mode's default)."""
    allow_limit_excess: bool = False
    """Run a plan whose commands exceed the command limits (refused otherwise)."""


@dataclass(frozen=True, slots=True)
class TracePoints:
    """Every ``every``-th of a job's ``samples`` stored samples, ``m`` points, SI units.

    ``cycle (m,)`` and ``t_s (m,)``: the samples' cycles and times from the plan's start;
    ``tip_ref_m``, ``tip_act_m``, ``tip_foot_m (m, 3)``: the plan's tool tip of the same cycle,
    the measured tip (forward kinematics of ``actual``) and its foot point on the reference path;
    ``ttp_contour_m``, ``tori_contour_rad (m,)``: the contour errors; ``command``, ``precomp``,
    ``applied``, ``actual (m, 5)``: axis positions (m, rad) in :class:`~shared.axes.Axis` order,
    interpolated, pre-compensated, applied to the drives and measured.
    """

    samples: int
    every: int
    cycle: NDArray[np.int64]
    t_s: NDArray[np.float64]
    tip_ref_m: NDArray[np.float64]
    tip_act_m: NDArray[np.float64]
    tip_foot_m: NDArray[np.float64]
    ttp_contour_m: NDArray[np.float64]
    tori_contour_rad: NDArray[np.float64]
    command: NDArray[np.float64]
    precomp: NDArray[np.float64]
    applied: NDArray[np.float64]
    actual: NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class JobTrace:
    """A job's document and its trace (``points`` None until its plan is done and samples are
    stored)."""

    job: dict[str, Any]
    points: TracePoints | None


def limit_refusal(plan_id: str, usage: dict[str, Any]) -> str:
    """The error text of a job refused because its plan exceeds the command limits."""
    worst = ", ".join(LimitUsage.from_dict(usage).exceeded())
    return (
        f"plan {plan_id} exceeds the command limits ({worst}; {usage['cycles_over']} cycles): "
        "the drives would not follow it; plan with the constrained compensation or set "
        "allow_limit_excess to run it anyway"
    )


@dataclass(eq=False)
class LiveJob:
    """A job of this process until its final state is stored.

    ``values`` are the row's columns as the API shows them; ``phase`` is where the job thread is
    (queued, planning, streaming, finishing, final); ``blocks`` are the sample blocks received,
    in order (the report's input, shared with the write-behind queue, not copied).
    """

    job_id: str
    req: JobRequest
    values: dict[str, Any]
    cancel: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)
    phase: str = "queued"
    blocks: list[NDArray[Any]] = field(default_factory=list)
    received: int = 0
    final_values: dict[str, Any] | None = None
    """The final state, shown once stored or once ``final_state_wait_s`` has passed."""
    published: bool = False
    stored: threading.Event = field(default_factory=threading.Event)
    fence: Fence | None = None
    """``(replica, epoch)`` every write of the row requires (a fleet); None on a single server."""
    lost: str | None = None
    """Why the job stops although nobody cancelled it (its replica lost the machine)."""

    def document(self) -> dict[str, Any]:
        with self.lock:
            values = dict(self.values)
            if self.published and self.final_values is not None:
                values.update(self.final_values)
        return job_document(values)


def job_document(values: dict[str, Any]) -> dict[str, Any]:
    """A job as the API shows it, from its column values."""
    doc = {name: values.get(name) for name in ROW_FIELDS}
    for name in ("created_at", "started_at", "finished_at"):
        doc[name] = _iso(doc[name])
    doc["samples_expired"] = False
    return doc


def stored_job_document(values: dict[str, Any], expired_before: datetime | None) -> dict[str, Any]:
    """:func:`job_document` of a stored row; ``samples_expired`` says the history retention
    (cut ``expired_before``) removed its samples, so an empty sample range is not a loss."""
    doc = job_document(values)
    created = values.get("created_at")
    doc["samples_expired"] = bool(expired_before and created and created < expired_before)
    return doc


class JobRowWriter:
    """Row updates of jobs, queued by job threads and written by the storage thread.

    The latest values of each job are kept (coalesced: a progress update replaces the last);
    a job's final values are written only once none of its samples wait in the history writer,
    so a stored final state always comes with all the samples the job received. Thread-safe;
    :meth:`put` never waits on the database.
    """

    def __init__(self, repository: JobRepository) -> None:
        self._repository = repository
        self._lock = threading.Lock()
        self._pending: dict[str, dict[str, Any]] = {}
        self._version: dict[str, int] = {}
        self._final: set[str] = set()
        self._fence: dict[str, Fence] = {}
        self.last_error: str | None = None

    def put(
        self,
        job_id: str,
        values: dict[str, Any],
        *,
        final: bool = False,
        fence: Fence | None = None,
    ) -> None:
        """Queue ``values``; with ``fence`` they are written only while the row still has that
        owner and epoch (else dropped: the machine changed hands)."""
        with self._lock:
            self._pending.setdefault(job_id, {}).update(values)
            self._version[job_id] = self._version.get(job_id, 0) + 1
            if final:
                self._final.add(job_id)
            if fence is not None:
                self._fence[job_id] = fence

    @property
    def pending(self) -> int:
        """Jobs with values not yet written."""
        with self._lock:
            return len(self._pending)

    def flush(self, samples_pending: Any) -> list[str]:
        """Write the queued values in one transaction; returns the jobs whose final values were
        written. ``samples_pending(job_id)`` tells whether a job's samples are still queued.
        Raises what the database raises (everything stays queued then)."""
        with self._lock:
            batch = {
                job_id: (self._version[job_id], dict(values), job_id in self._final)
                for job_id, values in self._pending.items()
                if job_id not in self._final or not samples_pending(job_id)
            }
            fences = {job_id: self._fence.get(job_id) for job_id in batch}
        if not batch:
            return []
        matched = self._repository.update_many(
            {job_id: (values, fences[job_id]) for job_id, (_, values, _) in batch.items()}
        )
        finals = []
        with self._lock:
            for job_id, (version, _, final) in batch.items():
                fenced_out = fences[job_id] is not None and job_id not in matched
                if fenced_out:
                    log.warning("job %s: the machine changed hands; its writes are dropped", job_id)
                elif self._version.get(job_id) != version:
                    continue  # newer values arrived meanwhile: written next time
                del self._pending[job_id], self._version[job_id]
                if final or fenced_out:
                    self._final.discard(job_id)
                    self._fence.pop(job_id, None)
                    finals.append(job_id)
        return finals


class _JobSink:
    """Where a job's run puts its samples and progress (:class:`StreamSink`): memory and the
    write-behind queues only, never the database."""

    def __init__(self, service: JobService, job: LiveJob) -> None:
        self._service = service
        self._job = job
        self._last_progress = 0.0

    def on_sample_base(self, index: int) -> None:
        self._service._update(self._job, sample_base_index=index)

    def on_running(self) -> None:
        self._service._update(self._job, state="running", started_at=_now())

    def on_samples(self, first_cycle: int, block: NDArray[Any]) -> None:
        self._service._writer.add(self._job.job_id, first_cycle, block)
        self._job.blocks.append(block)
        self._job.received += block.shape[0]

    def on_progress(self, received: int, total: int) -> None:
        if time.monotonic() - self._last_progress > PROGRESS_WRITE_S:
            self._last_progress = time.monotonic()
            pct = round(100.0 * received / total, 2)
            self._service._update(self._job, progress_pct=pct, cycles_received=received)

    def should_cancel(self) -> bool:
        return self._job.cancel.is_set() or self._service._writer.overflowing


class JobService:
    """Jobs on the configured machines; one active job per machine."""

    def __init__(
        self,
        engine: Engine,
        registry: MachineRegistry,
        plans: PlanService,
        samples: BlockStore,
        writer: HistoryWriter,
        *,
        watchdog_s: float,
        ads_timeout_ms: int,
        flush_s: float,
        retry_max_s: float = 5.0,
        final_state_wait_s: float = 5.0,
        shutdown_flush_s: float = 10.0,
        ownership: MachineOwnership | None = None,
    ) -> None:
        self._repository = JobRepository(engine)
        self._registry = registry
        self._plans = plans
        self._samples = samples
        self._writer = writer
        self._rows = JobRowWriter(self._repository)
        self._fleet = ownership
        self._watchdog_s = watchdog_s
        self._timeout_ms = ads_timeout_ms
        self._flush_s = flush_s
        self._retry_max_s = max(retry_max_s, flush_s)
        self._final_wait_s = final_state_wait_s
        self._shutdown_flush_s = shutdown_flush_s
        self._lock = threading.Lock()
        self._live: dict[str, LiveJob] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._kick = threading.Event()
        self._storage_stop = threading.Event()
        self._storage_ok = True
        self._storage = threading.Thread(target=self._storage_loop, daemon=True, name="job-store")

    # -- lifecycle
    def start(self) -> None:
        if self._fleet is None:  # a fleet recovers each machine as it takes it over
            self.recover()
        self._storage.start()

    def stop(self) -> None:
        with self._lock:
            live = list(self._live.values())
        for job in live:
            job.cancel.set()
        for t in list(self._threads.values()):
            t.join(timeout=10)
        self._storage_stop.set()
        self._kick.set()
        if self._storage.is_alive():
            self._storage.join(timeout=self._shutdown_flush_s + 1.0)
        if self._writer.pending_cycles or self._rows.pending:
            log.warning(
                "stopping with %d samples and %d job states not stored: the next start "
                "finalises those jobs from what was stored",
                self._writer.pending_cycles,
                self._rows.pending,
            )

    def _storage_loop(self) -> None:
        """Store queued samples, then job rows; back off while the database is unavailable."""
        delay = self._flush_s
        deadline: float | None = None
        while True:
            self._kick.wait(delay)
            self._kick.clear()
            ok = self._store_once()
            if self._storage_stop.is_set():
                if deadline is None:
                    deadline = time.monotonic() + self._shutdown_flush_s
                idle = not self._writer.pending_cycles and not self._rows.pending
                if (ok and idle) or time.monotonic() > deadline:
                    return
            delay = self._flush_s if ok else min(max(2.0 * delay, RETRY_MIN_S), self._retry_max_s)

    def _store_once(self) -> bool:
        self._writer.flush()
        ok = self._writer.last_error is None
        try:
            finals = self._rows.flush(self._writer.has_pending)
            self._rows.last_error = None
        except Exception as exc:  # the database may be down: everything stays queued
            self._rows.last_error = f"{type(exc).__name__}: {exc}"
            finals = []
            ok = False
        for job_id in finals:
            with self._lock:
                job = self._live.pop(job_id, None)
            if job is not None:
                job.stored.set()
        if ok != self._storage_ok:
            if ok:
                log.warning("history store available again; queued writes stored")
            else:
                log.warning(
                    "history store unavailable, writes queued and retried: %s",
                    self._writer.last_error or self._rows.last_error,
                )
            self._storage_ok = ok
        return ok

    def recover(self) -> None:
        """Jobs left unfinished by a previous server process: finalised with what they received.

        Samples the old process had read but not yet stored are fetched again from the
        controller's sample ring when it still holds them (8 s), so nothing received is lost.
        The report is computed from the stored samples; a job whose every planned cycle is
        stored is done (its final state had not been stored), any other failed.
        """
        for row in self._repository.unfinished():
            self._recover_one(row, RECOVERED_ERROR, None)

    def recover_machine(self, machine_id: str, epoch: int) -> list[str]:
        """A fleet replica that took ``machine_id`` over under ``epoch``: the jobs its previous
        owner had started and not finished are fenced (theirs no more), then finalised as
        :meth:`recover` does; returns their ids. Queued jobs nobody started stay queued."""
        assert self._fleet is not None
        fence = (self._fleet.replica_id, epoch)
        rows = self._repository.take_over(machine_id, *fence)
        for row in rows:
            self._recover_one(row, TAKEN_OVER_ERROR, fence)
        return [str(r["id"]) for r in rows]

    def _recover_one(self, row: dict[str, Any], error: str, fence: Fence | None) -> None:
        job_id, base = str(row["id"]), row["sample_base_index"]
        if base is not None:
            try:
                self._refetch_tail(job_id, str(row["machine_id"]), int(base))
            except ContourTwinError as exc:
                log.warning("job %s: could not fetch unstored samples: %s", job_id, exc)
        self._finalise_stored(job_id, "failed", error, fence)

    def _finalise_stored(
        self, job_id: str, state: str, error: str, fence: Fence | None = None
    ) -> dict[str, Any]:
        """Final state, counts, gaps and report of a job without a live job, from the database."""
        row = self._repository.get(job_id)
        if row is None:
            raise NotFoundError(f"no job {job_id!r}")
        values = {name: row[name] for name in ROW_FIELDS}
        planned = int(values["cycles_planned"] or 0)
        received = self._samples.count(job_id)
        gaps = self._samples.gaps(job_id, planned or None)
        if state == "failed" and planned and received and not gaps:
            state, error = "done", "final state written at the next start of the twin server"
        report = None
        if values["plan_id"] is not None and received:
            try:
                plan = self._plans.load(str(values["plan_id"]))
                rec = self._samples.query(job_id, 0, plan.cycles)
                mode = CompensationMode(values["mode"])
                report = self._report(rec, plan, values["machine_id"], mode, values["k_ce"])
            except Exception as exc:  # recovery finalises the job even without its report
                error = f"{error}; report: {type(exc).__name__}: {exc}"
        final = {
            "state": state,
            "error": error,
            "cycles_received": received,
            "gaps": [list(g) for g in gaps],
            "report": report,
            "finished_at": _now(),
        }
        if not self._repository.update(job_id, final, fence):
            log.warning("job %s: the machine changed hands while it was finalised", job_id)
            return self.get(job_id)
        values.update(final)
        return job_document(values)

    def _refetch_tail(self, job_id: str, machine_id: str, base: int) -> None:
        """Store the samples of ``job_id`` still in the controller's ring after the last stored."""
        entry = self._registry.get(machine_id)
        stored = self._samples.count(job_id)
        with ControllerLink(entry.address, self._timeout_ms) as link:
            write_index = link.read_u64(SYM_SAMPLE_WRITE_INDEX)
            first = base + stored
            start = max(first, write_index - SAMPLE_CAPACITY + 1)
            count = write_index - start
            if count <= 0:
                return
            rec = link.read_samples(start, count).copy()
        # Only the run's own samples: cycle start - base, then +1 each; a later run restarts at 0.
        expected = np.arange(start - base, start - base + count)
        mismatch = np.nonzero(rec["nCycle"].astype(np.int64) != expected)[0]
        rec = rec[: int(mismatch[0])] if mismatch.size else rec
        if rec.shape[0] == 0:
            return
        blocks = [(int(rec["nCycle"][i]), rec[i : i + 1024]) for i in range(0, rec.shape[0], 1024)]
        self._samples.append_many(job_id, blocks)
        log.info(
            "job %s: stored %d samples fetched again from the controller", job_id, rec.shape[0]
        )

    # -- requests
    def create(self, req: JobRequest) -> dict[str, Any]:
        entry = self._registry.get(req.machine_id)
        if (req.toolpath_id is None) == (req.plan_id is None):
            raise ContourTwinError("give exactly one of toolpath_id and plan_id")
        toolpath_id = req.toolpath_id
        if req.plan_id is not None:
            info = self._plans.get(req.plan_id)
            if info["machine_id"] != req.machine_id:
                raise ContourTwinError(
                    f"plan {req.plan_id} was made for machine {info['machine_id']}"
                )
            if bool(info["options"]["mpcc"]) != req.mode.uses_mpcc:
                raise ContourTwinError(f"plan {req.plan_id} does not match mode {req.mode.value}")
            usage = (info["result"] or {}).get("command_limits")
            if usage is not None and not usage["within"] and not req.allow_limit_excess:
                raise CommandLimitError(limit_refusal(req.plan_id, usage))
            toolpath_id = info["toolpath_id"]
        else:
            self._plans.check_toolpath(str(toolpath_id), req.machine_id)  # 404 / 422 before storing
        k_ce = req.k_ce if req.mode.uses_feedback else None
        if req.mode.uses_feedback and k_ce is None:
            k_ce = DEFAULT_K_CE
        job_id = uuid.uuid4().hex
        values: dict[str, Any] = {
            "id": job_id, "machine_id": req.machine_id, "toolpath_id": toolpath_id,
            "plan_id": req.plan_id, "mode": req.mode.value, "k_ce": k_ce, "state": "queued",
            "model_version_id": None, "progress_pct": 0.0, "cycles_planned": 0,
            "cycles_received": 0, "gaps": [], "report": None, "error": None,
            "created_at": _now(), "started_at": None, "finished_at": None,
            "allow_limit_excess": req.allow_limit_excess,
        }  # fmt: skip
        fence: Fence | None = None
        if self._fleet is not None:
            epoch = self._fleet.epoch(req.machine_id)
            if epoch is None:  # owned by another replica: it starts the job (hand-over)
                self._insert_if_idle(values)
                return job_document(values)
            fence = (self._fleet.replica_id, epoch)
            values.update(owner_replica=fence[0], epoch=fence[1])
        if not self._registry.claim(req.machine_id, job_id):
            raise ConflictError(f"machine {req.machine_id} is busy with job {entry.active_job}")
        try:
            if fence is None:
                self._repository.insert(values)
            else:
                self._insert_if_idle(values)
        except Exception:
            self._registry.release(req.machine_id, job_id)
            raise
        return self._launch(job_id, req, values, k_ce, fence)

    def _insert_if_idle(self, values: dict[str, Any]) -> None:
        busy = self._repository.insert_if_idle(values)
        if busy is not None:
            raise ConflictError(f"machine {values['machine_id']} is busy with job {busy}")

    def _launch(
        self,
        job_id: str,
        req: JobRequest,
        values: dict[str, Any],
        k_ce: float | None,
        fence: Fence | None,
    ) -> dict[str, Any]:
        job = LiveJob(job_id, req, values, fence=fence)
        with self._lock:
            self._live[job_id] = job
        t = threading.Thread(
            target=self._run, args=(job, k_ce), daemon=True, name=f"job-{job_id[:8]}"
        )
        self._threads[job_id] = t
        t.start()
        return job.document()

    # -- fleet hand-over
    def adopt(self, job_id: str) -> bool:
        """Start a queued job posted on another replica for a machine this one owns; False if
        it is not this replica's to start (any more), or the machine is busy here."""
        assert self._fleet is not None
        row = self._repository.get(job_id)
        if row is None or row["state"] != "queued" or row["owner_replica"] is not None:
            return False
        machine_id = str(row["machine_id"])
        epoch = self._fleet.epoch(machine_id)
        if epoch is None or not self._registry.claim(machine_id, job_id):
            return False
        try:
            row = self._repository.adopt(job_id, self._fleet.replica_id, epoch)
        except Exception:
            self._registry.release(machine_id, job_id)
            raise
        if row is None:
            self._registry.release(machine_id, job_id)
            return False
        req = JobRequest(
            machine_id=machine_id,
            mode=CompensationMode(row["mode"]),
            toolpath_id=None if row["plan_id"] is not None else row["toolpath_id"],
            plan_id=row["plan_id"],
            k_ce=row["k_ce"],
            allow_limit_excess=bool(row["allow_limit_excess"]),
        )
        values = {name: row[name] for name in ROW_FIELDS}
        self._launch(job_id, req, values, row["k_ce"], (self._fleet.replica_id, epoch))
        log.info("job %s: started for the request made on another replica", job_id)
        return True

    def adopt_queued(self, machine_ids: list[str]) -> int:
        """Start the queued jobs of ``machine_ids`` (owned here); returns how many started."""
        return sum(self.adopt(job_id) for job_id in self._repository.queued_for(machine_ids))

    def honour_cancels(self) -> int:
        """Cancel this replica's live jobs that a request on any replica asked to cancel."""
        assert self._fleet is not None
        done = 0
        for job_id in self._repository.cancel_requested(self._fleet.replica_id):
            with self._lock:
                live = job_id in self._live
            if live:
                try:
                    self.cancel(job_id)
                    done += 1
                except ConflictError:
                    pass  # it ended meanwhile
        return done

    def machine_lost(self, machine_id: str) -> None:
        """This replica lost ``machine_id``: its live job there stops (its writes are fenced
        out, the new owner finalises the row)."""
        with self._lock:
            live = [j for j in self._live.values() if j.req.machine_id == machine_id]
        for job in live:
            log.warning(
                "job %s: machine %s lost to another replica; stopping", job.job_id, machine_id
            )
            job.lost = f"this replica lost machine {machine_id} to another replica"
            job.cancel.set()

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel in any state: queued or planning at once (the machine never moved), streaming
        by a controlled stop (STOP; the job ends cancelled once the axes are at rest). Works
        while the database is down for jobs of this process (their rows follow)."""
        with self._lock:
            job = self._live.get(job_id)
        if job is None:
            info = self.get(job_id)
            if info["state"] in TERMINAL_STATES:
                raise ConflictError(f"job {job_id} is already {info['state']}")
            if self._fleet is not None:
                return self._cancel_elsewhere(job_id)
            # A row no live job owns (its server stopped and recovery has not run): close it.
            return self._finalise_stored(job_id, "cancelled", "cancelled (no live job)")
        with job.lock:
            phase = job.phase
            if phase in ("queued", "planning"):
                job.phase = "final"
        if phase in ("queued", "planning"):
            job.cancel.set()
            self._publish_final(
                job,
                {"state": "cancelled", "error": f"cancelled while {phase}", "finished_at": _now()},
                wait=False,
            )
            self._registry.release(job.req.machine_id, job_id)
            return job.document()
        if phase == "streaming":
            job.cancel.set()
            return job.document()
        doc = job.document()
        if doc["state"] in TERMINAL_STATES:
            raise ConflictError(f"job {job_id} is already {doc['state']}")
        raise ConflictError(
            f"job {job_id} has finished on the machine; its final state is being stored"
        )

    def _cancel_elsewhere(self, job_id: str) -> dict[str, Any]:
        """A fleet job this replica does not run: closed at once if no owner started it yet,
        else flagged for its owner, which stops the run (the answer shows the state before)."""
        final = {"state": "cancelled", "error": "cancelled while queued", "finished_at": _now()}
        if not self._repository.cancel_unstarted(
            job_id, final
        ) and not self._repository.request_cancel(job_id):
            raise ConflictError(f"job {job_id} is already {self.get(job_id)['state']}")
        return self.get(job_id)

    def get(self, job_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._live.get(job_id)
        if job is not None:
            return job.document()
        row = self._repository.get(job_id)
        if row is None:
            raise NotFoundError(f"no job {job_id!r}")
        return stored_job_document(row, self._samples.expired_before())

    def list(self, limit: int = 200) -> list[dict[str, Any]]:
        cut = self._samples.expired_before()
        docs = [stored_job_document(row, cut) for row in self._repository.newest(limit)]
        with self._lock:
            live = dict(self._live)
        return [live[d["id"]].document() if d["id"] in live else d for d in docs]

    def samples(self, job_id: str, from_cycle: int, to_cycle: int | None) -> NDArray[Any]:
        self.get(job_id)
        return self._samples.query(job_id, from_cycle, to_cycle)

    def trace(self, job_id: str, max_points: int) -> JobTrace:
        """The stored samples of a job against its plan, every ``every``-th so that at most
        ``max_points`` (>= 1) are kept; contour errors by :func:`evaluate`, the report's
        evaluation, over all samples (the decimation only selects)."""
        job = self.get(job_id)
        plan_id = job["plan_id"]
        if plan_id is None or self._plans.get(plan_id)["state"] != "done":
            return JobTrace(job, None)
        plan = self._plans.load(plan_id)
        rec = self._samples.query(job_id, 0, plan.cycles)
        n = int(rec.shape[0])
        if n == 0:
            return JobTrace(job, None)
        machine = self._registry.get(job["machine_id"]).machine
        cycles = rec["nCycle"].astype(np.int64)
        pose = plan.pose[cycles]
        actual = np.ascontiguousarray(rec["fAxisAct"])
        _, ce = evaluate(machine, pose[:, :3], pose[:, 3:], actual)
        every = -(-n // max_points)
        pick = np.arange(0, n, every)
        picked = cycles[pick]
        # evaluate keeps its tips to itself: the plotted ones again, for the picked samples only
        tips, _ = machine.kinematics.forward_many(actual[pick])
        points = TracePoints(
            samples=n,
            every=every,
            cycle=picked,
            t_s=np.asarray(picked * plan.dt_s, dtype=np.float64),
            tip_ref_m=pose[pick, :3],
            tip_act_m=tips,
            tip_foot_m=ce.foot_point[pick],
            ttp_contour_m=ce.ttp_error_m[pick],
            tori_contour_rad=ce.tori_error_rad[pick],
            command=plan.u_m[picked],
            precomp=plan.u_r[picked],
            applied=np.asarray(rec["fAxisApplied"][pick], dtype=np.float64),
            actual=actual[pick],
        )
        return JobTrace(job, points)

    def wait(self, job_id: str, timeout_s: float) -> dict[str, Any]:
        """Block until the job is in a terminal state (for the CLI and tests)."""
        t = self._threads.get(job_id)
        if t is not None:
            t.join(timeout=timeout_s)
        return self.get(job_id)

    # -- the job thread: memory only while the controller runs
    def _update(self, job: LiveJob, **values: Any) -> None:
        """New column values: shown at once, stored by the storage thread."""
        shown = {k: v for k, v in values.items() if k in ROW_FIELDS}
        with job.lock:
            if job.phase == "final":
                return  # cancelled meanwhile: the final values must stay the last
            job.values.update(shown)
            self._rows.put(job.job_id, values, fence=job.fence)

    def _publish_final(self, job: LiveJob, final: dict[str, Any], *, wait: bool) -> None:
        """Queue the final values; with ``wait``, show them once stored or after
        ``final_state_wait_s`` (a reader who sees a final state finds its samples stored,
        unless the database is down longer than that)."""
        with job.lock:
            job.final_values = final
            job.published = not wait
        self._rows.put(job.job_id, final, final=True, fence=job.fence)
        self._kick.set()
        if wait and not job.stored.wait(self._final_wait_s):
            log.warning(
                "job %s: final state %s not stored yet (%s); shown from memory, retried until "
                "the database is back",
                job.job_id,
                final["state"],
                self._writer.last_error or self._rows.last_error,
            )
        with job.lock:
            job.published = True

    def _run(self, job: LiveJob, k_ce: float | None) -> None:
        req = job.req
        job_id = job.job_id
        entry = self._registry.get(req.machine_id)
        link: ControllerLink | None = None
        plan: Plan | None = None
        result = StreamResult()
        state, error = "done", None
        try:
            with job.lock:
                if job.phase != "queued":
                    return  # cancelled while queued
                job.phase = "planning"
            self._update(job, state="planning")
            if req.plan_id is not None:
                plan_id = req.plan_id
            else:
                recipe = req.recipe or PlanRecipe.for_mode(req.mode)
                plan_id = self._plans.create(
                    str(req.toolpath_id), req.machine_id, recipe, k_ce=k_ce, background=False
                )
            info = self._plans.get(plan_id)
            if info["state"] != "done":
                raise RunError(f"planning failed: {info['error']}")
            usage = info["result"].get("command_limits")
            if usage is not None and not usage["within"] and not req.allow_limit_excess:
                raise RunError(limit_refusal(plan_id, usage))
            plan = self._plans.load(plan_id)
            with job.lock:
                if job.phase != "planning":
                    return  # cancelled while planning: the machine never moved
                if job.lost is not None:
                    raise RunError(job.lost)  # never start a machine this replica lost
                job.phase = "streaming"
            self._update(
                job,
                plan_id=plan_id,
                model_version_id=info["model_version_id"],
                state="streaming",
                cycles_planned=plan.cycles,
            )
            link = ControllerLink(entry.address, min(self._timeout_ms, STREAM_ADS_TIMEOUT_MS))
            link.open()
            options = StreamOptions(
                k_ce=k_ce or 0.0,
                du_max=req.du_max,
                feedback=req.mode.uses_feedback,
                watchdog_s=self._watchdog_s,
            )
            stream_run(
                link, plan.command_records, plan.cycles, options, _JobSink(self, job),
                result=result,
            )  # fmt: skip
        except RunCancelledError as exc:
            if job.lost is not None:
                state, error = "failed", f"{job.lost}; stopped with a controlled stop"
            elif self._writer.overflowing:
                state, error = "failed", f"history store unavailable: {self._writer.last_error}"
            else:
                state, error = "cancelled", str(exc)
        except Exception as exc:  # every failure ends in the job's record
            log.warning("job %s failed: %s", job_id, exc)
            state, error = "failed", f"{type(exc).__name__}: {exc}"
        finally:
            if link is not None:
                link.close()
        try:
            self._finish(job, plan, state, error, result)
        finally:
            self._registry.release(req.machine_id, job_id)

    def _finish(
        self,
        job: LiveJob,
        plan: Plan | None,
        state: str,
        error: str | None,
        result: StreamResult,
    ) -> None:
        """Final state, counts, gaps and report from the samples received (memory only), then
        stored behind this job's samples."""
        with job.lock:
            if job.phase == "final":
                return  # cancelled before streaming: already final
            job.phase = "finishing"
        expected = plan.cycles if plan is not None else None
        gaps = block_gaps(((int(b["nCycle"][0]), b.shape[0]) for b in job.blocks), expected)
        report = None
        if plan is not None and job.blocks:
            try:
                rec = np.concatenate(job.blocks)
                rec = rec[rec["nCycle"] < plan.cycles]
                report = self._report(
                    rec, plan, job.req.machine_id, job.req.mode, job.req.k_ce, job.req.du_max,
                    overruns=result.overruns, underruns=result.underruns,
                    samples_lost=result.samples_lost,
                    duration_s=result.duration_s if state == "done" else None,
                )  # fmt: skip
            except ContourTwinError as exc:
                error = (error + "; " if error else "") + f"report: {exc}"
        final: dict[str, Any] = {
            "state": state,
            "error": error,
            "cycles_received": job.received,
            "gaps": [list(g) for g in gaps] if job.received or expected else [],
            "report": report,
            "finished_at": _now(),
        }
        if state == "done":
            final["progress_pct"] = 100.0
        with job.lock:
            job.phase = "final"
        self._publish_final(job, final, wait=True)

    def _report(
        self,
        rec: NDArray[Any],
        plan: Plan,
        machine_id: str,
        mode: CompensationMode,
        k_ce: float | None,
        du_max: tuple[float, ...] = DU_MAX_PAPER,
        *,
        overruns: int | None = None,
        underruns: int | None = None,
        samples_lost: int | None = None,
        duration_s: float | None = None,
    ) -> dict[str, Any]:
        """The measured-vs-predicted report of samples ``rec`` (cycles < ``plan.cycles``, in
        order) of a run of ``plan``; the counters are the run's own (None: unknown)."""
        n = rec.shape[0]
        if n == 0:
            raise ContourTwinError("no samples received")
        cycles = rec["nCycle"].astype(np.int64)
        pose = plan.pose[cycles]
        machine = self._registry.get(machine_id).machine
        correction = rec["fFeedback"] if mode.uses_feedback else None
        measured, _ = evaluate(
            machine,
            pose[:, :3],
            pose[:, 3:],
            np.ascontiguousarray(rec["fAxisAct"]),
            correction,
            np.asarray(du_max),
        )
        predicted = plan.predicted_mpcc if mode.uses_mpcc else plan.predicted_none
        applied = limit_usage(
            np.ascontiguousarray(rec["fAxisApplied"]), plan.dt_s, machine.command_limits
        )
        return {
            "measured": measured.to_row(),
            "predicted": None if predicted is None else predicted.to_row(),
            "controller_estimate": {
                "ttp_contour_max_um": round(float(rec["fTtpError"].max()) * UM_PER_M, 4),
                "ttp_contour_mean_um": round(float(rec["fTtpError"].mean()) * UM_PER_M, 4),
                "tori_contour_max_mrad": round(float(rec["fToriError"].max()) * MRAD_PER_RAD, 5),
                "tori_contour_mean_mrad": round(float(rec["fToriError"].mean()) * MRAD_PER_RAD, 5),
                "mean_iterations": round(float(rec["nIterations"].mean()), 4),
            },
            "command_limits": {
                "planned": plan.command_usage.to_dict(),
                "applied": applied.to_dict(),
            },
            "lead_in_cycles": plan.lead_in,
            "lead_out_cycles": plan.lead_out,
            "recipe": plan.recipe.to_dict(),
            "cycles": n,
            "overruns": overruns,
            "underruns": underruns,
            "samples_lost": samples_lost,
            "duration_s": None if duration_s is None else round(duration_s, 3),
            "mode": mode.value,
            "k_ce": k_ce,
        }


SAMPLE_FIELDS: tuple[str, ...] = tuple(SAMPLE_DTYPE.names or ())
COMMAND_FIELDS: tuple[str, ...] = tuple(COMMAND_DTYPE.names or ())
