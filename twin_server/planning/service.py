"""The plan service: the only writer of plans and their command blocks (through the plan
repository), and the one (cached) loader of stored toolpaths.

Every plan, whoever asks for it (``POST /toolpaths/{id}/plans``, a job by toolpath, improve,
optimize-feed, learning), is inserted here with its recipe and submitted to the work
dispatcher (:mod:`twin_server.work`) as a :attr:`~twin_server.work.WorkKind.PLAN` item, or built
inline; :meth:`PlanService.run_plan` rebuilds every input from the stored rows, so any process
with the same database can build it. Results are stored as command blocks plus a JSON result;
recently used plans are kept in memory.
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

from shared.command_limits import LimitUsage
from shared.errors import ContourTwinError
from shared.machine import Machine
from twin_server.identification.estimation import model_with_servo, servo_from_json
from twin_server.planning.builder import TORQUE_FIELD, LearnedOffset, Plan, build_plan
from twin_server.planning.recipe import PlanRecipe
from twin_server.repositories.models import ModelRepository
from twin_server.repositories.plans import PlanRecord, PlanRepository, PlanState
from twin_server.repositories.toolpaths import ToolpathRepository
from twin_server.services.errors import ConflictError, FieldError, NotFoundError
from twin_server.services.interpolation import check_cycles
from twin_server.services.machines import MachineRegistry
from twin_server.simulation import RunMetrics
from twin_server.toolpath.model import Toolpath
from twin_server.toolpath.schema import ToolpathDocument, toolpath_from_document
from twin_server.work import ThreadDispatcher, WorkDispatcher, WorkKind

log = logging.getLogger(__name__)

PLAN_BLOCK_CYCLES = 4096
PLAN_CACHE_SIZE = 8
TOOLPATH_CACHE_SIZE = 16
MODEL_CACHE_SIZE = 16
"""Models of stored versions kept built (a version never changes; a plan names its own)."""
PROGRESS_WRITE_S = 0.5


def _now() -> datetime:
    return datetime.now(UTC)


def json_clean(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_clean(v) for v in value]
    if isinstance(value, np.floating):
        return json_clean(float(value))
    if isinstance(value, np.integer):
        return int(value)
    return value


class ToolpathLoader:
    """Stored toolpaths as domain objects, validated and rebuilt once, then cached (a stored
    toolpath never changes)."""

    def __init__(self, repository: ToolpathRepository, cache_size: int = TOOLPATH_CACHE_SIZE):
        self._repository = repository
        self._cache: OrderedDict[str, Toolpath] = OrderedDict()
        self._size = cache_size
        self._lock = threading.Lock()

    def toolpath(self, toolpath_id: str) -> Toolpath:
        """The toolpath ``toolpath_id`` (:class:`NotFoundError` if none is stored)."""
        with self._lock:
            if toolpath_id in self._cache:
                self._cache.move_to_end(toolpath_id)
                return self._cache[toolpath_id]
        record = self._repository.get(toolpath_id)
        if record is None:
            raise NotFoundError(f"no toolpath {toolpath_id!r}")
        toolpath = toolpath_from_document(ToolpathDocument.model_validate(record["toolpath"]))
        with self._lock:
            self._cache[toolpath_id] = toolpath
            while len(self._cache) > self._size:
                self._cache.popitem(last=False)
        return toolpath


def plan_result(plan: Plan, k_ce: float | None) -> dict[str, Any]:
    """The plan's JSON result: recipe, lead-in/out, predicted figures with and without
    compensation, command-limit usage, critical gains, warnings, the interpolation summary."""
    return json_clean(
        {
            "cycles": plan.cycles,
            "duration_s": round(plan.cycles * plan.dt_s, 4),
            "mpcc": plan.mpcc,
            "recipe": plan.recipe.to_dict(),
            "lead_in_cycles": plan.lead_in,
            "lead_out_cycles": plan.lead_out,
            "predicted": {
                "none": plan.predicted_none.to_row(),
                "mpcc": None if plan.predicted_mpcc is None else plan.predicted_mpcc.to_row(),
            },
            "predicted_si": {
                "none": plan.predicted_none.as_dict(),
                "mpcc": None if plan.predicted_mpcc is None else plan.predicted_mpcc.as_dict(),
            },
            "command_limits": plan.command_usage.to_dict(),
            "critical_k_ce": {
                a: round(k, 6) for a, k in zip("XYZAC", plan.critical_k_ce, strict=True)
            },
            "warnings": plan.warnings(k_ce),
            "interpolation": plan.summary,
            "twin": plan.extra,
        }
    )


@dataclass(frozen=True, slots=True)
class CommandRange:
    """Every ``every``-th command record of cycles ``start .. stop`` of a plan of ``cycles``
    cycles (``records``: ``COMMAND_DTYPE``, SI units)."""

    plan_id: str
    start: int
    stop: int
    every: int
    cycles: int
    records: NDArray[Any]


class PlanService:
    """Plans of toolpaths on the configured machines, built from recipes.

    Plans live in the ``plans`` table (recipe, state, progress, result) and their command
    records in ``plan_blocks``, both behind :class:`PlanRepository`; this class is the only one
    that writes either. Builds run on ``dispatcher`` (default: a thread per plan in this
    process), registered for :attr:`WorkKind.PLAN`.
    """

    def __init__(
        self,
        repository: PlanRepository,
        models: ModelRepository,
        registry: MachineRegistry,
        toolpaths: ToolpathLoader,
        *,
        dispatcher: WorkDispatcher | None = None,
        max_cycles: int | None = None,
    ) -> None:
        self._repository = repository
        self._models = models
        self._registry = registry
        self._toolpaths = toolpaths
        self._dispatcher: WorkDispatcher = (
            dispatcher if dispatcher is not None else ThreadDispatcher()
        )
        self._max_cycles = max_cycles
        self._cache: OrderedDict[str, Plan] = OrderedDict()
        self._servo_models: OrderedDict[int, Machine] = OrderedDict()
        self._lock = threading.Lock()
        self._dispatcher.register(WorkKind.PLAN, self.run_plan)

    @property
    def toolpaths(self) -> ToolpathLoader:
        return self._toolpaths

    def check_toolpath(self, toolpath_id: str, machine_id: str) -> Toolpath:
        """The toolpath ``toolpath_id`` if the machine can plan it: :class:`NotFoundError` for an
        unknown toolpath or machine, :class:`LimitExceededError` when it needs more than
        ``max_cycles`` cycles (checked before anything is interpolated)."""
        toolpath = self._toolpaths.toolpath(toolpath_id)
        model = self._registry.get(machine_id).current_model
        if self._max_cycles is not None:
            check_cycles(toolpath, model, self._max_cycles)
        return toolpath

    def create(
        self,
        toolpath_id: str,
        machine_id: str,
        recipe: PlanRecipe,
        *,
        k_ce: float | None = None,
        offset: LearnedOffset | None = None,
        background: bool = True,
    ) -> str:
        """Insert a queued plan of ``recipe`` with the machine's current model and build it;
        returns its id.

        With ``background`` the plan is submitted to the work dispatcher, which builds it by
        :meth:`run_plan` from the stored row alone (in a thread of this process, or in any
        worker of a fleet); without, it is built in the caller's thread before this returns.
        A plan with a learned ``offset`` (improve sessions) is always built in the caller's
        thread: the offset is a per-cycle array that is not stored, so no other worker could
        build it.

        Raises :class:`NotFoundError` (toolpath, machine) and :class:`LimitExceededError` (the
        toolpath needs more than ``max_cycles`` cycles) before anything is stored.
        """
        self.check_toolpath(toolpath_id, machine_id)  # before anything is stored
        entry = self._registry.get(machine_id)
        plan_id = uuid.uuid4().hex
        options: dict[str, Any] = {
            "mpcc": recipe.compensates,
            "k_ce": k_ce,
            "recipe": recipe.to_dict(),
            "friction": recipe.friction,
            "learning": offset is not None,
        }
        if recipe.ttp_tolerance_m is not None:
            options["ttp_tolerance_um"] = recipe.to_dict()["ttp_tolerance_um"]
        self._repository.add(
            plan_id,
            toolpath_id=toolpath_id,
            machine_id=machine_id,
            model_version_id=entry.model_version_id,
            options=options,
        )
        if offset is not None or not background:
            self._run(plan_id, offset)
        else:
            self._dispatcher.submit(WorkKind.PLAN, plan_id)
        return plan_id

    def run_plan(self, plan_id: str) -> None:
        """Build the stored plan ``plan_id`` (the :attr:`WorkKind.PLAN` runner): toolpath,
        machine, model version, recipe and ``k_ce`` come from its row; progress, result and
        failure go back into it. A plan that is done or failed already is left alone."""
        self._run(plan_id, None)

    def _model(self, machine_id: str, version_id: int | None) -> Machine:
        """The model of a stored plan: the machine file's, or the stored version's servo on it
        (cached: a version never changes)."""
        machine = self._registry.get(machine_id).machine
        if version_id is None:
            return machine
        with self._lock:
            cached = self._servo_models.get(version_id)
            if cached is not None:
                self._servo_models.move_to_end(version_id)
                return cached
        version = self._models.by_id(version_id)
        if version is None or version.machine_id != machine_id:
            raise NotFoundError(f"no model version row {version_id} for machine {machine_id}")
        model = model_with_servo(machine, servo_from_json(version.servo))
        with self._lock:
            self._servo_models[version_id] = model
            while len(self._servo_models) > MODEL_CACHE_SIZE:
                self._servo_models.popitem(last=False)
        return model

    def _run(self, plan_id: str, offset: LearnedOffset | None) -> None:
        last = [0.0]

        def progress(pct: float, done: int) -> None:
            if time.monotonic() - last[0] > PROGRESS_WRITE_S or pct >= 100.0:
                last[0] = time.monotonic()
                self._repository.progress(plan_id, round(pct, 1), done)

        try:
            if not self._repository.claim(plan_id):
                return
            stored = self._record(plan_id)
            recipe = PlanRecipe.from_dict(stored.options["recipe"])
            if recipe.learning and offset is None:
                raise ContourTwinError(
                    "a plan with a learned correction is built by its caller (the offset is not "
                    "stored)"
                )
            toolpath = self._toolpaths.toolpath(stored.toolpath_id)
            model = self._model(stored.machine_id, stored.model_version_id)
            plan = build_plan(
                toolpath,
                model,
                recipe,
                offset=offset,
                max_cycles=self._max_cycles,
                progress=progress,
            )
            blocks = [
                (start, plan.command_records(start, min(start + PLAN_BLOCK_CYCLES, plan.cycles)))
                for start in range(0, plan.cycles, PLAN_BLOCK_CYCLES)
            ]
            self._repository.finish(
                plan_id,
                blocks,
                cycles=plan.cycles,
                result=plan_result(plan, stored.options.get("k_ce")),
                finished_at=_now(),
            )
            self._remember(plan_id, plan)
        except Exception as exc:  # a plan build reports every failure in the plan itself
            log.warning("plan %s failed: %s", plan_id, exc)
            self._repository.fail(plan_id, f"{type(exc).__name__}: {exc}", finished_at=_now())

    def _remember(self, plan_id: str, plan: Plan) -> None:
        with self._lock:
            self._cache[plan_id] = plan
            self._cache.move_to_end(plan_id)
            while len(self._cache) > PLAN_CACHE_SIZE:
                self._cache.popitem(last=False)

    def _record(self, plan_id: str) -> PlanRecord:
        record = self._repository.get(plan_id)
        if record is None:
            raise NotFoundError(f"no plan {plan_id!r}")
        return record

    def record(self, plan_id: str) -> PlanRecord:
        """The stored plan ``plan_id``: inputs, state, progress, result (:class:`NotFoundError`
        if there is none)."""
        return self._record(plan_id)

    def get(self, plan_id: str) -> dict[str, Any]:
        """:meth:`record` as a JSON-able document (:meth:`PlanRecord.document`)."""
        return self._record(plan_id).document()

    def load(self, plan_id: str) -> Plan:
        """A finished plan (from the cache, else rebuilt from its stored records and result)."""
        with self._lock:
            if plan_id in self._cache:
                self._cache.move_to_end(plan_id)
                return self._cache[plan_id]
        info = self._record(plan_id)
        if info.state is not PlanState.DONE or info.result is None:
            raise ConflictError(f"plan {plan_id} is {info.state.value}, not done")
        rec = self._repository.commands(plan_id)
        result = info.result
        if rec.shape[0] != result["cycles"]:
            raise ContourTwinError(
                f"plan {plan_id}: {rec.shape[0]} stored cycles, expected {result['cycles']}"
            )
        machine = self._registry.get(info.machine_id).machine
        pred = result["predicted_si"]
        u_m = np.ascontiguousarray(rec["fAxisCmd"])
        names = rec.dtype.names or ()
        torque = (
            np.ascontiguousarray(rec[TORQUE_FIELD]) if TORQUE_FIELD in names else np.zeros_like(u_m)
        )
        plan = Plan(
            dt_s=machine.cycle_time_s,
            recipe=PlanRecipe.from_dict(result["recipe"]),
            u_m=u_m,
            u_r=np.ascontiguousarray(rec["fAxisPrecomp"]),
            torque_offset=torque,
            pose=np.hstack([rec["fTipRef"], rec["fOriRef"]]),
            lead_in=int(result["lead_in_cycles"]),
            lead_out=int(result["lead_out_cycles"]),
            predicted_none=RunMetrics(**pred["none"]),
            predicted_mpcc=None if pred["mpcc"] is None else RunMetrics(**pred["mpcc"]),
            critical_k_ce=tuple(result["critical_k_ce"].values()),
            command_usage=LimitUsage.from_dict(result["command_limits"]),
            summary=result["interpolation"],
            extra=result.get("twin") or {},
        )
        self._remember(plan_id, plan)
        return plan

    def commands(
        self,
        plan_id: str,
        from_cycle: int,
        to_cycle: int | None,
        *,
        every: int,
        max_records: int,
    ) -> CommandRange:
        """Every ``every``-th command record of cycles ``from_cycle .. to_cycle`` (exclusive;
        None: to the end), clipped to the plan. :class:`ConflictError` until the plan is done;
        :class:`FieldError` (``query.every``) beyond ``max_records`` records."""
        plan = self.load(plan_id)
        stop = plan.cycles if to_cycle is None else min(to_cycle, plan.cycles)
        start = min(from_cycle, stop)
        if (stop - start) // every > max_records:
            raise FieldError(
                f"query.every: a range of {(stop - start) // every} records exceeds "
                f"{max_records} (setting TWIN_MAX_SAMPLE_QUERY_CYCLES; raise `every`)",
                where="query.every",
            )
        records = plan.command_records(start, stop)[::every]
        return CommandRange(plan_id, start, stop, every, plan.cycles, records)
