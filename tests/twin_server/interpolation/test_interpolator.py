"""NURBS direct interpolation: shapes, rest at both ends, chord error, feed tracking, options."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import make_interp_spline

from shared.errors import ContourTwinError, KinematicsError
from shared.machine import Machine
from twin_server.interpolation import (
    ArcLengthTable,
    Interpolation,
    InterpolationError,
    InterpolationOptions,
    check_limits,
    interpolate,
)
from twin_server.interpolation.arclength import SpanPolynomials
from twin_server.interpolation.kernels import phase_plane_into
from twin_server.interpolation.schedule import (
    CHORD_K,
    CHORD_U,
    PoseEvaluator,
    erode,
    jerk_filter,
)
from twin_server.toolpath import (
    DualNurbsPath,
    Nurbs,
    OrientationForm,
    ToolpathError,
    load_toolpath,
    standard_toolpath_names,
)

STANDARD = ("s-curve", "cone-frustum", "circle")
FEED_M_PER_S = 0.05


def fitted_path(tips: np.ndarray, oris: np.ndarray, feed_m_per_s: float) -> DualNurbsPath:
    """Cubic dual NURBS through tips ``(n, 3)`` and orientation vectors ``(n, 3)``."""
    x = np.linspace(0.0, 1.0, tips.shape[0])
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(
        Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed_m_per_s
    )


def tilted(tilt: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    return np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )


def line_path(length_m: float = 0.06, feed_m_per_s: float = FEED_M_PER_S) -> DualNurbsPath:
    """Straight line in X, the tool tilting from vertical to 10 deg (starts at the singularity)."""
    n = 6
    tips = np.stack([np.linspace(0.0, length_m, n), np.zeros(n), np.zeros(n)], axis=1)
    oris = tilted(np.linspace(0.0, math.radians(10.0), n), np.full(n, 0.3))
    return fitted_path(tips, oris, feed_m_per_s)


def helix_path(turns: int = 2, radius_m: float = 0.02) -> DualNurbsPath:
    a = np.linspace(0.0, 2 * np.pi * turns, 16 * turns + 1)
    tips = np.stack([radius_m * np.cos(a), radius_m * np.sin(a), 0.002 * a / (2 * np.pi)], axis=1)
    oris = tilted(0.3 + 0.1 * np.sin(a / 3), 0.3 * np.sin(a / 5))
    return fitted_path(tips, oris, FEED_M_PER_S)


@pytest.fixture(scope="module")
def s_curve() -> DualNurbsPath:
    return load_toolpath("s-curve").path


@pytest.fixture(scope="module")
def standard_runs(damped_machine: Machine) -> dict[str, Interpolation]:
    return {name: interpolate(load_toolpath(name).path, damped_machine) for name in STANDARD}


def chord_errors_dense(interp: Interpolation, samples: int = 7) -> np.ndarray:
    """Max distance between each chord and the true curve, sampled at ``samples`` interior u."""
    u0, u1 = interp.u[:-1], interp.u[1:]
    w = np.arange(1, samples + 1) / (samples + 1)
    u = (u0[:, None] + (u1 - u0)[:, None] * w[None, :]).ravel()
    p = interp.path.tip(u).reshape(u0.size, samples, 3)
    a = interp.tip[:-1, None, :]
    chord = (interp.tip[1:] - interp.tip[:-1])[:, None, :]
    length2 = np.sum(chord * chord, axis=2)
    h = np.clip(np.sum((p - a) * chord, axis=2) / np.where(length2 > 0, length2, 1.0), 0, 1)
    foot = a + h[:, :, None] * chord
    return np.linalg.norm(p - foot, axis=2).max(axis=1)


def test_standard_paths_are_the_expected_ones() -> None:
    assert set(STANDARD) <= set(standard_toolpath_names())


@pytest.mark.parametrize("name", STANDARD)
def test_shapes_and_pose(name: str, standard_runs: dict[str, Interpolation]) -> None:
    it = standard_runs[name]
    n = it.cycles
    assert it.dt_s == pytest.approx(0.002)
    for arr, shape in (
        (it.u, (n,)),
        (it.s, (n,)),
        (it.tip, (n, 3)),
        (it.orientation, (n, 3)),
        (it.feed_m_per_s, (n,)),
        (it.scheduled_feed_m_per_s, (n,)),
        (it.axes, (n, 5)),
    ):
        assert arr.shape == shape
        assert np.all(np.isfinite(arr))
    assert_allclose(np.linalg.norm(it.orientation, axis=1), 1.0, atol=1e-12)
    # Axis commands reproduce the pose through forward kinematics.
    tips, oris = it.machine.kinematics.forward_many(it.axes)
    assert_allclose(tips, it.tip, atol=1e-12)
    assert_allclose(oris, it.orientation, atol=1e-12)
    # C is unwrapped: no jumps of a half turn.
    assert np.abs(np.diff(it.axes[:, 4])).max() < 0.1
    assert np.all(np.diff(it.s) >= 0.0) and np.all(np.diff(it.u) >= 0.0)


@pytest.mark.parametrize("name", STANDARD)
def test_starts_and_ends_at_rest_on_the_path_ends(
    name: str, standard_runs: dict[str, Interpolation]
) -> None:
    it = standard_runs[name]
    u0, u1 = it.path.u_range
    assert it.u[0] == u0 and it.u[-1] == pytest.approx(u1, abs=1e-12)
    assert_allclose(it.tip[0], it.path.tip(np.array([u0]))[0], atol=1e-12)
    assert_allclose(it.tip[-1], it.path.tip(np.array([u1]))[0], atol=1e-9)
    # The first and last cycle move less than a micrometre (jerk-limited start and stop).
    assert it.feed_m_per_s[0] * it.dt_s < 1e-6
    assert it.feed_m_per_s[-2] * it.dt_s < 1e-6
    assert it.feed_m_per_s[-1] == 0.0 and it.scheduled_feed_m_per_s[-1] == 0.0


@pytest.mark.parametrize("name", STANDARD)
def test_standard_paths_meet_every_limit(
    name: str, standard_runs: dict[str, Interpolation], damped_machine: Machine
) -> None:
    rep = check_limits(standard_runs[name], damped_machine)
    assert rep.passed, rep.violations
    assert rep.tip_jerk_usage <= 1.001
    assert rep.tip_acceleration_usage <= 1.001


@pytest.mark.parametrize("name", STANDARD)
def test_chord_error_under_setting(name: str, standard_runs: dict[str, Interpolation]) -> None:
    it = standard_runs[name]
    dense = chord_errors_dense(it)
    assert dense.max() <= it.options.chord_error_max_m
    # The summary's mid-cycle estimate agrees with the dense check.
    assert it.summary().chord_error_max_m == pytest.approx(dense.max(), rel=0.05)


def test_chord_error_bound_slows_a_tight_setting(
    damped_machine: Machine, standard_runs: dict[str, Interpolation]
) -> None:
    path = load_toolpath("circle").path
    opts = InterpolationOptions(chord_error_max_m=1e-8)
    it = interpolate(path, damped_machine, opts)
    assert chord_errors_dense(it).max() <= 1e-8
    # r = 20 mm, 10 nm: v <= 2/dt sqrt(2 r delta) = 20 mm/s, well below the 50 mm/s feed.
    v_chord = 2.0 / it.dt_s * math.sqrt(2 * 0.02 * 1e-8)
    assert it.scheduled_feed_m_per_s.max() <= v_chord * 1.001
    assert it.duration_s > 2.0 * standard_runs["circle"].duration_s


@pytest.mark.parametrize("name", STANDARD)
def test_realised_feed_follows_schedule_in_cruise(
    name: str, standard_runs: dict[str, Interpolation]
) -> None:
    it = standard_runs[name]
    dev = it.feed_deviation()
    assert dev.size > it.cycles // 2  # most of the path is cruise
    assert dev.max() < 1e-3
    assert it.summary().max_feed_deviation == pytest.approx(dev.max())
    # Never above the programmed feed.
    assert it.feed_m_per_s.max() <= FEED_M_PER_S * (1 + 1e-6)
    assert it.scheduled_feed_m_per_s.max() <= FEED_M_PER_S * (1 + 1e-9)


def test_scheduled_feed_is_jerk_limited(standard_runs: dict[str, Interpolation]) -> None:
    it = standard_runs["circle"]
    s = np.concatenate([[0.0] * 3, it.s, [it.s[-1]] * 3])
    jerk = np.diff(s, 3) / it.dt_s**3
    assert np.abs(jerk).max() <= it.tip_jerk_max_m_per_s3 * (1 + 1e-6)
    acc = np.diff(s, 2) / it.dt_s**2
    assert np.abs(acc).max() <= it.tip_acceleration_max_m_per_s2 * (1 + 1e-6)


def test_circle_time_close_to_feed_time(standard_runs: dict[str, Interpolation]) -> None:
    it = standard_runs["circle"]
    at_feed = it.s[-1] / FEED_M_PER_S
    assert at_feed < it.duration_s < at_feed + 0.2


def test_feed_override_scales_a_feed_limited_path(
    damped_machine: Machine, standard_runs: dict[str, Interpolation]
) -> None:
    slow = interpolate(
        load_toolpath("circle").path, damped_machine, InterpolationOptions(feed_override=0.5)
    )
    assert slow.programmed_feed_m_per_s == pytest.approx(0.025)
    assert slow.scheduled_feed_m_per_s.max() <= 0.025 * (1 + 1e-9)
    assert slow.duration_s == pytest.approx(2 * standard_runs["circle"].duration_s, rel=0.05)


def test_tip_limits_from_options_are_honoured(
    damped_machine: Machine, s_curve: DualNurbsPath
) -> None:
    opts = InterpolationOptions(tip_acceleration_max_m_per_s2=0.5, tip_jerk_max_m_per_s3=5.0)
    it = interpolate(s_curve, damped_machine, opts)
    rep = check_limits(it, damped_machine)
    assert rep.passed, rep.violations
    assert rep.tip_acceleration_max_m_per_s2 <= 0.5 * 1.001
    assert rep.tip_jerk_max_m_per_s3 <= 5.0 * 1.001


def test_tip_limits_default_to_the_linear_axes(damped_machine: Machine) -> None:
    it = interpolate(line_path(), damped_machine)
    assert it.tip_acceleration_max_m_per_s2 == pytest.approx(2.0)
    assert it.tip_jerk_max_m_per_s3 == pytest.approx(40.0)


def test_vertical_start_has_no_c_jump(damped_machine: Machine) -> None:
    it = interpolate(line_path(), damped_machine)
    assert it.orientation[0] == pytest.approx([0.0, 0.0, -1.0])
    assert check_limits(it, damped_machine).passed
    c = it.axes[:, 4]
    assert c[0] == pytest.approx(c[-1], abs=1e-6)  # the tilt plane is constant: C never moves


def test_long_helix(damped_machine: Machine) -> None:
    it = interpolate(helix_path(turns=2), damped_machine)
    assert check_limits(it, damped_machine).passed
    assert it.feed_deviation().max() < 1e-3
    assert chord_errors_dense(it).max() <= 1e-6


def test_deterministic(damped_machine: Machine, s_curve: DualNurbsPath) -> None:
    a = interpolate(s_curve, damped_machine)
    b = interpolate(s_curve, damped_machine)
    assert np.array_equal(a.axes, b.axes) and np.array_equal(a.s, b.s)


def test_summary_and_to_dict(standard_runs: dict[str, Interpolation]) -> None:
    it = standard_runs["s-curve"]
    summ = it.summary()
    assert summ.cycles == it.cycles
    assert summ.duration_s == pytest.approx((it.cycles - 1) * it.dt_s)
    assert summ.path_length_m == pytest.approx(0.14637, rel=1e-3)
    assert summ.limits_passed
    assert len(summ.velocity_usage) == 5 and max(summ.velocity_usage) <= 1.001
    d = summ.to_dict()
    assert d["path_length_mm"] == pytest.approx(summ.path_length_m * 1e3, rel=1e-6)
    assert set(d["jerk_usage_pct"]) == {"X", "Y", "Z", "A", "C"}
    full = it.to_dict(every=10)
    text = json.dumps(full)
    assert json.loads(text)["summary"]["cycles"] == it.cycles
    assert len(full["t_s"]) == len(full["axes"]["C_deg"]) == math.ceil(it.cycles / 10)
    assert full["tip_mm"][0] == pytest.approx((it.tip[0] * 1e3).tolist())
    assert full["axes"]["A_deg"][-1] == pytest.approx(math.degrees(it.axes[-1, 3]))
    with pytest.raises(InterpolationError):
        it.to_dict(every=0)


def test_arc_length_table_of_a_circle() -> None:
    circle = load_toolpath("circle").path
    table = ArcLengthTable.build(circle.tip, 1e-3)
    # The shipped circle's control points are rounded to 1 nm.
    assert table.length_m == pytest.approx(2 * math.pi * 0.02, rel=1e-8)
    s = np.linspace(0.0, table.length_m, 20001)
    p = circle.tip(table.u_of_s(s))
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    # Chords of 6.3 µm on r = 20 mm differ from the arc by 4e-9 relative.
    assert_allclose(step, s[1] - s[0], rtol=1e-6)


def test_span_polynomials_and_nurbs_share_the_quotient_rule() -> None:
    # A rational quarter circle (middle weight sqrt(1/2)): exact, so its derivatives are known.
    quarter = Nurbs(
        2, [0, 0, 0, 1, 1, 1], [[1, 0, 0], [1, 1, 0], [0, 1, 0]], [1, math.sqrt(0.5), 1]
    )
    u = np.linspace(0.0, 1.0, 101)
    direct = quarter.derivatives(u, 2)
    by_span = SpanPolynomials.of(quarter).derivatives(u, 2)
    for d, s in zip(direct, by_span, strict=True):
        assert_allclose(s.T, d, rtol=0, atol=1e-12)
    p, d1, d2 = direct
    # |P| = 1, so P . P' = 0 and P . P'' = -|P'|².
    assert_allclose(np.linalg.norm(p, axis=1), 1.0, rtol=0, atol=1e-14)
    assert_allclose(np.einsum("ij,ij->i", p, d1), 0.0, rtol=0, atol=1e-13)
    assert_allclose(np.einsum("ij,ij->i", p, d2), -np.einsum("ij,ij->i", d1, d1), atol=1e-12)


def test_options_are_validated() -> None:
    bad: list[dict[str, object]] = [
        {"chord_error_max_m": 0.0},
        {"chord_error_max_m": -1e-6},
        {"chord_error_max_m": 1.0},
        {"tip_acceleration_max_m_per_s2": 0.0},
        {"tip_jerk_max_m_per_s3": float("nan")},
        {"feed_override": 0.0},
        {"feed_override": 2.5},
        {"limit_margin": 0.5},
        {"limit_margin": -0.1},
        {"grid_step_m": 0.0},
        {"grid_step_m": 0.01},
        {"table_step_m": float("inf")},
        {"max_repair_iterations": 0},
        {"max_cycles": 1.5},
        {"max_cycles": True},
        {"feed_override": "1"},
    ]
    for kwargs in bad:
        with pytest.raises(InterpolationError) as info:
            InterpolationOptions(**kwargs)  # type: ignore[arg-type]
        assert next(iter(kwargs)) in str(info.value)
        assert isinstance(info.value, ValueError) and isinstance(info.value, ContourTwinError)


def test_every_option_is_documented() -> None:
    doc = InterpolationOptions.__doc__ or ""
    for name in InterpolationOptions.field_names():
        assert f"{name} :" in doc, name


def test_pure_reorientation_is_refused(damped_machine: Machine) -> None:
    n = 5
    tips = np.zeros((n, 3))
    oris = tilted(np.linspace(0.1, 0.3, n), np.zeros(n))
    with pytest.raises(ToolpathError, match="stands still"):
        interpolate(fitted_path(tips, oris, FEED_M_PER_S), damped_machine)


def test_too_many_cycles_is_refused(damped_machine: Machine, s_curve: DualNurbsPath) -> None:
    with pytest.raises(InterpolationError, match="max_cycles"):
        interpolate(s_curve, damped_machine, InterpolationOptions(max_cycles=100))


def test_outside_travel_is_refused(damped_machine: Machine) -> None:
    n = 5
    tips = np.stack([np.linspace(0.0, 0.5, n), np.zeros(n), np.zeros(n)], axis=1)  # X to 500 mm
    oris = tilted(np.full(n, 0.2), np.zeros(n))
    with pytest.raises(KinematicsError, match="outside travel"):
        interpolate(fitted_path(tips, oris, FEED_M_PER_S), damped_machine)


def test_pose_evaluator_matches_the_curves() -> None:
    for name in STANDARD:
        path = load_toolpath(name).path
        u = np.linspace(*path.u_range, 2001)
        tip, ori = PoseEvaluator.build(path).pose(u)
        ref_tip, ref_ori = path.pose(u)
        assert_allclose(tip, ref_tip, atol=1e-13)
        assert_allclose(ori, ref_ori, atol=1e-12)


def _phase_plane(
    cap: np.ndarray,
    dq: np.ndarray,
    ddq: np.ndarray,
    curvature: np.ndarray,
    acc: np.ndarray,
    acc_tip: float,
    share: np.ndarray,
    h: float,
) -> np.ndarray:
    x = np.empty(cap.size)
    phase_plane_into(
        cap, dq, ddq, curvature, acc, acc_tip, CHORD_U, CHORD_K, share, h, np.empty(cap.size), x
    )
    return x


def test_phase_plane_on_a_line_is_the_textbook_pass() -> None:
    # Only X moves, along the path (dX/ds = 1) and straight: the allowed acceleration is
    # share * min(a_X, a_tip) everywhere, and the passes are the classic backward/forward ones.
    rng = np.random.default_rng(7)
    n, h = 400, 1e-4
    cap = rng.uniform(0.0, 4e-3, n) ** 1.5 + 1e-6
    share = rng.uniform(0.5, 1.0, n)
    dq = np.zeros((5, n))
    dq[0] = 1.0
    acc = np.array([1.5, 2.0, 2.0, 10.0, 20.0])
    x = _phase_plane(cap, dq, np.zeros((5, n)), np.zeros(n), acc, 2.0, share, h)
    a = share * 1.5
    ref = cap.copy()
    ref[0] = ref[-1] = 0.0
    for i in range(n - 2, -1, -1):
        ref[i] = min(ref[i], ref[i + 1] + 2 * a[i] * h)
    for i in range(n - 1):
        ref[i + 1] = min(ref[i + 1], ref[i] + 2 * a[i] * h)
    assert_allclose(x, ref, rtol=1e-9, atol=1e-15)


def test_phase_plane_holds_the_signed_limits_and_uses_them() -> None:
    # Random signed path derivatives: every cell's tangential acceleration keeps every axis and
    # the tip's norm inside the limits at the cell's start (the collocation TOPP-RA uses), and
    # where the curvature term helps, the profile brakes harder than the magnitudes would allow.
    rng = np.random.default_rng(11)
    n, h = 600, 2e-4
    cap = np.full(n, 0.01)
    dq = rng.normal(scale=1.0, size=(5, n))
    ddq = rng.normal(scale=40.0, size=(5, n))
    curvature = rng.uniform(0.0, 30.0, n)
    acc = np.array([2.0, 2.0, 2.0, 12.0, 25.0])
    share = np.ones(n)
    x = _phase_plane(cap, dq, ddq, curvature, acc, 2.0, share, h)
    assert x[0] == 0.0 and x[-1] == 0.0
    assert np.all(x >= 0.0) and np.all(x <= cap)
    u = np.diff(x) / (2 * h)
    axis_acc = ddq[:, :-1] * x[:-1] + dq[:, :-1] * u
    assert np.all(np.abs(axis_acc) <= acc[:, None] * (1 + 1e-9) + 1e-12)
    tip = np.hypot(u, curvature[:-1] * x[:-1])
    assert np.all(tip <= 2.0 * (1 + 1e-9))
    # The same path under the sign-blind bound |q''| x + |q'| |u| <= a: at least one cell uses
    # more tangential acceleration than that bound allows (the signs are what TOPP-RA exploits).
    blind = (acc[:, None] - np.abs(ddq[:, :-1]) * x[:-1]) / np.abs(dq[:, :-1])
    assert np.any(np.abs(u) > blind.min(axis=0) * (1 + 1e-6))


def test_erode_caps_each_neighbourhood() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(1.0, 2.0, 300)
    width = rng.integers(0, 12, 300)
    out = erode(x, width)
    ref = x.copy()
    for i in range(x.size):
        lo, hi = max(0, i - width[i]), min(x.size, i + width[i] + 1)
        ref[lo:hi] = np.minimum(ref[lo:hi], x[i])
    # Widths are rounded up, never down: the result is at most the exact erosion.
    assert np.all(out <= ref)
    assert np.all(out >= x.min())


def test_jerk_filter_bounds_the_third_difference() -> None:
    dt, a, m = 0.002, 2.0, 50
    # Bang-bang acceleration: +a, cruise, -a back to rest (exact per-cycle integration).
    acc = np.concatenate([np.full(50, a), np.zeros(40), np.full(50, -a)])
    v = np.concatenate([[0.0], np.cumsum(acc) * dt])
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * dt + 0.5 * acc * dt * dt)])
    assert v[-1] == pytest.approx(0.0, abs=1e-12)
    f = jerk_filter(s, m)
    assert f.size == s.size + m - 1 and f[0] == 0.0 and f[-1] == s[-1]
    padded = np.concatenate([[0.0] * 3, f, [f[-1]] * 3])
    jerk = np.abs(np.diff(padded, 3)) / dt**3
    assert jerk.max() <= 2 * a / (m * dt) * (1 + 1e-6)
    assert np.abs(np.diff(padded, 2)).max() / dt**2 <= a * (1 + 1e-6)
