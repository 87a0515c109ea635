"""Model versions of each machine and the loops that produce them: identification from stored
runs, promotion (the model new plans use), plans with the identified friction, the closed
improve loop (run, identify, re-plan, run again) and feed-optimised plans.

Version 0 is the machine file; every identification stores a new version, numbered per machine
and never overwritten. At most one version per machine is promoted; it is loaded at start-up.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.ads_contract import StatusFlag
from shared.errors import ContourTwinError
from shared.machine import Machine
from twin_server.history import BlockStore
from twin_server.identification.estimation import (
    IdentificationError,
    IdentificationOptions,
    RunData,
    identify,
    model_with_servo,
    servo_from_json,
    servo_to_json,
)
from twin_server.identification.learning import LearningSettings, learn
from twin_server.planning import (
    CompensationMode,
    LearnedOffset,
    PlanRecipe,
    PlanService,
)
from twin_server.planning.builder import align_offset
from twin_server.planning.service import json_clean
from twin_server.repositories.models import ModelRepository, ModelVersionRecord
from twin_server.repositories.plans import PlanRecord, PlanState
from twin_server.services.errors import ConflictError, NotFoundError
from twin_server.services.jobs import TERMINAL_STATES, JobRequest, JobService
from twin_server.services.machines import MachineRegistry
from twin_server.toolpath.model import Toolpath

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

IMPROVE_MAX_RUNS = 20
IMPROVE_SESSIONS_KEPT = 50
IMPROVE_JOB_TIMEOUT_S = 600.0
LEARNING_MODEL_CHANGE = 0.02
"""An axis' learned correction is dropped when identification moves its Jm, Cm or fc by more
than this fraction: it corrects what one model leaves, and another model leaves other errors."""
MACHINE_FILE_VERSION = 0


def _now() -> datetime:
    return datetime.now(UTC)


def _servo_document(servo: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    return {row["axis"]: {k: v for k, v in row.items() if k != "axis"} for row in servo}


@dataclass(frozen=True, slots=True)
class ModelVersion:
    """A model version of a machine as clients see it.

    ``id`` is the stored row's id (None for version 0, the machine file); ``in_use``: the model
    the machine's next plans use; ``servo`` the per-axis servo parameters by axis name;
    ``fit`` the identification's report (None for the machine file).
    """

    machine_id: str
    id: int | None
    version: int
    source: str
    promoted: bool
    in_use: bool
    created_at: datetime | None
    servo: dict[str, dict[str, float]]
    fit: dict[str, Any] | None


# ---------------------------------------------------------------------------- versions
class ModelService:
    """Model versions: list, identify, promote; plans made with a model's friction."""

    def __init__(
        self,
        repository: ModelRepository,
        registry: MachineRegistry,
        plans: PlanService,
        jobs: JobService,
        samples: BlockStore,
    ) -> None:
        self._repository = repository
        self._registry = registry
        self._plans = plans
        self._jobs = jobs
        self._samples = samples
        self._lock = threading.Lock()

    @property
    def jobs(self) -> JobService:
        return self._jobs

    @property
    def plans(self) -> PlanService:
        return self._plans

    @property
    def registry(self) -> MachineRegistry:
        return self._registry

    # -- start-up
    def load_promoted(self) -> None:
        """Make each machine's promoted version (if any) the model its new plans use."""
        for row in self._repository.promoted():
            if row.machine_id not in self._registry.ids():
                continue
            entry = self._registry.get(row.machine_id)
            model = model_with_servo(entry.machine, servo_from_json(row.servo))
            self._registry.set_model(row.machine_id, model, row.id)
            log.info("machine %s: model version %d promoted", row.machine_id, row.version)

    # -- reading
    def _file_version(self, machine_id: str) -> ModelVersion:
        entry = self._registry.get(machine_id)
        return ModelVersion(
            machine_id=machine_id,
            id=None,
            version=MACHINE_FILE_VERSION,
            source="machine_file",
            promoted=entry.model_version_id is None,
            in_use=entry.model_version_id is None,
            created_at=None,
            servo=_servo_document(servo_to_json(entry.machine.servo)),
            fit=None,
        )

    def _version(self, row: ModelVersionRecord) -> ModelVersion:
        entry = self._registry.get(row.machine_id)
        return ModelVersion(
            machine_id=row.machine_id,
            id=row.id,
            version=row.version,
            source=row.source,
            promoted=row.promoted,
            in_use=entry.model_version_id == row.id,
            created_at=row.created_at,
            servo=_servo_document(row.servo),
            fit=row.fit or {},
        )

    def versions(self, machine_id: str) -> list[ModelVersion]:
        """Every version of the machine, version 0 (the machine file) first."""
        self._registry.get(machine_id)
        rows = self._repository.versions(machine_id)
        return [self._file_version(machine_id), *(self._version(r) for r in rows)]

    def _row(self, machine_id: str, version: int) -> ModelVersionRecord:
        row = self._repository.version(machine_id, version)
        if row is None:
            raise NotFoundError(f"machine {machine_id} has no model version {version}")
        return row

    def get(self, machine_id: str, version: int) -> ModelVersion:
        self._registry.get(machine_id)
        if version == MACHINE_FILE_VERSION:
            return self._file_version(machine_id)
        return self._version(self._row(machine_id, version))

    def version_number(self, machine_id: str, row_id: int | None) -> int:
        """The per-machine version number of a ``model_versions`` row id (None: 0)."""
        if row_id is None:
            return MACHINE_FILE_VERSION
        row = self._repository.by_id(row_id)
        if row is None or row.machine_id != machine_id:
            raise NotFoundError(f"no model version row {row_id} for machine {machine_id}")
        return row.version

    # -- identification
    def _runs(self, machine_id: str, job_ids: list[str]) -> list[RunData]:
        runs: list[RunData] = []
        for job_id in job_ids:
            info = self._jobs.get(job_id)
            if info["machine_id"] != machine_id:
                raise IdentificationError(f"job {job_id} ran on machine {info['machine_id']}")
            if info["state"] not in TERMINAL_STATES:
                raise ConflictError(f"job {job_id} is {info['state']}; wait until it ends")
            records = self._samples.query(job_id)
            runs.extend(
                RunData.from_samples(
                    records, source=job_id, torque_offset=self._applied_offset(info, records)
                )
            )
        return runs

    def _applied_offset(self, job: dict[str, Any], records: NDArray[Any]) -> Array | None:
        """The torque feed-forward each sample's cycle applied: the plan's, except in cycles
        the controller generated itself (a stop or hold applies none)."""
        plan_id = job.get("plan_id")
        if plan_id is None or records.shape[0] == 0:
            return None
        plan = self._plans.load(plan_id)
        if not np.any(plan.torque_offset):
            return None
        cycles = np.clip(records["nCycle"].astype(np.int64), 0, plan.cycles - 1)
        offset = plan.torque_offset[cycles].copy()
        generated = (records["nFlags"] & int(StatusFlag.HOLD_GENERATED)) != 0
        offset[generated] = 0.0
        return offset

    def identify(
        self,
        machine_id: str,
        *,
        job_ids: list[str] | None = None,
        time_from: datetime | None = None,
        time_to: datetime | None = None,
        promote: bool = False,
        options: IdentificationOptions | None = None,
    ) -> ModelVersion:
        """Identify the machine's servo parameters from the given jobs (or the finished jobs
        overlapping the time range) and store the result as a new version."""
        entry = self._registry.get(machine_id)
        if job_ids is None:
            job_ids = self._repository.finished_job_ids(
                machine_id, TERMINAL_STATES, time_from, time_to
            )
            if not job_ids:
                raise IdentificationError(
                    f"machine {machine_id}: no finished job in the time range"
                )
        runs = self._runs(machine_id, job_ids)
        previous = entry.current_model
        previous_version = self.version_number(machine_id, entry.model_version_id)
        ident = identify(entry.machine, runs, previous=previous, options=options)
        fit = json_clean(ident.to_dict())
        fit["job_ids"] = list(job_ids)
        fit["previous_version"] = previous_version
        version = self._repository.add(
            machine_id, servo=ident.servo_json(), source="identification", fit=fit
        ).version
        if promote:
            return self.promote(machine_id, version)
        return self.get(machine_id, version)

    def promote(self, machine_id: str, version: int) -> ModelVersion:
        """Make ``version`` the model of the machine's next plans (0: the machine file)."""
        entry = self._registry.get(machine_id)
        with self._lock:
            if version == MACHINE_FILE_VERSION:
                row_id, model = None, entry.machine
            else:
                row = self._row(machine_id, version)
                row_id = row.id
                model = model_with_servo(entry.machine, servo_from_json(row.servo))
            self._repository.promote(machine_id, row_id)
            self._registry.set_model(machine_id, model, row_id)
        return self.get(machine_id, version)

    # -- plans with the model's friction
    def toolpath(self, toolpath_id: str) -> Toolpath:
        """The stored toolpath (404 if there is none)."""
        return self._plans.toolpaths.toolpath(toolpath_id)

    def create_plan(
        self,
        machine_id: str,
        toolpath_id: str,
        *,
        k_ce: float | None = None,
        offset: LearnedOffset | None = None,
        tolerance_m: float | None = None,
        background: bool = False,
    ) -> str:
        """A plan with the machine's current model including its friction (and optionally a
        learned correction or a feed lowered to a TTP tolerance); returns its id. The plan is
        an ordinary one, built by the plan service: ``GET /plans/{id}`` shows it and a job runs
        it by ``plan_id``."""
        recipe = PlanRecipe(
            friction=True,
            learning=offset is not None,
            ttp_tolerance_m=tolerance_m,
        )
        return self._plans.create(
            toolpath_id, machine_id, recipe, k_ce=k_ce, offset=offset, background=background
        )

    def plan(self, plan_id: str) -> PlanRecord:
        return self._plans.record(plan_id)


