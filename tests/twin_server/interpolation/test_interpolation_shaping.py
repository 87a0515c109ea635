"""Jerk shaping of the phase-plane profile: departure curves at the dips, rounded peaks, the
windowed phase-plane passes (issue 15's fifth part)."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose

from twin_server.interpolation.kernels import (
    dip_caps_into,
    parabolic_erosion_into,
    phase_plane_into,
    phase_plane_range_into,
)
from twin_server.interpolation.schedule import CHORD_K, CHORD_U, _opening, round_peaks


def test_parabolic_erosion_is_the_lower_envelope() -> None:
    rng = np.random.default_rng(5)
    f = rng.uniform(0.0, 1.0, 300)
    for w in (1e-4, 0.03, 2.0):
        out = np.empty_like(f)
        parabolic_erosion_into(f, w, out)
        q = np.arange(f.size)
        ref = (f[None, :] + w * (q[:, None] - q[None, :]) ** 2).min(axis=1)
        assert_allclose(out, ref, rtol=0, atol=1e-12)


def test_dip_caps_follow_the_jerk_limited_departure_curve() -> None:
    # A V-shaped dip to rest in the middle (bang-bang at a = 2 m/s²): both sides become
    # v = J t²/2 at distance d = J t³/6 from the bottom, until the acceleration reaches a.
    n, h, acc, jerk = 2001, 1e-6, 2.0, 40.0
    d = np.abs(np.arange(n) - n // 2) * h
    x = 2.0 * acc * d + 1e-3 * (d > 0.5e-3)  # a plateau step further out stays untouched
    out = np.empty_like(x)
    dip_caps_into(x, np.full(n, jerk), acc, h, out)
    assert np.all(out <= x)
    t = np.cbrt(6.0 * d / jerk)
    ramp = t < acc / jerk  # still on the parabola (the acceleration has not reached a)
    assert ramp.sum() > 100
    assert_allclose(np.sqrt(out[ramp]), 0.5 * jerk * t[ramp] ** 2, rtol=1e-6, atol=1e-12)
    # Symmetric: the fall into the dip is the mirror image of the rise out of it.
    assert_allclose(out, out[::-1], rtol=1e-9, atol=1e-15)


def test_dip_caps_leave_a_jerk_limited_profile_alone() -> None:
    n, h, jerk = 500, 1e-5, 40.0
    x = np.full(n, 4e-4)  # constant speed: nothing rises
    out = np.empty_like(x)
    dip_caps_into(x, np.full(n, jerk), 2.0, h, out)
    assert_allclose(out, x, rtol=0, atol=0)


def test_round_peaks_bounds_the_bend_and_only_lowers() -> None:
    rng = np.random.default_rng(9)
    n, h = 3000, 2e-4
    # Peaks and plateau entries: a saw of random slopes under a plateau.
    slopes = rng.uniform(-4.0, 4.0, n // 100).repeat(100)
    x = np.minimum(np.abs(np.cumsum(slopes) * h) + 1e-4, 6e-3)
    for bend in (np.full(n, 150.0), np.full(n, 1500.0)):
        out = round_peaks(x, h, bend)
        assert np.all(out <= x + 1e-18)
        assert np.any(out < x - 1e-6)  # there were peaks to round
        d2 = out[2:] - 2.0 * out[1:-1] + out[:-2]
        assert np.all(d2 >= -bend[1:-1] * h * h * (1 + 1e-9) - 1e-15)


def test_round_peaks_computes_only_near_the_sharp_bends() -> None:
    # A bound that varies along the path (rungs a factor 2 apart): the stretches computed
    # around the sharp bends give what the opening over the whole path gives.
    rng = np.random.default_rng(10)
    n, h = 6000, 2e-4
    slopes = np.zeros(n)
    for start in (500, 2500, 4800):  # three isolated hills on a plateau
        slopes[start : start + 80] = 3.0
        slopes[start + 80 : start + 160] = -3.0
    x = 2e-3 + np.cumsum(slopes) * h
    bend = np.repeat(rng.uniform(100.0, 2000.0, 6), n // 6)
    out = round_peaks(x, h, bend)
    assert np.any(out < x - 1e-6)
    assert_allclose(out, _opening(x, h, bend, float(bend.max())), rtol=0, atol=1e-12)


def test_round_peaks_keeps_a_gentle_profile() -> None:
    n, h = 400, 1e-4
    s = np.arange(n) * h
    x = 1e-3 - 10.0 * (s - s[-1] / 2) ** 2  # x'' = -20, within the bound 50
    out = round_peaks(x, h, np.full(n, 50.0))
    assert_allclose(out, x, rtol=0, atol=1e-15)


def test_phase_plane_range_matches_the_whole_path_pass() -> None:
    rng = np.random.default_rng(13)
    n, h = 800, 2e-4
    cap = rng.uniform(1e-4, 4e-3, n)
    dq = rng.normal(scale=1.0, size=(5, n))
    ddq = rng.normal(scale=20.0, size=(5, n))
    curvature = rng.uniform(0.0, 30.0, n)
    acc = np.array([2.0, 2.0, 2.0, 12.0, 25.0])
    share = np.ones(n)
    args = (cap, dq, ddq, curvature, acc, 2.0, CHORD_U, CHORD_K, share, h)
    whole = np.empty(n)
    phase_plane_into(*args, np.empty(n), whole)
    ranged = np.full(n, np.nan)
    phase_plane_range_into(*args, 0, n - 1, 0.0, 0.0, np.empty(n), ranged)
    assert_allclose(ranged, whole, rtol=0, atol=0)
    # A window started and ended on the whole-path profile reproduces it inside.
    lo, hi = 200, 600
    part = whole.copy()
    part[lo + 1 : hi] = -1.0
    controllable = np.empty(n)
    phase_plane_range_into(*args, lo, hi, whole[lo], whole[hi], controllable, part)
    assert controllable[lo] >= whole[lo] * (1 - 1e-12)
    assert_allclose(part, whole, rtol=1e-12, atol=1e-18)
