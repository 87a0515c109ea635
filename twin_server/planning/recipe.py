"""What a plan is made of: the recipe (compensation kind, friction, learning, feed) that the plan
records, and the job modes that choose a default recipe.

One recipe type serves every way a plan is asked for (REST plans, jobs by toolpath, improve,
optimize-feed, learning), so that one pipeline (:mod:`twin_server.planning.builder`) builds them
all and each plan says how it was built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from shared.errors import ContourTwinError
from shared.units import M_PER_UM, UM_PER_M


class RecipeError(ContourTwinError, ValueError):
    """A recipe that cannot be built (unknown kind, contradicting options)."""


class CompensationMode(StrEnum):
    """How a job's commands are compensated: in the twin, and online in the controller."""

    NONE = "none"
    MPCC = "mpcc"
    MPCC_FEEDBACK = "mpcc+feedback"

    @property
    def uses_mpcc(self) -> bool:
        return self is not CompensationMode.NONE

    @property
    def uses_feedback(self) -> bool:
        return self is CompensationMode.MPCC_FEEDBACK


class CompensationKind(StrEnum):
    """How the twin pre-compensates the interpolated commands.

    ``constrained``: the command limits as constraints (the default of the mpcc modes);
    ``mpcc``: the paper's unconstrained closed form (Eq. 24), kept for comparison and for the
    paper's cases; ``none``: the interpolated commands as they are.
    """

    NONE = "none"
    MPCC = "mpcc"
    CONSTRAINED = "constrained"


@dataclass(frozen=True, slots=True)
class PlanRecipe:
    """How one plan is built.

    Attributes
    ----------
    compensation : CompensationKind
    friction : bool
        Compensate the model's Coulomb friction (and predict with it).
    learning : bool
        A learned correction from earlier runs is added to the reference (the offset itself is
        an input of the build, not part of the recipe).
    ttp_tolerance_m : float or None
        Lower the feed where the twin predicts a larger TTP contour error than this.
    """

    compensation: CompensationKind = CompensationKind.CONSTRAINED
    friction: bool = True
    learning: bool = False
    ttp_tolerance_m: float | None = None

    def __post_init__(self) -> None:
        if self.ttp_tolerance_m is not None and not (
            math.isfinite(self.ttp_tolerance_m) and self.ttp_tolerance_m > 0
        ):
            raise RecipeError(
                f"ttp_tolerance: expected a length > 0, got {self.ttp_tolerance_m!r} m"
            )
        if self.compensation is CompensationKind.NONE and (
            self.learning or self.ttp_tolerance_m is not None
        ):
            raise RecipeError("learning and feed optimisation need a compensating recipe")
        if self.learning and self.ttp_tolerance_m is not None:
            raise RecipeError(
                "a learned correction and feed optimisation exclude each other "
                "(a correction belongs to one timing)"
            )

    @property
    def compensates(self) -> bool:
        return self.compensation is not CompensationKind.NONE

    @classmethod
    def for_mode(cls, mode: CompensationMode) -> PlanRecipe:
        """The best recipe the twin has for a job mode: constrained pre-compensation with
        friction compensation, or none."""
        if not mode.uses_mpcc:
            return cls(compensation=CompensationKind.NONE, friction=False)
        return cls()

    def to_dict(self) -> dict[str, Any]:
        """JSON-able, display units (the tolerance in µm)."""
        return {
            "compensation": self.compensation.value,
            "friction": self.friction,
            "learning": self.learning,
            "ttp_tolerance_um": None
            if self.ttp_tolerance_m is None
            else round(self.ttp_tolerance_m * UM_PER_M, 6),
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> PlanRecipe:
        """Inverse of :meth:`to_dict` (a stored plan's recipe)."""
        tol = doc.get("ttp_tolerance_um")
        try:
            kind = CompensationKind(doc.get("compensation", CompensationKind.CONSTRAINED.value))
        except ValueError as exc:
            raise RecipeError(f"recipe.compensation: {exc}") from None
        return cls(
            compensation=kind,
            friction=bool(doc.get("friction", True)),
            learning=bool(doc.get("learning", False)),
            ttp_tolerance_m=None if tol is None else float(tol) * M_PER_UM,
        )
