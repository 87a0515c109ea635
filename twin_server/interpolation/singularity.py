"""The rotary singularity: near A = a0 the C command follows a smooth curve of its own.

Inside a cone of half-angle ``singularity_cone_rad`` around the C axis the commanded tool
orientation may deviate from the programmed one by at most ``orientation_tolerance_rad``, so that
C does not have to spin (docs/interpolation.md, "The rotary singularity"). There C is the
smoothest curve in s (least squared second and first differences, a sparse QP) that stays inside
the band the tolerance allows; A follows by projecting the programmed orientation onto the plane
C selects, and X, Y, Z keep the tool tip exact. Outside the cones C is the inverse kinematics, on
the branch nearest the planned C curve, so C flips by a half turn only where the path makes it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import piqp  # type: ignore[import-untyped]  # no stubs or py.typed marker
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.interpolate import BSpline, make_interp_spline

from shared.axes import N_AXES, Axis
from shared.kinematics import AcHeadKinematics

Array = NDArray[np.float64]
PoseAt = Callable[[Array], tuple[Array, Array]]

PIN_POINTS = 6
"""Grid points beyond each cone edge where the planned C equals the inverse kinematics (a smooth
hand-over from the planned curve to the inverse kinematics)."""
FINE_STEPS = 8
"""Sub-steps per grid step of the grid the C curve is planned on inside a cone."""
AZIMUTH_STEP_RAD = 0.02
"""Largest change of the programmed C between planning points where the band is narrow."""
MAX_FINE_POINTS = 60_000
"""Bound on the planning grid of one cone (long stretches near vertical get fewer sub-steps)."""
BAND_SHARE = 0.9
"""The planned C keeps within this share of the tolerance at its planning points; the rest
covers the pose between them (the per-cycle deviation is measured exactly)."""
SLOPE_LENGTH_M = 0.01
"""The QP minimises the integral of C''² + C'² / SLOPE_LENGTH_M² over s: mostly smoothness,
and of two equally smooth curves the one that turns C less."""
_RIDGE = 1e-12


def tilt_and_azimuth(ori: Array) -> tuple[Array, Array]:
    """Tilt from the C axis ``(n,)`` and principal physical C ``(n,)`` of unit orientations."""
    oi, oj, ok = ori[:, 0], ori[:, 1], ori[:, 2]
    return np.arctan2(np.hypot(oi, oj), -ok), np.arctan2(-oi, oj)


@dataclass(frozen=True, eq=False)
class SingularRegion:
    """One stretch of path near the singularity with its planned C.

    Attributes
    ----------
    s_lo_m, s_hi_m : float
        Arc-length range, m (cone plus :data:`PIN_POINTS` grid points on each side).
    c_rad : BSpline
        Planned physical C (C - c0) over the range, rad, C² in s.
    """

    s_lo_m: float
    s_hi_m: float
    c_rad: BSpline


@dataclass(frozen=True, eq=False)
class RotaryCommand:
    """C along the path: the planned curve inside the cones, inverse kinematics elsewhere.

    Attributes
    ----------
    kinematics : AcHeadKinematics
    s_grid : ndarray, shape (N,)
        Arc lengths of the path grid, m.
    c_grid : ndarray, shape (N,)
        Physical C on the grid (lifted, continuous): the reference each sample's branch is chosen
        nearest to.
    regions : tuple of SingularRegion
        The stretches near the singularity, in order of s.
    """

    kinematics: AcHeadKinematics
    s_grid: Array
    c_grid: Array
    regions: tuple[SingularRegion, ...]

    @classmethod
    def plan(
        cls,
        s: Array,
        ori: Array,
        pose_at: PoseAt,
        kinematics: AcHeadKinematics,
        cone_rad: float,
        tolerance_rad: float,
    ) -> RotaryCommand:
        """Plan C on the grid ``s (N,)`` with programmed orientations ``ori (N, 3)``.

        ``pose_at(s)`` gives tips and orientations at other arc lengths (the finer planning grid
        inside the cones).
        """
        period = math.pi if kinematics.negative_tilt_allowed else 2.0 * math.pi
        tilt, c_p = tilt_and_azimuth(ori)
        n = s.size
        runs = _runs(tilt < cone_rad)
        spans: list[list[int]] = []
        for i0, i1 in runs:
            lo, hi = max(0, i0 - PIN_POINTS), min(n - 1, i1 + PIN_POINTS)
            if spans and lo <= spans[-1][1]:
                spans[-1][1] = hi
            else:
                spans.append([lo, hi])
        lifted = np.empty(n)
        regions: list[SingularRegion] = []
        pos = 0
        for a, b in spans:
            if a > pos:
                _unwrap_piece(c_p, lifted, pos, a, period, start=not regions)
            anchor = float(lifted[a]) if a > 0 else None
            step = np.linalg.norm(np.diff(ori[a : b + 1], axis=0), axis=1).max(initial=0.0)
            rate = float(step) / float(s[1] - s[0])  # largest |dO/ds| in the stretch, rad/m
            region = _plan_region(
                s, a, b, n, anchor, pose_at, period, cone_rad, tolerance_rad, rate
            )
            regions.append(region)
            lifted[a : b + 1] = region.c_rad(s[a : b + 1])
            pos = b
        if not spans:
            _unwrap_piece(c_p, lifted, 0, n - 1, period, start=True)
        elif pos < n - 1:
            _unwrap_piece(c_p, lifted, pos, n - 1, period, start=False)
        return cls(kinematics, s, lifted, tuple(regions))

    def axes(self, s: Array, tip: Array, ori: Array, *, check_travel: bool = True) -> Array:
        """Axis commands ``(n, 5)`` at arc lengths ``s (n,)`` for programmed poses ``(n, 3)``.

        Samples need not be ordered (the branch of each is chosen against :attr:`c_grid`).
        """
        kin = self.kinematics
        period = math.pi if kin.negative_tilt_allowed else 2.0 * math.pi
        oi, oj, ok = ori[:, 0], ori[:, 1], ori[:, 2]
        ref = np.interp(s, self.s_grid, self.c_grid)
        c = np.arctan2(-oi, oj)
        c += period * np.round((ref - c) / period)
        singular = np.hypot(oi, oj) < math.sin(kin.singular_tol_rad)
        if np.any(singular):
            c[singular] = ref[singular]
        for region in self.regions:
            inside = np.flatnonzero((s >= region.s_lo_m) & (s <= region.s_hi_m))
            if inside.size:
                c[inside] = region.c_rad(s[inside])
        sc, cc = np.sin(c), np.cos(c)
        a = np.arctan2(-oi * sc + oj * cc, -ok)
        if not kin.negative_tilt_allowed:
            np.maximum(a, 0.0, out=a)
        sa, ca = np.sin(a), np.cos(a)
        length = kin.tool_length_m
        q = np.empty((s.size, N_AXES))
        q[:, Axis.X] = tip[:, 0] + kin.x0_m - length * sa * sc
        q[:, Axis.Y] = tip[:, 1] + kin.y0_m + length * sa * cc
        q[:, Axis.Z] = tip[:, 2] + kin.z0_m - length * ca
        q[:, Axis.A] = a + kin.a0_rad
        q[:, Axis.C] = c + kin.c0_rad
        if check_travel:
            kin.check_travel(q)
        return q

    def commanded_orientation(self, q: Array) -> Array:
        """Unit tool orientations ``(n, 3)`` the axis commands ``q (n, 5)`` give (Eq. 3)."""
        a = q[:, Axis.A] - self.kinematics.a0_rad
        c = q[:, Axis.C] - self.kinematics.c0_rad
        sa = np.sin(a)
        return np.column_stack([-sa * np.sin(c), sa * np.cos(c), -np.cos(a)])


def deviation_rad(programmed: Array, commanded: Array) -> Array:
    """Angle ``(n,)`` rad between programmed and commanded unit orientations ``(n, 3)``."""
    cross = np.cross(programmed, commanded)
    dot = np.einsum("ij,ij->i", programmed, commanded)
    return np.arctan2(np.linalg.norm(cross, axis=1), dot)


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Inclusive index ranges of the runs of True in ``mask``."""
    if not np.any(mask):
        return []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return [(int(i), int(j) - 1) for i, j in zip(edges[::2], edges[1::2], strict=True)]