# ---------------------------------------------------------------------------- improve loop
def model_change(a: Machine, b: Machine) -> Array:
    """Per axis ``(5,)``: the largest relative change of Jm, Cm or fc between two models."""
    out = np.zeros(len(a.servo))
    for q, (pa, pb) in enumerate(zip(a.servo, b.servo, strict=True)):
        for name in ("jm", "cm", "fc"):
            va, vb = getattr(pa, name), getattr(pb, name)
            scale = max(abs(va), abs(vb))
            if scale > 0:
                out[q] = max(out[q], abs(va - vb) / scale)
    return out


@dataclass
class ImproveRequest:
    machine_id: str
    toolpath_id: str
    runs: int = 3
    mode: CompensationMode = CompensationMode.MPCC
    k_ce: float | None = None
    learning: bool = False


RUN_FIGURES = (
    "ttp_contour_max_um",
    "ttp_contour_mean_um",
    "tori_contour_max_mrad",
    "tori_contour_mean_mrad",
)


class ImproveService:
    """``improve``: run a path, identify from the runs so far, promote, re-plan with the new
    model (and, with ``learning``, the filtered measured error of the last run), run again.

    Sessions live in memory (the jobs, plans and versions they create are stored as usual).
    """

    def __init__(self, models: ModelService) -> None:
        self._models = models
        self._sessions: OrderedDict[str, dict[str, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def start(self, req: ImproveRequest) -> dict[str, Any]:
        if not 1 <= req.runs <= IMPROVE_MAX_RUNS:
            raise ContourTwinError(f"runs: expected 1..{IMPROVE_MAX_RUNS}, got {req.runs}")
        if not req.mode.uses_mpcc:
            raise ContourTwinError("improve needs a compensating mode (mpcc or mpcc+feedback)")
        self._models.registry.get(req.machine_id)
        self._models.toolpath(req.toolpath_id)  # 404 before the session starts
        session_id = uuid.uuid4().hex
        doc: dict[str, Any] = {
            "id": session_id,
            "machine_id": req.machine_id,
            "toolpath_id": req.toolpath_id,
            "runs_requested": req.runs,
            "mode": req.mode.value,
            "k_ce": req.k_ce,
            "learning": req.learning,
            "state": "running",
            "runs": [],
            "versions": [],
            "error": None,
            "created_at": _now().isoformat(),
            "finished_at": None,
        }
        with self._lock:
            self._sessions[session_id] = doc
            while len(self._sessions) > IMPROVE_SESSIONS_KEPT:
                self._sessions.popitem(last=False)
        threading.Thread(
            target=self._run, args=(session_id, req), daemon=True, name=f"improve-{session_id[:8]}"
        ).start()
        return self.get(req.machine_id, session_id)

    def get(self, machine_id: str, session_id: str) -> dict[str, Any]:
        with self._lock:
            doc = self._sessions.get(session_id)
            if doc is None or doc["machine_id"] != machine_id:
                raise NotFoundError(f"no improve session {session_id!r} on machine {machine_id}")
            return json_clean(
                {**doc, "runs": [dict(r) for r in doc["runs"]], "versions": list(doc["versions"])}
            )

    def _update(self, session_id: str, **values: Any) -> None:
        with self._lock:
            self._sessions[session_id].update(values)

    def _append(self, session_id: str, key: str, item: Any) -> None:
        with self._lock:
            self._sessions[session_id][key].append(item)

    def _run(self, session_id: str, req: ImproveRequest) -> None:
        models = self._models
        jobs = models.jobs
        job_ids: list[str] = []
        offset: LearnedOffset | None = None
        try:
            for run in range(1, req.runs + 1):
                entry = models.registry.get(req.machine_id)
                version = models.version_number(req.machine_id, entry.model_version_id)
                run_model = entry.current_model
                plan_id = models.create_plan(
                    req.machine_id, req.toolpath_id, k_ce=req.k_ce, offset=offset
                )
                planned = models.plan(plan_id)
                if planned.state is not PlanState.DONE:
                    raise ContourTwinError(f"run {run}: planning failed: {planned.error}")
                job = jobs.create(
                    JobRequest(
                        machine_id=req.machine_id, mode=req.mode, plan_id=plan_id, k_ce=req.k_ce
                    )
                )
                job = self._wait(jobs, job["id"])
                if job["state"] != "done" or job["report"] is None:
                    raise ContourTwinError(
                        f"run {run}: job {job['id']} {job['state']}: {job['error']}"
                    )
                job_ids.append(job["id"])
                report = job["report"]
                measured = report["measured"]
                row = {
                    "run": run,
                    "job_id": job["id"],
                    "plan_id": plan_id,
                    "model_version": version,
                    "learning": offset is not None,
                    **{k: measured[k] for k in RUN_FIGURES},
                    "predicted_ttp_contour_max_um": report["predicted"]["ttp_contour_max_um"],
                    "duration_s": report["duration_s"],
                }
                self._append(session_id, "runs", row)
                if run == req.runs:
                    break
                learned: Array | None = None
                if req.learning:
                    plan = models.plans.load(plan_id)
                    rec = jobs.samples(job["id"], 0, plan.cycles)
                    if rec.shape[0] != plan.cycles:
                        raise ContourTwinError(f"run {run}: samples missing, cannot learn")
                    previous = None
                    if offset is not None:
                        previous = align_offset(offset, plan.lead_in, plan.cycles)
                    learned = learn(
                        previous,
                        plan.u_m,
                        np.ascontiguousarray(rec["fAxisAct"]),
                        plan.dt_s,
                        LearningSettings(),
                    )
                    learned_lead_in = plan.lead_in
                new = models.identify(req.machine_id, job_ids=list(job_ids), promote=True)
                if learned is not None:
                    # Per axis: a correction learned with one model does not fit another.
                    now = models.registry.get(req.machine_id).current_model
                    changed = model_change(run_model, now) > LEARNING_MODEL_CHANGE
                    learned[:, changed] = 0.0
                    offset = None if changed.all() else LearnedOffset(learned, learned_lead_in)
                self._append(
                    session_id,
                    "versions",
                    {
                        "after_run": run,
                        "version": new.version,
                        "status": {a: v["status"] for a, v in (new.fit or {})["axes"].items()},
                    },
                )
            self._update(session_id, state="done", finished_at=_now().isoformat())
        except Exception as exc:  # the session reports every failure
            log.warning("improve session %s failed: %s", session_id, exc)
            self._update(
                session_id,
                state="failed",
                error=f"{type(exc).__name__}: {exc}",
                finished_at=_now().isoformat(),
            )

    @staticmethod
    def _wait(jobs: JobService, job_id: str) -> dict[str, Any]:
        deadline = time.monotonic() + IMPROVE_JOB_TIMEOUT_S
        while True:
            info = jobs.wait(job_id, timeout_s=1.0)
            if info["state"] in TERMINAL_STATES or time.monotonic() > deadline:
                return info
