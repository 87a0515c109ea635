"""The designs of the standard test paths shipped in ``standard/*.json``, and their writer.

The shipped files are the reference (``load_toolpath("s-curve")`` reads them); this module says how
they were made, and a test checks that it still makes the same. Regenerate with
``python -m twin_server.toolpath.designs``.

- ``s-curve``: an S in the spirit of the ISO 10791-7 S piece, tip y = 25 sin(pi x / 50) mm for
  x in [-50, 50] mm (about 149 mm long), the tool leaning sideways to the path by 10..30 deg, so
  both A and C move; second-point form (the usual CAM output) at 20 mm.
- ``cone-frustum``: NAS 979 style finishing pass around a 15 deg (half-angle) cone frustum whose
  axis is inclined 10 deg: a 40 mm radius circle with the tool along the cone's generator, so A
  swings between 5 and 25 deg while C turns a full revolution; exact rational quadratic circles.
- ``circle``: ISO 230-4 circular test, r = 20 mm, tool at a constant 10 deg tilt.

All at the paper's feed of 50 mm/s. :func:`random_path` makes seeded random paths (not shipped)
that start vertical, pass near or through the rotary singularity, for the interpolation bench and
its tests.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import make_interp_spline, make_lsq_spline

from shared.units import M_PER_MM, RAD_PER_DEG
from twin_server.toolpath.loader import STANDARD_DIR
from twin_server.toolpath.model import Toolpath
from twin_server.toolpath.nurbs import DualNurbsPath, Nurbs, OrientationForm
from twin_server.toolpath.schema import toolpath_to_json

Array = NDArray[np.float64]

FEED_M_PER_S = 0.05

# Stored precision: 1 nm for points, 1e-9 for unit vectors, 1e-12 for knots and weights.
_POINT_DECIMALS_M = 12
_UNIT_DECIMALS = 9
_PARAM_DECIMALS = 12

# The rational quadratic unit circle: 9 control points, weights 1 and sqrt(2)/2.
_CIRCLE_XY = np.array(
    [[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1], [1, 0]], dtype=float
)
_CIRCLE_WEIGHTS = np.round(np.array([1.0, math.sqrt(0.5)] * 4 + [1.0]), _PARAM_DECIMALS)
_CIRCLE_KNOTS = np.array([0, 0, 0, 0.25, 0.25, 0.5, 0.5, 0.75, 0.75, 1, 1, 1], dtype=float)


def _rotation_x(angle_rad: float) -> Array:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _vector_path(
    name: str, description: str, degree: int, knots: Array, tips_m: Array, vectors: Array,
    weights: Array | None = None,
) -> Toolpath:  # fmt: skip
    tip = Nurbs(degree, knots, np.round(tips_m, _POINT_DECIMALS_M), weights)
    ori = Nurbs(degree, knots, np.round(vectors, _UNIT_DECIMALS), weights)
    path = DualNurbsPath(tip, ori, OrientationForm.VECTOR, FEED_M_PER_S)
    return Toolpath(name=name, description=description, path=path)


def circle() -> Toolpath:
    """ISO 230-4 circle: r = 20 mm about the origin, counter-clockwise from (20, 0, 0) mm."""
    radius_m = 20.0 * M_PER_MM
    tips = np.column_stack([radius_m * _CIRCLE_XY, np.zeros(9)])
    tilt = 10.0 * RAD_PER_DEG
    vectors = np.tile([0.0, math.sin(tilt), -math.cos(tilt)], (9, 1))
    return _vector_path(
        "circle",
        "ISO 230-4 circular test: r = 20 mm, tool at a constant 10 deg tilt, 50 mm/s",
        2, _CIRCLE_KNOTS, tips, vectors, _CIRCLE_WEIGHTS,
    )  # fmt: skip


def cone_frustum() -> Toolpath:
    """NAS 979 style cone frustum pass: r = 40 mm, 15 deg half-angle, cone axis inclined 10 deg."""
    radius_m = 40.0 * M_PER_MM
    half_angle = 15.0 * RAD_PER_DEG
    incline = _rotation_x(10.0 * RAD_PER_DEG)
    tips = np.column_stack([radius_m * _CIRCLE_XY, np.zeros(9)]) @ incline.T
    # Along the generator: leaning towards the cone axis, pivot side (-z at A = 0, Eq. 3).
    vectors = np.column_stack(
        [-math.sin(half_angle) * _CIRCLE_XY, np.full(9, -math.cos(half_angle))]
    )
    return _vector_path(
        "cone-frustum",
        "NAS 979 style: circle of r = 40 mm on a 15 deg cone frustum inclined 10 deg, tool along "
        "the generator (A 5..25 deg, C one turn), 50 mm/s",
        2, _CIRCLE_KNOTS, tips, vectors @ incline.T, _CIRCLE_WEIGHTS,
    )  # fmt: skip


def _s_curve_pose(t: Array) -> tuple[Array, Array]:
    """Tip ``(m, 3)`` m and unit orientation ``(m, 3)`` of the S design at ``t (m,)`` in [0, 1]."""
    x = (-50.0 + 100.0 * t) * M_PER_MM
    y = 25.0 * M_PER_MM * np.sin(np.pi * (2.0 * t - 1.0))
    dy_dx = 25.0 * np.pi / 50.0 * np.cos(np.pi * (2.0 * t - 1.0))
    heading = np.arctan(dy_dx)
    tilt = (20.0 + 10.0 * np.cos(2.0 * np.pi * t)) * RAD_PER_DEG
    # Lean to the left of the direction of travel.
    lean = np.column_stack([-np.sin(heading), np.cos(heading)])
    ori = np.column_stack([np.sin(tilt)[:, None] * lean, -np.cos(tilt)])
    return np.column_stack([x, y, np.zeros_like(x)]), ori


S_CURVE_DISTANCE_M = 20.0 * M_PER_MM
S_CURVE_CONTROL_POINTS = 48
S_CURVE_TOLERANCE_M = 1e-6


def s_curve() -> Toolpath:
    """The S: cubic least-squares fit of the design (tip and second point) to within 1 µm."""
    t = np.linspace(0.0, 1.0, 2001)
    tips, ori = _s_curve_pose(t)
    second = tips + S_CURVE_DISTANCE_M * ori
    p = 3
    interior = np.linspace(0.0, 1.0, S_CURVE_CONTROL_POINTS - p + 1)[1:-1]
    knots = np.round(np.concatenate([np.zeros(p + 1), interior, np.ones(p + 1)]), _PARAM_DECIMALS)
    spline = make_lsq_spline(t, np.hstack([tips, second]), knots, k=p)
    coef = np.round(np.asarray(spline.c), _POINT_DECIMALS_M)
    tip = Nurbs(p, knots, coef[:, :3])
    q = Nurbs(p, knots, coef[:, 3:])
    err = max(
        float(np.linalg.norm(tip(t) - tips, axis=1).max()),
        float(np.linalg.norm(q(t) - second, axis=1).max()),
    )
    if err > S_CURVE_TOLERANCE_M:
        raise AssertionError(f"s-curve fit error {err:.3g} m exceeds {S_CURVE_TOLERANCE_M} m")
    return Toolpath(
        name="s-curve",
        description="S-shaped five-axis path (ISO 10791-7 S piece spirit): tip y = 25 "
        "sin(pi x / 50) mm over x = -50..50 mm, tool leaning 10..30 deg to the left of travel, "
        "second point at 20 mm, 50 mm/s",
        path=DualNurbsPath(tip, q, OrientationForm.SECOND_POINT, FEED_M_PER_S),
        second_point_distance_m=S_CURVE_DISTANCE_M,
    )


DESIGNS: dict[str, Callable[[], Toolpath]] = {
    "s-curve": s_curve,
    "cone-frustum": cone_frustum,
    "circle": circle,
}


RANDOM_KINDS = ("tilted", "start-vertical", "near", "through")
"""The kinds of :func:`random_path` (bench/interpolation.py cycles through them by seed)."""


def random_path(seed: int, kind: str, n: int = 10) -> DualNurbsPath:
    """A seeded random dual NURBS: random-walk tip (~10 mm steps), tilting and turning tool.

    ``kind``: ``"tilted"`` (tilt 0.05-0.6 rad, either sign: passes near A = 0 where the sign
    changes), ``"start-vertical"`` (the first pose along the C axis), ``"near"`` (passes within
    0.5-5 mrad of the C axis) or ``"through"`` (the orientation passes exactly through it: the tilt
    stays in one plane and changes sign). Feed 10-250 mm/s.
    """
    rng = np.random.default_rng(seed)
    tips = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    tilt = rng.uniform(0.05, 0.6, n) * rng.choice([-1.0, 1.0], n)
    azimuth = np.cumsum(rng.normal(scale=0.5, size=n))
    if kind == "start-vertical":
        tilt[0] = 0.0
    elif kind == "through":
        azimuth[:] = azimuth[0]
        tilt = np.linspace(-1.0, 1.0, n) * rng.uniform(0.1, 0.5) + rng.normal(scale=0.05, size=n)
    oris = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )
    if kind == "near":
        # Shift the tilt vectors so that their curve passes at a small distance from the axis.
        k = n // 2
        offset = oris[k, :2] - rng.uniform(5e-4, 5e-3) * np.array([1.0, 0.0])
        oris[:, :2] -= offset
        oris /= np.linalg.norm(oris, axis=1)[:, None]
    feed = float(rng.uniform(0.01, 0.25))
    x = np.linspace(0.0, 1.0, n)
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed)


def write_standard_files(directory: Path = STANDARD_DIR) -> list[Path]:
    """Write every design as ``<name>.json`` into ``directory``; returns the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name, design in DESIGNS.items():
        path = directory / f"{name}.json"
        path.write_text(toolpath_to_json(design()) + "\n", encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":
    for written in write_standard_files():
        print(written)
    sys.exit(0)
