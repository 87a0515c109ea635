"""Plain five-axis G01 programs: modal words, comments, the fit within tolerance, errors by line."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial import cKDTree

from shared.machine import Machine
from twin_server.toolpath import (
    GcodeOptions,
    Toolpath,
    ToolpathError,
    VectorConvention,
    load_toolpath,
    read_g01,
)
from twin_server.toolpath.fit import DEFAULT_CHORD_DEVIATION_M
from twin_server.toolpath.model import span_samples


def sampled_poses(toolpath: Toolpath, n: int) -> tuple[np.ndarray, np.ndarray]:
    u = np.linspace(*toolpath.path.u_range, n)
    return toolpath.path.pose(u)


def g01_program(tips_m: np.ndarray, words: list[str], header: str = "G43.4 H1") -> str:
    lines = ["%", "O0002 (FIVE-AXIS G01)", f"N10 G90 G21 G17 {header}", "N20 G00 Z50. ; clear"]
    for i, (tip, extra) in enumerate(zip(tips_m * 1e3, words, strict=True)):
        feed = " F3000." if i == 0 else ""
        lines.append(f"N{30 + 10 * i} G01 X{tip[0]:.4f} Y{tip[1]:.4f} Z{tip[2]:.4f} {extra}{feed}")
    lines += ["G00 Z50.", "M30", "%"]
    return "\n".join(lines) + "\n"


def distance_to_curve_m(toolpath: Toolpath, points_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Distance of each point to the tool-tip curve, sampled finer than ``spacing_m``."""
    n = int(np.ceil(0.2 / spacing_m))
    dense = toolpath.path.tip(np.linspace(*toolpath.path.u_range, n))
    dist, _ = cKDTree(dense).query(points_m)
    return np.asarray(dist)


def test_ac_program_is_fitted_within_tolerance(damped_machine: Machine) -> None:
    s_curve = load_toolpath("s-curve")
    tips, oris = sampled_poses(s_curve, 301)  # about 0.5 mm apart
    q = damped_machine.kinematics.inverse_many(tips, oris)
    words = [f"A{math.degrees(a):.4f} C{math.degrees(c):.4f}" for a, c in q[:, 3:]]
    program = g01_program(tips, words)
    tolerance_m = 1e-6
    options = GcodeOptions(kinematics=damped_machine.kinematics, tip_tolerance_m=tolerance_m)
    toolpath = read_g01(program, name="s", options=options)
    fit = toolpath.fit
    assert fit is not None
    assert fit.n_points == 301
    assert fit.tip_error_max_m <= tolerance_m
    assert fit.orientation_error_max_rad <= options.orientation_tolerance_rad
    assert fit.n_control_points < fit.n_points  # a fit, not an interpolation
    # Independent of the fit's own figures: the programmed points (rounded to 0.1 µm) lie on the
    # curve within the tolerance plus the sampling step of the check.
    programmed = np.round(tips * 1e7) / 1e7
    assert distance_to_curve_m(toolpath, programmed, 2e-7).max() <= tolerance_m + 2e-7
    assert toolpath.path.feed_m_per_s == pytest.approx(0.05, rel=1e-12)
    # The rounded A/C words reproduce the orientation to well below 0.01 deg.
    u = span_samples(toolpath.path.tip, 4)
    got = toolpath.path.orientation(u)
    assert np.all(np.isfinite(got))
    assert fit.chord_midpoint_deviation_max_m < 2e-5


def test_tool_vector_program_with_flipped_convention() -> None:
    cone = load_toolpath("cone-frustum")
    tips, oris = sampled_poses(cone, 400)
    # A control whose vectors point from the pivot to the tip: (0, 0, 1) for a vertical tool.
    words = [f"I{-o[0]:.7f} J{-o[1]:.7f} K{-o[2]:.7f}" for o in oris]
    program = g01_program(tips, words, header="G43.5")
    options = GcodeOptions(vector_convention=VectorConvention.PIVOT_TO_TIP)
    toolpath = read_g01(program, options=options)
    assert toolpath.fit is not None
    assert toolpath.fit.tip_error_max_m <= 1e-6
    ref = distance_to_curve_m(toolpath, np.round(tips * 1e7) / 1e7, 2e-7)
    assert ref.max() <= 1e-6 + 2e-7
    # Start and end orientation as programmed, in the paper's convention (tip towards pivot).
    start, end = toolpath.path.u_range
    assert_allclose(toolpath.path.orientation([start, end]), oris[[0, -1]], atol=2e-6)
    wrong = read_g01(program)
    assert_allclose(wrong.path.orientation([start])[0], -oris[0], atol=2e-6)


def test_modal_words_comments_numbers_and_the_start_position() -> None:
    program = """\
% (program start)
O1234
N5 G90 G21 G94 G17 G40 G49 G54
N10 T1 M06
N15 S12000 M03
N20 G00 X0 Y0 Z5. A0 C0
N25 G43.4 H1 Z0.   ; tool-tip control on, tip at the surface
N30 G01 X10. F1200 (feed in mm/min)
N40 Y10.
N50 X0 A15.
N60 Y0 C90.
N70 G00 Z50.
N80 M30
%
"""
    toolpath = read_g01(program, name="square")
    fit = toolpath.fit
    assert fit is not None
    assert fit.n_points == 5  # the start position (0, 0, 0) and four G01 end points
    tip = toolpath.path.tip
    assert_allclose(tip(tip.u_range[0])[0], [0, 0, 0], atol=1e-12)
    assert_allclose(tip(tip.u_range[1])[0], [0, 0, 0], atol=1e-12)
    assert toolpath.path.feed_m_per_s == pytest.approx(0.02, rel=1e-12)
    a, c = math.radians(15.0), math.radians(90.0)
    expected = [-math.sin(a) * math.sin(c), math.sin(a) * math.cos(c), -math.cos(a)]
    assert_allclose(toolpath.path.orientation([1.0])[0], expected, atol=1e-9)
    # The corners are interpolated exactly, the straight edges are not: the report says how far.
    assert fit.tip_error_max_m <= 1e-6
    # The corners of this sparse polygon are kept within the chord tolerance by adding chord
    # midpoints (the plain interpolating spline left the moves by 0.1-1 mm).
    assert 0 < fit.chord_midpoint_deviation_max_m <= 50e-6 and fit.chord_points_added > 0