def _unwrap_piece(
    c_p: Array, lifted: Array, i0: int, i1: int, period: float, *, start: bool
) -> None:
    """Unwrap ``c_p[i0:i1+1]`` into ``lifted``, continuing from ``lifted[i0]`` unless ``start``."""
    piece = np.unwrap(c_p[i0 : i1 + 1], period=period)
    if not start:
        piece += period * round((lifted[i0] - piece[0]) / period)
    lifted[i0 : i1 + 1] = piece


def _plan_region(
    s: Array,
    a: int,
    b: int,
    n: int,
    anchor: float | None,
    pose_at: PoseAt,
    period: float,
    cone_rad: float,
    tolerance_rad: float,
    rate: float,
) -> SingularRegion:
    """The smoothest C over grid points ``a..b`` within the band the tolerance allows.

    The planning grid resolves the programmed C where the band is narrow: with the orientation
    turning at up to ``rate`` rad/m, C turns at most ``rate / tilt`` < ``rate / tolerance``
    there, so a step of ``AZIMUTH_STEP_RAD * tolerance / rate`` moves it by at most
    ``AZIMUTH_STEP_RAD`` (and at least :data:`FINE_STEPS` steps per grid step).
    """
    h = float(s[1] - s[0])
    step = h / FINE_STEPS
    if rate > 0.0:
        step = min(step, AZIMUTH_STEP_RAD * tolerance_rad / rate)
    count = min(MAX_FINE_POINTS, max(b - a, math.ceil((s[b] - s[a]) / step)))
    sf = np.linspace(s[a], s[b], count + 1)
    _, ori = pose_at(sf)
    tilt, c_f = tilt_and_azimuth(ori)
    m = sf.size
    tol = BAND_SHARE * tolerance_rad
    free = tilt <= tol
    with np.errstate(divide="ignore", invalid="ignore"):
        width = np.arcsin(np.minimum(1.0, math.sin(tol) / np.sin(tilt)))
    width[tilt >= cone_rad] = 0.0
    pin = math.ceil(PIN_POINTS * h / (sf[1] - sf[0]))
    if a > 0:
        width[:pin] = 0.0
        free[:pin] = False
    if b < n - 1:
        width[m - pin :] = 0.0
        free[m - pin :] = False
    # Centre line: the programmed C, lifted run by run (each run of constrained points on the
    # branch nearest the previous one: the least rotation across a free stretch).
    centre = np.full(m, np.nan)
    prev = anchor
    for i0, i1 in _runs(~free):
        piece = np.unwrap(c_f[i0 : i1 + 1], period=period)
        if prev is not None:
            piece += period * round((prev - piece[0]) / period)
        centre[i0 : i1 + 1] = piece
        prev = float(piece[-1])
    known = ~np.isnan(centre)
    if not np.any(known):  # near vertical throughout: hold C
        c = np.full(m, 0.0 if anchor is None else anchor)
    else:
        idx = np.flatnonzero(known)
        centre = np.interp(np.arange(m), idx, centre[idx])
        hf = float(sf[1] - sf[0])
        c = centre + _smooth_offset(centre, np.where(free, np.inf, width), hf)
    spline = make_interp_spline(sf, c, k=3)
    return SingularRegion(float(s[a]), float(s[b]), spline)


