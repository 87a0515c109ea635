"""C travel, the refined grid near the rotary singularity and the compiled kernels.

C is moved by whole (half) turns into its travel before any axis is commanded; a path whose C
curve spans more than the travel is refused naming axis, place and travel. The compiled kernels
give what the numpy definitions give.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.interpolate import make_interp_spline

from shared.axes import Axis
from shared.errors import KinematicsError
from shared.machine import Machine
from twin_server.interpolation import InterpolationOptions, check_limits, interpolate
from twin_server.interpolation.interpolator import _channel_limits, _violation_details
from twin_server.interpolation.kernels import within_limits
from twin_server.interpolation.schedule import PoseEvaluator, sample_in_time
from twin_server.toolpath import DualNurbsPath, Nurbs, OrientationForm


def winding_path(turns: float, feed_m_per_s: float = 0.05) -> DualNurbsPath:
    """A 0.3 m straight line along which the tilted tool turns ``turns`` times about Z."""
    n = 8 * math.ceil(turns) + 8
    x = np.linspace(0.0, 1.0, n)
    tips = np.stack([0.3 * x - 0.15, np.zeros(n), np.zeros(n)], axis=1)
    azimuth = 2.0 * math.pi * turns * x
    tilt = 0.3
    oris = np.stack(
        [
            math.sin(tilt) * np.cos(azimuth),
            math.sin(tilt) * np.sin(azimuth),
            np.full(n, -math.cos(tilt)),
        ],
        axis=1,
    )
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(
        Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed_m_per_s
    )


def test_a_winding_that_fits_starts_on_a_shifted_branch(damped_machine: Machine) -> None:
    # 3.5 turns (1260 deg) fit the 1440 deg travel only if C does not start near 0.
    it = interpolate(winding_path(3.5), damped_machine)
    c = it.axes[:, Axis.C]
    assert math.degrees(c.max() - c.min()) == pytest.approx(1260.0, abs=2.0)
    assert math.degrees(c.max()) <= 720.0 and math.degrees(c.min()) >= -720.0
    assert check_limits(it, damped_machine).passed


def test_a_winding_beyond_the_travel_names_axis_place_and_travel(
    damped_machine: Machine,
) -> None:
    with pytest.raises(KinematicsError) as info:
        interpolate(winding_path(4.5), damped_machine)
    text = str(info.value)
    assert "axis C outside travel" in text
    assert "C must turn through 16" in text  # ~1620 deg
    assert "[-720, 720] deg" in text
    assert "s = " in text and "path parameter u = " in text


@pytest.mark.parametrize("name", ["grid_refine_max", "max_grid_points"])
def test_grid_options_are_validated(name: str) -> None:
    with pytest.raises(ValueError, match=name):
        InterpolationOptions(**{name: 0})


def test_compiled_axes_match_the_plain_inverse_kinematics(damped_machine: Machine) -> None:
    path = winding_path(1.25)
    it = interpolate(path, damped_machine)
    tip, ori = PoseEvaluator.build(path).pose(it.u)
    reference = damped_machine.kinematics.inverse_many(tip, ori, float(it.axes[0, Axis.C]))
    assert_allclose(it.axes, reference, rtol=0, atol=1e-12)


def test_compiled_pose_matches_the_numpy_horner_scheme() -> None:
    path = winding_path(1.25)
    evaluator = PoseEvaluator.build(path)
    u = np.random.default_rng(3).uniform(*path.u_range, 500)
    tip, ori = evaluator.pose(u)
    h = evaluator.homogeneous(u)
    raw = h[4:7] / h[7]
    assert_allclose(tip, (h[0:3] / h[3]).T, rtol=0, atol=1e-15)
    assert_allclose(ori, (raw / np.linalg.norm(raw, axis=0)).T, rtol=0, atol=1e-15)


def test_compiled_limit_check_agrees_with_the_numpy_one(damped_machine: Machine) -> None:
    rng = np.random.default_rng(11)
    dt = damped_machine.cycle_time_s
    lim = _channel_limits(damped_machine, 0.05, 2.0, 40.0, 0.0)
    base = interpolate(winding_path(0.5), damped_machine)
    verdicts = []
    for scale in (0.0, 1e-9, 1e-7, 1e-6, 1e-5):
        axes = base.axes + scale * rng.standard_normal(base.axes.shape)
        tip = base.tip + scale * rng.standard_normal(base.tip.shape)
        fast = within_limits(
            axes,
            np.ascontiguousarray(tip),
            lim.velocity[1:] * dt,
            lim.acceleration[1:] * dt**2,
            lim.jerk[1:] * dt**3,
            float(lim.acceleration[0]) * dt**2,
            float(lim.jerk[0]) * dt**3,
        )
        _, _, breach = _violation_details(axes, tip, dt, lim)
        verdicts.append(fast)
        assert fast == (breach is None), scale
    assert verdicts[0] and not verdicts[-1]  # both outcomes were exercised


def test_compiled_time_sampling_matches_the_numpy_reading() -> None:
    rng = np.random.default_rng(5)
    n = 400
    s = np.linspace(0.0, 0.08, n + 1)
    x = np.concatenate(([0.0], rng.uniform(1e-4, 4e-3, n - 1), [0.0]))
    dt = 0.002
    out = sample_in_time(s, x, dt, 10**6)
    # The numpy reading: searchsorted, gather, clip to the end, never decreasing.
    v = np.sqrt(x)
    h = s[1] - s[0]
    cell_t = 2.0 * h / (v[:-1] + v[1:])
    t = np.concatenate(([0.0], np.cumsum(cell_t)))
    tau = np.arange(math.ceil(t[-1] / dt) + 1) * dt
    idx = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, v.size - 2)
    delta = np.minimum(tau - t[idx], cell_t[idx])
    ref = s[idx] + v[idx] * delta + 0.5 * (x[idx + 1] - x[idx]) / (2.0 * h) * delta**2
    ref[-1] = s[-1]
    ref = np.maximum.accumulate(np.minimum(ref, s[-1]))
    assert out.shape == ref.shape
    assert_allclose(out, ref, rtol=0, atol=1e-15)
