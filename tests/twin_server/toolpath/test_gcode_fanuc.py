"""Fanuc G06.2 NURBS programs: import, the manual's rules (each with its line), round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.machine import Machine
from twin_server.toolpath import (
    GcodeOptions,
    OrientationForm,
    ToolpathError,
    VectorConvention,
    load_toolpath,
    read_g06_2,
    toolpath_to_document,
    write_g06_2,
)
from twin_server.toolpath.model import span_samples

# The Fanuc manual's example: rank 3 (degree 2), three control points, three closing knots.
MANUAL_EXAMPLE = """\
N001 G0 X0.0 Y0.0 Z0.0
N002 G05 P10000 ; high-speed, high-precision mode on
N003 G06.2 P3 K0.0 X0.0 Y0.0 Z0.0 R1.0 F5000.
N004 K0.0 X0.0 Y5.0 Z0.0 R1.0
N005 K0.0 X5.0 Y5.0 Z0.0 R1.0
N006 K1.0
N007 K1.0
N008 K1.0
N009 G05 P0
"""

VALID = """\
%
O0100 (A/C NURBS)
G90 G21 G17
G00 X0 Y0 Z0 A0 C0
G06.2 P4 K0 X0 Y0 Z0 A0 C0 R1 F3000
K0 X10 Y0 Z0 A10 C20 R1
K0 X20 Y10 Z0 A20 C40 R1
K0 X30 Y10 Z0 A30 C90 R1
K1
K1
K1
K1
G01 Z20. (retract)
M30
%
"""


def test_manual_example() -> None:
    toolpath = read_g06_2(MANUAL_EXAMPLE)
    tip = toolpath.path.tip
    assert tip.degree == 2
    assert_allclose(tip.knots, [0, 0, 0, 1, 1, 1])
    assert_allclose(tip.points, [[0, 0, 0], [0, 0.005, 0], [0.005, 0.005, 0]], atol=1e-15)
    assert toolpath.path.feed_m_per_s == pytest.approx(5000.0 / 60.0 * 1e-3, rel=1e-15)
    # No orientation words: the tool stays at A = C = 0, O = (0, 0, -1) (Eq. 3).
    assert_allclose(toolpath.path.orientation([0.0, 0.5, 1.0]), [[0, 0, -1]] * 3, atol=1e-15)
    assert toolpath.fit is None


def test_rotary_axes_become_an_orientation_curve_within_tolerance(
    damped_machine: Machine,
) -> None:
    options = GcodeOptions(kinematics=damped_machine.kinematics, orientation_tolerance_rad=1e-5)
    toolpath = read_g06_2(VALID, options=options)
    assert toolpath.fit is not None
    assert toolpath.fit.orientation_error_max_rad <= 1e-5
    # Independent check: the rotary NURBS evaluated and mapped by the forward kinematics.
    from twin_server.toolpath.nurbs import Nurbs

    knots = [0, 0, 0, 0, 1, 1, 1, 1]
    ac_deg = [[0, 0, 0], [10, 20, 0], [20, 40, 0], [30, 90, 0]]
    rotary = Nurbs(3, knots, np.radians(ac_deg))
    tip = Nurbs(3, knots, np.array([[0, 0, 0], [10, 0, 0], [20, 10, 0], [30, 10, 0]]) * 1e-3)
    u = np.linspace(0.0, 1.0, 997)
    q = np.zeros((u.size, 5))
    q[:, 3:] = rotary(u)[:, :2]
    _, expected = damped_machine.kinematics.forward_many(q)
    got = toolpath.path.orientation(u)
    angle = np.arctan2(np.linalg.norm(np.cross(got, expected), axis=1), np.sum(got * expected, 1))
    assert angle.max() <= 1e-5
    # The tip curve is unchanged by the knots the orientation fit inserted.
    assert_allclose(toolpath.path.tip(u), tip(u), rtol=0, atol=1e-15)


def _assert_same_curves(a_doc: dict, b_doc: dict) -> None:
    for key in ("knots", "tip_mm"):
        assert_allclose(np.asarray(b_doc[key]), np.asarray(a_doc[key]), rtol=0, atol=1e-9)
    wa = a_doc["weights"] or [1.0] * len(a_doc["tip_mm"])
    wb = b_doc["weights"] or [1.0] * len(b_doc["tip_mm"])
    assert_allclose(wb, wa, rtol=0, atol=1e-9)
    assert b_doc["feed_mm_per_s"] == pytest.approx(a_doc["feed_mm_per_s"], abs=1e-9)
    assert b_doc["degree"] == a_doc["degree"]


@pytest.mark.parametrize("name", ["circle", "cone-frustum"])
def test_json_to_g06_2_to_json_round_trip(name: str) -> None:
    toolpath = load_toolpath(name)
    again = read_g06_2(write_g06_2(toolpath), name=name)
    a = toolpath_to_document(toolpath).model_dump()
    b = toolpath_to_document(again).model_dump()
    _assert_same_curves(a, b)
    assert_allclose(
        np.asarray(b["orientation"]["points"]),
        np.asarray(a["orientation"]["points"]),
        rtol=0,
        atol=1e-9,
    )
    assert again.fit is None


def test_second_point_form_round_trips_as_the_same_poses() -> None:
    toolpath = load_toolpath("s-curve")
    assert toolpath.path.form is OrientationForm.SECOND_POINT
    again = read_g06_2(write_g06_2(toolpath))
    assert again.path.form is OrientationForm.VECTOR
    _assert_same_curves(
        toolpath_to_document(toolpath).model_dump(), toolpath_to_document(again).model_dump()
    )
    u = span_samples(toolpath.path.tip, 8)
    assert_allclose(again.path.orientation(u), toolpath.path.orientation(u), rtol=0, atol=1e-9)


def test_vector_convention_flips_the_sign() -> None:
    toolpath = load_toolpath("cone-frustum")
    flipped = write_g06_2(toolpath, vector_convention=VectorConvention.PIVOT_TO_TIP)
    assert "PIVOT_TO_TIP" in flipped
    u = np.linspace(0.0, 1.0, 101)
    options = GcodeOptions(vector_convention=VectorConvention.PIVOT_TO_TIP)
    same = read_g06_2(flipped, options=options)
    assert_allclose(same.path.orientation(u), toolpath.path.orientation(u), atol=1e-12)
    opposite = read_g06_2(flipped)
    assert_allclose(opposite.path.orientation(u), -toolpath.path.orientation(u), atol=1e-12)
    # In the paper's convention a tool at A = 0 points (0, 0, -1).
    assert toolpath.path.orientation([0.0])[0, 2] < -0.9


HEAD = "G90 G21\nG06.2 P4 K0 X0 Y0 Z0 F3000\n"


@pytest.mark.parametrize(
    ("program", "line", "phrase"),
    [
        # every control block carries a knot
        (HEAD + "X1 Y0 Z0\n", 3, "without knot K"),
        # non-decreasing knots
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK0.5 X4\nK0.4 X5\nK1\nK1\nK1\nK1\n", 7, "non-decreasing"),
        # clamped start: the first P knots equal
        (HEAD + "K0 X1\nK0.2 X2\nK0.4 X3\nK1\nK1\nK1\nK1\n", 4, "first P4 knots must be equal"),
        # clamped end: the P closing knots equal
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1\nK2\nK2\n", 8, "closing knots must be equal"),
        # #knots = #points + rank: too few closing knots before the end of the program
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1\nK1\nM30\n", 9, "until the curve is closed"),
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1\nK1\n", 8, "got 3"),
        # ... or too many
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1\nK1\nK1\nK1\n", 10, "exactly P knot-only"),
        # a linear move before the curve is closed
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nG01 X9\n", 7, "not closed"),
        # weights > 0
        (HEAD + "K0 X1 R0\n", 3, "weight R must be > 0"),
        (HEAD + "K0 X1 R-1.5\n", 3, "weight R must be > 0"),
        # no knot value more than P times (PS1008)
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK0 X4\n", 6, "PS1008"),
        # inner knots at most P - 1 times
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK.5 X4\nK.5 X5\nK.5 X6\nK.5 X7\n", 9, "would break"),
        # rank range and placement
        ("G06.2 P5 K0 X0 Y0 Z0 F3000\n", 1, "rank P must be 2, 3 or 4"),
        (HEAD + "K0 X1 P3\n", 3, "rank P belongs in the G06.2 block"),
        # at least P control points
        (HEAD + "K0 X1\nK0 X2\nK1\n", 5, "at least 4 control points"),
        # control point after the closing knots started
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1 X5\n", 7, "after the closing"),
        # unknown G-code, bad words, G91, ...
        (HEAD + "G12 K0 X1\n", 3, "unknown or unsupported G-code G12"),
        ("G91\n" + HEAD, 1, "incremental positioning (G91) is not supported"),
        (HEAD + "K0 X1.2.3\n", 3, "bad word"),
        (HEAD + "K0 X1 B4\n", 3, "unsupported word B4"),
        (HEAD + "K0 X1 (open comment\n", 3, "not closed with ')'"),
        (HEAD + "K0 X#1\n", 3, "macro variables"),
        (HEAD + "K0 X1 X2\n", 3, "given twice"),
        ("G90\nM98 P100\n", 2, "unsupported M-code M98"),
        # one curve per program, starting where the tool is, with one feed
        (HEAD + "K0 X1\nK0 X2\nK0 X3\nK1\nK1\nK1\nK1\nG06.2 K0 X3\n", 10, "only one NURBS curve"),
        ("G0 X5 Y0 Z0\n" + HEAD, 3, "must start at the current position X5. Y0. Z0."),
        (HEAD + "K0 X1 F1000\n", 3, "one toolpath has one programmed feed"),
        ("G06.2 P4 K0 X0 Y0 Z0\n", 1, "no feed F"),
        ("G06.2 P4 K0 X0 Z0 F100\n", 1, "Y has no value yet"),
        # orientation words: one kind throughout, each vector block with its vector
        (HEAD.replace("Z0 F", "Z0 A0 C0 F") + "K0 X1 (TOOLVEC I0 J0 K-1)\n", 3, "use one kind"),
        (
            HEAD.replace("F3000", "F3000 (TOOLVEC I0 J0 K-1)") + "K0 X1 Y0\n",
            3,
            "without its (TOOLVEC",
        ),
        (HEAD + "K0 X1 (TOOLVEC I0 J0)\n", 3, "bad tool-vector comment"),
        (HEAD.replace("F3000", "F3000 (TOOLVEC I0 J0 K0)"), 2, "(0, 0, 0) is no orientation"),
        (HEAD + "M8\n", 3, "only NURBS blocks"),
    ],
)
def test_broken_rules_are_rejected_with_their_line(program: str, line: int, phrase: str) -> None:
    with pytest.raises(ToolpathError) as info:
        read_g06_2(program)
    message = str(info.value)
    assert message.startswith(f"line {line}: "), message
    assert info.value.where == f"line {line}"
    assert phrase in message, message


def test_program_without_curve() -> None:
    with pytest.raises(ToolpathError, match=r"no G06\.2 NURBS curve"):
        read_g06_2("G90\nG01 X1 Y2 Z3 F100\n")


def test_weights_and_knots_are_kept() -> None:
    program = (
        "G06.2 P3 K0 X0 Y0 Z0 R1 F600\n"
        "K0 X10 Y0 Z0 R0.5\n"
        "K0 X10 Y10 Z0 R2.\n"
        "K0.5 X0 Y10 Z0 R1\n"
        "K1\nK1\nK1\n"
    )
    toolpath = read_g06_2(program)
    assert_allclose(toolpath.path.tip.weights, [1, 0.5, 2, 1])
    assert_allclose(toolpath.path.tip.knots, [0, 0, 0, 0.5, 1, 1, 1])
    text = write_g06_2(toolpath)
    assert "R0.5" in text and "R2." in text and "F600." in text
    assert math.isclose(read_g06_2(text).path.feed_m_per_s, 0.01, rel_tol=1e-12)


def test_inner_knot_of_multiplicity_degree_is_accepted() -> None:
    # K0.5 three times in a cubic: a C0 corner through the control point, not a break.
    program = HEAD + "K0 X1\nK0 X2\nK0 X3\nK.5 X4\nK.5 X5\nK.5 X6\nK1\nK1\nK1\nK1\n"
    toolpath = read_g06_2(program)
    assert_allclose(toolpath.path.tip([0.5])[0], [0.003, 0, 0], atol=1e-15)  # control point 3


def test_export_refuses_what_g06_2_cannot_hold() -> None:
    from twin_server.toolpath import DualNurbsPath, Nurbs, Toolpath

    knots = [0] * 6 + [1] * 6
    points = np.column_stack([np.linspace(0, 0.01, 6), np.zeros(6), np.zeros(6)])
    quintic = Nurbs(5, knots, points)
    vertical = Nurbs(5, knots, np.tile([0.0, 0.0, -1.0], (6, 1)))
    toolpath = Toolpath("quintic", DualNurbsPath(quintic, vertical, OrientationForm.VECTOR, 0.01))
    with pytest.raises(ToolpathError, match="degree 1 to 3"):
        write_g06_2(toolpath)
