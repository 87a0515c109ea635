"""Contour error estimation (paper Eq. 5-8): iterative foot-point search over interpolation points.

The reference path is the polyline of interpolation points ``P_ref (n, 3)`` with orientations
``O_ref (n, 3)``. Segment ``i`` (1 <= i < n) joins points ``i-1`` and ``i``; the foot point on it is
``P_f = P(i-1) + h (P(i) - P(i-1))`` (Eq. 5, sign per errata) with
``h = (P_act - P(i-1)) . (P(i) - P(i-1)) / |P(i) - P(i-1)|^2`` (Eq. 6). The search (Fig. 7):

(a) ``0 <= h <= 1``: the foot lies on segment i;
(b) ``h < 0``: move to the previous segment; (c) ``h > 1``: move to the next one;
(d) after moving back, ``h > 1``: the foot is the vertex shared with the segment we came from;
(e) after moving forward, ``h < 0``: likewise. At the path's ends ``h`` is clamped to 0 or 1.

Zero-length segments (standstill, dwell) are skipped and not counted. ``iterations`` counts the
segments evaluated. ``O_f`` is the slerp of the two end orientations (Eq. 7, linear blend when
the angle is below 1e-9 rad); the TORI error is the angle between ``O_f`` and ``O_act``, computed
as ``atan2(|O_f x O_act|, O_f . O_act)``, which is Eq. 8 without arccos' loss of precision near 0.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.errors import ContourError, ShapeError
from shared.validate import as_float_array

SLERP_SMALL_ANGLE_RAD = 1e-9
ZERO_SEGMENT_M2 = 1e-30
"""Squared length below which a segment counts as zero-length."""
MAX_ITERATIONS = 100_000


@dataclass(frozen=True, slots=True)
class ContourErrors:
    """Batch result, one entry per actual pose.

    Attributes
    ----------
    ttp_error_m : ndarray, shape (m,)
        Tool-tip contour error, m.
    tori_error_rad : ndarray, shape (m,)
        Tool-orientation contour error, rad.
    iterations : ndarray of int, shape (m,)
        Segments evaluated by the search.
    segment : ndarray of int, shape (m,)
        Index i of the foot segment (points i-1 and i).
    h : ndarray, shape (m,)
        Foot parameter on that segment, 0..1.
    foot_point : ndarray, shape (m, 3)
    foot_orientation : ndarray, shape (m, 3)
    """

    ttp_error_m: NDArray[np.float64]
    tori_error_rad: NDArray[np.float64]
    iterations: NDArray[np.int64]
    segment: NDArray[np.int64]
    h: NDArray[np.float64]
    foot_point: NDArray[np.float64]
    foot_orientation: NDArray[np.float64]


def slerp_many(
    o0: NDArray[np.float64], o1: NDArray[np.float64], h: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Spherical linear interpolation (Eq. 7) of unit vectors ``(m, 3)`` at ``h (m,)``."""
    dot = np.clip(np.einsum("ij,ij->i", o0, o1), -1.0, 1.0)
    theta = np.arccos(dot)
    small = theta < SLERP_SMALL_ANGLE_RAD
    sin_t = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - h, np.sin((1.0 - h) * theta) / sin_t)
    w1 = np.where(small, h, np.sin(h * theta) / sin_t)
    out = w0[:, None] * o0 + w1[:, None] * o1
    return out / np.linalg.norm(out, axis=1)[:, None]


