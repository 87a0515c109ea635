"""Plans: recipes, the one pipeline that builds a plan from a toolpath, a model and a recipe,
feed optimisation beside it, and the service that stores plans (the only writer of plans)."""

from twin_server.planning.builder import LearnedOffset, Plan, build_plan
from twin_server.planning.recipe import CompensationKind, CompensationMode, PlanRecipe
from twin_server.planning.service import CommandRange, PlanService, ToolpathLoader, plan_result

__all__ = [
    "CommandRange",
    "CompensationKind",
    "CompensationMode",
    "LearnedOffset",
    "Plan",
    "PlanRecipe",
    "PlanService",
    "ToolpathLoader",
    "build_plan",
    "plan_result",
]
