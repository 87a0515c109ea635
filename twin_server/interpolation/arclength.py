"""Arc-length table of the tool-tip curve: s(u) by composite Simpson, u(s) by quintic Hermite.

The table's nodes lie on a grid in u that contains every knot (the curve is a polynomial ratio
inside a knot span, so each quadrature interval sees a smooth integrand). At each node the table
holds s, du/ds = 1/|P'(u)| and d²u/ds² = -(P'·P'')/|P'|⁴; the inverse u(s) is the quintic
Hermite interpolant of these, which is C² in s (the planned acceleration stays continuous) and
accurate to O(h⁶).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BSpline

from twin_server.toolpath.nurbs import Nurbs, ToolpathError, homogeneous, rational_derivatives

Array = NDArray[np.float64]

# Power-basis coefficients (t^1 .. t^5) of the quintic Hermite basis, rows in the order of the
# data (h du0, h² u''0, h² u''1, h du1, Δu) where Δu = u1 - u0.
_HERMITE = np.array(
    [
        [1.0, 0.0, -6.0, 8.0, -3.0],
        [0.0, 0.5, -1.5, 1.5, -0.5],
        [0.0, 0.0, 0.5, -1.0, 0.5],
        [0.0, 0.0, -4.0, 7.0, -3.0],
        [0.0, 0.0, 10.0, -15.0, 6.0],
    ]
)
_PRESAMPLES_PER_SPAN = 8
_MIN_INTERVALS_PER_SPAN = 4
_MAX_REFINEMENTS = 8


@dataclass(frozen=True, eq=False)
class SpanPolynomials:
    """A rational curve as power-basis polynomials per knot span, with derivatives.

    ``coef[k]`` ``(p + 1 - k, 4, m)`` holds the coefficients of the k-th derivative of the
    homogeneous coordinates ``(w P, w)`` on each of the m spans, highest power first. Evaluating
    by span lookup and Horner is faster than B-spline evaluation and gives the left limit at a
    knot exactly (the previous span's polynomial at its end).
    """

    breaks: Array
    coef: tuple[Array, ...]

    @classmethod
    def of(cls, curve: Nurbs, max_order: int = 2) -> SpanPolynomials:
        """Expand ``curve`` on its knot spans, with derivatives up to ``max_order``."""
        spline = BSpline(curve.knots, homogeneous(curve.points, curve.weights), curve.degree)
        breaks = np.unique(curve.knots)
        p = curve.degree
        # Right-continuous derivatives at a span start are its Taylor coefficients.
        taylor = [spline(breaks[:-1], nu=j).T / math.factorial(j) for j in range(p + 1)]
        coef = []
        for k in range(max_order + 1):
            # d^k/du^k sum_j a_j x^j = sum_{j>=k} a_j j!/(j-k)! x^(j-k); highest power first.
            rows = [
                taylor[j] * (math.factorial(j) / math.factorial(j - k)) for j in range(k, p + 1)
            ]
            coef.append(np.array(rows[::-1]) if rows else np.zeros((1, 4, breaks.size - 1)))
        return cls(breaks, tuple(coef))

    def derivatives(self, u: Array, order: int, *, left: bool = False) -> list[Array]:
        """``[P, P', ...]`` up to ``order``, each ``(3, n)``, at ``u (n,)`` (or left limits)."""
        idx = np.searchsorted(self.breaks, u, side="left" if left else "right") - 1
        np.clip(idx, 0, self.breaks.size - 2, out=idx)
        dx = u - self.breaks[idx]
        hom = []
        for k in range(order + 1):
            c = self.coef[k]
            acc = c[0].take(idx, axis=1)
            for row in c[1:]:
                acc *= dx
                acc += row.take(idx, axis=1)
            hom.append(acc)
        return rational_derivatives([h[:3] for h in hom], [h[3] for h in hom])


def _norm(rows: Array) -> Array:
    return np.sqrt(rows[0] * rows[0] + rows[1] * rows[1] + rows[2] * rows[2])


@dataclass(frozen=True, eq=False)
class ArcLengthTable:
    """Arc length of a curve against its parameter, and the inverse.

    Attributes
    ----------
    u_nodes : ndarray, shape (m,)
        Parameter values of the nodes (every knot is one).
    s_nodes : ndarray, shape (m,)
        Arc length at the nodes, m; ``s_nodes[0] = 0``.
    length_m : float
        Total arc length, m.
    """

    u_nodes: Array
    s_nodes: Array
    length_m: float
    _coef: Array  # (m - 1, 5): t^1..t^5 coefficients of u - u0 on each interval
    _h: Array  # (m - 1,) interval lengths in s

    @classmethod
    def build(cls, curve: Nurbs, step_m: float, tolerance: float = 1e-6) -> ArcLengthTable:
        """Tabulate ``curve`` with intervals of at most ``step_m`` (>= 4 per knot span).

        Intervals are then halved (up to 8 times) until the table is self-consistent at every
        interval's middle: ``|du/ds · |P'(u(s))| - 1| <= tolerance``, i.e. the tool tip moves at
        the planned speed to that relative accuracy.

        Raises
        ------
        ToolpathError
            The curve's speed |P'(u)| vanishes somewhere (a cusp or a standstill of the tool tip):
            arc length cannot parametrise it.
        """
        poly = SpanPolynomials.of(curve)
        knots = poly.breaks
        # Rough span lengths from a polyline, to give every span as many intervals as it needs.
        frac = np.linspace(0.0, 1.0, _PRESAMPLES_PER_SPAN + 1)
        pre_u = (knots[:-1, None] + (knots[1:] - knots[:-1])[:, None] * frac[None, :]).ravel()
        pre = poly.derivatives(pre_u, 0)[0].reshape(3, len(knots) - 1, _PRESAMPLES_PER_SPAN + 1)
        span_len = np.sqrt((np.diff(pre, axis=2) ** 2).sum(axis=0)).sum(axis=1)
        counts = np.maximum(_MIN_INTERVALS_PER_SPAN, np.ceil(span_len / step_m)).astype(np.int64)
        # Nodes: each span split uniformly in u into counts[i] intervals (knots stay nodes).
        starts = np.repeat(knots[:-1], counts)
        widths = np.repeat((knots[1:] - knots[:-1]) / counts, counts)
        local = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        u_nodes = np.append(starts + widths * local, knots[-1])
        table = cls._from_nodes(poly, u_nodes)
        for _ in range(_MAX_REFINEMENTS):
            s_mid = 0.5 * (table.s_nodes[:-1] + table.s_nodes[1:])
            u_mid, du_ds = table._eval(s_mid, derivative=True)
            speed = _norm(poly.derivatives(u_mid, 1)[1])
            bad = np.abs(du_ds * speed - 1.0) > tolerance
            if not np.any(bad):
                break
            extra = 0.5 * (table.u_nodes[:-1][bad] + table.u_nodes[1:][bad])
            table = cls._from_nodes(poly, np.sort(np.concatenate([table.u_nodes, extra])))
        return table

    @classmethod
    def _from_nodes(cls, poly: SpanPolynomials, u_nodes: Array) -> ArcLengthTable:
        _, d1, d2 = poly.derivatives(u_nodes, 2)
        # At an interior knot the parametric speed may jump (a G1/G2 join of C0/C1 pieces): the
        # interval ending at a node takes the left limit there.
        _, l1, l2 = poly.derivatives(u_nodes[1:], 2, left=True)
        speed = _norm(d1)
        speed_left = _norm(l1)
        scale = float(np.median(speed))
        low = np.minimum(speed[1:], speed_left)
        if not scale > 0.0 or speed[0] < 1e-9 * scale or np.any(low < 1e-9 * scale):
            i = int(np.argmin(np.concatenate([speed[:1], low])))
            raise ToolpathError(
                f"the tool tip stands still at u = {u_nodes[i]:.9g} (|dP/du| ~ 0):"
                " the interpolator needs a tip path that moves everywhere (no cusps, no pure"
                " reorientation)"
            )
        u_mid = 0.5 * (u_nodes[:-1] + u_nodes[1:])
        speed_mid = _norm(poly.derivatives(u_mid, 1)[1])
        du = np.diff(u_nodes)
        # Composite Simpson per interval, reusing the node speeds.
        ds = du / 6.0 * (speed[:-1] + 4.0 * speed_mid + speed_left)
        s_nodes = np.concatenate(([0.0], np.cumsum(ds)))
        dot0 = (d1[:, :-1] * d2[:, :-1]).sum(axis=0)
        dot1 = (l1 * l2).sum(axis=0)
        h = ds
        data = np.column_stack(
            [
                h / speed[:-1],
                -h * h * dot0 / speed[:-1] ** 4,
                -h * h * dot1 / speed_left**4,
                h / speed_left,
                du,
            ]
        )
        length = float(s_nodes[-1])
        if not (math.isfinite(length) and length > 0.0):
            raise ToolpathError(f"tool-tip path length is {length!r}: nothing to interpolate")
        return cls(u_nodes, s_nodes, length, data @ _HERMITE, h)

    def _eval(self, s: Array, derivative: bool = False) -> tuple[Array, Array]:
        s = np.clip(s, 0.0, self.length_m)
        idx = np.searchsorted(self.s_nodes, s, side="right") - 1
        np.clip(idx, 0, self._h.size - 1, out=idx)
        h = self._h.take(idx)
        t = (s - self.s_nodes.take(idx)) / h
        c = self._coef_t
        acc = c[4].take(idx) * t
        for k in (3, 2, 1, 0):
            acc += c[k].take(idx)
            acc *= t
        u = self.u_nodes.take(idx) + acc
        if not derivative:
            return u, u
        der = 5.0 * c[4].take(idx) * t
        for k in (3, 2, 1):
            der += (k + 1) * c[k].take(idx)
            der *= t
        der += c[0].take(idx)
        return u, der / h

    @property
    def _coef_t(self) -> Array:
        # (5, m - 1) rows of the coefficients: gathers along contiguous rows are faster.
        cached = self.__dict__.get("_coef_rows")
        if cached is None:
            cached = np.ascontiguousarray(self._coef.T)
            object.__setattr__(self, "_coef_rows", cached)
        return cached

    def u_of_s(self, s: Array) -> Array:
        """Parameter ``u (n,)`` at arc lengths ``s (n,)`` in m (clipped to ``[0, length_m]``)."""
        return self._eval(s)[0]
