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
from dataclasses import dataclass, field

import numpy as np
import piqp  # type: ignore[import-untyped]  # no stubs or py.typed marker
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.interpolate import BSpline, make_interp_spline

from shared.axes import N_AXES, Axis
from shared.errors import KinematicsError
from shared.kinematics import AcHeadKinematics
from twin_server.interpolation.kernels import axes_into

Array = NDArray[np.float64]
PoseAt = Callable[[Array], tuple[Array, Array]]
UOfS = Callable[[Array], Array]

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
_NO_FIXED = np.empty(0)  # no sample of a call lies in a planned stretch
_NO_TRAVEL = (np.full(N_AXES, -np.inf), np.full(N_AXES, np.inf))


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
    u_of_s : callable or None
        Path parameter of arc lengths (named in travel errors), when known.
    """

    kinematics: AcHeadKinematics
    s_grid: Array
    c_grid: Array
    regions: tuple[SingularRegion, ...]
    u_of_s: UOfS | None = None
    _geometry: Array = field(init=False, repr=False)
    _travel: tuple[Array, Array] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        kin = self.kinematics
        object.__setattr__(self, "_geometry", np.asarray(kin.geometry, dtype=np.float64))
        travel = (
            np.asarray(kin.travel_min, dtype=np.float64),
            np.asarray(kin.travel_max, dtype=np.float64),
        )
        object.__setattr__(self, "_travel", travel)

    @classmethod
    def plan(
        cls,
        s: Array,
        ori: Array,
        pose_at: PoseAt,
        kinematics: AcHeadKinematics,
        cone_rad: float,
        tolerance_rad: float,
        u_of_s: UOfS | None = None,
    ) -> RotaryCommand:
        """Plan C on the grid ``s (N,)`` with programmed orientations ``ori (N, 3)``.

        ``pose_at(s)`` gives tips and orientations at other arc lengths (the finer planning grid
        inside the cones); ``u_of_s(s)`` the path parameter, for errors that say where.
        The whole C curve is moved by the whole turns (half turns with the A sign flipped, when
        negative tilt is reachable) that bring it inside C's travel, the fewest from the
        principal start; :class:`KinematicsError` when none does.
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
        shift = _travel_shift(s, ori, lifted, kinematics, period, u_of_s)
        if shift != 0.0:
            lifted += shift
            regions = [
                SingularRegion(r.s_lo_m, r.s_hi_m, BSpline(r.c_rad.t, r.c_rad.c + shift, r.c_rad.k))
                for r in regions
            ]
        return cls(kinematics, s, lifted, tuple(regions), u_of_s)

    def axes(self, s: Array, tip: Array, ori: Array, *, check_travel: bool = True) -> Array:
        """Axis commands ``(n, 5)`` at arc lengths ``s (n,)`` for programmed poses ``(n, 3)``.

        Samples need not be ordered (the branch of each is chosen against :attr:`c_grid`).
        """
        kin = self.kinematics
        period = math.pi if kin.negative_tilt_allowed else 2.0 * math.pi
        ref = np.interp(s, self.s_grid, self.c_grid)
        c_fixed = _NO_FIXED
        for region in self.regions:
            inside = np.flatnonzero((s >= region.s_lo_m) & (s <= region.s_hi_m))
            if inside.size:
                if c_fixed is _NO_FIXED:
                    c_fixed = np.full(s.size, np.nan)
                c_fixed[inside] = region.c_rad(s[inside])
        q = np.empty((s.size, N_AXES))
        if check_travel:
            lo, hi = self._travel
        else:
            lo, hi = _NO_TRAVEL
        bad = axes_into(
            tip,
            ori,
            ref,
            c_fixed,
            period,
            kin.negative_tilt_allowed,
            math.sin(kin.singular_tol_rad),
            self._geometry,
            lo,
            hi,
            q,
        )
        if bad >= 0:
            _check_travel(
                q[bad // N_AXES : bad // N_AXES + 1], s[bad // N_AXES :], kin, self.u_of_s
            )
        return q

    def commanded_orientation(self, q: Array) -> Array:
        """Unit tool orientations ``(n, 3)`` the axis commands ``q (n, 5)`` give (Eq. 3)."""
        a = q[:, Axis.A] - self.kinematics.a0_rad
        c = q[:, Axis.C] - self.kinematics.c0_rad
        sa = np.sin(a)
        return np.column_stack([-sa * np.sin(c), sa * np.cos(c), -np.cos(a)])


def _where(s_m: float, u_of_s: UOfS | None) -> str:
    """``s = ... mm`` and, when known, ``(path parameter u = ...)``."""
    text = f"s = {s_m * 1e3:.4f} mm"
    if u_of_s is not None:
        text += f" (path parameter u = {float(u_of_s(np.array([s_m]))[0]):.9g})"
    return text


def _check_travel(q: Array, s: Array, kin: AcHeadKinematics, u_of_s: UOfS | None) -> None:
    """Raise :class:`KinematicsError` for the first sample of ``q (n, 5)`` outside travel,
    naming the axis, its value, the travel and the place on the path."""
    lo = np.asarray(kin.travel_min)
    hi = np.asarray(kin.travel_max)
    bad = (q < lo) | (q > hi)
    if not np.any(bad):
        return
    i, ax = (int(v) for v in np.argwhere(bad)[0])
    rotary = ax in (Axis.A, Axis.C)
    scale, unit = (180.0 / math.pi, "deg") if rotary else (1e3, "mm")
    raise KinematicsError(
        f"axis {Axis(ax).name} = {q[i, ax] * scale:.6g} {unit} outside travel "
        f"[{lo[ax] * scale:.6g}, {hi[ax] * scale:.6g}] {unit} at {_where(float(s[i]), u_of_s)}"
    )


def _travel_shift(
    s: Array,
    ori: Array,
    lifted: Array,
    kin: AcHeadKinematics,
    period: float,
    u_of_s: UOfS | None,
) -> float:
    """The multiple of ``period`` that moves the C curve ``lifted (N,)`` into C's travel.

    Of the shifts that keep C (and, for an odd number of half turns, the A of the flipped sign)
    inside travel the smallest is taken. Raises :class:`KinematicsError` when the curve spans
    more than the travel or no shift fits, naming where C is lowest and highest.
    """
    lo_c = kin.travel_min[Axis.C] - kin.c0_rad
    hi_c = kin.travel_max[Axis.C] - kin.c0_rad
    c_min, c_max = float(lifted.min()), float(lifted.max())
    k_lo = math.ceil((lo_c - c_min) / period - 1e-12)
    k_hi = math.floor((hi_c - c_max) / period + 1e-12)
    candidates = sorted(range(k_lo, k_hi + 1), key=lambda k: (abs(k), k))
    if candidates and candidates[0] == 0:
        return 0.0
    a_lo = kin.travel_min[Axis.A] - kin.a0_rad
    a_hi = kin.travel_max[Axis.A] - kin.a0_rad
    a = np.arctan2(-ori[:, 0] * np.sin(lifted) + ori[:, 1] * np.cos(lifted), -ori[:, 2])
    a_min, a_max = float(a.min()), float(a.max())
    for k in candidates:
        flipped = period < 2.0 * math.pi and k % 2 == 1
        lo_a, hi_a = (-a_max, -a_min) if flipped else (a_min, a_max)
        if lo_a >= a_lo and hi_a <= a_hi:
            return k * period
    deg = 180.0 / math.pi
    i_min, i_max = int(np.argmin(lifted)), int(np.argmax(lifted))
    travel = f"[{kin.travel_min[Axis.C] * deg:.6g}, {kin.travel_max[Axis.C] * deg:.6g}] deg"
    if not candidates:
        why = (
            f"C must turn through {(c_max - c_min) * deg:.6g} deg along the path, more than its "
            f"travel {travel} allows (unwound on the branch that never flips)"
        )
    else:
        why = f"no whole turn of C fits its travel {travel} with A inside its travel"
    raise KinematicsError(
        f"axis C outside travel: {why}; C is lowest at {_where(float(s[i_min]), u_of_s)} "
        f"and highest at {_where(float(s[i_max]), u_of_s)}"
    )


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
