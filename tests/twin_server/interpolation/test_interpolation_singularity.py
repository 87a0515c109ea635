"""The rotary singularity: programs that start or pass vertical interpolate within every limit,
the commanded orientation keeps within its tolerance, C does not flip, errors say where."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.machine import Machine
from twin_server.interpolation import (
    Interpolation,
    InterpolationError,
    InterpolationOptions,
    check_limits,
    interpolate,
)
from twin_server.interpolation.singularity import tilt_and_azimuth
from twin_server.toolpath.loader import parse_toolpath

# The G43.5 program: the tool starts vertical and tilts away.
START_VERTICAL = """G43.5
G01 X10. Y0. Z0. I0 J0 K-1. F600
X20. I0 J0.1 K-1.
X30. Y5. I0 J0.2 K-1.
X40. Y10. I0.1 J0.2 K-1.
"""
# The same with the tool passing exactly through vertical (second pose).
THROUGH_VERTICAL = """G43.5
G01 X10. Y0. Z0. I0 J-0.1 K-1. F600
X20. I0 J0 K-1.
X30. Y5. I0 J0.2 K-1.
X40. Y10. I0.1 J0.2 K-1.
"""
# In one plane through the C axis: A changes sign, C never has to move.
THROUGH_IN_A_PLANE = """G43.5
G01 X10. Y0. Z0. I0 J-0.1 K-1. F600
X20. I0 J0 K-1.
X30. Y5. I0 J0.2 K-1.
X40. Y10. I0 J0.3 K-1.
"""
# Passing 1 mrad beside the C axis: without the tolerance C would turn by a half turn.
NEAR_VERTICAL = """G43.5
G01 X10. Y0. Z0. I0.001 J-0.1 K-1. F600
X20. I0.001 J0 K-1.
X30. Y5. I0.001 J0.2 K-1.
X40. Y10. I0.1 J0.2 K-1.
"""
PROGRAMS = {
    "start-vertical": START_VERTICAL,
    "through-vertical": THROUGH_VERTICAL,
    "through-in-a-plane": THROUGH_IN_A_PLANE,
    "near-vertical": NEAR_VERTICAL,
}


@pytest.fixture(scope="module")
def singular_runs(paper_machine: Machine) -> dict[str, Interpolation]:
    return {
        name: interpolate(parse_toolpath(text).path, paper_machine)
        for name, text in PROGRAMS.items()
    }


@pytest.mark.parametrize("name", list(PROGRAMS))
def test_singular_programs_meet_every_limit(
    name: str, singular_runs: dict[str, Interpolation], paper_machine: Machine
) -> None:
    it = singular_runs[name]
    rep = check_limits(it, paper_machine)
    assert rep.passed, rep.violations
    # The tip keeps its path and feed: it ends where the program ends.
    assert_allclose(it.tip[-1], [0.04, 0.01, 0.0], atol=1e-9)


@pytest.mark.parametrize("name", list(PROGRAMS))
def test_deviation_within_tolerance_and_inside_the_cone(
    name: str, singular_runs: dict[str, Interpolation]
) -> None:
    it = singular_runs[name]
    opts = it.options
    dev = it.orientation_deviation_rad
    assert dev.shape == (it.cycles,)
    assert dev.max() <= opts.orientation_tolerance_rad
    tilt, _ = tilt_and_azimuth(it.programmed_orientation)
    assert np.all(dev[tilt > opts.singularity_cone_rad] < 1e-9)
    # The deviation is the angle between the programmed and the commanded orientation, and the
    # commanded one is what the axes give (contour errors are measured against it).
    cos = np.clip(np.einsum("ij,ij->i", it.orientation, it.programmed_orientation), -1, 1)
    assert_allclose(np.arccos(cos), dev, atol=2e-7)
    tips, oris = it.machine.kinematics.forward_many(it.axes)
    assert_allclose(oris, it.orientation, atol=1e-12)
    assert_allclose(tips, it.tip, atol=1e-12)
    summary = it.summary()
    assert summary.orientation_deviation_max_rad == pytest.approx(float(dev.max()))
    assert summary.to_dict()["orientation_deviation_max_mrad"] == pytest.approx(
        dev.max() * 1e3, abs=1e-6
    )


def test_c_does_not_flip_and_a_plane_pass_holds_c(
    singular_runs: dict[str, Interpolation],
) -> None:
    for name, it in singular_runs.items():
        # No half turn between cycles, and no net half turn the path does not call for.
        assert np.abs(np.diff(it.axes[:, 4])).max() < 0.01, name
    plane = singular_runs["through-in-a-plane"]
    # C held: the corner at X20 gets chord points (G01 corner blending), whose fit leaves the
    # plane by ~1e-17; C then moves by at most a few µrad (encoder resolution), never turns.
    assert np.ptp(plane.axes[:, 4]) < 1e-5
    assert plane.axes[:, 3].min() < 0.0 < plane.axes[:, 3].max()  # A changes sign instead
    assert plane.orientation_deviation_rad.max() < 1e-6  # 2 mrad allowed


def test_a_tighter_tolerance_stays_within_itself(paper_machine: Machine) -> None:
    opts = InterpolationOptions(orientation_tolerance_rad=5e-4)
    it = interpolate(parse_toolpath(NEAR_VERTICAL).path, paper_machine, opts)
    assert check_limits(it, paper_machine).passed
    assert it.orientation_deviation_rad.max() <= 5e-4


def test_paths_away_from_the_singularity_keep_the_programmed_orientation(
    damped_machine: Machine,
) -> None:
    tilted = THROUGH_VERTICAL.replace("J-0.1 K", "J0.3 K").replace("I0 J0 K", "I0 J0.25 K")
    it = interpolate(parse_toolpath(tilted).path, damped_machine)
    assert it.orientation_deviation_rad.max() == 0.0
    assert np.array_equal(it.orientation, it.programmed_orientation)


def test_singularity_options_are_validated() -> None:
    for kwargs in (
        {"singularity_cone_rad": 0.0},
        {"singularity_cone_rad": 1.0},
        {"orientation_tolerance_rad": -1e-3},
        {"orientation_tolerance_rad": 0.04},  # not below the default cone
    ):
        with pytest.raises(InterpolationError, match=next(iter(kwargs))):
            InterpolationOptions(**kwargs)  # type: ignore[arg-type]


def test_no_schedule_names_axis_place_and_limit(paper_machine: Machine) -> None:
    # One repair round is too few for this program: the error must say where and what.
    path = parse_toolpath(NEAR_VERTICAL).path
    with pytest.raises(InterpolationError) as info:
        interpolate(path, paper_machine, InterpolationOptions(max_repair_iterations=1))
    err = info.value
    text = str(err)
    assert "after 1 repair rounds" in text
    assert err.axis is not None and err.axis in text
    assert err.s_m is not None and err.u is not None
    assert f"s = {err.s_m * 1e3:.4f} mm" in text and "path parameter u =" in text
    assert err.limit is not None and err.limit in text
    u0, u1 = path.u_range
    assert u0 <= err.u <= u1
    # Only options that exist are named.
    assert "feed_override" in text and "limit_margin" not in text
    assert math.isfinite(err.s_m)