def angle_between_many(u: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle between rows of ``u`` and ``v`` ``(m, 3)``, rad, accurate near 0 and pi."""
    cross = np.linalg.norm(np.cross(u, v), axis=1)
    return np.arctan2(cross, np.einsum("ij,ij->i", u, v))


def _nonzero_maps(seg_len2: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For each segment index 1..n-1: nearest non-zero segment at-or-before and at-or-after.

    Index arrays of length n (entry 0 unused); -1 / n mark "none".
    """
    n = seg_len2.size + 1
    ok = np.zeros(n, dtype=bool)
    ok[1:] = seg_len2 > ZERO_SEGMENT_M2
    idx = np.arange(n)
    prev = np.where(ok, idx, -1)
    np.maximum.accumulate(prev, out=prev)
    nxt = np.where(ok, idx, n)
    nxt = np.minimum.accumulate(nxt[::-1])[::-1].copy()
    return prev, nxt


def contour_errors(
    p_ref: ArrayLike,
    o_ref: ArrayLike,
    p_act: ArrayLike,
    o_act: ArrayLike,
    start_segment: ArrayLike | None = None,
) -> ContourErrors:
    """Contour errors of ``m`` actual poses against the reference polyline, in batch.

    Foot point ``P_f`` on a segment by Eq. 5-6 and the search of Fig. 7, foot orientation by
    :func:`slerp_many`, TTP and TORI errors by Eq. 8 (the angle by atan2).

    Parameters
    ----------
    p_ref, o_ref : array_like, shape (n, 3)
        Interpolation points (m) and unit orientations, n >= 1.
    p_act, o_act : array_like, shape (m, 3)
        Actual tool tips (m) and orientations (normalised here).
    start_segment : array_like of int, shape (m,), optional
        Segment each search starts at; default ``clip(k, 1, n-1)`` for pose k, i.e. the
        segment from the previous to the current command point (the paper's rule).

    Returns
    -------
    ContourErrors
    """
    pr = as_float_array("p_ref", p_ref, (None, 3))
    orf = as_float_array("o_ref", o_ref, (None, 3))
    pa = as_float_array("p_act", p_act, (None, 3))
    oa = as_float_array("o_act", o_act, (None, 3))
    n, m = pr.shape[0], pa.shape[0]
    if orf.shape[0] != n or oa.shape[0] != m:
        raise ShapeError("p_ref/o_ref and p_act/o_act must have matching lengths")
    if n == 0:
        raise ContourError("reference path is empty")
    orf = orf / np.linalg.norm(orf, axis=1)[:, None]
    oa = oa / np.linalg.norm(oa, axis=1)[:, None]
    if start_segment is None:
        start = np.clip(np.arange(m), 1, max(n - 1, 1))
    else:
        start = np.asarray(start_segment, dtype=np.int64)
        if start.shape != (m,):
            raise ShapeError(f"start_segment: expected shape ({m},), got {start.shape}")
        start = np.clip(start, 1, max(n - 1, 1))

    seg_vec = np.diff(pr, axis=0)  # (n-1, 3): segment i is seg_vec[i-1]
    seg_len2 = np.einsum("ij,ij->i", seg_vec, seg_vec)
    prev_map, next_map = _nonzero_maps(seg_len2)
    has_segment = bool(n > 1 and np.any(seg_len2 > ZERO_SEGMENT_M2))

    seg = np.ones(m, dtype=np.int64)
    h = np.zeros(m)
    iters = np.zeros(m, dtype=np.int64)
    if has_segment:
        # Start on the nearest non-zero segment at or before the start, else after it.
        s0 = prev_map[start]
        s0 = np.where(s0 < 1, next_map[start], s0)
        seg = s0.copy()
        direction = np.zeros(m, dtype=np.int64)  # 0 unset, -1 moved back, +1 moved forward
        active = np.arange(m)
        for _ in range(MAX_ITERATIONS):
            if active.size == 0:
                break
            i = seg[active]
            d = seg_vec[i - 1]
            hh = np.einsum("ij,ij->i", pa[active] - pr[i - 1], d) / seg_len2[i - 1]
            iters[active] += 1
            dirs = direction[active]
            back_to = np.where(i - 1 >= 1, prev_map[np.maximum(i - 1, 0)], -1)
            fwd_to = np.where(i + 1 <= n - 1, next_map[np.minimum(i + 1, n - 1)], n)
            # (d)/(e): overshoot against the direction we came from -> shared vertex.
            vertex_back = (hh > 1.0) & (dirs == -1)
            vertex_fwd = (hh < 0.0) & (dirs == 1)
            at_start = (hh < 0.0) & (dirs != 1) & (back_to < 1)
            at_end = (hh > 1.0) & (dirs != -1) & (fwd_to > n - 1)
            go_back = (hh < 0.0) & ~vertex_fwd & ~at_start
            go_fwd = (hh > 1.0) & ~vertex_back & ~at_end
            h[active] = np.clip(hh, 0.0, 1.0)
            # A vertex (d) lies at the end of the current segment, (e) at its start: clip did it.
            seg[active[go_back]] = back_to[go_back]
            seg[active[go_fwd]] = fwd_to[go_fwd]
            direction[active[go_back]] = -1
            direction[active[go_fwd]] = 1
            active = active[go_back | go_fwd]
        else:  # pragma: no cover - the search moves monotonically, so this cannot be reached
            raise ContourError("foot-point search did not terminate")
        p0 = pr[seg - 1]
        foot = p0 + h[:, None] * seg_vec[seg - 1]
        foot_o = slerp_many(orf[seg - 1], orf[seg], h)
    else:
        k = np.clip(start, 0, n - 1)
        foot = pr[k].copy()
        foot_o = orf[k].copy()
    ttp = np.linalg.norm(pa - foot, axis=1)
    tori = angle_between_many(foot_o, oa)
    return ContourErrors(
        ttp_error_m=ttp,
        tori_error_rad=tori,
        iterations=iters,
        segment=seg,
        h=h,
        foot_point=foot,
        foot_orientation=foot_o,
    )


class IncrementalContourEstimator:
    """Per-cycle contour error for the 2 ms loop, over a ring of recent interpolation points.

    Reference points arrive one per cycle with :meth:`push`; :meth:`estimate` searches from the
    previous foot segment (so a steady run needs one or two iterations) within the points still
    in the ring. Plain floats, no arrays allocated per call.

    Parameters
    ----------
    capacity : int
        Points kept; the foot must stay within this many cycles of the newest point.
    """

    __slots__ = ("_cap", "_count", "_data", "_foot_seg", "result")

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 2:
            raise ContourError(f"capacity: expected >= 2, got {capacity}")
        self._cap = capacity
        self._data = [0.0] * (6 * capacity)
        self._count = 0  # points pushed so far (global index of the next point)
        self._foot_seg = 1
        self.result = [0.0] * 9
        """Last estimate: ttp_error_m, tori_error_rad, iterations, segment, h, foot xyz."""

    def reset(self) -> None:
        """Forget all points."""
        self._count = 0
        self._foot_seg = 1

    @property
    def count(self) -> int:
        """Number of points pushed since the last reset."""
        return self._count

    def push(self, pose: Sequence[float]) -> None:
        """Append reference point ``(px, py, pz, oi, oj, ok)`` (unit orientation)."""
        base = 6 * (self._count % self._cap)
        data = self._data
        data[base] = pose[0]
        data[base + 1] = pose[1]
        data[base + 2] = pose[2]
        data[base + 3] = pose[3]
        data[base + 4] = pose[4]
        data[base + 5] = pose[5]
        self._count += 1

    def estimate(self, actual: Sequence[float], out: MutableSequence[float] | None = None) -> None:
        """Foot-point search for ``actual = (px, py, pz, oi, oj, ok)``; fills :attr:`result`.

        ``out``, if given, receives the foot pose ``(px, py, pz, oi, oj, ok)``.
        """
        res = self.result
        count = self._count
        data = self._data
        cap = self._cap
        if count == 0:
            for j in range(9):
                res[j] = 0.0
            return
        oldest = max(count - cap, 0)
        lo_seg = oldest + 1
        hi_seg = count - 1
        ax, ay, az = actual[0], actual[1], actual[2]
        seg = min(max(self._foot_seg, lo_seg), max(hi_seg, lo_seg))
        start = seg
        direction = 0  # -1 moved back, +1 moved forward, 0 not moved yet
        skip = -1  # where to skip zero-length segments before the first move (the tool lags)
        iters = 0
        h = 0.0
        found_seg = -1
        while True:
            if not lo_seg <= seg <= hi_seg:
                if direction == 0 and skip == -1:
                    skip = 1
                    seg = start + 1
                    continue
                break
            b0 = 6 * ((seg - 1) % cap)
            b1 = 6 * (seg % cap)
            dx = data[b1] - data[b0]
            dy = data[b1 + 1] - data[b0 + 1]
            dz = data[b1 + 2] - data[b0 + 2]
            len2 = dx * dx + dy * dy + dz * dz
            if len2 <= ZERO_SEGMENT_M2:
                seg += direction if direction else skip
                continue
            iters += 1
            hh = ((ax - data[b0]) * dx + (ay - data[b0 + 1]) * dy + (az - data[b0 + 2]) * dz) / len2
            found_seg = seg
            if hh < 0.0:
                if direction == 1 or seg - 1 < lo_seg:
                    h = 0.0
                    break
                direction = -1
                seg -= 1
                h = 0.0
            elif hh > 1.0:
                if direction == -1 or seg + 1 > hi_seg:
                    h = 1.0
                    break
                direction = 1
                seg += 1
                h = 1.0
            else:
                h = hh
                break
        if found_seg < 0:
            # Only zero-length segments (or a single point): the foot is the newest point.
            b1 = 6 * ((count - 1) % cap)
            fx, fy, fz = data[b1], data[b1 + 1], data[b1 + 2]
            oi, oj, ok = data[b1 + 3], data[b1 + 4], data[b1 + 5]
            found_seg = max(count - 1, 1)
        else:
            b0 = 6 * ((found_seg - 1) % cap)
            b1 = 6 * (found_seg % cap)
            fx = data[b0] + h * (data[b1] - data[b0])
            fy = data[b0 + 1] + h * (data[b1 + 1] - data[b0 + 1])
            fz = data[b0 + 2] + h * (data[b1 + 2] - data[b0 + 2])
            o0i, o0j, o0k = data[b0 + 3], data[b0 + 4], data[b0 + 5]
            o1i, o1j, o1k = data[b1 + 3], data[b1 + 4], data[b1 + 5]
            dot = o0i * o1i + o0j * o1j + o0k * o1k
            dot = 1.0 if dot > 1.0 else (-1.0 if dot < -1.0 else dot)
            theta = math.acos(dot)
            if theta < SLERP_SMALL_ANGLE_RAD:
                w0 = 1.0 - h
                w1 = h
            else:
                s = math.sin(theta)
                w0 = math.sin((1.0 - h) * theta) / s
                w1 = math.sin(h * theta) / s
            oi = w0 * o0i + w1 * o1i
            oj = w0 * o0j + w1 * o1j
            ok = w0 * o0k + w1 * o1k
            norm = math.sqrt(oi * oi + oj * oj + ok * ok)
            oi /= norm
            oj /= norm
            ok /= norm
            self._foot_seg = found_seg
        ex = ax - fx
        ey = ay - fy
        ez = az - fz
        ai, aj, ak = actual[3], actual[4], actual[5]
        cx = oj * ak - ok * aj
        cy = ok * ai - oi * ak
        cz = oi * aj - oj * ai
        res[0] = math.sqrt(ex * ex + ey * ey + ez * ez)
        res[1] = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), oi * ai + oj * aj + ok * ak)
        res[2] = float(iters)
        res[3] = float(found_seg)
        res[4] = h
        res[5] = fx
        res[6] = fy
        res[7] = fz
        if out is not None:
            out[0] = fx
            out[1] = fy
            out[2] = fz
            out[3] = oi
            out[4] = oj
            out[5] = ok
