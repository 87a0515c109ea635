"""Fitting dual NURBS to programmed poses: least squares on one knot vector, refined to tolerance.

Two jobs, one mechanism (``scipy.interpolate.make_lsq_spline`` with knots inserted where the error
is too large):

- :func:`fit_poses`: a G01 polyline of tool tips and orientations becomes a cubic B-spline pair;
- :func:`fit_orientation`: the rotary-axis NURBS A(u), C(u) of a G06.2 program becomes an
  orientation-vector curve on the tool-tip curve's knots and weights (the tip curve stays exact;
  knots are inserted into it by Boehm's algorithm where the orientation needs them).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BSpline, make_interp_spline, make_lsq_spline

from shared.contour import angle_between_many
from twin_server.toolpath.model import FitReport, span_samples
from twin_server.toolpath.nurbs import Nurbs, ToolpathError

Array = NDArray[np.float64]

DEFAULT_TIP_TOLERANCE_M = 1e-6
"""Default largest tool-tip fit error at the programmed points: 1 µm."""
DEFAULT_ORIENTATION_TOLERANCE_RAD = 1e-4
"""Default largest orientation fit error: 0.1 mrad (0.0057 deg, a 7.5 µm pivot shift at 75 mm)."""
DEFAULT_CHORD_DEVIATION_M = 50e-6
"""Largest distance a smoothed G01 path may leave a programmed straight move (at its middle),
m: 50 µm, the order of a finishing CAM tolerance. A polygon with sharp corners (a roughing
program, a pocket outline) exceeds it and is refused rather than silently rounded off."""
REORIENTATION_LENGTH_M_PER_RAD = 0.01
"""In the parameterisation of a polyline, 1 rad of re-orientation counts as 10 mm of tip travel, so
moves that only turn the tool still get a parameter interval."""
_MAX_REFINEMENTS = 60
_ORIENTATION_SAMPLES_PER_SPAN = 16


def parameterize(tips_m: Array, orientations: Array) -> Array:
    """Parameters ``(m,)`` in [0, 1] by accumulated pose distance.

    The distance of two consecutive poses is ``sqrt(|dP|^2 + (rho * dtheta)^2)`` with
    ``rho`` = :data:`REORIENTATION_LENGTH_M_PER_RAD`; consecutive equal poses must be removed.
    """
    step = np.hypot(
        np.linalg.norm(np.diff(tips_m, axis=0), axis=1),
        REORIENTATION_LENGTH_M_PER_RAD * angle_between_many(orientations[:-1], orientations[1:]),
    )
    u = np.concatenate([[0.0], np.cumsum(step)])
    return u / u[-1]


def _span_index(knots: Array, u: Array) -> Array:
    """Index k of the non-empty span ``knots[k] <= u < knots[k+1]`` (the last one at the end)."""
    last = int(np.searchsorted(knots, knots[-1], side="left")) - 1
    return np.minimum(np.searchsorted(knots, u, side="right") - 1, last)


def _split_points(knots: Array, u: Array, bad: Array) -> Array:
    """New knots: one between the middle two data sites of every span holding a bad site."""
    span = _span_index(knots, u)
    new = []
    for s in np.unique(span[bad]):
        sites = u[span == s]
        if sites.size >= 2:
            mid = sites.size // 2
            new.append(0.5 * (sites[mid - 1] + sites[mid]))
    return np.asarray(new)


def fit_poses(
    tips_m: Array,
    orientations: Array,
    *,
    tip_tolerance_m: float = DEFAULT_TIP_TOLERANCE_M,
    orientation_tolerance_rad: float = DEFAULT_ORIENTATION_TOLERANCE_RAD,
    degree: int = 3,
) -> tuple[Nurbs, Nurbs, FitReport]:
    """Fit a tool-tip and an orientation B-spline on one knot vector to a sequence of poses.

    Starts with about one knot span per 16 poses and inserts knots in every span where a pose
    misses a tolerance until all poses meet both; if a span can no longer be split the curves
    interpolate the poses instead (exact at the points).

    Parameters
    ----------
    tips_m : ndarray, shape (m, 3)
        Programmed tool tips, m; consecutive equal poses removed, m >= 2.
    orientations : ndarray, shape (m, 3)
        Programmed unit orientations (tip towards pivot).
    tip_tolerance_m, orientation_tolerance_rad : float
        Largest allowed error at the programmed poses.
    degree : int
        Degree of the curves (lowered to m - 1 for very short programs).

    Returns
    -------
    tip, orientation : Nurbs
        Plain B-splines (weights 1) on the same knots; ``orientation`` is in the vector form.
    report : FitReport
    """
    m = tips_m.shape[0]
    p = min(degree, m - 1)
    u = parameterize(tips_m, orientations)
    values = np.hstack([tips_m, orientations])
    n_interior = max(0, min(m - p - 1, (m - 1) // 16))
    interior = np.quantile(u, np.linspace(0.0, 1.0, n_interior + 2)[1:-1])
    knots = np.concatenate([np.zeros(p + 1), interior, np.ones(p + 1)])
    spline: BSpline | None = None
    for _ in range(_MAX_REFINEMENTS):
        try:
            spline = make_lsq_spline(u, values, knots, k=p)
        except (np.linalg.LinAlgError, ValueError):
            spline = None
            break
        fitted = spline(u)
        bad = (np.linalg.norm(fitted[:, :3] - tips_m, axis=1) > tip_tolerance_m) | (
            angle_between_many(fitted[:, 3:], orientations) > orientation_tolerance_rad
        )
        if not np.any(bad):
            break
        new = _split_points(knots, u, bad)
        if new.size == 0 or knots.size - p - 1 + new.size > m:
            spline = None
            break
        knots = np.sort(np.concatenate([knots, new]))
    else:
        spline = None
    if spline is None:
        spline = make_interp_spline(u, values, k=p)
    coef = np.asarray(spline.c)
    tip = Nurbs(p, spline.t, coef[:, :3])
    ori = Nurbs(p, spline.t, coef[:, 3:])
    fitted = spline(u)
    u_mid = 0.5 * (u[:-1] + u[1:])
    chord_mid = 0.5 * (tips_m[:-1] + tips_m[1:])
    chord_dev = np.linalg.norm(tip(u_mid) - chord_mid, axis=1)
    report = FitReport(
        n_points=m,
        n_control_points=coef.shape[0],
        tip_tolerance_m=tip_tolerance_m,
        orientation_tolerance_rad=orientation_tolerance_rad,
        tip_error_max_m=float(np.linalg.norm(fitted[:, :3] - tips_m, axis=1).max()),
        orientation_error_max_rad=float(angle_between_many(fitted[:, 3:], orientations).max()),
        chord_midpoint_deviation_max_m=float(chord_dev.max()),
        chord_midpoint_deviation_segment=int(np.argmax(chord_dev)),
    )
    _check_report(report)
    return tip, ori, report


def _check_report(report: FitReport) -> None:
    if (
        report.tip_error_max_m > report.tip_tolerance_m
        or report.orientation_error_max_rad > report.orientation_tolerance_rad
    ):
        raise ToolpathError(
            f"cannot fit the programmed poses within tolerance: tip error "
            f"{report.tip_error_max_m * 1e3:.6g} mm (tolerance "
            f"{report.tip_tolerance_m * 1e3:.6g} mm), orientation error "
            f"{math.degrees(report.orientation_error_max_rad):.6g} deg (tolerance "
            f"{math.degrees(report.orientation_tolerance_rad):.6g} deg)"
        )


def fit_orientation(
    tip: Nurbs,
    orientation_at: Callable[[Array], Array],
    *,
    orientation_tolerance_rad: float = DEFAULT_ORIENTATION_TOLERANCE_RAD,
    n_points: int,
) -> tuple[Nurbs, Nurbs, FitReport]:
    """Fit an orientation-vector curve on ``tip``'s knots and weights.

    Parameters
    ----------
    tip : Nurbs
        The exact tool-tip curve.
    orientation_at : callable
        ``orientation_at(u)`` gives the true unit orientations ``(m, 3)`` at ``u (m,)``.
    orientation_tolerance_rad : float
        Largest allowed angle between the true and the fitted orientation, checked at 16 samples
        per knot span and in between.
    n_points : int
        Programmed control points (for the report).

    Returns
    -------
    tip, orientation : Nurbs
        ``tip`` with any knots inserted (same curve) and the fitted orientation curve.
    report : FitReport
    """
    p = tip.degree
    for _ in range(_MAX_REFINEMENTS):
        u = span_samples(tip, _ORIENTATION_SAMPLES_PER_SPAN)
        target = orientation_at(u)
        basis = BSpline(tip.knots, tip.weights, p)
        w_u = basis(u)
        # Rational least squares as a weighted plain one: (N (w c))_i / W_i - y_i.
        spline = make_lsq_spline(u, target * w_u[:, None], tip.knots, k=p, w=1.0 / w_u)
        ori = Nurbs(p, tip.knots, np.asarray(spline.c) / tip.weights[:, None], tip.weights)
        check = span_samples(tip, 2 * _ORIENTATION_SAMPLES_PER_SPAN)
        err = angle_between_many(ori(check), orientation_at(check))
        bad = err > orientation_tolerance_rad
        if not np.any(bad):
            break
        spans = np.unique(_span_index(tip.knots, check[bad]))
        tip = tip.insert_knots(0.5 * (tip.knots[spans] + tip.knots[spans + 1]))
    report = FitReport(
        n_points=n_points,
        n_control_points=tip.points.shape[0],
        tip_tolerance_m=0.0,
        orientation_tolerance_rad=orientation_tolerance_rad,
        tip_error_max_m=0.0,
        orientation_error_max_rad=float(err.max()),
    )
    _check_report(report)
    return tip, ori, report
