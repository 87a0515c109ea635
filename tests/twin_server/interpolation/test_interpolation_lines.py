"""Interpolation errors on an imported G-code program name its lines (issue 15).

The importers keep the line of every fitted pose (G01) or knot (G06.2) at its path parameter;
:func:`interpolate_toolpath` extends the message of an error that has a path parameter ``u`` by
the lines there, keeping its type and attributes.
"""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from shared.errors import KinematicsError
from shared.machine import Machine
from twin_server.interpolation import InterpolationError, toolpaths
from twin_server.interpolation.toolpaths import interpolate_toolpath, with_source_lines
from twin_server.toolpath import ToolpathError, read_g01, read_g06_2
from twin_server.toolpath.model import Toolpath, lines_at

# Line 1 switches tool-centre-point programming on; the moves are lines 2 to 5. Fitting adds
# chord midpoints at the corners (the sites then carry the line of their move).
NEAR_VERTICAL = """G43.5
G01 X10. Y0. Z0. I0.001 J-0.1 K-1. F600
X20. I0.001 J0 K-1.
X30. Y5. I0.001 J0.2 K-1.
X40. Y10. I0.1 J0.2 K-1.
"""
NEAR_VERTICAL_ENDS_MM = np.array([[10, 0, 0], [20, 0, 0], [30, 5, 0], [40, 10, 0]], dtype=float)

RANK_3 = """\
G0 X0 Y0 Z0
G06.2 P3 K0 X0 Y0 Z0 F3000
K0 X0 Y5 Z0
K0 X5 Y5 Z0
K1 X10 Y5 Z0
K2
K2
K2
"""


def named_lines(message: str) -> tuple[int, int]:
    """The ``(first, last)`` lines of the ``(G-code line(s) ...)`` suffix of ``message``."""
    match = re.search(r"\(G-code lines? (\d+)(?:-(\d+))?\)$", message)
    assert match is not None, message
    first = int(match.group(1))
    return first, int(match.group(2) or first)


def test_g01_sites_carry_the_line_of_their_move() -> None:
    toolpath = read_g01(NEAR_VERTICAL)
    sites = toolpath.source_lines
    assert toolpath.fit is not None and toolpath.fit.chord_points_added > 0
    assert len(sites) == toolpath.fit.n_points + toolpath.fit.chord_points_added
    u = np.array([s[0] for s in sites])
    lines = [s[1] for s in sites]
    assert u[0] == 0.0 and u[-1] == 1.0 and np.all(np.diff(u) > 0)
    assert lines == sorted(lines) and set(lines) == {2, 3, 4, 5}
    # Each site's pose lies on the programmed move of its line (the first pose on its own).
    tips_mm = toolpath.path.tip(u) * 1e3
    for tip_mm, line in zip(tips_mm[1:], lines[1:], strict=True):
        a, b = NEAR_VERTICAL_ENDS_MM[line - 3], NEAR_VERTICAL_ENDS_MM[line - 2]
        t = np.dot(tip_mm - a, b - a) / np.dot(b - a, b - a)
        assert 0.0 < t <= 1.0 + 1e-9
        assert np.linalg.norm(tip_mm - (a + t * (b - a))) <= 1e-6  # the fit tolerance, 1 um


def test_g06_2_sites_are_the_knots_with_their_blocks() -> None:
    toolpath = read_g06_2(RANK_3)
    assert toolpath.source_lines == ((0, 2), (0, 3), (0, 4), (1, 5), (2, 6), (2, 7), (2, 8))
    assert lines_at(toolpath, 0.5) == (4, 5)
    assert lines_at(toolpath, 1.0) == (5, 5)
    assert lines_at(toolpath, 1.5) == (5, 6)
    assert lines_at(toolpath, 2.0) == (8, 8)


def test_lines_at_the_ends_and_without_sites() -> None:
    toolpath = read_g01(NEAR_VERTICAL)
    assert lines_at(toolpath, 0.0) == (2, 2)
    assert lines_at(toolpath, -0.1) == (2, 2)
    assert lines_at(toolpath, 1.0) == (5, 5)
    assert lines_at(replace(toolpath, source_lines=()), 0.5) is None


@pytest.mark.parametrize(
    ("sites", "expected"),
    [
        (((0.5, 3), (0.2, 4)), "source_lines.1: expected sites sorted by u"),
        (((0.5, 0),), "source_lines.0: expected a pair"),
        (((float("nan"), 3),), "source_lines.0: expected a pair"),
        (((0.5, 2.0),), "source_lines.0: expected a pair"),
    ],
)
def test_source_lines_are_validated(sites: tuple[tuple[float, int], ...], expected: str) -> None:
    toolpath = read_g01(NEAR_VERTICAL)
    with pytest.raises(ToolpathError, match=re.escape(expected)):
        replace(toolpath, source_lines=sites)


def test_no_schedule_names_the_g_code_line(
    paper_machine: Machine, monkeypatch: pytest.MonkeyPatch
) -> None:
    # One repair round is too few for this program on the paper's machine (the C jerk near the
    # vertical): the interpolator's own error, only the options are forced.
    plain = toolpaths.options_for
    monkeypatch.setattr(
        toolpaths,
        "options_for",
        lambda *a, **k: replace(plain(*a, **k), max_repair_iterations=1),
    )
    toolpath = read_g01(NEAR_VERTICAL)
    with pytest.raises(InterpolationError) as info:
        interpolate_toolpath(toolpath, paper_machine)
    err = info.value
    assert type(err) is InterpolationError
    assert err.u is not None and err.s_m is not None
    assert err.axis is not None and err.limit is not None
    assert "no schedule within the limits after 1 repair rounds" in str(err)
    first, last = named_lines(str(err))
    # Independently: the programmed move (polyline) nearest the tool tip at err.u.
    tip_mm = toolpath.path.tip(np.array([err.u]))[0] * 1e3
    a, b = NEAR_VERTICAL_ENDS_MM[:-1], NEAR_VERTICAL_ENDS_MM[1:]
    t = np.clip(
        np.einsum("ij,ij->i", tip_mm - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1
    )
    move_line = 3 + int(np.argmin(np.linalg.norm(tip_mm - (a + t[:, None] * (b - a)), axis=1)))
    assert last == move_line and first in (move_line - 1, move_line)


def test_an_error_keeps_its_type_and_attributes() -> None:
    toolpath = read_g06_2(RANK_3)
    err = InterpolationError("too fast here", s_m=0.004, u=1.5, axis="axis X", limit="X jerk")
    out = with_source_lines(err, toolpath)
    assert type(out) is InterpolationError and out is not err
    assert str(out) == "too fast here (G-code lines 5-6)"
    assert (out.s_m, out.u, out.axis, out.limit) == (0.004, 1.5, "axis X", "X jerk")
    at_knot = with_source_lines(InterpolationError("here", u=1.0), toolpath)
    assert str(at_knot) == "here (G-code line 5)"


def test_errors_without_a_place_or_without_lines_pass_unchanged() -> None:
    toolpath = read_g06_2(RANK_3)
    no_place = InterpolationError("max_cycles: too many cycles")
    assert with_source_lines(no_place, toolpath) is no_place
    travel = KinematicsError("axis X = 400 mm outside travel [-300, 300] mm")
    assert with_source_lines(travel, toolpath) is travel
    placed = InterpolationError("here", u=0.5)
    bare: Toolpath = replace(toolpath, source_lines=())
    assert with_source_lines(placed, bare) is placed
