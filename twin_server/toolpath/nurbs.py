"""Rational B-spline curves and the dual-NURBS five-axis toolpath built from two of them.

Evaluation uses ``scipy.interpolate.BSpline`` on homogeneous coordinates ``(w P, w)``; values
and parametric derivatives follow from the quotient rule (:func:`rational_derivatives`, also used
by the interpolator's span polynomials). Lengths are in m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline

from shared.validate import as_float_array
from twin_server.toolpath.errors import ToolpathError as ToolpathError

Array = NDArray[np.float64]


def homogeneous(points: Array, weights: Array) -> Array:
    """Homogeneous control points ``(w P, w)`` ``(n, 4)`` of ``points (n, 3)``, ``weights (n,)``."""
    return np.column_stack([points * weights[:, None], weights])


def rational_derivatives(a: Sequence[Array], w: Sequence[Array]) -> list[Array]:
    """Derivatives of a rational curve ``C = A / w`` from those of its homogeneous parts.

    Parameters
    ----------
    a : sequence of ndarray
        ``a[k]`` is the k-th parametric derivative of ``A = w P``, e.g. each ``(m, 3)`` or
        ``(3, m)``.
    w : sequence of ndarray
        ``w[k]`` is the k-th derivative of the weight function, shaped to broadcast against
        ``a[k]`` (``(m, 1)`` with ``(m, 3)``, ``(m,)`` with ``(3, m)``); as many as ``a``.

    Returns
    -------
    list of ndarray
        ``[C, C', ..., C^(K)]``, each shaped like ``a[k]``, by the quotient rule
        ``C^(k) = (A^(k) - sum_{i=1..k} binom(k, i) w^(i) C^(k-i)) / w``.
    """
    out: list[Array] = []
    for k in range(len(a)):
        acc = a[k].copy()
        for i in range(1, k + 1):
            acc -= math.comb(k, i) * w[i] * out[k - i]
        out.append(acc / w[0])
    return out


@dataclass(frozen=True, eq=False)
class Nurbs:
    """One rational B-spline curve in R^3.

    Parameters
    ----------
    degree : int
        Polynomial degree p >= 1 (the Fanuc "rank" is p + 1).
    knots : array_like, shape (n + p + 1,)
        Non-decreasing, clamped (first and last value repeated p + 1 times).
    points : array_like, shape (n, 3)
        Control points.
    weights : array_like, shape (n,), optional
        Positive weights; default all 1 (a plain B-spline).
    """

    degree: int
    knots: Array
    points: Array
    weights: Array

    def __init__(
        self, degree: int, knots: ArrayLike, points: ArrayLike, weights: ArrayLike | None = None
    ) -> None:
        pts = as_float_array("points", points, (None, 3))
        n = pts.shape[0]
        kn = as_float_array("knots", knots, (None,))
        w = np.ones(n) if weights is None else as_float_array("weights", weights, (n,))
        p = int(degree)
        if p < 1:
            raise ToolpathError(f"degree: expected >= 1, got {degree}", where="degree")
        if n < p + 1:
            raise ToolpathError(
                f"points: degree {p} needs at least {p + 1} control points, got {n}",
                where="points",
            )
        if kn.size != n + p + 1:
            raise ToolpathError(
                f"knots: expected #knots = #points + degree + 1 = {n + p + 1}, got {kn.size}",
                where="knots",
            )
        if np.any(np.diff(kn) < 0):
            i = int(np.argmax(np.diff(kn) < 0))
            raise ToolpathError(
                f"knots: must be non-decreasing, knots[{i + 1}] < knots[{i}]", where="knots"
            )
        if not (np.all(kn[: p + 1] == kn[0]) and np.all(kn[-p - 1 :] == kn[-1])):
            raise ToolpathError(
                f"knots: must be clamped (first and last value repeated {p + 1} times)",
                where="knots",
            )
        if not kn[-1] > kn[0]:
            raise ToolpathError("knots: the parameter range is empty", where="knots")
        if np.any(w <= 0):
            i = int(np.argmax(w <= 0))
            raise ToolpathError(f"weights[{i}]: expected > 0, got {w[i]}", where=f"weights.{i}")
        object.__setattr__(self, "degree", p)
        object.__setattr__(self, "knots", kn)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "_spline", BSpline(kn, homogeneous(pts, w), p))

    @property
    def u_range(self) -> tuple[float, float]:
        """Parameter interval ``(u_start, u_end)``."""
        return float(self.knots[0]), float(self.knots[-1])

    def derivatives(self, u: ArrayLike, order: int = 0) -> list[Array]:
        """``[C(u), C'(u), ..., C^(order)(u)]``, each ``(m, 3)``; ``order`` <= 3."""
        ua = np.atleast_1d(np.asarray(u, dtype=np.float64))
        spline: BSpline = self.__dict__["_spline"]
        hom = [spline(ua, nu=k) for k in range(order + 1)]  # each (m, 4)
        return rational_derivatives([h[:, :3] for h in hom], [h[:, 3:4] for h in hom])

    def __call__(self, u: ArrayLike) -> Array:
        """Points ``(m, 3)`` at parameters ``u (m,)``."""
        return self.derivatives(u, 0)[0]

    def insert_knots(self, values: ArrayLike) -> Nurbs:
        """The same curve with the knots ``values (k,)`` added (Boehm's algorithm).

        Insertion works on the homogeneous control points ``(w P, w)``, so the rational curve is
        unchanged to rounding; each value must lie strictly inside the parameter range.
        """
        new = np.sort(as_float_array("values", values, (None,)))
        lo, hi = self.u_range
        if np.any((new <= lo) | (new >= hi)):
            raise ToolpathError(f"insert_knots: values must lie strictly inside ({lo}, {hi})")
        p = self.degree
        knots = self.knots
        hom = homogeneous(self.points, self.weights)
        for x in new:
            k = int(np.searchsorted(knots, x, side="right")) - 1  # knots[k] <= x < knots[k+1]
            i = np.arange(k - p + 1, k + 1)
            alpha = ((x - knots[i]) / (knots[i + p] - knots[i]))[:, None]
            blended = alpha * hom[i] + (1.0 - alpha) * hom[i - 1]
            hom = np.vstack([hom[: k - p + 1], blended, hom[k:]])
            knots = np.insert(knots, k + 1, x)
        w = hom[:, 3]
        return Nurbs(p, knots, hom[:, :3] / w[:, None], w)


class OrientationForm(StrEnum):
    """How the second curve of a dual NURBS gives the tool orientation."""

    VECTOR = "vector"
    """The second curve is the orientation itself (normalised after evaluation)."""
    SECOND_POINT = "second_point"
    """The second curve Q(u) is a point on the tool axis towards the pivot: O = (Q - P)/|Q - P|."""


@dataclass(frozen=True, eq=False)
class DualNurbsPath:
    """A five-axis toolpath: tool-tip curve P(u) and orientation curve sharing degree and knots.

    ``feed_m_per_s`` is the programmed tool-tip feed.
    """

    tip: Nurbs
    second: Nurbs
    form: OrientationForm
    feed_m_per_s: float

    def __post_init__(self) -> None:
        if self.tip.degree != self.second.degree or not np.array_equal(
            self.tip.knots, self.second.knots
        ):
            raise ToolpathError("the tip and orientation curves must share degree and knot vector")
        if not (math.isfinite(self.feed_m_per_s) and self.feed_m_per_s > 0):
            raise ToolpathError(f"feed: expected a finite value > 0, got {self.feed_m_per_s!r}")

    @property
    def u_range(self) -> tuple[float, float]:
        return self.tip.u_range

    def orientation(self, u: ArrayLike) -> Array:
        """Unit tool orientations ``(m, 3)`` (tip towards pivot) at ``u``."""
        raw = self.second(u)
        if self.form is OrientationForm.SECOND_POINT:
            raw = raw - self.tip(u)
        norm = np.linalg.norm(raw, axis=1)
        if np.any(norm < 1e-12):
            i = int(np.argmax(norm < 1e-12))
            raise ToolpathError(f"orientation is zero at u = {np.atleast_1d(u)[i]:.9g}")
        return raw / norm[:, None]

    def pose(self, u: ArrayLike) -> tuple[Array, Array]:
        """Tips ``(m, 3)`` and unit orientations ``(m, 3)`` at parameters ``u (m,)``."""
        return self.tip(u), self.orientation(u)
