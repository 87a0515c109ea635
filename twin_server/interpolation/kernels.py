"""Compiled per-sample kernels of the interpolator: pose of both curves, axis commands, the
limit check's peaks. One pass each over trusted arrays, no temporaries (numba, cached).

The callers (``PoseEvaluator.pose``, ``RotaryCommand.axes``, the repair loop) validate once and
keep the numpy definitions of the same arithmetic for what runs rarely (errors, breach details).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@numba.njit(cache=True)
def pose_into(
    u: Array,
    breaks: Array,
    coef: Array,
    second_point: bool,
    tip: Array,
    ori: Array,
) -> int:
    """Tips and unit orientations of a dual NURBS at ``u (n,)`` into ``tip``, ``ori (3, n)``.

    ``coef (p + 1, 8, m)``: Taylor coefficients of ``(w P, w, w2 Q, w2)`` at each span start
    ``breaks[:-1]`` (:class:`~twin_server.interpolation.schedule.PoseEvaluator`). With
    ``second_point`` the second curve is a point on the tool axis, else the orientation itself.
    Returns the first index whose orientation is (near) zero, or -1.
    """
    n = u.size
    last = breaks.size - 2
    p1 = coef.shape[0]
    h = np.empty(8)
    bad = -1
    k = 0
    for i in range(n):
        ui = u[i]
        # The span of ui: the last break <= ui (clipped to the spans). Samples mostly come in
        # order, so walk on from the previous span; search when ui went back or far ahead.
        if ui < breaks[k] or (k + 8 <= last and breaks[k + 8] <= ui):
            k = np.searchsorted(breaks, ui, side="right") - 1
            if k < 0:
                k = 0
        while k < last and breaks[k + 1] <= ui:
            k += 1
        if k > last:
            k = last
        dx = ui - breaks[k]
        for c in range(8):
            acc = coef[0, c, k]
            for d in range(1, p1):
                acc = acc * dx + coef[d, c, k]
            h[c] = acc
        px = h[0] / h[3]
        py = h[1] / h[3]
        pz = h[2] / h[3]
        ox = h[4] / h[7]
        oy = h[5] / h[7]
        oz = h[6] / h[7]
        if second_point:
            ox -= px
            oy -= py
            oz -= pz
        norm = math.sqrt(ox * ox + oy * oy + oz * oz)
        if not norm > 1e-12:
            if bad < 0:
                bad = i
            norm = 1.0
        tip[0, i] = px
        tip[1, i] = py
        tip[2, i] = pz
        ori[0, i] = ox / norm
        ori[1, i] = oy / norm
        ori[2, i] = oz / norm
    return bad


@numba.njit(cache=True)
def axes_into(
    tip: Array,
    ori: Array,
    ref: Array,
    c_fixed: Array,
    period: float,
    negative_tilt: bool,
    sin_singular: float,
    geometry: Array,
    lo: Array,
    hi: Array,
    q: Array,
) -> int:
    """Axis commands ``q (n, 5)`` of poses ``tip``, ``ori (n, 3)`` (RTCP inverse kinematics).

    C of sample i: ``c_fixed[i]`` when that is not NaN (planned near the singularity; an empty
    ``c_fixed`` means none is), the reference ``ref[i]`` when the tool is along the C axis
    (``|(oi, oj)| < sin_singular``), else the branch of the azimuth nearest ``ref[i]`` (branches
    ``period`` apart). A is the projection of the orientation onto the plane C selects (>= 0
    unless ``negative_tilt``); X, Y, Z keep the tip. ``geometry`` is ``(L, x0, y0, z0, a0, c0)``.
    Returns ``5 i + axis`` of the first value outside ``[lo, hi] (5,)``, or -1.
    """
    n = tip.shape[0]
    fixed = c_fixed.size > 0
    length = geometry[0]
    bad = -1
    for i in range(n):
        oi = ori[i, 0]
        oj = ori[i, 1]
        ok = ori[i, 2]
        c = np.nan
        if fixed:
            c = c_fixed[i]
        r = math.sqrt(oi * oi + oj * oj)  # math.hypot costs 20 ns more per call
        if math.isnan(c) and r >= sin_singular:
            # The azimuth branch nearest the reference; its sine and cosine follow from the
            # orientation itself (a half turn flips both), and so do those of A.
            c = math.atan2(-oi, oj)
            turns = np.round((ref[i] - c) / period)
            c += period * turns
            sign = 1.0 if period > 4.0 or turns % 2.0 == 0.0 else -1.0
            sc = -sign * oi / r
            cc = sign * oj / r
            n_a = sign * r
            a = math.atan2(n_a, -ok)
            hyp = math.sqrt(n_a * n_a + ok * ok)
            sa = n_a / hyp
            ca = -ok / hyp
        else:
            if math.isnan(c):
                c = ref[i]
            sc = math.sin(c)
            cc = math.cos(c)
            n_a = -oi * sc + oj * cc
            a = math.atan2(n_a, -ok)
            sa = math.sin(a)
            ca = math.cos(a)
        if not negative_tilt and a < 0.0:
            a = 0.0
            sa = 0.0
            ca = 1.0
        q[i, 0] = tip[i, 0] + geometry[1] - length * sa * sc
        q[i, 1] = tip[i, 1] + geometry[2] + length * sa * cc
        q[i, 2] = tip[i, 2] + geometry[3] - length * ca
        q[i, 3] = a + geometry[4]
        q[i, 4] = c + geometry[5]
        if bad < 0:
            for ax in range(5):
                if q[i, ax] < lo[ax] or q[i, ax] > hi[ax]:
                    bad = 5 * i + ax
                    break
    return bad


@numba.njit(cache=True)
def within_limits(
    axes: Array, tip: Array, v_lim: Array, a_lim: Array, j_lim: Array, tip_a: float, tip_j: float
) -> bool:
    """Whether every rest-padded difference of ``axes (n, 5)`` and ``tip (n, 3)`` is in its limit.

    The same differences as :func:`shared.command_limits.rest_differences` with ``dt = 1``
    (three copies of the first and last sample, then first, second, third differences, in the
    same order of operations): ``|Δq| <= v_lim``, ``|Δ²q| <= a_lim``, ``|Δ³q| <= j_lim`` per
    axis ``(5,)`` and ``|Δ²P| <= tip_a``, ``|Δ³P| <= tip_j`` for the tip (limits times dt^k).
    """
    n = axes.shape[0]
    m = n + 6  # padded length
    for ax in range(5):
        p2 = axes[0, ax]  # the previous padded sample
        v1 = 0.0  # the previous first difference
        a0 = 0.0  # the previous second difference
        for j in range(1, m):
            k = j - 3
            if k < 0:
                k = 0
            elif k > n - 1:
                k = n - 1
            p3 = axes[k, ax]
            v = p3 - p2
            if abs(v) > v_lim[ax]:
                return False
            if j >= 2:
                acc = v - v1
                if abs(acc) > a_lim[ax]:
                    return False
                if j >= 3 and abs(acc - a0) > j_lim[ax]:
                    return False
                a0 = acc
            v1 = v
            p2 = p3
    ta2 = tip_a * tip_a
    tj2 = tip_j * tip_j
    prev = np.empty((3, 3))  # rows: last position, last velocity, last acceleration
    for j in range(1, m):
        k = j - 3
        if k < 0:
            k = 0
        elif k > n - 1:
            k = n - 1
        na = 0.0
        nj = 0.0
        for c in range(3):
            x = tip[k, c]
            if j == 1:
                prev[0, c] = tip[0, c]
            v = x - prev[0, c]
            acc = v - prev[1, c] if j >= 2 else 0.0
            jerk = acc - prev[2, c] if j >= 3 else 0.0
            na += acc * acc
            nj += jerk * jerk
            prev[0, c] = x
            prev[1, c] = v
            prev[2, c] = acc
        if j >= 2 and na > ta2:
            return False
        if j >= 3 and nj > tj2:
            return False
    return True


@numba.njit(cache=True)
def grid_derivatives_into(tip: Array, q: Array, h: float, d1: Array, d2: Array, d3: Array) -> None:
    """Magnitudes of the first three derivatives along a uniform grid of step h into
    ``d1, d2, d3 (6, N)``: row 0 the norms of the tip's ``(3, N)``, rows 1..5 the absolute
    values of the axes' ``q (5, N)``.

    Central differences ``(f[i+1] - f[i-1]) / 2h``, ``(f[i+1] - 2 f[i] + f[i-1]) / h²`` and
    ``(f[i+2] - 2 f[i+1] + 2 f[i-1] - f[i-2]) / 2h³``; the ends copy their nearest interior value.
    Written straight into the outputs (no per-row temporaries: fresh large arrays cost page
    faults that dominate a pass this simple).
    """
    n = tip.shape[1]
    c1 = 0.5 / h
    c2 = 1.0 / (h * h)
    c3 = 0.5 / (h * h * h)
    for i in range(n):
        d1[0, i] = 0.0
        d2[0, i] = 0.0
        d3[0, i] = 0.0
    for r in range(3):
        x = tip[r]
        for i in range(1, n - 1):
            v = (x[i + 1] - x[i - 1]) * c1
            d1[0, i] += v * v
            v = (x[i + 1] - 2.0 * x[i] + x[i - 1]) * c2
            d2[0, i] += v * v
        for i in range(2, n - 2):
            v = (x[i + 2] - x[i - 2] - 2.0 * (x[i + 1] - x[i - 1])) * c3
            d3[0, i] += v * v
    for i in range(n):
        d1[0, i] = math.sqrt(d1[0, i])
        d2[0, i] = math.sqrt(d2[0, i])
        d3[0, i] = math.sqrt(d3[0, i])
    for r in range(5):
        x = q[r]
        for i in range(1, n - 1):
            d1[r + 1, i] = abs(x[i + 1] - x[i - 1]) * c1
            d2[r + 1, i] = abs(x[i + 1] - 2.0 * x[i] + x[i - 1]) * c2
        for i in range(2, n - 2):
            d3[r + 1, i] = abs(x[i + 2] - x[i - 2] - 2.0 * (x[i + 1] - x[i - 1])) * c3
    for r in range(6):
        d1[r, 0] = d1[r, 1]
        d1[r, n - 1] = d1[r, n - 2]
        d2[r, 0] = d2[r, 1]
        d2[r, n - 1] = d2[r, n - 2]
        d3[r, 0] = d3[r, 1] = d3[r, 2]
        d3[r, n - 1] = d3[r, n - 2] = d3[r, n - 3]


@numba.njit(cache=True)
def neighbour_max_inplace(x: Array) -> None:
    """Each value of the rows of ``x (d, N)`` becomes the max of itself and its two neighbours."""
    rows, n = x.shape
    for r in range(rows):
        prev = x[r, 0]
        for i in range(n):
            cur = x[r, i]
            best = cur if cur > prev else prev
            if i + 1 < n and x[r, i + 1] > best:
                best = x[r, i + 1]
            prev = cur
            x[r, i] = best


@numba.njit(cache=True)
def sample_into(
    s: Array, x: Array, v: Array, t: Array, cell_t: Array, h: float, dt_s: float, out: Array
) -> None:
    """Positions at ``tau_k = k dt`` (``out (K + 1,)``) of a profile with constant acceleration
    per grid cell: cell i starts at time ``t[i]`` at ``s[i]`` with speed ``v[i]`` and
    acceleration ``(x[i+1] - x[i]) / 2h`` (``x = v²``) for ``cell_t[i]``.

    One merge of the two sorted time axes; the result is clipped to the path end, ends on it
    and never decreases (the numpy reading: ``searchsorted``, gather, ``maximum.accumulate``).
    """
    n_cells = v.size - 1
    end = s[s.size - 1]
    i = 0
    best = -np.inf
    k_last = out.size - 1
    for k in range(k_last + 1):
        tau = k * dt_s
        while i < n_cells - 1 and t[i + 1] <= tau:
            i += 1
        delta = tau - t[i]
        if delta > cell_t[i]:
            delta = cell_t[i]
        acc = (x[i + 1] - x[i]) / (2.0 * h)
        pos = s[i] + v[i] * delta + 0.5 * acc * delta * delta
        if k == k_last or pos > end:
            pos = end
        if pos < best:
            pos = best
        best = pos
        out[k] = pos


@numba.njit(cache=True)
def signed_derivatives_into(q: Array, h: float, dq: Array, ddq: Array) -> None:
    """Signed first and second derivatives of ``q (5, N)`` along a uniform grid of step h into
    ``dq, ddq (5, N)``: central differences (the rows of :func:`grid_derivatives_into` before
    their absolute values); the ends copy their nearest interior value."""
    rows, n = q.shape
    c1 = 0.5 / h
    c2 = 1.0 / (h * h)
    for r in range(rows):
        x = q[r]
        for i in range(1, n - 1):
            dq[r, i] = (x[i + 1] - x[i - 1]) * c1
            ddq[r, i] = (x[i + 1] - 2.0 * x[i] + x[i - 1]) * c2
        dq[r, 0] = dq[r, 1]
        dq[r, n - 1] = dq[r, n - 2]
        ddq[r, 0] = ddq[r, 1]
        ddq[r, n - 1] = ddq[r, n - 2]


@numba.njit(cache=True)
def _acceleration_rows(
    i: int,
    dq: Array,
    ddq: Array,
    curvature: Array,
    acc_axes: Array,
    acc_tip: float,
    chord_u: Array,
    chord_k: Array,
    share: float,
    hi0: Array,
    hi1: Array,
    lo0: Array,
    lo1: Array,
) -> int:
    """The tangential accelerations ``u`` allowed at grid point i and squared speed x, as lines
    ``lo0[k] + lo1[k] x <= u <= hi0[k] + hi1[k] x``; returns how many.

    Axis c: ``|q''_c x + q'_c u| <= share a_c`` (signed: the path's own curvature may help or
    hinder). Tool tip: ``|u| + chord_k kappa x / chord_u <= share a_tip / chord_u`` per chord of
    the disc ``u² + (kappa x)² <= a_tip²`` (an inner polygon: never over the norm)."""
    k = 0
    for c in range(dq.shape[0]):
        d = dq[c, i]
        if abs(d) < 1e-12:
            continue  # no tangential share: |q'' x| <= a is in the limit curve
        room = share * acc_axes[c] / abs(d)
        slope = -ddq[c, i] / d
        hi0[k] = room
        hi1[k] = slope
        lo0[k] = -room
        lo1[k] = slope
        k += 1
    kap = curvature[i]
    for j in range(chord_u.size):
        room = share * acc_tip / chord_u[j]
        slope = chord_k[j] * kap / chord_u[j]
        hi0[k] = room
        hi1[k] = -slope
        lo0[k] = -room
        lo1[k] = slope
        k += 1
    return k


@numba.njit(cache=True)
def _largest_controllable(
    cap: float,
    count: int,
    hi0: Array,
    hi1: Array,
    lo0: Array,
    lo1: Array,
    next_x: float,
    h: float,
) -> float:
    """The largest ``x <= cap`` with an allowed ``u`` that reaches at most ``next_x`` over the
    cell (``x + 2 h u <= next_x``). The gap (lowest upper line minus highest lower line) is
    concave in x, so Newton steps on its active lines from the right reach the root in a few
    steps (lines: exactly)."""
    x = cap
    brake0 = next_x / (2.0 * h)
    brake1 = -1.0 / (2.0 * h)
    for _ in range(64):
        upper = brake0 + brake1 * x
        u0 = brake0
        u1 = brake1
        for k in range(count):
            v = hi0[k] + hi1[k] * x
            if v < upper:
                upper = v
                u0 = hi0[k]
                u1 = hi1[k]
        lower = -1e300
        l0 = 0.0
        l1 = 0.0
        for k in range(count):
            v = lo0[k] + lo1[k] * x
            if v > lower:
                lower = v
                l0 = lo0[k]
                l1 = lo1[k]
        if upper >= lower - 1e-12 * (abs(upper) + abs(lower)):
            return x
        slope = u1 - l1
        if slope >= 0.0:
            return 0.0  # infeasible at every smaller x too (the gap is concave)
        nxt = (l0 - u0) / slope
        if nxt >= x:
            nxt = x * (1.0 - 1e-12)
        if nxt <= 0.0:
            return 0.0
        x = nxt
    return x


@numba.njit(cache=True)
def phase_plane_into(
    x_cap: Array,
    dq: Array,
    ddq: Array,
    curvature: Array,
    acc_axes: Array,
    acc_tip: float,
    chord_u: Array,
    chord_k: Array,
    share: Array,
    h: float,
    controllable: Array,
    out: Array,
) -> None:
    """Time-optimal squared speed ``out (N,)`` under ``x_cap (N,)`` and the signed acceleration
    limits, at rest at both ends: a backward pass for the largest speeds from which the rest of
    the path can still be braked (``controllable (N,)``), then a forward pass at the largest
    allowed acceleration (the reachability form of TOPP-RA, one grid point at a time: each
    point's constraints are lines in (x, u), see :func:`_acceleration_rows`).

    ``dq, ddq (5, N)``: signed dq/ds, d²q/ds² of the axes; ``curvature (N,)`` of the tool tip;
    ``acc_axes (5,)``, ``acc_tip``: acceleration limits; ``share (N,)``: factor on every
    acceleration limit at each point (the repairs'); u = dv/dt is constant over a cell, so
    ``x[i+1] = x[i] + 2 h u[i]``.
    """
    n = x_cap.size
    phase_plane_range_into(
        x_cap,
        dq,
        ddq,
        curvature,
        acc_axes,
        acc_tip,
        chord_u,
        chord_k,
        share,
        h,
        0,
        n - 1,
        0.0,
        0.0,
        controllable,
        out,
    )


@numba.njit(cache=True)
def phase_plane_range_into(
    x_cap: Array,
    dq: Array,
    ddq: Array,
    curvature: Array,
    acc_axes: Array,
    acc_tip: float,
    chord_u: Array,
    chord_k: Array,
    share: Array,
    h: float,
    lo: int,
    hi: int,
    x_lo: float,
    x_hi: float,
    controllable: Array,
    out: Array,
) -> None:
    """:func:`phase_plane_into` over the grid points ``lo..hi`` only, from ``x_lo`` at lo to at
    most ``x_hi`` at hi (instead of rest at both ends); the rest of ``out`` is left as it is.
    ``controllable[lo]`` below ``x_lo`` means the start cannot be braked in time."""
    width = dq.shape[0] + chord_u.size
    hi0 = np.empty(width)
    hi1 = np.empty(width)
    lo0 = np.empty(width)
    lo1 = np.empty(width)
    controllable[hi] = x_hi
    for i in range(hi - 1, lo - 1, -1):
        count = _acceleration_rows(
            i, dq, ddq, curvature, acc_axes, acc_tip, chord_u, chord_k, share[i], hi0, hi1, lo0, lo1
        )
        controllable[i] = _largest_controllable(
            x_cap[i], count, hi0, hi1, lo0, lo1, controllable[i + 1], h
        )
    out[lo] = x_lo
    for i in range(lo, hi):
        count = _acceleration_rows(
            i, dq, ddq, curvature, acc_axes, acc_tip, chord_u, chord_k, share[i], hi0, hi1, lo0, lo1
        )
        x = out[i]
        upper = 1e300
        for k in range(count):
            v = hi0[k] + hi1[k] * x
            if v < upper:
                upper = v
        nxt = x + 2.0 * h * upper
        if nxt > controllable[i + 1]:
            nxt = controllable[i + 1]
        if nxt < 0.0:
            nxt = 0.0
        out[i + 1] = nxt


@numba.njit(cache=True)
def _jerk_step(v: float, a: float, h: float, jerk: float, acc: float) -> tuple[float, float]:
    """Speed and acceleration after travelling ``h`` from ``(v, a)`` with the acceleration rising
    at ``jerk`` up to ``acc`` (then constant): one cell of the jerk-limited departure curve."""
    if a < acc:
        # Time to reach acc and the distance covered meanwhile.
        t_a = (acc - a) / jerk
        d_a = t_a * (v + t_a * (0.5 * a + t_a * jerk / 6.0))
        if d_a >= h:
            # Newton on d(t) = v t + a t²/2 + J t³/6 = h (convex, increasing) from the right,
            # from the smallest of the upper bounds each term alone gives.
            t = min(t_a, (6.0 * h / jerk) ** (1.0 / 3.0))
            if v > 0.0:
                t = min(t, h / v)
            if a > 0.0:
                t = min(t, math.sqrt(2.0 * h / a))
            for _ in range(40):
                d = t * (v + t * (0.5 * a + t * jerk / 6.0)) - h
                dd = v + t * (a + 0.5 * jerk * t)
                if dd <= 0.0:
                    break
                step = d / dd
                t -= step
                if step < 1e-12 * t:
                    break
            return v + t * (a + 0.5 * jerk * t), a + jerk * t
        v = v + t_a * (a + 0.5 * jerk * t_a)
        h -= d_a
    return math.sqrt(v * v + 2.0 * acc * h), acc


@numba.njit(cache=True)
def dip_caps_into(x: Array, jerk: Array, acc: float, h: float, out: Array) -> None:
    """Squared-speed cap ``out (N,)`` that makes every speed rise of ``x (N,)`` jerk-limited.

    Forward: from each point where ``x`` binds, the speed may rise no faster than with the
    acceleration growing at ``jerk[i]`` (m/s³) from the profile's own (>= 0) up to ``acc``;
    backward the same for every fall (the arrival at each local minimum). ``out`` is the
    minimum of ``x`` and both curves.
    """
    n = x.size
    for i in range(n):
        out[i] = x[i]
    for direction in range(2):
        v = math.sqrt(max(x[0 if direction == 0 else n - 1], 0.0))
        a = 0.0
        for k in range(n - 1):
            i = k if direction == 0 else n - 1 - k
            j = i + 1 if direction == 0 else i - 1
            xp = x[j]
            if xp <= v * v:
                # Not rising: the profile binds (the departure curve only rises).
                v = math.sqrt(max(xp, 0.0))
                a = 0.0
                continue
            vn, an = _jerk_step(v, a, h, jerk[i], acc)
            if xp <= vn * vn:
                v = math.sqrt(max(xp, 0.0))
                a = (xp - x[i]) / (2.0 * h)
                if a < 0.0:
                    a = 0.0
                if a > an:
                    a = an
            else:
                v = vn
                a = an
                if vn * vn < out[j]:
                    out[j] = vn * vn


@numba.njit(cache=True)
def parabolic_erosion_into(f: Array, w: float, out: Array) -> None:
    """``out[p] = min_q f[q] + w (p - q)²`` over the indices of ``f (N,)`` (the lower envelope of
    parabolas, Felzenszwalb and Huttenlocher's linear-time distance transform)."""
    n = f.size
    v = np.empty(n, dtype=np.int64)
    z = np.empty(n + 1)
    k = 0
    v[0] = 0
    z[0] = -np.inf
    z[1] = np.inf
    for q in range(1, n):
        while True:
            r = v[k]
            s = ((f[q] + w * q * q) - (f[r] + w * r * r)) / (2.0 * w * (q - r))
            if s <= z[k] and k > 0:
                k -= 1
                continue
            break
        if s <= z[k]:
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            k = 0
            continue
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    k = 0
    for p in range(n):
        while z[k + 1] < p:
            k += 1
        d = p - v[k]
        out[p] = f[v[k]] + w * d * d


@numba.njit(cache=True)
def moving_average_into(s_k: Array, m: int, out: Array) -> None:
    """Moving average of ``m`` samples of ``s_k (K + 1,)`` over rest outside into
    ``out (K + m,)``, summed on the increments ``(s[k + 1] - s[k + 1 - m]) / m`` in order (the
    numpy reading: one ``cumsum``), ending exactly on ``s_k[-1]`` and never beyond it."""
    k1 = s_k.size
    end = s_k[k1 - 1]
    acc = 0.0
    out[0] = 0.0
    for k in range(k1 + m - 2):
        i_hi = k + 1
        if i_hi > k1 - 1:
            i_hi = k1 - 1
        i_lo = k + 1 - m
        if i_lo < 0:
            i_lo = 0
        acc += (s_k[i_hi] - s_k[i_lo]) / m
        out[k + 1] = acc if acc < end else end
    out[k1 + m - 2] = end


@numba.njit(cache=True)
def ladder_opening_into(
    x: Array, bend: Array, top: float, h: float, ladder: float, out: Array
) -> None:
    """Opening of ``x (N,)`` by parabolas of second derivative ``-top / ladder**k``, point i
    taking the rung k at or below its own ``bend[i]`` (k = ceil(log(top / bend) / log(ladder)),
    at least 0), and ``out`` the minimum of ``x`` and that; two :func:`parabolic_erosion_into`
    per rung in use."""
    n = x.size
    rung = np.empty(n, dtype=np.int64)
    last = 0
    scale = 1.0 / math.log(ladder)
    for i in range(n):
        k = math.ceil(math.log(top / bend[i]) * scale - 1e-12)
        if k < 0:
            k = 0
        rung[i] = k
        if k > last:
            last = k
        out[i] = x[i]
    used = np.zeros(last + 1, dtype=np.bool_)
    for i in range(n):
        used[rung[i]] = True
    eroded = np.empty(n)
    opened = np.empty(n)
    for k in range(last + 1):
        if not used[k]:
            continue
        w = 0.5 * top * h * h / ladder**k
        parabolic_erosion_into(x, w, eroded)
        for i in range(n):
            eroded[i] = -eroded[i]
        parabolic_erosion_into(eroded, w, opened)
        for i in range(n):
            if rung[i] == k and -opened[i] < out[i]:
                out[i] = -opened[i]
