from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from shared.contour import IncrementalContourEstimator, contour_errors, slerp_many
from shared.errors import ContourError, NonFiniteError, ShapeError

DOWN = np.array([0.0, 0.0, -1.0])


def brute_force_nearest(p_ref: np.ndarray, p_act: np.ndarray) -> np.ndarray:
    """Distance from each actual point to the nearest point of the whole polyline."""
    a, b = p_ref[:-1], p_ref[1:]
    d = b - a
    len2 = np.einsum("ij,ij->i", d, d)
    safe = np.where(len2 > 0, len2, 1.0)
    h = np.clip(np.einsum("mij,ij->mi", p_act[:, None, :] - a[None], d) / safe, 0.0, 1.0)
    h = np.where(len2 > 0, h, 0.0)
    foot = a[None] + h[..., None] * d[None]
    return np.linalg.norm(p_act[:, None, :] - foot, axis=2).min(axis=1)


def dense_curve(
    seed: int, n: int, min_radius_m: float = 0.02, max_step_m: float = 2e-4
) -> np.ndarray:
    """A random dense polyline like interpolation points: steps 0..0.2 mm (5 % standstill),
    turning radius >= 20 mm, n points (too short to come back near itself)."""
    rng = np.random.default_rng(seed)
    step = rng.uniform(0.0, max_step_m, n - 1)
    step[rng.random(n - 1) < 0.05] = 0.0
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    turn = rng.normal(size=3)
    pts = np.zeros((n, 3))
    for i in range(n - 1):
        turn = 0.9 * turn + 0.1 * rng.normal(size=3)
        t = turn - np.dot(turn, d) * d
        nt = np.linalg.norm(t)
        if nt > 0:
            d = d + (step[i] / min_radius_m) * t / nt
            d /= np.linalg.norm(d)
        pts[i + 1] = pts[i] + step[i] * d
    return pts


# The search stops at the first local minimum (Fig. 7); inside a polyline corner the neighbouring
# segment can be nearer by about |P - vertex| * turn angle^2, which on dense interpolation
# points is about a nanometre (measured: < 0.9 nm over 90,000 random queries; 1.02 nm once).
BRUTE_FORCE_TOL_M = 2e-9


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(30, 600),
    lag=st.integers(0, 12),
    noise_um=st.floats(0.0, 20.0),
    repeats=st.integers(0, 4),
)
def test_batch_search_equals_brute_force(
    seed: int, n: int, lag: int, noise_um: float, repeats: int
) -> None:
    rng = np.random.default_rng(seed)
    p_ref = dense_curve(seed, n)
    # Zero-length segments: duplicate some points (standstill, dwell).
    dup = rng.choice(n, size=min(repeats * 5, n), replace=False)
    p_ref = np.insert(p_ref, np.sort(dup), p_ref[np.sort(dup)], axis=0)
    m = p_ref.shape[0]
    k = np.arange(m)
    p_act = p_ref[np.maximum(k - lag, 0)] + rng.normal(0.0, noise_um * 1e-6, (m, 3))
    o = np.tile(DOWN, (m, 1))
    res = contour_errors(p_ref, o, p_act, o)
    assert_allclose(res.ttp_error_m, brute_force_nearest(p_ref, p_act), atol=BRUTE_FORCE_TOL_M)
    assert np.all((res.h >= 0) & (res.h <= 1))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), lag=st.integers(0, 12), repeats=st.integers(0, 4))
def test_incremental_equals_batch(seed: int, lag: int, repeats: int) -> None:
    rng = np.random.default_rng(seed)
    p_ref = dense_curve(seed, 200)
    # Orientation as a function of arc length, so standstill points share it (TTP-only search).
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p_ref, axis=0), axis=1))])
    tilt = 0.1 + 0.4 * arc / arc[-1]
    o_ref = np.stack([np.sin(tilt), np.zeros_like(tilt), -np.cos(tilt)], axis=1)
    # Dwell: whole poses repeated (zero-length segments).
    dup = np.sort(rng.choice(200, size=repeats * 5, replace=False))
    p_ref = np.insert(p_ref, dup, p_ref[dup], axis=0)
    o_ref = np.insert(o_ref, dup, o_ref[dup], axis=0)
    m = p_ref.shape[0]
    idx = np.maximum(np.arange(m) - lag, 0)
    p_act = p_ref[idx] + rng.normal(0.0, 5e-6, (m, 3))
    o_act = o_ref[idx]
    batch = contour_errors(p_ref, o_ref, p_act, o_act)
    est = IncrementalContourEstimator(capacity=64)
    foot = [0.0] * 6
    compared = ambiguous = 0
    for k in range(m):
        est.push(np.concatenate([p_ref[k], o_ref[k]]).tolist())
        est.estimate(np.concatenate([p_act[k], o_act[k]]).tolist(), foot)
        # The estimator only knows points up to k; the batch search sees the whole path.
        if batch.segment[k] > k:
            continue
        compared += 1
        assert est.result[0] == pytest.approx(batch.ttp_error_m[k], abs=BRUTE_FORCE_TOL_M)
        same_point = np.allclose(foot[:3], batch.foot_point[k], atol=1e-12, rtol=0)
        if not same_point:
            # Started from another segment, the search found the other local minimum of a corner.
            ambiguous += 1
            continue
        assert est.result[1] == pytest.approx(batch.tori_error_rad[k], abs=1e-12)
    assert ambiguous <= max(2, compared // 50)


def straight_path() -> np.ndarray:
    # An L-shaped polyline: along +x, then a corner at (3, 0, 0), then along +y.
    return (
        np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [3, 1, 0], [3, 2, 0]], dtype=float)
        * 1e-3
    )


