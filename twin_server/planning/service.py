"""The plan service: the only writer of plans and their command blocks, and the one (cached)
loader of stored toolpaths.

Every plan, whoever asks for it (``POST /toolpaths/{id}/plans``, a job by toolpath, improve,
optimize-feed, learning), is inserted here with its recipe, built by
:func:`~twin_server.planning.builder.build_plan` in the background or inline, and stored as
command blocks plus a JSON result; recently used plans are kept in memory.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import OrderedDict
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import Engine, update
from sqlalchemy.orm import Session

from shared.command_limits import LimitUsage
from shared.errors import ContourTwinError
from shared.machine import Machine
from twin_server.db.models import PlanRow
from twin_server.history import BlockStore
from twin_server.planning.builder import TORQUE_FIELD, LearnedOffset, Plan, build_plan
from twin_server.planning.recipe import PlanRecipe
from twin_server.repositories.toolpaths import ToolpathRepository
from twin_server.services.errors import ConflictError, NotFoundError
from twin_server.services.interpolation import check_cycles
from twin_server.services.machines import MachineRegistry
from twin_server.simulation import RunMetrics
from twin_server.toolpath.model import Toolpath
from twin_server.toolpath.schema import ToolpathDocument, toolpath_from_document

log = logging.getLogger(__name__)

PLAN_BLOCK_CYCLES = 4096
PLAN_CACHE_SIZE = 8
TOOLPATH_CACHE_SIZE = 16
PROGRESS_WRITE_S = 0.5


def _now() -> datetime:
    return datetime.now(UTC)


def _iso(dt: datetime | None) -> str | None:
    return None if dt is None else dt.astimezone(UTC).isoformat()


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


class PlanService:
    """Plans of toolpaths on the configured machines, built from recipes.

    Plans live in the ``plans`` table (recipe, state, progress, result) and their command
    records in ``plan_blocks``; this class is the only one that writes either.
    """

    def __init__(
        self,
        engine: Engine,
        registry: MachineRegistry,
        toolpaths: ToolpathLoader,
        store: BlockStore,
        *,
        max_cycles: int | None = None,
    ) -> None:
        self._engine = engine
        self._registry = registry
        self._toolpaths = toolpaths
        self._store = store
        self._max_cycles = max_cycles
        self._cache: OrderedDict[str, Plan] = OrderedDict()
        self._lock = threading.Lock()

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
        """Insert a queued plan of ``recipe`` with the machine's current model and build it (in a
        thread unless ``background`` is False); returns its id.

        Raises :class:`NotFoundError` (toolpath, machine) and :class:`LimitExceededError` (the
        toolpath needs more than ``max_cycles`` cycles) before anything is stored.
        """
        toolpath = self.check_toolpath(toolpath_id, machine_id)  # before anything is stored
        entry = self._registry.get(machine_id)
        model, version_id = entry.current_model, entry.model_version_id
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
        with Session(self._engine) as s, s.begin():
            s.add(
                PlanRow(
                    id=plan_id, toolpath_id=toolpath_id, machine_id=machine_id, options=options,
                    state="queued", model_version_id=version_id,
                )
            )  # fmt: skip
        args = (plan_id, toolpath, model, recipe, k_ce, offset)
        if background:
            threading.Thread(
                target=self._build, args=args, daemon=True, name=f"plan-{plan_id[:8]}"
            ).start()
        else:
            self._build(*args)
        return plan_id

    def _set(self, plan_id: str, **values: Any) -> None:
        with Session(self._engine) as s, s.begin():
            s.execute(update(PlanRow).where(PlanRow.id == plan_id).values(**values))

    def _build(
        self,
        plan_id: str,
        toolpath: Toolpath,
        model: Machine,
        recipe: PlanRecipe,
        k_ce: float | None,
        offset: LearnedOffset | None,
    ) -> None:
        last = [0.0]

        def progress(pct: float, done: int) -> None:
            if time.monotonic() - last[0] > PROGRESS_WRITE_S or pct >= 100.0:
                last[0] = time.monotonic()
                self._set(plan_id, progress_pct=round(pct, 1), cycles_done=done)

        try:
            self._set(plan_id, state="planning")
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
            self._store.append_many(plan_id, blocks)
            self._set(
                plan_id,
                state="done",
                progress_pct=100.0,
                cycles_done=plan.cycles,
                cycles_total=plan.cycles,
                result=plan_result(plan, k_ce),
                finished_at=_now(),
            )
            self._remember(plan_id, plan)
        except Exception as exc:  # a plan thread reports every failure in the plan itself
            log.warning("plan %s failed: %s", plan_id, exc)
            self._set(
                plan_id, state="failed", error=f"{type(exc).__name__}: {exc}", finished_at=_now()
            )

    def _remember(self, plan_id: str, plan: Plan) -> None:
        with self._lock:
            self._cache[plan_id] = plan
            self._cache.move_to_end(plan_id)
            while len(self._cache) > PLAN_CACHE_SIZE:
                self._cache.popitem(last=False)

    def get(self, plan_id: str) -> dict[str, Any]:
        with Session(self._engine) as s:
            row = s.get(PlanRow, plan_id)
            if row is None:
                raise NotFoundError(f"no plan {plan_id!r}")
            return {
                "id": row.id,
                "toolpath_id": row.toolpath_id,
                "machine_id": row.machine_id,
                "options": row.options,
                "model_version_id": row.model_version_id,
                "state": row.state,
                "progress_pct": row.progress_pct,
                "cycles_done": row.cycles_done,
                "cycles_total": row.cycles_total,
                "result": row.result,
                "error": row.error,
                "created_at": _iso(row.created_at),
                "finished_at": _iso(row.finished_at),
            }

    def load(self, plan_id: str) -> Plan:
        """A finished plan (from the cache, else rebuilt from its stored records and result)."""
        with self._lock:
            if plan_id in self._cache:
                self._cache.move_to_end(plan_id)
                return self._cache[plan_id]
        info = self.get(plan_id)
        if info["state"] != "done":
            raise ConflictError(f"plan {plan_id} is {info['state']}, not done")
        rec = self._store.query(plan_id)
        result = info["result"]
        if rec.shape[0] != result["cycles"]:
            raise ContourTwinError(
                f"plan {plan_id}: {rec.shape[0]} stored cycles, expected {result['cycles']}"
            )
        machine = self._registry.get(info["machine_id"]).machine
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
