"""Feed scheduling on an arc-length grid: limit curve, phase-plane passes, jerk filter, repair.

Everything here is vectorised over the grid or the cycles or compiled (``kernels``); the only
Python loops run over a handful of erosion widths (repairs) and over repair rounds. Notation:
``s`` arc length of the tool tip (m), ``x = v²`` squared path speed (m²/s²), channel 0 is the
tool tip, channels 1..5 the axes X, Y, Z, A, C (see docs/interpolation.md for the derivation of
each bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BSpline
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from shared.axes import N_AXES, Axis
from shared.kinematics import AcHeadKinematics
from twin_server.interpolation.arclength import ArcLengthTable
from twin_server.interpolation.kernels import (
    dip_caps_into,
    grid_derivatives_into,
    ladder_opening_into,
    moving_average_into,
    neighbour_max_inplace,
    phase_plane_into,
    phase_plane_range_into,
    pose_into,
    sample_into,
    signed_derivatives_into,
)
from twin_server.interpolation.options import InterpolationError
from twin_server.interpolation.singularity import RotaryCommand
from twin_server.toolpath.nurbs import DualNurbsPath, OrientationForm

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

N_CHANNELS = 1 + N_AXES
REFINE_ROTARY_STEP_RAD = 0.02
"""A or C steps larger than this between grid points get resampled (see _refine_rotary)."""
NARROW_TURN_FRACTION = 0.25
"""Intervals where the slope of A or C changes by more than this fraction of the step it makes
(and by more than :data:`NARROW_TURN_MIN_RAD`) get resampled too: a turn narrower than the grid,
whose peak rate and jerk lie between the points (see _refine_rotary)."""
NARROW_TURN_MIN_RAD = 1e-4
_REFINE = 16
# The limit curve holds each channel's curvature terms at constant speed, |q''| v² <= a_max and
# |q'''| v³ <= j_max; the tangential acceleration is bounded at the actual speed by the
# phase-plane passes, the tangential jerk by the jerk filter and the repairs (see the docs).
TIP_CHORDS = 3
"""Chords of the quarter circle that stand for the tool-tip disc a_t² + (kappa v²)² <= a_max² in
the phase-plane passes: an inner polygon, 1 - cos(pi / 12) = 3.4 % inside the norm at worst."""
_CHORD_MID = (np.arange(TIP_CHORDS) + 0.5) * (0.5 * np.pi / TIP_CHORDS)
_CHORD_COS = math.cos(0.25 * np.pi / TIP_CHORDS)
CHORD_U = np.cos(_CHORD_MID) / _CHORD_COS  # chord: CHORD_U |a_t| + CHORD_K kappa v² <= a_max
CHORD_K = np.sin(_CHORD_MID) / _CHORD_COS
BEND_LADDER = 2.0
"""Rungs of the bend bound in :func:`round_peaks`: each point is rounded with the rung at or
below its own bound (at most this factor stricter than needed)."""
MAX_WINDOWS = 64
"""More separate stretches than this are shaped (:func:`round_peaks`) or planned again
(:func:`jerk_shape`) over the whole path in one pass instead."""
WINDOWS_MIN_POINTS = 8192
"""Grids up to this many points are planned again whole (:func:`jerk_shape`: one compiled pass
costs less than finding the stretches)."""
# Erosion widths are rounded up to these grid counts (ratio <= 1.25), one minimum filter each.
_WIDTH_LEVELS = np.unique(
    np.concatenate([np.arange(0, 9), np.round(8 * 1.25 ** np.arange(1, 40))]).astype(np.int64)
)


@dataclass(frozen=True, eq=False)
class PoseEvaluator:
    """Both curves of a dual NURBS as one piecewise polynomial in u, evaluated together.

    The tip and orientation curves share degree and knots, so one span lookup serves both: each
    knot span holds the power-basis (Taylor) coefficients of the homogeneous coordinates
    ``(w P, w, w2 Q, w2)`` at its start, and a point costs one ``searchsorted`` and a Horner
    scheme over 8 columns instead of two B-spline evaluations.
    """

    path: DualNurbsPath
    breaks: Array  # (m + 1,) distinct knots
    coef: Array  # (p + 1, 8, m): coef[k] multiplies (u - breaks[i])**(p - k)

    @classmethod
    def build(cls, path: DualNurbsPath) -> PoseEvaluator:
        """Expand ``path``'s curves on every knot span."""
        tip, second = path.tip, path.second
        hom = np.column_stack(
            [
                tip.points * tip.weights[:, None],
                tip.weights,
                second.points * second.weights[:, None],
                second.weights,
            ]
        )
        spline = BSpline(tip.knots, hom, tip.degree)
        breaks = np.unique(tip.knots)
        p = tip.degree
        # Right-continuous derivatives at each span start are that span's Taylor coefficients;
        # stored column-major (8 rows of m spans) so the Horner scheme runs along rows.
        coef = np.empty((p + 1, 8, breaks.size - 1))
        for k in range(p + 1):
            coef[p - k] = spline(breaks[:-1], nu=k).T / math.factorial(k)
        return cls(path, breaks, np.ascontiguousarray(coef))

    def homogeneous(self, u: Array) -> Array:
        """Homogeneous coordinates ``(8, n)`` at ``u (n,)``: rows w P, w, w2 Q, w2 (numpy; the
        same Horner scheme as the compiled :meth:`pose`)."""
        idx = np.searchsorted(self.breaks, u, side="right") - 1
        np.clip(idx, 0, self.breaks.size - 2, out=idx)
        dx = u - self.breaks[idx]
        acc = self.coef[0].take(idx, axis=1)
        for k in range(1, self.coef.shape[0]):
            acc *= dx
            acc += self.coef[k].take(idx, axis=1)
        return acc

    def pose(self, u: Array) -> tuple[Array, Array]:
        """Tips ``(n, 3)`` m and unit orientations ``(n, 3)`` at parameters ``u (n,)``.

        Both are transposed views of ``(3, n)`` arrays (Fortran order): column access is
        contiguous. One compiled pass (:func:`~twin_server.interpolation.kernels.pose_into`).
        """
        uu = np.ascontiguousarray(u, dtype=np.float64)
        tip = np.empty((3, uu.size))
        raw = np.empty((3, uu.size))
        second = self.path.form is OrientationForm.SECOND_POINT
        i = pose_into(uu, self.breaks, self.coef, second, tip, raw)
        if i >= 0:
            raise InterpolationError(f"the tool orientation is zero at u = {uu[i]:.9g}")
        return tip.T, raw.T


