"""Command limits: the velocity, acceleration and jerk a command stream may use per axis, and
the check that measures how much of them a stream uses.

Every stream that leaves the twin (the pre-compensated commands of a plan, whatever its recipe)
and the stream the controller applies after Eq. 26 are held to these limits. By default they are
the machine file's axis limits; a machine file may declare separate command limits per axis
(``[axes.X.command_limits]``, with a rationale), e.g. when the drive accepts more jerk than the NC
plans with.

Derivatives are finite differences at the cycle time, the way a drive sees the commands, with the
machine at rest before the first and after the last cycle (three copies of the first and last
sample): ``v_k = (q[k+1] - q[k]) / dt``, ``a_k = (q[k+2] - 2 q[k+1] + q[k]) / dt²``,
``j_k = (q[k+3] - 3 q[k+2] + 3 q[k+1] - q[k]) / dt³``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.axes import AXIS_NAMES, N_AXES
from shared.errors import ContourTwinError
from shared.validate import as_float_array

Array = NDArray[np.float64]

REST_PAD = 3
"""Copies of the first and last sample added before differencing (rest outside the stream)."""

USAGE_SLACK = 1e-6
"""A usage ratio up to ``1 + USAGE_SLACK`` counts as within the limit (floating-point noise)."""

KINDS = ("velocity", "acceleration", "jerk")


class CommandLimitError(ContourTwinError, ValueError):
    """A command stream exceeds its command limits (and the request did not allow it)."""


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """Per-axis limits ``(5,)`` in axis units (m or rad per s, s², s³), order X, Y, Z, A, C."""

    velocity: tuple[float, ...]
    acceleration: tuple[float, ...]
    jerk: tuple[float, ...]

    def __post_init__(self) -> None:
        for kind in KINDS:
            values = getattr(self, kind)
            if len(values) != N_AXES or not all(np.isfinite(v) and v > 0 for v in values):
                raise ContourTwinError(
                    f"command limits {kind}: expected {N_AXES} finite values > 0, got {values!r}"
                )

    def array(self, kind: str) -> Array:
        """One kind of limit of all axes ``(5,)``: ``velocity``, ``acceleration`` or ``jerk``."""
        return np.asarray(getattr(self, kind), dtype=np.float64)

    def scaled(
        self, *, velocity: float = 1.0, acceleration: float = 1.0, jerk: float = 1.0
    ) -> CommandLimits:
        """These limits with each kind multiplied by a factor (e.g. the jerk limit at 2x)."""
        return CommandLimits(
            velocity=tuple(v * velocity for v in self.velocity),
            acceleration=tuple(a * acceleration for a in self.acceleration),
            jerk=tuple(j * jerk for j in self.jerk),
        )


def rest_differences(x: Array, dt_s: float) -> tuple[Array, Array, Array]:
    """Velocity, acceleration, jerk of ``x (n, d)`` at rest outside, column-major.

    Returns ``(d, n + 5)``, ``(d, n + 4)``, ``(d, n + 3)`` arrays (contiguous rows: reductions
    along time are fast in this form).
    """
    n, d = x.shape
    p = np.empty((d, n + 2 * REST_PAD))
    p[:, REST_PAD : REST_PAD + n] = x.T
    p[:, :REST_PAD] = x[0][:, None]
    p[:, REST_PAD + n :] = x[-1][:, None]
    v = np.diff(p, axis=1)
    a = np.diff(v, axis=1)
    j = np.diff(a, axis=1)
    if dt_s != 1.0:
        v *= 1.0 / dt_s
        a *= 1.0 / dt_s**2
        j *= 1.0 / dt_s**3
    return v, a, j


@dataclass(frozen=True, slots=True)
class LimitUsage:
    """Peak usage of each limit per axis: ratio of the largest |derivative| to the limit.

    Attributes
    ----------
    velocity, acceleration, jerk : ndarray, shape (5,)
        Ratios; <= 1 means within the limit.
    cycles_over : int
        Cycles in which any derivative of any axis exceeded its limit.
    """

    velocity: Array
    acceleration: Array
    jerk: Array
    cycles_over: int

    @property
    def max_ratio(self) -> float:
        """The largest ratio of any limit of any axis."""
        return float(max(self.velocity.max(), self.acceleration.max(), self.jerk.max()))

    @property
    def within(self) -> bool:
        """True if no limit is exceeded (up to :data:`USAGE_SLACK`)."""
        return self.max_ratio <= 1.0 + USAGE_SLACK

    def exceeded(self) -> list[str]:
        """Human-readable list of exceeded limits: ``"jerk A 27.6x"``, largest first."""
        out: list[tuple[float, str]] = []
        for kind in KINDS:
            for axis, ratio in zip(AXIS_NAMES, getattr(self, kind).tolist(), strict=True):
                if ratio > 1.0 + USAGE_SLACK:
                    out.append((ratio, f"{kind} {axis} {ratio:.3g}x"))
        return [text for _, text in sorted(out, reverse=True)]

    def to_dict(self) -> dict[str, object]:
        """JSON-able: ``{"velocity": {"X": r, ...}, ..., "max_ratio": r, "cycles_over": n}``."""
        doc: dict[str, object] = {
            kind: {
                a: round(float(r), 4)
                for a, r in zip(AXIS_NAMES, getattr(self, kind).tolist(), strict=True)
            }
            for kind in KINDS
        }
        doc["max_ratio"] = round(self.max_ratio, 4)
        doc["within"] = self.within
        doc["cycles_over"] = self.cycles_over
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, object]) -> LimitUsage:
        """Inverse of :meth:`to_dict` (ratios as rounded there)."""

        def ratios(kind: str) -> Array:
            values = doc[kind]
            assert isinstance(values, dict)
            return np.array([float(values[a]) for a in AXIS_NAMES])

        cycles = doc.get("cycles_over", 0)
        assert isinstance(cycles, int)
        return cls(ratios("velocity"), ratios("acceleration"), ratios("jerk"), cycles)


def limit_usage(stream: Array, dt_s: float, limits: CommandLimits) -> LimitUsage:
    """How much of ``limits`` the command ``stream (n, 5)`` uses, the machine at rest outside.

    Raises :class:`~shared.errors.ShapeError` / ``NonFiniteError`` for a malformed stream.
    """
    x = as_float_array("stream", stream, (None, N_AXES))
    if x.shape[0] == 0:
        zero = np.zeros(N_AXES)
        return LimitUsage(zero, zero.copy(), zero.copy(), 0)
    v, a, j = rest_differences(x, dt_s)
    ratios = []
    over = np.zeros(x.shape[0] + 2 * REST_PAD - 1, dtype=bool)
    for kind, d in zip(KINDS, (v, a, j), strict=True):
        r = np.abs(d) / limits.array(kind)[:, None]
        ratios.append(r.max(axis=1))
        hit = (r > 1.0 + USAGE_SLACK).any(axis=0)
        over[: hit.shape[0]] |= hit
    return LimitUsage(ratios[0], ratios[1], ratios[2], int(over.sum()))