@pytest.mark.parametrize(
    ("actual_mm", "start", "segment", "h", "iterations", "case"),
    [
        ((1.5, 0.2, 0.0), 2, 2, 0.5, 1, "a: inside the start segment"),
        ((0.5, 0.2, 0.0), 3, 1, 0.5, 3, "b: h < 0, search backwards twice"),
        ((3.2, 1.5, 0.0), 2, 5, 0.5, 4, "c: h > 1, search forwards"),
        ((3.5, -0.5, 0.0), 4, 3, 1.0, 2, "d: outside the corner, moved back then h > 1 -> vertex"),
        (
            (3.5, -0.5, 0.0),
            3,
            4,
            0.0,
            2,
            "e: outside the corner, moved forward then h < 0 -> vertex",
        ),
        ((-1.0, 0.3, 0.0), 2, 1, 0.0, 2, "before the path start: clamp to h = 0"),
        ((3.1, 3.0, 0.0), 4, 5, 1.0, 2, "beyond the path end: clamp to h = 1"),
    ],
)
def test_five_cases_of_fig7(actual_mm, start, segment, h, iterations, case) -> None:  # type: ignore[no-untyped-def]
    p = straight_path()
    o = np.tile(DOWN, (p.shape[0], 1))
    act = np.array([actual_mm]) * 1e-3
    res = contour_errors(p, o, act, o[:1], start_segment=[start])
    assert (int(res.segment[0]), float(res.h[0]), int(res.iterations[0])) == (
        segment,
        pytest.approx(h),
        iterations,
    ), case
    assert res.ttp_error_m[0] == pytest.approx(brute_force_nearest(p, act)[0], abs=1e-15)


def test_zero_length_segments_not_counted() -> None:
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float) * 1e-3
    o = np.tile(DOWN, (5, 1))
    res = contour_errors(p, o, np.array([[0.5e-3, 1e-4, 0]]), o[:1], start_segment=[4])
    # Start on segment 4 (1->2 mm): h < 0; skip the two standstill segments; land on segment 1.
    assert int(res.segment[0]) == 1
    assert int(res.iterations[0]) == 2
    assert res.ttp_error_m[0] == pytest.approx(1e-4)


def test_degenerate_path_is_a_point() -> None:
    p = np.zeros((4, 3))
    o = np.tile(DOWN, (4, 1))
    res = contour_errors(p, o, np.array([[3e-6, 4e-6, 0.0]]), o[:1])
    assert res.ttp_error_m[0] == pytest.approx(5e-6)
    assert int(res.iterations[0]) == 0
    est = IncrementalContourEstimator(8)
    for _ in range(4):
        est.push([0, 0, 0, 0, 0, -1.0])
    est.estimate([3e-6, 4e-6, 0.0, 0, 0, -1.0])
    assert est.result[0] == pytest.approx(5e-6)
    assert est.result[2] == 0.0


def test_orientation_error_uses_slerp() -> None:
    p = np.array([[0, 0, 0], [1e-3, 0, 0]])
    o = np.array([[0.0, 0.0, -1.0], [math.sin(0.2), 0.0, -math.cos(0.2)]])
    tilt = 0.05  # actual orientation at the foot's slerp angle 0.1 plus 0.05 about y
    o_act = np.array([[math.sin(0.1 + tilt), 0.0, -math.cos(0.1 + tilt)]])
    res = contour_errors(p, o, np.array([[0.5e-3, 0.0, 0.0]]), o_act, start_segment=[1])
    assert res.h[0] == pytest.approx(0.5)
    assert res.tori_error_rad[0] == pytest.approx(tilt, rel=1e-12)


def test_slerp_small_angle_fallback() -> None:
    o0 = np.array([[0.0, 0.0, -1.0]])
    o1 = np.array([[1e-12, 0.0, -1.0]]) / np.linalg.norm([1e-12, 0.0, -1.0])
    out = slerp_many(o0, o1, np.array([0.5]))
    assert np.all(np.isfinite(out))
    assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    big = slerp_many(o0, np.array([[1.0, 0.0, 0.0]]), np.array([0.5]))
    assert_allclose(big[0], [math.sqrt(0.5), 0.0, -math.sqrt(0.5)], atol=1e-15)


def test_bad_inputs() -> None:
    p = straight_path()
    o = np.tile(DOWN, (p.shape[0], 1))
    with pytest.raises(ShapeError, match=r"p_act: expected shape \(n, 3\)"):
        contour_errors(p, o, np.zeros((2, 2)), o[:2])
    with pytest.raises(NonFiniteError, match="p_ref: non-finite"):
        contour_errors(np.full((3, 3), np.nan), o[:3], p[:1], o[:1])
    with pytest.raises(ContourError, match="empty"):
        contour_errors(np.zeros((0, 3)), np.zeros((0, 3)), p[:1], o[:1])
    with pytest.raises(ShapeError, match="matching lengths"):
        contour_errors(p, o[:2], p[:1], o[:1])