def pose_many(path: DualNurbsPath, u: Array) -> tuple[Array, Array]:
    """Tips ``(n, 3)`` m and unit orientations ``(n, 3)`` at ``u (n,)`` (one-off evaluations)."""
    return PoseEvaluator.build(path).pose(u)


@dataclass(frozen=True, eq=False)
class PathGrid:
    """The path on a uniform arc-length grid and its derivatives w.r.t. arc length.

    Attributes
    ----------
    h : float
        Grid step, m.
    s : ndarray, shape (N,)
        Arc length, m.
    d1, d2, d3 : ndarray, shape (6, N)
        ``|dq/ds|``, ``|d²q/ds²|``, ``|d³q/ds³|`` per channel (tool tip: norms of the vector
        derivatives, so ``d2[0]`` is the curvature), each the max over a sample and its
        neighbours. Units: 1, 1/m, 1/m² for the tip and linear axes; rad/m, rad/m², rad/m³ for A, C.
    curvature : ndarray, shape (N,)
        Tool-tip curvature, 1/m.
    dq, ddq : ndarray, shape (5, N)
        Signed ``dq/ds`` and ``d²q/ds²`` of the axes X, Y, Z, A, C at each point (no neighbour
        maximum): the phase-plane passes bound the tangential acceleration with them.
    rotary : RotaryCommand
        C along the path, planned near the singularity (module ``singularity``); every axis
        command of this path comes from its :meth:`~RotaryCommand.axes`.
    rotary_rate : ndarray, shape (N,)
        ``max(|dA/ds|, |dC/ds|)`` at each point (including the peaks between points found by
        resampling), rad/m: what decides whether the grid is refined.
    """

    h: float
    s: Array
    d1: Array
    d2: Array
    d3: Array
    curvature: Array
    dq: Array
    ddq: Array
    rotary: RotaryCommand
    rotary_rate: Array

    @classmethod
    def sample(
        cls,
        path: DualNurbsPath,
        evaluator: PoseEvaluator,
        table: ArcLengthTable,
        kinematics: AcHeadKinematics,
        step_m: float,
        cone_rad: float,
        tolerance_rad: float,
        refine_max: int = 1,
        max_points: int = 2_000_000,
    ) -> PathGrid:
        """Sample ``path`` every ``step_m`` (or finer: at least 8 intervals) of tip arc length.

        Within ``cone_rad`` of the C axis the commanded orientation may deviate from the
        programmed one by up to ``tolerance_rad`` (:class:`RotaryCommand`). Where A or C turn by
        more than :data:`REFINE_ROTARY_STEP_RAD` per step the whole grid is sampled again up to
        ``refine_max`` times finer (at most ``max_points`` points): the limit curve then follows
        a fast rotary turn instead of spreading its peak over whole coarse steps.
        """
        grid = cls._sample_at(path, evaluator, table, kinematics, step_m, cone_rad, tolerance_rad)
        if refine_max <= 1:
            return grid
        rate = float(grid.rotary_rate.max())
        factor = min(refine_max, math.ceil(rate * grid.h / REFINE_ROTARY_STEP_RAD))
        factor = min(factor, max(1, (max_points - 1) // grid.s.size))
        if factor <= 1:
            return grid
        return cls._sample_at(
            path, evaluator, table, kinematics, grid.h / factor, cone_rad, tolerance_rad
        )

    @classmethod
    def _sample_at(
        cls,
        path: DualNurbsPath,
        evaluator: PoseEvaluator,
        table: ArcLengthTable,
        kinematics: AcHeadKinematics,
        step_m: float,
        cone_rad: float,
        tolerance_rad: float,
    ) -> PathGrid:
        n = max(8, math.ceil(table.length_m / step_m - 1e-9))
        s = np.linspace(0.0, table.length_m, n + 1)
        h = table.length_m / n
        u = table.u_of_s(s)
        tip, ori = evaluator.pose(u)
        rotary = RotaryCommand.plan(
            s,
            ori,
            lambda sq: evaluator.pose(table.u_of_s(sq)),
            kinematics,
            cone_rad,
            tolerance_rad,
            table.u_of_s,
        )
        q = rotary.axes(s, tip, ori)
        # Channel-major (6, N): differences and reductions run along contiguous rows.
        d1 = np.empty((N_CHANNELS, n + 1))
        d2 = np.empty((N_CHANNELS, n + 1))
        d3 = np.empty((N_CHANNELS, n + 1))
        q_rows = np.ascontiguousarray(q.T)
        grid_derivatives_into(tip.T, q_rows, h, d1, d2, d3)
        dq = np.empty((N_AXES, n + 1))
        ddq = np.empty((N_AXES, n + 1))
        signed_derivatives_into(q_rows, h, dq, ddq)
        curvature = d2[0].copy()
        _refine_rotary(s, h, evaluator, table, rotary, d1, d2, d3)
        rotary_rate = np.maximum(d1[1 + Axis.A], d1[1 + Axis.C])
        for d in (d1, d2, d3):
            neighbour_max_inplace(d)
        return cls(h, s, d1, d2, d3, curvature, dq, ddq, rotary, rotary_rate)


def _refine_rotary(
    s: Array,
    h: float,
    evaluator: PoseEvaluator,
    table: ArcLengthTable,
    rotary: RotaryCommand,
    d1: Array,
    d2: Array,
    d3: Array,
) -> None:
    """Resample where A or C turn fast between grid points and raise d1..d3 to what is found.

    Near the rotary singularity C can turn by a large angle within one grid step, a peak the
    grid's differences miss. Every interval whose A or C step exceeds ``REFINE_ROTARY_STEP_RAD``,
    or whose A or C slope changes within the step by more than :data:`NARROW_TURN_FRACTION` of
    the step (a turn narrower than the grid, e.g. A through zero beside the C axis), is
    resampled (the largest steps first, at most ``max(64, N / 16)``) ``_REFINE`` times finer over
    three intervals around it, and the axis derivatives found there raise the grid's at both ends
    of the interval. The resampled axes come from the same :class:`RotaryCommand` as the grid's
    (branch nearest the planned C), without travel checks (the grid and the cycles have one).
    """
    n = s.size - 1
    # Rotary step per interval from the grid's own derivative rows (d1[4], d1[5]: A, C).
    rate = np.maximum(d1[1 + Axis.A], d1[1 + Axis.C])
    step = np.maximum(rate[:-1], rate[1:]) * h
    # Also where the slope of A or C changes by a large part of itself within one step (a
    # turn narrower than the grid: its peak rate and jerk lie between the points).
    bend = np.maximum(d2[1 + Axis.A], d2[1 + Axis.C]) * (h * h)
    bend = np.maximum(bend[:-1], bend[1:])
    narrow = (bend > NARROW_TURN_FRACTION * step) & (bend > NARROW_TURN_MIN_RAD)
    flagged = np.flatnonzero((step > REFINE_ROTARY_STEP_RAD) | narrow)
    if flagged.size == 0:
        return
    cap = max(64, n // 16)
    if flagged.size > cap:
        flagged = flagged[np.argsort(step[flagged])[-cap:]]
    start = np.clip(flagged - 1, 0, n - 3)
    m = 3 * _REFINE + 1
    hs = h / _REFINE
    s_sub = (s[start][:, None] + hs * np.arange(m)[None, :]).ravel()
    tip, ori = evaluator.pose(table.u_of_s(s_sub))
    sub = rotary.axes(s_sub, tip, ori, check_travel=False).reshape(flagged.size, m, N_AXES)
    fd1 = np.abs(sub[:, 2:] - sub[:, :-2]).max(axis=1) / (2.0 * hs)
    fd2 = np.abs(sub[:, 2:] - 2.0 * sub[:, 1:-1] + sub[:, :-2]).max(axis=1) / (hs * hs)
    fd3 = np.abs(sub[:, 4:] - 2.0 * sub[:, 3:-1] + 2.0 * sub[:, 1:-3] - sub[:, :-4]).max(axis=1) / (
        2.0 * hs**3
    )
    for d, fd in ((d1, fd1), (d2, fd2), (d3, fd3)):
        for end in (flagged, flagged + 1):
            np.maximum.at(d[1:].T, end, fd)


@dataclass(frozen=True, slots=True)
class ChannelLimits:
    """Planning limits per channel (tip, X, Y, Z, A, C), margins already applied, SI."""

    velocity: Array  # (6,)
    acceleration: Array  # (6,)
    jerk: Array  # (6,)


def limit_curve(grid: PathGrid, limits: ChannelLimits, chord_error_m: float, dt_s: float) -> Array:
    """Largest squared path speed ``x (N,)`` (m²/s²) the speed-dependent terms allow.

    The minimum of: the programmed feed (tip channel velocity), the chord-error bound
    ``v <= 2/dt sqrt(2 rho delta - delta²)`` on the largest curvature within a cycle's reach,
    per-channel velocity ``|q'| v <= v_max``, acceleration ``|q''| v² <= a_max`` and jerk
    ``|q'''| v³ <= j_max`` at constant speed (the terms that grow with speed; the tangential
    motion is bounded by :func:`phase_plane`, the jerk filter and the repairs).
    """
    with np.errstate(divide="ignore", over="ignore"):
        # Powers are monotone: take the minimum over channels first, then the power (N values).
        vv = (limits.velocity[:, None] / grid.d1).min(axis=0)
        xa = (limits.acceleration[:, None] / grid.d2).min(axis=0)
        xj = np.cbrt((limits.jerk[:, None] / grid.d3).min(axis=0))
        x = np.minimum(np.minimum(vv * vv, xa), xj * xj)
        # The chord of one cycle spans up to v dt of arc: use the largest curvature within reach.
        reach = math.ceil(float(limits.velocity[0]) * dt_s / grid.h) + 1
        kappa = maximum_filter1d(grid.curvature, 2 * reach + 1, mode="nearest")
        delta = chord_error_m
        rho = 1.0 / kappa
        sagitta_room = np.where(rho > delta, 2.0 * rho * delta - delta * delta, delta * delta)
        x_chord = 4.0 / (dt_s * dt_s) * sagitta_room
    # The programmed feed caps the planned path speed itself (d1 of the tip is 1 only to the
    # accuracy of the arc-length table).
    return np.minimum(np.minimum(x, x_chord), float(limits.velocity[0]) ** 2)


def erode(x: Array, half_width: IntArray) -> Array:
    """Each value ``x[i]`` caps the grid points within ``half_width[i]`` samples of i.

    Widths are rounded up to a geometric ladder, one minimum filter per width used.
    """
    level = np.minimum(np.searchsorted(_WIDTH_LEVELS, half_width), _WIDTH_LEVELS.size - 1)
    present = np.flatnonzero(np.bincount(level))
    if present.size == 1:
        k = int(_WIDTH_LEVELS[present[0]])
        return minimum_filter1d(x, 2 * k + 1, mode="nearest") if k else x.copy()
    out = x.copy()
    for li in present:
        k = int(_WIDTH_LEVELS[li])
        if k == 0:
            continue
        vals = np.where(level == li, x, np.inf)
        np.minimum(out, minimum_filter1d(vals, 2 * k + 1, mode="nearest"), out=out)
    return out


def phase_plane(grid: PathGrid, limits: ChannelLimits, x_cap: Array, share: Array) -> Array:
    """Fastest squared speed ``x (N,)`` under ``x_cap (N,)`` whose tangential acceleration keeps
    every axis and the tool tip within ``share (N,)`` times its acceleration limit, at rest at
    both ends (:func:`~twin_server.interpolation.kernels.phase_plane_into`).

    Per axis the bound is signed, ``|q'' v² + q' a_t| <= a_max`` at the actual speed (the
    constraint TOPP-RA holds), so the path's own curvature may help to brake or to accelerate;
    the tool tip keeps the norm of its acceleration (:data:`TIP_CHORDS`).
    """
    x = np.empty(x_cap.size)
    controllable = np.empty(x_cap.size)
    phase_plane_into(
        np.ascontiguousarray(x_cap),
        grid.dq,
        grid.ddq,
        grid.curvature,
        np.ascontiguousarray(limits.acceleration[1:]),
        float(limits.acceleration[0]),
        CHORD_U,
        CHORD_K,
        np.ascontiguousarray(share),
        grid.h,
        controllable,
        x,
    )
    return x


def sample_in_time(s: Array, x: Array, dt_s: float, max_cycles: int) -> Array:
    """Positions ``(K + 1,)`` at t = k dt of the profile ``x(s)`` (constant acceleration per cell).

    Raises
    ------
    InterpolationError
        The profile stops inside the path or would need more than ``max_cycles`` cycles.
    """
    v = np.sqrt(x)
    h = s[1] - s[0]
    vsum = v[:-1] + v[1:]
    if not np.all(vsum > 0.0):
        i = int(np.argmax(~(vsum > 0.0)))
        raise InterpolationError(
            f"the feed limit vanishes at s = {s[i] * 1e3:.6g} mm: the path cannot be traversed "
            "(check for a tool orientation passing the rotary singularity)"
        )
    cell_t = 2.0 * h / vsum
    t = np.concatenate(([0.0], np.cumsum(cell_t)))
    k_end = math.ceil(t[-1] / dt_s)
    if k_end > max_cycles:
        raise InterpolationError(
            f"the schedule needs {k_end} cycles, more than max_cycles = {max_cycles}"
        )
    out = np.empty(k_end + 1)
    sample_into(s, x, v, t, cell_t, h, dt_s, out)
    return out


def jerk_filter(s_k: Array, m: int) -> Array:
    """Moving average of ``m`` samples over positions at rest outside: ``(K + 1,) -> (K + m,)``.

    Computed on the increments, so no long sums lose precision (compiled:
    :func:`~twin_server.interpolation.kernels.moving_average_into`). A profile whose second
    differences are at most ``a dt²`` leaves with third differences at most ``2 a dt² / m``.
    """
    out = np.empty(s_k.size + m - 1)
    moving_average_into(np.ascontiguousarray(s_k, dtype=np.float64), m, out)
    return out


def binding_limit(
    grid: PathGrid, limits: ChannelLimits, chord_error_m: float, dt_s: float, i: int
) -> tuple[str | None, str]:
    """The term of :func:`limit_curve` that sets the speed at grid point ``i``: its channel
    (``"axis C"``, ``"tool tip"``; ``None`` for the programmed feed and the chord error) and the
    term in words."""
    names = ("tool tip", "axis X", "axis Y", "axis Z", "axis A", "axis C")
    units = ("m", "m", "m", "m", "rad", "rad")
    feed = float(limits.velocity[0])
    cands: list[tuple[float, str, str | None]] = [
        (feed, f"the programmed feed {feed * 1e3:.6g} mm/s", None)
    ]
    for ch in range(N_CHANNELS):
        d1, d2, d3 = grid.d1[ch, i], grid.d2[ch, i], grid.d3[ch, i]
        u = units[ch]
        if ch > 0 and d1 > 0.0:
            v = float(limits.velocity[ch])
            cands.append((v / d1, f"{names[ch]} velocity {v:.6g} {u}/s", names[ch]))
        if d2 > 0.0:
            a = float(limits.acceleration[ch])
            cands.append((math.sqrt(a / d2), f"{names[ch]} acceleration {a:.6g} {u}/s²", names[ch]))
        if d3 > 0.0:
            j = float(limits.jerk[ch])
            cands.append((float(np.cbrt(j / d3)), f"{names[ch]} jerk {j:.6g} {u}/s³", names[ch]))
    kappa = float(grid.curvature[i])
    if kappa > 0.0 and 1.0 / kappa > chord_error_m:
        rho = 1.0 / kappa
        v_chord = 2.0 / dt_s * math.sqrt(2.0 * rho * chord_error_m - chord_error_m**2)
        cands.append((v_chord, f"the chord error {chord_error_m * 1e6:.6g} µm", None))
    v, text, channel = min(cands, key=lambda c: c[0])
    return channel, f"{text} (speed there {v * 1e3:.6g} mm/s)"


def tangential_jerk_room(grid: PathGrid, limits: ChannelLimits) -> Array:
    """Tangential jerk ``(N,)`` m/s³ that the term ``q' j_t`` of every channel allows,
    ``min_c j_c / |q'_c|`` (at most the tool tip's own limit), the smallest over each point and
    its two neighbours: the jerk of the speed shaping (:func:`jerk_shape`)."""
    with np.errstate(divide="ignore"):
        room = (limits.jerk[:, None] / grid.d1).min(axis=0)
    np.minimum(room, float(limits.jerk[0]), out=room)
    return minimum_filter1d(room, 3, mode="nearest")


def round_peaks(x: Array, h: float, bend: Array) -> Array:
    """The largest profile under ``x (N,)`` whose second derivative in s stays above
    ``-bend (N,)`` (m/s² per m): a morphological opening of ``x`` by parabolas.

    Only where ``x`` bends more than that (and within the reach of the parabola that rounds
    the sharpest corner there) is anything computed; see :func:`_opening`.
    """
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    flagged = np.flatnonzero(d2 < -bend[1:-1] * (h * h)) + 1
    if flagged.size == 0:
        return x.copy()
    n = x.size
    # A corner between slopes at most 2 max|x'| apart is rounded within 2 max|x'| / bend.
    slope = float(np.abs(np.diff(x)).max()) / h
    reach = np.ceil(2.0 * slope / (bend[flagged] * h)).astype(np.int64) + 2
    windows = _merged_windows(flagged - reach, flagged + reach, n)
    top = float(bend.max())
    if windows.shape[0] > MAX_WINDOWS or int((windows[:, 1] - windows[:, 0]).sum()) > n // 2:
        return _opening(x, h, bend, top)
    out = x.copy()
    for lo, hi in windows:
        out[lo : hi + 1] = _opening(x[lo : hi + 1], h, bend[lo : hi + 1], top)
    return out


def _merged_windows(start: IntArray, end: IntArray, n: int) -> IntArray:
    """Index ranges ``(k, 2)`` (inclusive ends, clipped to ``0..n-1``, in order) covering the
    union of ``[start[i], end[i]]``."""
    order = np.argsort(start, kind="stable")
    start = np.clip(start[order], 0, n - 1)
    end = np.maximum.accumulate(np.clip(end[order], 0, n - 1))
    new = np.concatenate(([True], start[1:] > end[:-1] + 1))
    first = np.flatnonzero(new)
    last = np.concatenate((first[1:] - 1, [start.size - 1]))
    return np.column_stack((start[first], end[last]))


def _opening(x: Array, h: float, bend: Array, top: float) -> Array:
    """:func:`round_peaks` over all of ``x``: an opening by two lower envelopes of parabolas
    (:func:`~twin_server.interpolation.kernels.parabolic_erosion_into`) per rung of a ladder
    from ``top`` down, :data:`BEND_LADDER` apart, each point taking the rung at or below its
    own ``bend`` (where the rung changes, the result may step: the departure curves after it
    smooth that, the repairs check it). Compiled:
    :func:`~twin_server.interpolation.kernels.ladder_opening_into`."""
    out = np.empty(x.size)
    ladder_opening_into(
        np.ascontiguousarray(x), np.ascontiguousarray(bend), top, h, BEND_LADDER, out
    )
    return out


def jerk_shape(
    grid: PathGrid, limits: ChannelLimits, x: Array, cap: Array, share: Array, jerk: Array
) -> Array:
    """The phase-plane profile ``x (N,)`` lowered so that its tangential acceleration changes
    at most at ``jerk (N,)`` m/s³, then the phase-plane passes again under ``cap (N,)`` and
    ``share (N,)`` where that changed anything (docs/interpolation.md, "Jerk shaping").

    Every rise and fall (both sides of each speed minimum, rest at the ends included) is capped
    by the jerk-limited departure curve (:func:`~twin_server.interpolation.kernels.dip_caps_into`),
    every peak and every entry into a plateau rounded (:func:`round_peaks`, bend ``2 j / v``),
    and the rises and falls capped once more (the rounding joins parabolas with corners).
    """
    acc = float(limits.acceleration[0])
    shaped = np.empty_like(x)
    dip_caps_into(x, jerk, acc, grid.h, shaped)
    # jerk = v da/ds = v x''/2: the bend of x allowed at the speed before rounding.
    bend = minimum_filter1d(2.0 * jerk / np.maximum(np.sqrt(shaped), 1e-4), 3, mode="nearest")
    rounded = round_peaks(shaped, grid.h, bend)
    dip_caps_into(rounded, jerk, acc, grid.h, shaped)
    np.minimum(shaped, cap, out=shaped)
    return _replan(grid, limits, x, shaped, share)


def _replan(grid: PathGrid, limits: ChannelLimits, x: Array, cap: Array, share: Array) -> Array:
    """The phase-plane passes under ``cap (N,)`` (at most the feasible profile ``x (N,)``), run
    only over the stretches where ``cap`` is below ``x``, each widened to the nearest points
    where ``x`` rests on ``cap`` (or to the path's ends), so the stretches join ``x`` without a
    jump; the whole path when there are many stretches or a stretch does not join."""
    n = x.size
    changed = np.flatnonzero(cap < x * (1.0 - 1e-12))
    if changed.size == 0:
        return x
    if n <= WINDOWS_MIN_POINTS:
        return phase_plane(grid, limits, cap, share)
    on_cap = np.flatnonzero(x >= cap * (1.0 - 1e-9))
    runs = _merged_windows(changed, changed, n)
    if runs.shape[0] > MAX_WINDOWS:
        return phase_plane(grid, limits, cap, share)
    # Widen each run to the last resting point before it and the first after it.
    left = np.searchsorted(on_cap, runs[:, 0]) - 1
    right = np.searchsorted(on_cap, runs[:, 1], side="right")
    lo = np.where(left >= 0, on_cap[np.maximum(left, 0)], 0)
    hi = np.where(right < on_cap.size, on_cap[np.minimum(right, on_cap.size - 1)], n - 1)
    windows = _merged_windows(lo, hi, n)
    if int((windows[:, 1] - windows[:, 0]).sum()) > n // 2:
        return phase_plane(grid, limits, cap, share)
    out = x.copy()
    controllable = np.empty(n)
    acc_axes = np.ascontiguousarray(limits.acceleration[1:])
    capc = np.ascontiguousarray(cap)
    sharec = np.ascontiguousarray(share)
    for a, b in windows:
        x_lo = float(x[a]) if a > 0 else 0.0
        x_hi = float(x[b]) if b < n - 1 else 0.0
        phase_plane_range_into(
            capc,
            grid.dq,
            grid.ddq,
            grid.curvature,
            acc_axes,
            float(limits.acceleration[0]),
            CHORD_U,
            CHORD_K,
            sharec,
            grid.h,
            int(a),
            int(b),
            x_lo,
            x_hi,
            controllable,
            out,
        )
        if controllable[a] < x_lo * (1.0 - 1e-9) or out[b] < x_hi * (1.0 - 1e-9):
            return phase_plane(grid, limits, cap, share)
    return out
