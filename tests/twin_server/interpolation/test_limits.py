"""The limit checker, and every limit held on the standard and on randomised dual-NURBS paths."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import make_interp_spline

from shared.machine import Machine
from twin_server.interpolation import (
    DEFAULT_SLACK,
    InterpolationOptions,
    check_limits,
    interpolate,
)
from twin_server.interpolation.limits import check_axis_arrays, finite_differences
from twin_server.toolpath import DualNurbsPath, Nurbs, OrientationForm, load_toolpath

DT = 0.002


def random_path(seed: int, n: int = 10, feed_m_per_s: float = 0.05) -> DualNurbsPath:
    """A seeded random-walk tip (steps of ~10 mm) with a randomly tilting and turning tool."""
    rng = np.random.default_rng(seed)
    tips = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    tilt = rng.uniform(0.05, 0.6, n) * rng.choice([-1.0, 1.0], n)
    azimuth = np.cumsum(rng.normal(scale=0.5, size=n))
    oris = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )
    x = np.linspace(0.0, 1.0, n)
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(
        Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed_m_per_s
    )


def cubic_axes(n: int, coeff: float, axis: int) -> np.ndarray:
    """Axis ``axis`` follows ``coeff * t³`` (m or rad); the others stand still."""
    q = np.zeros((n, 5))
    t = np.arange(n) * DT
    q[:, axis] = coeff * t**3
    return q


def test_finite_differences_shapes_and_values() -> None:
    x = (np.arange(10.0) * DT * 0.1)[:, None] * np.ones((1, 2))  # 0.1 m/s, then rest
    v, a, j = finite_differences(x, DT)
    assert v.shape == (15, 2) and a.shape == (14, 2) and j.shape == (13, 2)
    assert_allclose(v[3:12], 0.1)  # inside: constant velocity
    assert_allclose(v[:3], 0.0)
    assert_allclose(v[12:], 0.0)  # after the last sample: at rest


def test_peaks_and_usage_of_a_cubic(damped_machine: Machine) -> None:
    # Third differences of c t³ are exactly 6 c; the rest padding adds the stop after the end.
    jmax = damped_machine.limits[0].jerk_max
    coeff = 0.5 * jmax / 6.0
    q = cubic_axes(40, coeff, 0)
    _, _, j = finite_differences(q, DT)
    assert_allclose(j[3:-6, 0], 6 * coeff, rtol=1e-6)
    rep = check_axis_arrays(q, DT, damped_machine)
    assert rep.jerk_max[0] >= 6 * coeff * (1 - 1e-9)
    assert rep.jerk_max[1:].max() == 0.0
    assert rep.velocity_usage[0] == pytest.approx(rep.velocity_max[0] / 0.25)


def test_verdict_uses_the_slack(damped_machine: Machine) -> None:
    vmax = damped_machine.limits[1].velocity_max
    n = 2000
    for factor, ok in (
        (1.0, True),
        (1.0 + 0.5 * DEFAULT_SLACK, True),
        (1.0 + 3 * DEFAULT_SLACK, False),
    ):
        q = np.zeros((n, 5))
        # Y at constant speed factor * vmax, entered and left smoothly enough for acc/jerk:
        # only the velocity verdict is asked here.
        q[:, 1] = np.arange(n) * DT * vmax * factor
        rep = check_axis_arrays(q, DT, damped_machine)
        assert rep.velocity_usage[1] == pytest.approx(factor)
        assert any("axis Y velocity" in m for m in rep.violations) is not ok


def test_abrupt_start_is_a_violation(damped_machine: Machine) -> None:
    q = np.zeros((50, 5))
    q[:, 0] = np.arange(50) * DT * 0.01  # starts at 10 mm/s without ramp
    rep = check_axis_arrays(q, DT, damped_machine)
    assert not rep.passed
    assert any("axis X acceleration" in m for m in rep.violations)
    assert any("axis X jerk" in m for m in rep.violations)


def test_tip_limits_are_checked(damped_machine: Machine) -> None:
    q = np.zeros((10, 5))
    tip = np.zeros((10, 3))
    tip[5:, 0] = 1e-6  # a 1 µm step
    rep = check_axis_arrays(q, DT, damped_machine, tip, 2.0, 40.0)
    assert rep.tip_feed_max_m_per_s == pytest.approx(1e-6 / DT)
    assert rep.tip_jerk_usage > 1.0
    assert any("tool-tip jerk" in m for m in rep.violations)


@pytest.mark.parametrize("name", ["s-curve", "cone-frustum", "circle"])
def test_standard_paths_pass(name: str, damped_machine: Machine) -> None:
    it = interpolate(load_toolpath(name).path, damped_machine)
    rep = check_limits(it, damped_machine)
    assert rep.passed, rep.violations
    summ = it.summary()
    assert summ.limits_passed
    assert summ.jerk_usage == pytest.approx(tuple(rep.jerk_usage))


@pytest.mark.parametrize("seed", range(6))
def test_random_paths_pass(seed: int, damped_machine: Machine) -> None:
    path = random_path(seed)
    it = interpolate(path, damped_machine)
    rep = check_limits(it, damped_machine)
    assert rep.passed, rep.violations
    assert rep.tip_jerk_usage <= 1.0 + DEFAULT_SLACK
    assert it.feed_deviation().size == 0 or it.feed_deviation().max() < 1e-3
    assert np.linalg.norm(it.tip[0] - path.tip(np.array([0.0]))[0]) < 1e-12


@pytest.mark.parametrize("seed", range(3))
def test_random_paths_pass_at_high_feed(seed: int, damped_machine: Machine) -> None:
    # 200 mm/s: the axis and tip acceleration/jerk limits bind, not the feed.
    it = interpolate(
        random_path(100 + seed, feed_m_per_s=0.2), damped_machine, InterpolationOptions()
    )
    rep = check_limits(it, damped_machine)
    assert rep.passed, rep.violations