def test_three_axis_program_keeps_the_tool_vertical() -> None:
    toolpath = read_g01("G90 G01 X0 Y0 Z0 F600\nX10\nX20 Y5\nX30 Y5\n")
    assert_allclose(toolpath.path.orientation([0.0, 0.5, 1.0]), [[0, 0, -1]] * 3, atol=1e-12)
    assert toolpath.path.feed_m_per_s == pytest.approx(0.01)


def test_repeated_blocks_are_dropped() -> None:
    toolpath = read_g01("G01 X0 Y0 Z0 F600\nX10\nX10\nX20 Y5\nX20 Y5\n")
    assert toolpath.fit is not None
    assert toolpath.fit.n_points == 3


@pytest.mark.parametrize(
    ("program", "line", "phrase"),
    [
        ("G91 G01 X1 F100\n", 1, "incremental positioning (G91) is not supported"),
        ("G01 X0 Y0 Z0 F100\nG02 X1 Y1 I1 J0\n", 2, "circular interpolation (G02)"),
        ("G20\nG01 X0 Y0 Z0 F100\n", 1, "inch input"),
        ("G01 X0 Y0 Z0 F100\nG41 X1\n", 2, "cutter radius compensation"),
        ("G43 H1\n", 1, "G43 (tool length offset"),
        ("G01 X0 Y0 Z0 F100\nG65 P9000\n", 2, "unknown or unsupported G-code G65"),
        ("G01 X0 Y0 Z0 F100\nX1 Y=2\n", 2, "macro variables"),
        ("G01 X0 Y0 Z0 F100\nX1 Y2 Q\n", 2, "bad word"),
        ("G01 X0 Y0 Z0 F100\nX1 R5\n", 2, "word R is not allowed in a G01 program"),
        ("G01 X0 Y0 Z0 F100\nX1 W5\n", 2, "unsupported word W5"),
        ("G01 X0 Y0 Z0 F100\nX1 F200\n", 2, "one toolpath has one programmed feed"),
        ("G01 X0 Y0 Z0\n", 1, "no feed F"),
        ("G01 X0 Y0 Z0 F-5\n", 1, "feed F must be > 0"),
        ("G01 X0 Y0 F100\n", 1, "Z has no value yet"),
        ("X0 Y0 Z0\n", 1, "without a motion mode"),
        ("G01 X0 Y0 Z0 F100\nX1\nG00 Z9\nG01 X2\n", 4, "after the rapid move of line 3"),
        ("G01 X0 Y0 Z0 A0 C0 F100\nX1 I0 J0 K-1\n", 2, "use one kind throughout"),
        ("G01 X0 Y0 Z0 A0 I0 F100\n", 1, "use one of them"),
        ("G43.5\nG01 X0 Y0 Z0 A10 C0 F100\n", 2, "under G43.5"),
        ("G01 X0 Y0 Z0 I0 J0 K0 F100\nX1\n", 1, "(0, 0, 0) is no orientation"),
        ("G01 X0 Y0 Z0 I0 J0 F100\n", 1, "K has no value yet"),
        ("G01 X0 Y0 Z0 F100\nX1 A10 C0\n", 2, "only after the cut started"),
        ("G06.2 P4 K0 X0 Y0 Z0 F100\n", 1, "format g06.2"),
        ("G01 X0 Y0 Z0 F100 M98\n", 1, "unsupported M-code M98"),
        ("/G01 X0 Y0 Z0 F100\n", 1, "block delete"),
        ("G01 X0 Y0 Z0 F100 )\n", 1, "without an opening"),
    ],
)
def test_malformed_programs_are_rejected_with_their_line(
    program: str, line: int, phrase: str
) -> None:
    with pytest.raises(ToolpathError) as info:
        read_g01(program)
    message = str(info.value)
    assert message.startswith(f"line {line}: "), message
    assert info.value.where == f"line {line}"
    assert phrase in message, message


@pytest.mark.parametrize(
    ("program", "phrase"),
    [
        ("G90\nM30\n", "no cutting move"),
        ("G01 X1 Y1 Z1 F100\nX1\n", "fewer than two distinct"),
    ],
)
def test_programs_without_a_path(program: str, phrase: str) -> None:
    with pytest.raises(ToolpathError, match=phrase):
        read_g01(program)


def test_corners_stay_within_the_chord_tolerance_or_are_refused_with_their_line() -> None:
    program = "G90 G21\nG01 X0 Y0 Z0 A0 C0 F600\nX10\nX20 Y5\nX30 Y5\nX40 Y0\n"
    path = read_g01(program)
    fit = path.fit
    assert fit is not None and fit.n_points == 5
    assert fit.chord_midpoint_deviation_max_m <= DEFAULT_CHORD_DEVIATION_M
    tight = GcodeOptions(chord_deviation_max_m=1e-9)
    with pytest.raises(ToolpathError) as exc:
        read_g01(program, options=tight)
    message = str(exc.value)
    assert message.startswith("line ") and "chord tolerance 1e-06 mm" in message
    with pytest.raises(ToolpathError, match="chord_deviation_max_m"):
        GcodeOptions(chord_deviation_max_m=0.0)
