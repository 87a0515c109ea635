"""Plans and jobs: planning in the background, streaming a plan through a controller, the
persisted state machine, machining history and the final report.

Job states: queued -> planning -> streaming -> running -> done | failed | cancelled. A job that
was not finished when the server stopped is marked failed at the next start; every sample it had
received is kept.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session

from shared.ads_contract import COMMAND_DTYPE, SAMPLE_CAPACITY, SAMPLE_DTYPE
from shared.command_limits import CommandLimitError, LimitUsage, limit_usage
from shared.errors import ContourTwinError
from shared.units import MRAD_PER_RAD, UM_PER_M
from twin_server.cases import DU_MAX_PAPER
from twin_server.controller.link import ControllerLink
from twin_server.db.models import JobRow
from twin_server.history import BlockStore, HistoryWriter
from twin_server.jobs.runner import RunCancelledError, RunError, StreamOptions, stream_run
from twin_server.planning import CompensationMode, Plan, PlanRecipe, PlanService
from twin_server.services.errors import ConflictError, NotFoundError
from twin_server.services.machines import MachineRegistry
from twin_server.simulation import evaluate

log = logging.getLogger(__name__)

TERMINAL_STATES = ("done", "failed", "cancelled")
PROGRESS_WRITE_S = 0.5
FINAL_FLUSH_TIMEOUT_S = 30.0
DEFAULT_K_CE = 0.25
STREAM_ADS_TIMEOUT_MS = 200
"""ADS timeout of the streaming link: local round trips take < 1 ms, and a dead controller must
fail its job within a second (the runner gives up after StreamOptions.link_timeout_s)."""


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


def limit_refusal(plan_id: str, usage: dict[str, Any]) -> str:
    """The error text of a job refused because its plan exceeds the command limits."""
    worst = ", ".join(LimitUsage.from_dict(usage).exceeded())
    return (
        f"plan {plan_id} exceeds the command limits ({worst}; {usage['cycles_over']} cycles): "
        "the drives would not follow it; plan with the constrained compensation or set "
        "allow_limit_excess to run it anyway"
    )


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
    ) -> None:
        self._engine = engine
        self._registry = registry
        self._plans = plans
        self._samples = samples
        self._writer = writer
        self._watchdog_s = watchdog_s
        self._timeout_ms = ads_timeout_ms
        self._cancel: dict[str, threading.Event] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._flush_s = flush_s
        self._flusher_stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, daemon=True, name="history-flush")

    # -- lifecycle
    def start(self) -> None:
        self.recover()
        self._flusher.start()

    def stop(self) -> None:
        for ev in self._cancel.values():
            ev.set()
        for t in list(self._threads.values()):
            t.join(timeout=10)
        self._flusher_stop.set()
        if self._flusher.is_alive():
            self._flusher.join(timeout=5)
        self._writer.flush()

    def _flush_loop(self) -> None:
        while not self._flusher_stop.wait(self._flush_s):
            self._writer.flush()

    def recover(self) -> None:
        """Jobs left unfinished by a previous server process: failed, with what they received.

        Samples the old process had read but not yet stored are fetched again from the
        controller's sample ring when it still holds them (8 s), so nothing received is lost.
        """
        with Session(self._engine) as s:
            pending = s.scalars(select(JobRow).where(JobRow.state.not_in(TERMINAL_STATES))).all()
            todo = [(r.id, r.machine_id, r.sample_base_index) for r in pending]
        for job_id, machine_id, base in todo:
            if base is not None:
                try:
                    self._refetch_tail(job_id, machine_id, int(base))
                except ContourTwinError as exc:
                    log.warning("job %s: could not fetch unstored samples: %s", job_id, exc)
        with Session(self._engine) as s, s.begin():
            rows = s.scalars(select(JobRow).where(JobRow.state.not_in(TERMINAL_STATES))).all()
            for row in rows:
                received = self._samples.count(row.id)
                row.cycles_received = received
                row.gaps = [list(g) for g in self._samples.gaps(row.id, row.cycles_planned or None)]
                row.state = "failed"
                row.error = (
                    "the twin server stopped during the job; samples received until then are kept"
                )
                row.finished_at = _now()

    def _refetch_tail(self, job_id: str, machine_id: str, base: int) -> None:
        """Store the samples of ``job_id`` still in the controller's ring after the last stored."""
        entry = self._registry.get(machine_id)
        stored = self._samples.count(job_id)
        with ControllerLink(entry.address, self._timeout_ms) as link:
            write_index = link.read_u64("GVL_Twin.nSampleWriteIndex")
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
            self._plans.toolpaths.toolpath(str(toolpath_id))  # 404 before anything is stored
        k_ce = req.k_ce if req.mode.uses_feedback else None
        if req.mode.uses_feedback and k_ce is None:
            k_ce = DEFAULT_K_CE
        job_id = uuid.uuid4().hex
        if not self._registry.claim(req.machine_id, job_id):
            raise ConflictError(f"machine {req.machine_id} is busy with job {entry.active_job}")
        try:
            with Session(self._engine) as s, s.begin():
                s.add(
                    JobRow(
                        id=job_id, machine_id=req.machine_id, toolpath_id=toolpath_id,
                        plan_id=req.plan_id, mode=req.mode.value, k_ce=k_ce, state="queued",
                        gaps=[],
                    )
                )  # fmt: skip
        except Exception:
            self._registry.release(req.machine_id, job_id)
            raise
        cancel = threading.Event()
        self._cancel[job_id] = cancel
        t = threading.Thread(
            target=self._run,
            args=(job_id, req, k_ce, cancel),
            daemon=True,
            name=f"job-{job_id[:8]}",
        )
        self._threads[job_id] = t
        t.start()
        return self.get(job_id)

    def cancel(self, job_id: str) -> dict[str, Any]:
        info = self.get(job_id)
        if info["state"] in TERMINAL_STATES:
            raise ConflictError(f"job {job_id} is already {info['state']}")
        ev = self._cancel.get(job_id)
        if ev is not None:
            ev.set()
        return self.get(job_id)

    def get(self, job_id: str) -> dict[str, Any]:
        with Session(self._engine) as s:
            row = s.get(JobRow, job_id)
            if row is None:
                raise NotFoundError(f"no job {job_id!r}")
            return self._doc(row)

    def list(self, limit: int = 200) -> list[dict[str, Any]]:
        with Session(self._engine) as s:
            rows = s.scalars(select(JobRow).order_by(JobRow.created_at.desc()).limit(limit)).all()
            return [self._doc(r) for r in rows]

    @staticmethod
    def _doc(row: JobRow) -> dict[str, Any]:
        return {
            "id": row.id,
            "machine_id": row.machine_id,
            "toolpath_id": row.toolpath_id,
            "plan_id": row.plan_id,
            "mode": row.mode,
            "k_ce": row.k_ce,
            "model_version_id": row.model_version_id,
            "state": row.state,
            "progress_pct": row.progress_pct,
            "cycles_planned": row.cycles_planned,
            "cycles_received": row.cycles_received,
            "gaps": row.gaps,
            "report": row.report,
            "error": row.error,
            "created_at": _iso(row.created_at),
            "started_at": _iso(row.started_at),
            "finished_at": _iso(row.finished_at),
        }

    def samples(self, job_id: str, from_cycle: int, to_cycle: int | None) -> NDArray[Any]:
        self.get(job_id)
        return self._samples.query(job_id, from_cycle, to_cycle)

    def wait(self, job_id: str, timeout_s: float) -> dict[str, Any]:
        """Block until the job is in a terminal state (for the CLI and tests)."""
        t = self._threads.get(job_id)
        if t is not None:
            t.join(timeout=timeout_s)
        return self.get(job_id)

    # -- the job thread
    def _set(self, job_id: str, **values: Any) -> None:
        with Session(self._engine) as s, s.begin():
            s.execute(update(JobRow).where(JobRow.id == job_id).values(**values))

    def _set_best_effort(self, job_id: str, **values: Any) -> None:
        """Progress updates: a database outage must not stop the machine (samples are queued
        meanwhile and the final state is written with retries)."""
        try:
            self._set(job_id, **values)
        except Exception as exc:  # the database may be down: skip this update
            log.info("job %s: progress not written (%s)", job_id, type(exc).__name__)

    def _set_retrying(self, job_id: str, timeout_s: float, **values: Any) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self._set(job_id, **values)
                return
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)

    def _run(
        self, job_id: str, req: JobRequest, k_ce: float | None, cancel: threading.Event
    ) -> None:
        entry = self._registry.get(req.machine_id)
        link: ControllerLink | None = None
        plan: Plan | None = None
        received = [0]
        try:
            self._set(job_id, state="planning")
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
            version = info["model_version_id"]
            self._set(
                job_id,
                plan_id=plan_id,
                model_version_id=version,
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
            last = [0.0]

            def on_samples(first: int, block: NDArray[Any]) -> None:
                self._writer.add(job_id, first, block)
                received[0] += block.shape[0]

            def on_progress(done: int, total: int) -> None:
                if time.monotonic() - last[0] > PROGRESS_WRITE_S:
                    last[0] = time.monotonic()
                    self._set_best_effort(
                        job_id, progress_pct=round(100.0 * done / total, 2), cycles_received=done
                    )

            def should_cancel() -> bool:
                return cancel.is_set() or self._writer.overflowing

            def on_running() -> None:
                self._set_best_effort(job_id, state="running", started_at=_now())

            def on_sample_base(base: int) -> None:
                self._set_retrying(job_id, 5.0, sample_base_index=base)

            result = stream_run(
                link, plan.command_records, plan.cycles, options, on_samples,
                should_cancel=should_cancel, on_progress=on_progress,
                on_running=on_running, on_sample_base=on_sample_base,
            )  # fmt: skip
            self._finish(job_id, plan, req, "done", None, result.overruns, result.duration_s)
        except RunCancelledError as exc:
            state, err = (
                ("failed", f"history store unavailable: {self._writer.last_error}")
                if self._writer.overflowing
                else ("cancelled", str(exc))
            )
            self._finish(job_id, plan, req, state, err, None, None)
        except Exception as exc:  # every failure ends in the job's record
            log.warning("job %s failed: %s", job_id, exc)
            self._finish(job_id, plan, req, "failed", f"{type(exc).__name__}: {exc}", None, None)
        finally:
            if link is not None:
                link.close()
            self._registry.release(req.machine_id, job_id)
            self._cancel.pop(job_id, None)

    def _finish(
        self,
        job_id: str,
        plan: Plan | None,
        req: JobRequest,
        state: str,
        error: str | None,
        overruns: int | None,
        duration_s: float | None,
    ) -> None:
        deadline = time.monotonic() + FINAL_FLUSH_TIMEOUT_S
        while self._writer.pending_cycles and time.monotonic() < deadline:
            if not self._writer.flush():
                time.sleep(0.2)
        if self._writer.pending_cycles and state == "done":
            state, error = "failed", f"samples could not be stored: {self._writer.last_error}"
        received = self._samples.count(job_id)
        expected = plan.cycles if plan is not None else None
        gaps = (
            [list(g) for g in self._samples.gaps(job_id, expected)] if received or expected else []
        )
        report = None
        if plan is not None and received:
            try:
                report = self._report(job_id, plan, req, overruns, duration_s)
            except ContourTwinError as exc:
                error = (error + "; " if error else "") + f"report: {exc}"
        final: dict[str, Any] = {
            "state": state,
            "error": error,
            "cycles_received": received,
            "gaps": gaps,
            "report": report,
            "finished_at": _now(),
        }
        if state == "done":
            final["progress_pct"] = 100.0
        self._set_retrying(job_id, FINAL_FLUSH_TIMEOUT_S, **final)

    def _report(
        self,
        job_id: str,
        plan: Plan,
        req: JobRequest,
        overruns: int | None,
        duration_s: float | None,
    ) -> dict[str, Any]:
        rec = self._samples.query(job_id, 0, plan.cycles)
        n = rec.shape[0]
        if n == 0:
            raise ContourTwinError("no samples stored")
        cycles = rec["nCycle"].astype(np.int64)
        pose = plan.pose[cycles]
        machine = self._registry.get(req.machine_id).machine
        correction = rec["fFeedback"] if req.mode.uses_feedback else None
        measured, _ = evaluate(
            machine,
            pose[:, :3],
            pose[:, 3:],
            np.ascontiguousarray(rec["fAxisAct"]),
            correction,
            np.asarray(req.du_max),
        )
        predicted = plan.predicted_mpcc if req.mode.uses_mpcc else plan.predicted_none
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
            "duration_s": None if duration_s is None else round(duration_s, 3),
            "mode": req.mode.value,
            "k_ce": req.k_ce,
        }


SAMPLE_FIELDS: tuple[str, ...] = tuple(SAMPLE_DTYPE.names or ())
COMMAND_FIELDS: tuple[str, ...] = tuple(COMMAND_DTYPE.names or ())
