"""The shipped standard paths: present, reproducible from their designs, inside the travel."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import Axis
from shared.machine import Machine
from twin_server.toolpath import (
    ToolpathError,
    ToolpathFormat,
    detect_format,
    load_toolpath,
    standard_toolpath_names,
    summarize,
    toolpath_to_document,
    toolpath_to_json,
    write_g06_2,
)
from twin_server.toolpath.designs import DESIGNS
from twin_server.toolpath.model import span_samples


def test_the_three_standard_paths_are_shipped() -> None:
    assert standard_toolpath_names() == ("circle", "cone-frustum", "s-curve")


@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_shipped_file_equals_its_design(name: str) -> None:
    shipped = toolpath_to_document(load_toolpath(name)).model_dump()
    designed = toolpath_to_document(DESIGNS[name]()).model_dump()
    assert shipped["name"] == designed["name"] == name
    for key in ("knots", "tip_mm"):
        assert_allclose(np.asarray(shipped[key]), np.asarray(designed[key]), rtol=0, atol=1e-9)
    ori = "points" if "points" in shipped["orientation"] else "points_mm"
    assert_allclose(
        np.asarray(shipped["orientation"][ori]),
        np.asarray(designed["orientation"][ori]),
        rtol=0,
        atol=1e-9,
    )


@pytest.mark.parametrize("name", sorted(DESIGNS))
def test_standard_paths_stay_within_travel(name: str, damped_machine: Machine) -> None:
    toolpath = load_toolpath(name)
    u = span_samples(toolpath.path.tip, 32)
    tips, oris = toolpath.path.pose(u)
    q = damped_machine.kinematics.inverse_many(tips, oris)  # raises outside travel
    lo = np.asarray(damped_machine.kinematics.travel_min)
    hi = np.asarray(damped_machine.kinematics.travel_max)
    assert np.all((q >= lo) & (q <= hi))
    assert toolpath.path.feed_m_per_s == pytest.approx(0.05)


def test_s_curve_moves_both_rotary_axes_within_30_degrees(damped_machine: Machine) -> None:
    toolpath = load_toolpath("s-curve")
    length_mm = summarize(toolpath).length_m * 1e3
    assert 100.0 <= length_mm <= 200.0
    u = span_samples(toolpath.path.tip, 32)
    q = damped_machine.kinematics.inverse_many(*toolpath.path.pose(u))
    a_deg = np.degrees(q[:, Axis.A])
    c_deg = np.degrees(q[:, Axis.C])
    assert np.abs(a_deg).max() <= 30.0 + 1e-6
    assert np.ptp(a_deg) > 15.0
    assert np.ptp(c_deg) > 90.0


def test_circle_is_exact() -> None:
    toolpath = load_toolpath("circle")
    u = np.linspace(0.0, 1.0, 1001)
    tips, oris = toolpath.path.pose(u)
    assert_allclose(np.hypot(tips[:, 0], tips[:, 1]), 0.02, rtol=1e-10)
    assert_allclose(tips[:, 2], 0.0, atol=1e-15)
    tilt = np.degrees(np.arccos(-oris[:, 2]))
    assert_allclose(tilt, 10.0, atol=1e-6)


def test_cone_frustum_tool_lies_on_the_cone() -> None:
    toolpath = load_toolpath("cone-frustum")
    u = np.linspace(0.0, 1.0, 1001)
    tips, oris = toolpath.path.pose(u)
    incline = math.radians(10.0)
    axis = np.array([0.0, math.sin(incline), -math.cos(incline)])  # cone axis, pivot side
    angle = np.degrees(np.arccos(np.clip(oris @ axis, -1.0, 1.0)))
    assert_allclose(angle, 15.0, atol=1e-6)
    # The tip circle: radius 40 mm in the inclined plane.
    assert_allclose(np.linalg.norm(tips, axis=1), 0.04, rtol=1e-10)
    assert_allclose(tips @ axis, 0.0, atol=1e-12)


def test_load_toolpath_from_files(tmp_path: Path) -> None:
    circle = load_toolpath("circle")
    json_file = tmp_path / "mine.json"
    json_file.write_text(toolpath_to_json(circle), encoding="utf-8")
    assert load_toolpath(json_file).name == "circle"
    nc_file = tmp_path / "part.nc"
    nc_file.write_text(write_g06_2(circle), encoding="utf-8")
    loaded = load_toolpath(nc_file)
    assert loaded.name == "part"
    assert_allclose(loaded.path.tip.points, circle.path.tip.points, atol=1e-12)
    g01_file = tmp_path / "line.ngc"
    g01_file.write_text("G01 X0 Y0 Z0 F600\nX10\nX20 Y1\n", encoding="utf-8")
    assert load_toolpath(g01_file, ToolpathFormat.G01).fit is not None
    with pytest.raises(ToolpathError, match="not a standard toolpath"):
        load_toolpath("no-such-path")
    bad = tmp_path / "bad.nc"
    bad.write_text("G01 X0 Y0 Z0 F600\nG91 X1\n", encoding="utf-8")
    with pytest.raises(ToolpathError) as info:
        load_toolpath(bad)
    assert str(info.value).startswith(f"{bad}: line 2: ")
    assert info.value.where == "line 2"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('  {"name": "x"}', ToolpathFormat.JSON),
        ("G90\nG06.2 P4 K0 X0 Y0 Z0 F100\n", ToolpathFormat.G06_2),
        ("N10 g6.2 K0 X0\n", ToolpathFormat.G06_2),
        ("(G06.2 is mentioned in a comment)\nG01 X1 F100\n", ToolpathFormat.G01),
        ("G01 X1 F100 ; not G06.2\n", ToolpathFormat.G01),
        ("G06.25 X1\n", ToolpathFormat.G01),
    ],
)
def test_format_detection(text: str, expected: ToolpathFormat) -> None:
    assert detect_format(text) is expected