def _smooth_offset(centre: Array, width: Array, step_m: float) -> Array:
    """Offset ``y (m,)``, ``|y| <= width``, minimising the integral of c''² + c'² / SLOPE_LENGTH²
    of ``c = centre + y`` sampled every ``step_m`` (differences; the cost is scaled by step³).

    Points of zero width are fixed (eliminated from the QP: an interior-point solver handles
    equal bounds poorly); infinite widths are free.
    """
    m = centre.size
    y = np.zeros(m)
    move = np.flatnonzero(width > 1e-12)
    if m < 3 or move.size == 0:
        return y
    d2 = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(m - 2, m), format="csc")
    d1 = sp.diags([-1.0, 1.0], [0, 1], shape=(m - 1, m), format="csc")
    slope = (step_m / SLOPE_LENGTH_M) ** 2
    full = (d2.T @ d2 + slope * (d1.T @ d1)).tocsr()
    q = (full @ centre)[move]
    p = (full[move][:, move] + _RIDGE * sp.eye(move.size)).tocsc()
    w = width[move]
    lo = np.where(np.isfinite(w), -w, -np.inf)
    hi = np.where(np.isfinite(w), w, np.inf)
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 1e-10
    solver.settings.max_iter = 200
    solver.setup(p, q, None, None, None, None, None, lo, hi)
    status = solver.solve()
    x = np.asarray(solver.result.x, dtype=np.float64)
    if status != piqp.PIQP_SOLVED or not np.all(np.isfinite(x)):
        return y  # the programmed C itself: always within the band
    y[move] = np.clip(x, lo, hi)
    return y
